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
  points along the segment, 5 % short of either end, all in flesh tets -- exact
  point-in-tet since session 10, :func:`tasks.remesh.core.tets_containing`: the two lips or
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

Last figures (2026-12-13 21:13-21:42 UTC, session 10, commit 1cac38a): the 16 heads of
issue 6 (10 varied HM08 heads from bench/consistency.py's generator, seeds 7000-7009,
random pose, units and scale, every second one remeshed; the 6 heads of shared/data)
through ``nice -n 5 anatomorph batch SCANS --out OUT --jobs 2`` (a fresh-clone ``.ci/run``
alongside all of it, so ``run s`` -- the batch's wall time for the steps it ran, here
remesh and export -- is about twice the quiet figure)::

               model     tri  run s   tets inv min dih  <5   X in bone mus in in 1mm   mouth    lids  ears    cm3 teeth
      creature_beast   64618    297  49034   0    6.41   0   0       3  0.981  0.992   0/248    0/42  1292  24.08   2.4
           hm08_7000    8788    258  49994   0    5.46   0   0       2  0.976  0.985   0/122     0/4   591   7.74   2.4
           hm08_7001   11820    234  51696   0    5.80   0   0       0  0.979  0.987    0/30     0/3   131   2.34   2.4
           hm08_7002    8788    193  51514   0   11.37   0   0       1  0.979  0.986    0/53     0/0   433   7.65   2.3
           hm08_7003   10592    226  55701   0   10.92   0   0       0  0.976  0.991    0/50     0/4  1193  18.91   2.4
           hm08_7004    8788    190  40927   0   13.11   0   0       3  0.981  0.989   0/174     0/2   818  10.95   2.4
           hm08_7005   10710    169  48546   0    7.60   0   0       2  0.979  0.988    0/26    0/15   693  10.27   2.4
           hm08_7006    8788    176  47025   0    5.14   0   0       2  0.978  0.985    0/73    0/19   773  10.27   2.4
           hm08_7007   11861    185  56891   0    5.68   0   0       0  0.982  0.991    0/19    0/20   339   7.72   2.4
           hm08_7008    8788    254  50825   0    8.33   0   0       0  0.981  0.988   0/261     0/6   123   2.17   2.3
           hm08_7009   16109    213  60414   0    8.57   0   0       3  0.976  0.986    0/35     0/5   432   7.68   2.4
           ict_dev_0   67058    225  75194   0    6.89   0   0       0  0.998  0.999   0/103     0/1  1291  27.02   2.4
           ict_dev_1   22288    336  59033   0   11.09   0   0       5  0.979  0.990   0/136    0/10   671  10.71   2.6
           ict_dev_2   22288    128  61548   0    5.18   0   0       3  0.994  0.999   0/137     0/1   660  10.63   2.4
           ict_dev_3   56719    150  68991   0   10.03   0   0       2  0.990  0.997   0/126     0/3   461   9.40   2.3
         statue_igea  268686    102  46026   0    6.81   0 351       2  0.985  0.999   0/186    0/16   654  12.19   2.4
          crossings {'skin-cranium': 293, 'cranium-eye_left': 58}

No lid or lip gap is bridged by flesh on any head (session 9: 1-8 lid gaps on 4 heads, one
mouth gap): the remesh's lid push no longer halves itself around 0.2 mm slivers of the lid
margin, and the tets of a gap still bridged after the closing peel are removed together
(report ``remesh.gaps``: 0-22 gaps bridged after closing per head, 0 at the end; 0-9 tets
removed together, 0-2 nodes split, no piece cut off). hm08_7003's right palpebral
orbicularis oculi is under its rule (0.866 within 1 mm, rule 0.90; 0.995 in this
session's first batch, with the gap peel but before the removal): its 58 vertices out of
the flesh lie 0.4-0.6 mm under the skin of the lower lid, where the flesh boundary is up
to 3.6 mm short, and 14-17 mm from any gap sample point, so not where tets were removed
for a gap; that run peeled 33 tets after closing (35 bad after closing; the first batch
26 and 28). Cause not established (fTetWild's output varies from run to run). Every other
muscle is within its rule. Removing every tet that reached into a gap (not only those of
bridged gaps, an earlier version) took the statue's upper orbicularis oris to 0.954 (rule
0.97). hm08_7009's exported skin
has 2 triangles that touch: 0 self-intersections on the surface morph's own skin, 2 on
the exported one mapped back (the two differ by 6e-14 mm). In-bone centroids at most 0.19
mm inside a bone (within fTetWild's ~1.5 mm envelope); gap middles in flesh (the old
measure): mouth 0, lids 0-1 per head.

Not met: the statue's 351 crossings (the same as session 9: the collisions step did not
change). Measured this session: the template's nasal passage, mouth bag and pharynx are
one unsnapped part of the skin (3597 vertices, template y -94..-22 mm) that moves almost
rigidly with the surface morph's Poisson field; on the statue it moves up by 26.7 mm
(canonical), its snapped nostril rims by 11-13 mm, and the cranium's nasal walls 5-9 mm
from it in the template by 16-19 mm, so the passage engulfs them (3.5 mm plates of bone
with air on both sides); on the same statue decimated to 100k triangles the passage moves
13.1 mm and there are 0 crossings. The cranium dents then fold the bone (164
self-intersecting cranium faces after 2 passes) and diverge (largest move 11 m by pass
20); the best pass is kept (959 -> 293 edge crossings). Tried and not adopted: dents along
fixed inward normals (1081 crossings), spatial instead of graph smoothing of the dents
(208 crossings, 98 cranium self-intersections), cranium vertices near a cavity following
its displacement (154 crossings, 258 cranium self-intersections).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tasks.remesh import core as rc  # noqa: E402
# the gap probes are the remesh's (it removes the flesh it finds bridging them; GAP_M is
# their default width); end_to_end.py uses facing_gaps from here
from tasks.remesh.core import GAP_M, facing_gaps, gap_probes, gap_state  # noqa: E402,F401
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


_MOUTH = {}


def mouth_region(n: int) -> np.ndarray:
    """The lips' contact region, on the template (model/skin.ply is in template vertex
    order): :func:`tasks.remesh.task.lips_contact_region` -- skin vertices between the
    mouth corners (excluding the last 3 mm at each corner, where the lips join: the
    commissure), from 4 mm below the lower lip's landmark to 4 mm above the upper lip's,
    and at most 12 mm behind the corners (the lips and the front of the mouth slit; not
    the deeper mouth bag or the nostrils). Since session 11 the remesh opens and probes
    this region too."""
    if n not in _MOUTH:
        from flows.simulate import template_refs
        from tasks._store import Store
        from tasks.remesh.task import lips_contact_region, template_landmark_positions

        store = Store(ROOT / "cache")
        outs = template_refs(store)
        V = store.load_mesh(outs["skin"])[0]
        if len(V) != n:
            raise ValueError(f"model skin has {n} vertices, the template {len(V)}")
        lm = template_landmark_positions(V, store.load_json(outs["landmarks"])["landmarks"])
        _MOUTH[n] = lips_contact_region(V, lm)
    return _MOUTH[n]


def check(folder: Path) -> dict:
    import meshio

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
