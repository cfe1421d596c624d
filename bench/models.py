"""Checks of finished models (the quality a model must show), read from the output folders that
``anatomorph run`` / ``anatomorph batch`` wrote: one row per ``OUT/<name>/``.

    nice -n 10 .venv/bin/python bench/models.py OUT [OUT/<name> ...] [--json FILE]

Everything is read from the exported files (``model/*.ply``, ``model/flesh.vtu``,
``model/model.json``, ``report.json``), as a user's tools would see them, and mapped to the
model's canonical frame (``T_target_to_canonical``: metres at template size) so the
thresholds mean the same on every head. Columns:

- ``tets`` / ``inv`` / ``min dih`` / ``<5``: flesh tets, tets with volume <= 0, the smallest
  dihedral angle (deg) and how many tets have one under 5 deg;
- ``X``: edge/triangle crossings (tasks.target.collisions.core.crossings, both ways) summed over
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
  point-in-tet, :func:`tasks.target.remesh.core.tets_containing`: the two lips or
  lids are joined there; 0: the opening stayed open everywhere), and "gap middles in
  flesh" the gaps whose middle point alone is in a flesh tet (a gap narrower than twice
  fTetWild's envelope can be covered at its middle by one side's flesh bulging into it
  without being bridged, :func:`gap_state`);
- ``ears``: tets of the flesh beyond the morphed skin in the ear / horn boxes
  (``report.json`` remesh.ears_horns.tets_beyond_skin) and the ear/horn volume (cm^3,
  canonical) that the ears_horns step filled;
- ``teeth``: the longest teeth edge (mm, canonical): a collision repair that ran away
  shows here.

Goals (the quality points a model must show, over every folder): 0 inverted tets, 0 tets
with a dihedral angle under 5 deg, 0 crossings among skin, cranium, jaw and eyes, no
muscle under its inside rule, no lip or lid gap bridged, no folder that fails to check.
Records bench/results/models.json / .md (bench/harness.py); the exit code is 1 when a
goal is missed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from anatomorph.tasks.target.remesh import core as rc  # noqa: E402
# the gap probes are the remesh's (it removes the flesh it finds bridging them; GAP_M is
# their default width); end_to_end.py uses facing_gaps from here
from anatomorph.tasks.target.remesh.core import GAP_M, facing_gaps, gap_probes, gap_state  # noqa: E402,F401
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
    order): :func:`tasks.target.remesh.task.lips_contact_region` -- skin vertices between the
    mouth corners (excluding the last 3 mm at each corner, where the lips join: the
    commissure), from 4 mm below the lower lip's landmark to 4 mm above the upper lip's,
    and at most 12 mm behind the corners (the lips and the front of the mouth slit; not
    the deeper mouth bag or the nostrils). Since session 11 the remesh opens and probes
    this region too."""
    if n not in _MOUTH:
        from anatomorph.flows.simulate import template_refs
        from anatomorph.tasks.store import Store
        from anatomorph.tasks.target.remesh.task import lips_contact_region, template_landmark_positions

        store = Store()
        outs = template_refs(store)
        V = store.load_mesh(outs["skin"])[0]
        if len(V) != n:
            raise ValueError(f"model skin has {n} vertices, the template {len(V)}")
        lm = template_landmark_positions(V, store.load_json(outs["landmarks"])["landmarks"])
        _MOUTH[n] = lips_contact_region(V, lm)
    return _MOUTH[n]


def check(folder: Path) -> dict:
    import meshio

    from anatomorph.tasks.target.collisions.core import crossings
    from anatomorph.tasks import geometry, tetmesh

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
    vol = tetmesh.tet_volumes(TV, TT)
    dih = tetmesh.dihedral_angles(TV, TT)
    dmin = dih.min(axis=1)
    mesh = {k: load_mesh(md / f"{k}.ply", T) for k in ("skin", "cranium", "jaw", "eye_left", "eye_right")}
    from anatomorph.tasks.geometry import self_intersecting_faces
    from anatomorph.tasks.template.bones.core import _edges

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
        m = geometry.winding_number(*mesh[k], C) > 0.5
        inbone[k] = int(m.sum())
        if m.any():   # how deep inside the bone those centroids lie
            depth = max(depth, float(geometry.closest_points(*mesh[k], C[m])[0].max()))
    mfiles = sorted((md / "muscles").glob("*.ply"))
    Ms = [load_mesh(p, T)[0] for p in mfiles]
    MP = np.vstack(Ms)
    _, _, ins = rc.locate_bary(TV, TT, MP, clip=False)
    BF, _, _ = tetmesh.boundary_faces(TT)
    near = ins.copy()
    if (~ins).any():
        d, _, _ = geometry.closest_points(TV, BF, MP[~ins])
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
    # the muscle closest to its rule (the margin the model has)
    tight = min(per.items(), key=lambda kv: kv[1][0] - kv[1][1]) if per else None
    SV, SF = mesh["skin"]
    lm = {}
    try:
        from anatomorph.tasks.target.remesh.task import eyelid_region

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
            "muscle_tightest": None if tight is None else [tight[0], *tight[1]],
            "mouth": lm["mouth"], "lids": lm["lids"],
            "mouth_mid_covered": lm["mouth_mid_covered"], "lids_mid_covered": lm["lids_mid_covered"],
            "ears_tets": eh.get("tets_beyond_skin"),
            "ears_cm3": round(sum(v.get("volume_mm3_canonical", 0.0) for v in ehv.values()) / 1e3, 2),
            "teeth_max_edge_mm": round(1e3 * teeth_edge, 1),
            "seconds": rep.get("seconds"),
            "triangles": (rep.get("clean") or {}).get("input_faces")}


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+", help="OUT folders or OUT/<name> folders")
    ap.add_argument("--json", default="")
    a = ap.parse_args(argv)
    res = Result("models").tee()
    failed = {}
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
            failed[f.name] = f"{type(e).__name__}: {e}"
            continue
        rows.append(r)
        print(f"{r['name']:>16} {r['triangles'] or 0:7d} {r['seconds'] or 0:6.0f} {r['tets']:6d} {r['inv']:3d} "
              f"{r['min_dih']:7.2f} {r['below5']:3d} {r['X']:3d} {r['in_bone_total']:7d} "
              f"{r['muscle_in']:6.3f} {r['muscle_in_1mm']:6.3f} {'%d/%d' % r['mouth']:>7} "
              f"{'%d/%d' % r['lids']:>7} {r['ears_tets'] if r['ears_tets'] is not None else '-':>5} "
              f"{r['ears_cm3']:6.2f} {r['teeth_max_edge_mm']:5.1f}", flush=True)
        print(f"      skin self-intersecting triangles {r['skin_self_x_faces']}; in-bone centroids at most "
              f"{r['in_bone_max_depth_mm']:.2f} mm deep; gap middles in flesh: mouth "
              f"{r['mouth_mid_covered']}, lids {r['lids_mid_covered']}; muscle closest to its rule "
              f"{r['muscle_tightest']}", flush=True)
        if r["X"]:
            print("      crossings", {k: v for k, v in r["crossings"].items() if v},
                  "of which at skin self-intersections",
                  {k: v for k, v in r["crossings_at_skin_self_x"].items() if v}, flush=True)
        if r["muscles_below_rule"]:
            print("      muscles under the inside rule (fraction, needed)", r["muscles_below_rule"], flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    res.figures = {"models": rows, "failed": failed}
    res.goal("models checked", len(rows), ">=", 1)
    res.goal("models that failed to check", len(failed), "<=", 0)
    res.goal("inverted tets", sum(r["inv"] for r in rows), "<=", 0)
    res.goal("tets with a dihedral angle under 5 deg", sum(r["below5"] for r in rows), "<=", 0)
    res.goal("crossings among skin, cranium, jaw, eyes", sum(r["X"] for r in rows), "<=", 0)
    res.goal("muscles under their inside rule", sum(len(r["muscles_below_rule"]) for r in rows), "<=", 0)
    res.goal("lip and lid gaps bridged", sum(r["mouth"][0] + r["lids"][0] for r in rows), "<=", 0)
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
