"""Checks of finished models (issue 6 "must show"), read from the output folders that
``anatomorph run`` / ``anatomorph batch`` wrote: one row per ``OUT/<name>/``.

    nice -n 10 .venv/bin/python bench/models.py OUT [OUT/<name> ...] [--json FILE]

Everything is read from the exported files (``model/*.ply``, ``model/flesh.vtu``,
``model/model.json``, ``report.json``), as a user's tools would see them, and mapped to the
model's canonical frame (``T_target_to_canonical``: metres at template size) so the
thresholds mean the same on every head. Columns:

- ``tets`` / ``inv`` / ``min dih`` / ``<5``: flesh tets, tets with volume <= 0, the smallest
  dihedral angle (deg) and how many tets have one under 5 deg;
- ``X``: edge/triangle crossings (tasks.collisions.core.crossings, both ways) summed over
  the pairs skin-cranium, skin-jaw, skin-eyes, cranium-jaw, cranium-eyes, jaw-eyes (0: no
  intersection among skin, cranium, jaw and eyes); the flesh's own inner surfaces are
  checked by ``in bone``: flesh tets whose centroid lies inside the cranium, jaw or an eye
  (winding number > 0.5);
- ``mus in``: fraction of the muscle-surface vertices (model/muscles/*.ply) inside a flesh
  tet, and ``mus in 1mm``: inside or within 1 mm of the flesh (the exported muscle
  surfaces are the refitted B-spline solids' boundaries; the flesh is fTetWild's
  approximation of the region within its envelope); muscles whose fraction (within 1 mm)
  is under the template's own rule (templates/muscles.json ``min_inside``, default 0.99,
  minus 0.02, as tests/template_muscles applies to the template) are listed;
- ``mouth`` / ``lids``: the openings after the remesh. Skin vertices of the mouth slit
  (between the lips, 3 mm short of each corner: :func:`mouth_region`) / of the palpebral
  fissures (within the eye radius + 8 mm of an eye's centre, in front of it and within 5 mm
  of its height: the lid margins, not the lid crease folds) whose normal ray meets facing
  skin within 3 mm (closed lips and lids) are gap probes, placed in the middle of each such gap; ``fused/probes`` counts the probes some
  flesh tet covers (0: the opening stayed open everywhere);
- ``ears``: tets of the flesh beyond the morphed skin in the ear / horn boxes
  (``report.json`` remesh.ears_horns.tets_beyond_skin) and the ear/horn volume (cm^3,
  canonical) that the ears_horns step filled;
- ``teeth``: the longest teeth edge (mm, canonical; the template's are 2.2 / 2.4 mm): a
  collision repair that ran away shows here (session 6: 25-208 mm on 9 of the 15 models
  before the teeth moves were capped).

Last figures (2026-12-13 10:05-10:40 UTC, load 5-8): the 16 heads of issue 6 (10 varied
HM08 heads from bench/consistency.py's generator, seeds 7000-7009, random pose, units and
scale, every second one remeshed; the 6 heads of shared/data) through ``anatomorph batch
/tmp/s6/scans --out /tmp/s6/out2 --jobs 2`` at commit c7245ac (collisions v3 with the
edge check and the teeth cap, remesh with the quality guarantee and the lips opened);
``run s`` is the batch's wall time for the steps it ran (collisions, remesh, export; 1 s
where another process had built them)::

               model     tri  run s   tets inv min dih  <5   X in bone mus in in 1mm   mouth    lids  ears    cm3 teeth
      creature_beast   64618    173  49976   0    8.77   0 244       5  0.963  0.983   18/31    0/11  1250  23.07   4.8
          crossings {'skin-eye_left': 170, 'skin-eye_right': 74}
          muscles under the inside rule (fraction, needed) {'orbicularis_oculi_palpebral_left': (0.826, 0.9), 'orbicularis_oculi_palpebral_right': (0.769, 0.9)}
           hm08_7000    8788    133  51853   0    5.46   0   0       1  0.968  0.977   2/115    2/18   375   5.09   2.4
           hm08_7001   11820    415  53273   0   10.53   0  30       4  0.970  0.979    2/34    3/17   154   2.25   2.4
          crossings {'skin-eye_left': 30}
           hm08_7002    8788    521  51966   0    8.00   0   0       8  0.974  0.987    3/59     5/9   388   7.25   2.4
           hm08_7003   10592    552  54636   0   10.78   0  74       1  0.967  0.981    0/42    4/34  1248  21.56   2.4
          crossings {'skin-cranium': 74}
           hm08_7004    8788    441  41005   0    6.22   0   0       3  0.968  0.976  20/151    1/24   574   7.96   2.4
           hm08_7005   10710    740  48612   0   12.75   0   0       2  0.979  0.989    1/17    5/38   590   9.80   2.4
           hm08_7006    8788    733  49266   0   10.25   0  24       0  0.973  0.982    2/74    5/20   723  10.22   2.4
          crossings {'skin-cranium': 24}
           hm08_7007   11861    165  59894   0    9.31   0   0       5  0.977  0.990     0/5    7/29   319   5.07   2.4
           hm08_7008    8788    135  53280   0    5.40   0   0       1  0.971  0.984    9/19    6/23    76   1.79   2.3
           hm08_7009   16109    182  61501   0    6.67   0  44       1  0.976  0.987    1/11    1/36   192   4.16   2.4
          crossings {'skin-eye_right': 44}
           ict_dev_0   67058    134  75136   0    5.33   0   0       2  0.986  0.995    4/77     0/0  1215  28.74   2.4
          muscles under the inside rule (fraction, needed) {'orbicularis_oris_lower': (0.903, 0.97)}
           ict_dev_1   22288      1  63835   0    7.19   0   0       2  0.978  0.992  13/109    2/30  1057  17.09   2.3
          muscles under the inside rule (fraction, needed) {'levator_labii_superioris_alaeque_nasi_left': (0.894, 0.9299999999999999)}
           ict_dev_2   22288    205  64074   0    8.74   0  32       6  0.974  0.993   5/131    2/11  1063  11.45   2.4
          crossings {'skin-cranium': 32}
           ict_dev_3   56719      1  68444   0   10.98   0   0       3  0.994  0.999  15/108     1/3   505  11.28   2.3
         statue_igea  268686    231  46302   0   10.93   0 1039       3  0.961  0.982   20/64     5/8   654  12.04   2.4
          crossings {'skin-cranium': 832, 'cranium-eye_left': 128, 'cranium-eye_right': 79}
          muscles under the inside rule (fraction, needed) {'orbicularis_oculi_palpebral_left': (0.671, 0.9), 'orbicularis_oculi_palpebral_right': (0.676, 0.9)}

Met on all 16: 0 inverted tets, minimum dihedral >= 5 deg (lowest 5.33, ict_dev_0), teeth
intact, ears/horns in the flesh (the creature's 1250 tets beyond its skin, 23 cm^3).
Not met: edge crossings of the skin with the eyes or the cranium on 7 of 16 (the eye
pockets' deep skin and capped fans reaching into the orbit: the repair's 20 passes do
not converge there; the statue's carved eyes are inside its cranium); 0-8 flesh tets with
their centroid in a bone; 4 heads with a muscle under the inside rule (the palpebral
orbicularis oculi on the creature and the statue, orbicularis oris lower on ict_dev_0,
levator labii superioris alaeque nasi on ict_dev_1); some lip and lid gap probes meshed
over on most heads.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GAP_M = 3e-3
PAIRS = [("skin", "cranium"), ("skin", "jaw"), ("skin", "eye_left"), ("skin", "eye_right"),
         ("cranium", "jaw"), ("cranium", "eye_left"), ("cranium", "eye_right"),
         ("jaw", "eye_left"), ("jaw", "eye_right")]


def _apply(T, P):
    T = np.asarray(T, np.float64)
    return np.asarray(P, np.float64) @ T[:3, :3].T + T[:3, 3]


def load_mesh(p: Path, T):
    import trimesh

    m = trimesh.load(p, process=False, force="mesh")
    return _apply(T, m.vertices), np.asarray(m.faces, np.int64)


def facing_gaps(SV, SF, at):
    """For the skin vertices ``at``: the distance along the outward normal to the first
    skin triangle that faces back (the other lip or lid; inf where none), and the vertex
    normals ``(g (k,), N (n, 3))``."""
    import trimesh

    from tasks.remesh import core as rc

    N = rc.vertex_normals(SV, SF)
    g = np.full(len(at), np.inf)
    if not len(at):
        return g, N
    m = trimesh.Trimesh(SV, SF, process=False)
    loc, ri, ti = m.ray.intersects_location(SV[at] + 1e-7 * N[at], N[at], multiple_hits=True)
    for k in range(len(at)):
        s = np.flatnonzero(ri == k)
        d = np.linalg.norm(loc[s] - SV[at[k]], axis=1)
        ok = (d > 1e-6) & (m.face_normals[ti[s]] @ N[at[k]] < -0.2)
        if ok.any():
            g[k] = d[ok].min()
    return g, N


def gap_probes(SV, SF, region):
    """Skin vertices in ``region`` facing other skin within GAP_M along their normal: the
    middle points of those gaps (k, 3)."""
    from tasks.remesh import core as rc

    at = np.flatnonzero(region & rc.fusion_risk(SV, SF, GAP_M))
    g, N = facing_gaps(SV, SF, at)
    sel = g < GAP_M
    return SV[at[sel]] + 0.5 * g[sel, None] * N[at[sel]]


_MOUTH = {}


def mouth_region(n: int) -> np.ndarray:
    """The lips' contact region, on the template (model/skin.ply is in template vertex
    order): skin vertices between the mouth corners (excluding the last 3 mm at each
    corner, where the lips join: the commissure), from 4 mm below the lower
    lip's landmark to 4 mm above the upper lip's, and at most 12 mm behind the corners
    (the lips and the front of the mouth slit; not the deeper mouth bag or the nostrils)."""
    if n not in _MOUTH:
        from flows.simulate import template_refs
        from tasks._store import Store

        store = Store(ROOT / "cache")
        outs = template_refs(store)
        V = store.load_mesh(outs["skin"])[0]
        lm = {k: V[int(v["vid"])] for k, v in store.load_json(outs["landmarks"])["landmarks"].items()}
        if len(V) != n:
            raise ValueError(f"model skin has {n} vertices, the template {len(V)}")
        zc = max(abs(lm["mouth_corner_left"][2]), abs(lm["mouth_corner_right"][2]))
        xc = min(lm["mouth_corner_left"][0], lm["mouth_corner_right"][0])
        _MOUTH[n] = ((np.abs(V[:, 2]) < zc - 3e-3) & (V[:, 1] > lm["lower_lip"][1] - 4e-3)
                     & (V[:, 1] < lm["upper_lip"][1] + 4e-3) & (V[:, 0] > xc - 12e-3))
    return _MOUTH[n]


def check(folder: Path) -> dict:
    import meshio

    from tasks.remesh import core as rc
    from tasks.collisions.core import crossings
    from tasks.template_tets import core as tc

    folder = Path(folder)
    md = folder / "model"
    mj = json.loads((md / "model.json").read_text())
    T = np.asarray(mj["T_target_to_canonical"], np.float64)
    rep = json.loads((folder / "report.json").read_text()) if (folder / "report.json").is_file() else {}
    vt = meshio.read(md / "flesh.vtu")
    TV = _apply(T, vt.points)
    TT = np.asarray(vt.cells_dict["tetra"], np.int64)
    if np.linalg.det(T[:3, :3]) < 0:   # a mirroring frame map flips every tet
        TT = TT[:, [0, 2, 1, 3]]
    vol = tc.tet_volumes(TV, TT)
    dih = tc.dihedral_angles(TV, TT)
    dmin = dih.min(axis=1)
    mesh = {k: load_mesh(md / f"{k}.ply", T) for k in ("skin", "cranium", "jaw", "eye_left", "eye_right")}
    cross = {f"{a}-{b}": sum(len(c) for c in crossings(*mesh[a], *mesh[b])[::2]) for a, b in PAIRS}
    C = TV[TT].mean(1)
    inbone = {k: int((tc.winding(*mesh[k], C) > 0.5).sum()) for k in ("cranium", "jaw", "eye_left", "eye_right")}
    mfiles = sorted((md / "muscles").glob("*.ply"))
    Ms = [load_mesh(p, T)[0] for p in mfiles]
    MP = np.vstack(Ms)
    _, _, ins = rc.locate_bary(TV, TT, MP, clip=False)
    BF, _, _ = tc.boundary_faces(TT)
    near = ins.copy()
    if (~ins).any():
        d, _, _ = tc._closest(TV, BF, MP[~ins])
        near[~ins] = d < 1e-3
    # per muscle, against the template's own rule (tests/template_muscles
    # test_real_inside_flesh: surface vertices >= the table's min_inside (default 0.99)
    # - 0.02), here counting vertices inside the flesh or within 1 mm of it
    need = {m["name"]: m.get("inside_exception", {}).get("min_inside", 0.99)
            for m in json.loads((ROOT / "templates" / "muscles.json").read_text())["muscles"]}
    per, o = {}, 0
    for p, M_ in zip(mfiles, Ms):
        f = float(near[o:o + len(M_)].mean())
        o += len(M_)
        tab = p.stem[:-5] if p.stem.endswith("_left") else p.stem[:-6] if p.stem.endswith("_right") else p.stem
        per[p.stem] = (round(f, 3), need.get(tab, 0.99) - 0.02)
    mus_fail = {k: v for k, v in per.items() if v[0] < v[1]}
    SV, SF = mesh["skin"]
    lm = {}
    try:
        from tasks.remesh.task import eyelid_region

        E = [mesh["eye_left"][0], mesh["eye_right"][0]]
        lids = np.zeros(len(SV), bool)
        for Ee in E:   # the fissure: near the eye, in front of it, +-5 mm of its centre
            c = Ee.mean(0)
            lids |= eyelid_region(SV, [Ee], 8e-3) & (np.abs(SV[:, 1] - c[1]) < 5e-3) & (SV[:, 0] > c[0])
    except Exception:   # noqa: BLE001 - figures only
        lids = np.zeros(len(SV), bool)
    mouth = mouth_region(len(SV))
    for key, reg in (("mouth", mouth), ("lids", lids)):
        q = gap_probes(SV, SF, reg)
        if len(q):
            _, _, cov = rc.locate_bary(TV, TT, q, clip=False)
            lm[key] = (int(cov.sum()), int(len(q)))
        else:
            lm[key] = (0, 0)
    teeth_edge = 0.0
    for k in ("teeth_upper", "teeth_lower"):
        if (md / f"{k}.ply").is_file():
            V_, F_ = load_mesh(md / f"{k}.ply", T)
            teeth_edge = max(teeth_edge, float(np.linalg.norm(V_[F_] - V_[np.roll(F_, 1, axis=1)], axis=2).max()))
    eh = (rep.get("remesh") or {}).get("ears_horns") or {}
    ehv = (rep.get("ears_horns") or {}).get("per_box") or {}
    return {"name": folder.name, "tets": int(len(TT)), "inv": int((vol <= 0).sum()),
            "min_dih": float(dmin.min()), "below5": int((dmin < 5).sum()),
            "crossings": cross, "X": int(sum(cross.values())), "in_bone": inbone,
            "in_bone_total": int(sum(inbone.values())),
            "muscle_in": float(ins.mean()), "muscle_in_1mm": float(near.mean()),
            "muscles_below_rule": mus_fail,
            "mouth": lm["mouth"], "lids": lm["lids"],
            "ears_tets": eh.get("tets_beyond_skin"),
            "ears_cm3": round(sum(v.get("volume_mm3_canonical", 0.0) for v in ehv.values()) / 1e3, 2),
            "teeth_max_edge_mm": round(1e3 * teeth_edge, 1),
            "seconds": rep.get("seconds"),
            "triangles": (rep.get("clean") or {}).get("input_faces")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+", help="OUT folders or OUT/<name> folders")
    ap.add_argument("--json", default="")
    a = ap.parse_args(argv)
    folders = []
    for p in map(Path, a.paths):
        if (p / "model" / "model.json").is_file():
            folders.append(p)
        else:
            folders += sorted(q.parent.parent for q in p.glob("*/model/model.json"))
    print(f"{'model':>16} {'tri':>7} {'run s':>6} {'tets':>6} {'inv':>3} {'min dih':>7} {'<5':>3} {'X':>3} "
          f"{'in bone':>7} {'mus in':>6} {'in 1mm':>6} {'mouth':>7} {'lids':>7} {'ears':>5} {'cm3':>6} {'teeth':>5}",
          flush=True)
    rows = []
    for f in folders:
        try:
            r = check(f)
        except Exception as e:   # noqa: BLE001 - one bad folder must not stop the table
            print(f"{f.name:>16}  failed: {type(e).__name__}: {e}", flush=True)
            continue
        rows.append(r)
        print(f"{r['name']:>16} {r['triangles'] or 0:7d} {r['seconds'] or 0:6.0f} {r['tets']:6d} {r['inv']:3d} "
              f"{r['min_dih']:7.2f} {r['below5']:3d} {r['X']:3d} {r['in_bone_total']:7d} "
              f"{r['muscle_in']:6.3f} {r['muscle_in_1mm']:6.3f} {'%d/%d' % r['mouth']:>7} "
              f"{'%d/%d' % r['lids']:>7} {r['ears_tets'] if r['ears_tets'] is not None else '-':>5} "
              f"{r['ears_cm3']:6.2f} {r['teeth_max_edge_mm']:5.1f}", flush=True)
        if r["X"]:
            print("      crossings", {k: v for k, v in r["crossings"].items() if v}, flush=True)
        if r["muscles_below_rule"]:
            print("      muscles under the inside rule (fraction, needed)", r["muscles_below_rule"], flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
