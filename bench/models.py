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
  skin within 3 mm (closed lips and lids) are gap probes: the segment from the vertex to
  that facing skin. ``fused/probes`` counts the gaps flesh spans from end to end (19
  points along the segment, 5 % short of either end, all in flesh tets: the two lips or
  lids are joined there; 0: the opening stayed open everywhere), and "gap middles in
  flesh" the gaps whose middle point alone is in a flesh tet (the measure until session
  8: a gap narrower than twice fTetWild's ~1.5 mm envelope can be covered at its middle by
  one side's flesh bulging into it without being bridged, :func:`gap_state`);
- ``ears``: tets of the flesh beyond the morphed skin in the ear / horn boxes
  (``report.json`` remesh.ears_horns.tets_beyond_skin) and the ear/horn volume (cm^3,
  canonical) that the ears_horns step filled;
- ``teeth``: the longest teeth edge (mm, canonical; the template's are 2.2 / 2.4 mm): a
  collision repair that ran away shows here (session 6: 25-208 mm on 9 of the 15 models
  before the teeth moves were capped).

Last figures (2026-12-13 11:48-12:45 UTC): the 16 heads of issue 6 (10 varied HM08 heads
from bench/consistency.py's generator, seeds 7000-7009, random pose, units and scale, every
second one remeshed; the 6 heads of shared/data) through ``nice -n 5 anatomorph batch
/tmp/s6/scans --out /tmp/s7/out --jobs 2`` at commit 21ad72e plus the remesh peel of tets
in a bone (remesh v4); ``run s`` is the batch's wall time for the steps it ran (remesh,
export)::

               model     tri  run s   tets inv min dih  <5   X in bone mus in in 1mm   mouth    lids  ears    cm3 teeth
      creature_beast   64618    193  49845   0    8.40   0 202       3  0.963  0.982   16/31    0/11  1246  23.07   4.8
          crossings {'skin-eye_left': 180, 'skin-eye_right': 22}
          muscles under the inside rule (fraction, needed) {'depressor_labii_inferioris_left': (0.958, 0.97), 'orbicularis_oculi_palpebral_left': (0.785, 0.9), 'orbicularis_oculi_palpebral_right': (0.812, 0.9)}
           hm08_7000    8788    160  52372   0    5.17   0   0       3  0.965  0.978   2/115    1/18   394   5.09   2.4
           hm08_7001   11820    194  51754   0    6.18   0   8       1  0.970  0.979    6/34    3/17   127   2.25   2.4
          crossings {'skin-eye_left': 8}
           hm08_7002    8788    257  53279   0    5.53   0   0       1  0.975  0.984    5/59     4/9   348   7.25   2.4
           hm08_7003   10592    185  55300   0    5.73   0  60       5  0.969  0.979    0/42    2/34  1428  21.56   2.4
          crossings {'skin-cranium': 60}
           hm08_7004    8788    164  41419   0    5.58   0   0       1  0.970  0.978  28/151    1/24   514   7.96   2.4
           hm08_7005   10710    163  49344   0    8.98   0   0       4  0.979  0.989    0/17    4/38   613   9.80   2.4
           hm08_7006    8788    198  47271   0   12.41   0  18       2  0.973  0.983    4/74    5/20   639  10.22   2.4
          crossings {'skin-cranium': 18}
           hm08_7007   11861    165  58285   0   11.28   0   0       2  0.974  0.985     0/5    4/29   328   5.07   2.4
           hm08_7008    8788    196  50303   0   10.25   0   0       1  0.972  0.984    5/19    8/23    69   1.79   2.3
           hm08_7009   16109    162  59403   0    5.33   0  10       2  0.974  0.987    1/11    6/36   157   4.16   2.4
          crossings {'skin-eye_right': 10}
           ict_dev_0   67058    188  76233   0    5.18   0   0       2  0.988  0.997    9/77     0/0  1162  28.74   2.4
          muscles under the inside rule (fraction, needed) {'orbicularis_oris_lower': (0.961, 0.97)}
           ict_dev_1   22288    153  63404   0    7.38   0   0       2  0.976  0.991  13/109    7/30   892  17.09   2.3
          muscles under the inside rule (fraction, needed) {'levator_labii_superioris_alaeque_nasi_left': (0.896, 0.9299999999999999)}
           ict_dev_2   22288    177  64105   0    6.71   0  32       4  0.978  0.996   7/131    1/11   814  11.45   2.4
          crossings {'skin-cranium': 32}
           ict_dev_3   56719    153  67424   0   13.19   0   0       0  0.993  0.999  11/108     0/3   590  11.28   2.3
         statue_igea  268686    136  49130   0    5.95   0 1039       2  0.970  0.986   35/64     4/8   713  12.04   2.4
          crossings {'skin-cranium': 832, 'cranium-eye_left': 128, 'cranium-eye_right': 79}
          muscles under the inside rule (fraction, needed) {'orbicularis_oculi_palpebral_left': (0.671, 0.9), 'orbicularis_oculi_palpebral_right': (0.819, 0.9)}

The columns added afterwards (same folders, 8 heads): skin self-intersecting triangles
(:func:`tasks.export.model.self_intersecting_faces`) 83 (hm08_7000), 330 (7001), 146
(7003), 124 (7006), 269 (7009), 133 (ict_dev_2), 1372 (creature), 1130 (statue); the skin
crossings that touch one of
them: 7001 8 of 8, 7006 18 of 18, 7009 10 of 10, 7003 42 of 60, ict_dev_2 17 of 32, creature
98 of 202, statue 131 of 832; the in-bone centroids lie at most 0.01-0.35 mm inside the bone
(the fTetWild envelope is ~1.5 mm).

Met on all 16: 0 inverted tets, minimum dihedral >= 5 deg (lowest 5.17, hm08_7000), teeth
intact, ears/horns in the flesh (the creature's 1246 tets beyond its skin, 23 cm^3).
Not met: edge crossings of the skin with the eyes or the cranium on 7 of 16. The morphed
skin crosses itself on every head (83-1372 triangles: the eyelids and eye pockets, the lips,
the nostrils), and most of the remaining crossings are at those places, where the side
of the skin an inner surface must keep to is not defined and the repair does not
converge (the fix belongs to surface_morph: two local pushes tried offline in session 7
made the count grow). The statue's carved eyes
are inside its cranium. 1-5 flesh tets per head have their centroid inside a bone, at
most 0.35 mm deep (peeling them keeps the boundary a manifold only where they touch it;
the rest are within fTetWild's envelope of the bone surface). 4 heads have a muscle under
the inside rule (the palpebral orbicularis oculi on the creature and the statue, in lids
whose skin crosses itself, where the confinement of :mod:`tasks.volume_morph` did not
converge in its 20 + 20 passes on the creature;
depressor labii inferioris on the creature; orbicularis oris lower on ict_dev_0; LLSAN on
ict_dev_1). Some lip and lid gap probes are meshed over on most heads.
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
    gaps as segments from the vertex to the facing skin, ``(start (k, 3), end (k, 3))``."""
    from tasks.remesh import core as rc

    at = np.flatnonzero(region & rc.fusion_risk(SV, SF, GAP_M))
    g, N = facing_gaps(SV, SF, at)
    sel = g < GAP_M
    return SV[at[sel]], SV[at[sel]] + g[sel, None] * N[at[sel]]


#: points along a gap segment tested for flesh (the 5 % at either end excluded)
GAP_SAMPLES = np.linspace(0.05, 0.95, 19)


def gap_state(TV, TT, start, end):
    """``(covered (k,) bool, bridged (k,) bool)`` per gap: its middle point lies in a flesh
    tet / every one of :data:`GAP_SAMPLES` along it does (flesh spans the whole gap: the two
    lips or lids are joined there). A gap narrower than twice fTetWild's envelope (~1.5 mm)
    can be covered at its middle by the flesh of one side bulging into it (session 9: on
    the creature the 20 covered mouth probes were 0.9-1.7 mm gaps covered 0.01-0.45 mm
    deep) without being bridged."""
    from tasks.remesh import core as rc

    k = len(start)
    if not k:
        return np.zeros(0, bool), np.zeros(0, bool)
    t = GAP_SAMPLES[None, :, None]
    P = (start[:, None, :] * (1.0 - t) + end[:, None, :] * t).reshape(-1, 3)
    _, _, ins = rc.locate_bary(TV, TT, P, clip=False)
    ins = ins.reshape(k, len(GAP_SAMPLES))
    return ins[:, len(GAP_SAMPLES) // 2], ins.all(1)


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
    from tasks.export.model import self_intersecting_faces
    from tasks.template_bones.core import _edges

    SV0, SF0 = mesh["skin"]
    sx = self_intersecting_faces(SV0, SF0)
    sxv = np.zeros(len(SV0), bool)
    sxv[SF0[sx].ravel()] = True
    SE0 = _edges(SF0)
    cross, cross_at_sx = {}, {}
    for a, b in PAIRS:
        c = crossings(*mesh[a], *mesh[b])
        cross[f"{a}-{b}"] = len(c[0]) + len(c[2])
        if a == "skin":
            # crossings whose skin triangle / skin edge touches a self-intersecting skin
            # triangle: there the skin crosses itself, and no inner surface can clear it
            cross_at_sx[f"{a}-{b}"] = int(sxv[SF0[c[1]]].any(1).sum() + sxv[SE0[c[2]]].any(1).sum())
    C = TV[TT].mean(1)
    inbone, depth = {}, 0.0
    for k in ("cranium", "jaw", "eye_left", "eye_right"):
        m = tc.winding(*mesh[k], C) > 0.5
        inbone[k] = int(m.sum())
        if m.any():   # how deep inside the bone those centroids lie
            depth = max(depth, float(tc._closest(*mesh[k], C[m])[0].max()))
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
        cov, bri = gap_state(TV, TT, *gap_probes(SV, SF, reg))
        lm[key] = (int(bri.sum()), int(len(cov)))
        lm[key + "_mid_covered"] = int(cov.sum())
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
            "in_bone_total": int(sum(inbone.values())), "in_bone_max_depth_mm": round(1e3 * depth, 2),
            "skin_self_x_faces": int(sx.sum()), "crossings_at_skin_self_x": cross_at_sx,
            "muscle_in": float(ins.mean()), "muscle_in_1mm": float(near.mean()),
            "muscles_below_rule": mus_fail,
            "mouth": lm["mouth"], "lids": lm["lids"],
            "mouth_mid_covered": lm["mouth_mid_covered"], "lids_mid_covered": lm["lids_mid_covered"],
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
        print(f"      skin self-intersecting triangles {r['skin_self_x_faces']}; in-bone centroids at most "
              f"{r['in_bone_max_depth_mm']:.2f} mm deep; gap middles in flesh: mouth "
              f"{r['mouth_mid_covered']}, lids {r['lids_mid_covered']}", flush=True)
        if r["X"]:
            print("      crossings", {k: v for k, v in r["crossings"].items() if v},
                  "of which at skin self-intersections",
                  {k: v for k, v in r["crossings_at_skin_self_x"].items() if v}, flush=True)
        if r["muscles_below_rule"]:
            print("      muscles under the inside rule (fraction, needed)", r["muscles_below_rule"], flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
