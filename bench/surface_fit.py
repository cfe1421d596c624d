"""Surface morph (§8, §9.1, §8.1) on varied HM08 heads with synthetic exact curves.

For each head: random spec (half remeshed, random pose), target mesh = ``clean_mesh`` of
the head in its own frame, level set = ``shrinkwrap_levelset`` (resolution 96), the
ground-truth similarity as the orientation, curvature = the stencil curvature (for the ear
boxes), ground-truth landmarks. Curves: tasks/target/surface_morph/synthetic.py on the template;
target curves through the same HM08 ids of the *unremeshed* head (exact).

Figures (millimetres, the head's canonical frame ≈ template size):
skin->target over the morphed outer skin (ear boxes excluded, reported separately),
target->skin over the face (target points within 30 mm of a ground-truth face landmark),
inverted triangles (first pass / final), landmark transfer (template landmark vids on the
morphed skin vs ground truth; fixed-vertex landmarks only), HM08 vertex error (morphed
template vertex with an HM08 id vs the head vertex with that id), time of the step with
the cached factorization vs factorising anew.

Run: ``nice -n 10 .venv/bin/python bench/surface_fit.py [--n 30] [--front] [--interior]``.

Columns: ``s2t`` skin->target (outer skin, ear boxes excluded), ``ear_mean`` the same inside
the ear boxes (not snapped), ``t2s`` target->skin over the face (target points within 30
mm of a ground-truth face landmark and at most 2 mm inside the target's shrink-wrap),
``inv0`` inverted triangles of the snapped skin after the first snap, ``inv_rep`` after the
repair passes (same set), ``inv`` final count over the whole outer skin outside the ear
boxes (includes triangles touching vertices that were not snapped: eyelid and lip rims,
the repair's fallback), ``lm`` landmark transfer (14 fixed face landmarks), ``vert`` error
of every outer template vertex with an HM08 id against the head vertex with that id (a
correspondence error, not a distance), ``step_s`` the morph (ear boxes, Poisson, snap,
repair, second solve) with the cached factorization, ``poisson_s`` the cached solve alone.

Inverted triangles (``inv``) use the surface morph's own test: against the target's
level-set normal *and* against the triangle's template normal (``inverted_faces(...,
prior=)``). ``--truth`` shows why the level-set test alone cannot be the criterion: on the
exact correspondence of each HM08 head (template vertices at their HM08 counterparts,
refinement vertices interpolated) it flags triangles at the lip line and the mouth and
eye corners, which the combined test does not.

Records bench/results/surface_fit.json / .md (bench/harness.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from anatomorph.tasks.target.surface_morph import core, synthetic  # noqa: E402

FACE_LMS = ("nose_bridge", "nose_tip", "subnasale", "upper_lip", "lower_lip", "chin",
            "eye_inner_left", "eye_inner_right", "eye_outer_left", "eye_outer_right",
            "mouth_corner_left", "mouth_corner_right", "alar_left", "alar_right")


def load_template(store=None):
    from anatomorph.tasks.steps import resolving
    from anatomorph.tasks.store import Store
    from anatomorph.tasks.sources.task import pin_params, sources
    from anatomorph.tasks.template.bones.task import template_bones
    from anatomorph.tasks.template.skin.task import template_skin

    store = store or Store()
    with resolving(store, "template"):
        anny = sources(**pin_params("anny"))["manifest"]
        myo = sources(**pin_params("myo-sim"))["manifest"]
        skin = template_skin(sources=anny)
        bones = template_bones(skin=skin["skin"], landmarks=skin["landmarks"], parts=skin["parts"],
                               sources={"anny": anny, "myo-sim": myo})
    V, F, fields = store.load_mesh(bones["skin"])
    lms = store.load_json(skin["landmarks"])["landmarks"]
    parts = store.load_arrays(skin["parts"])
    fields["eyes"] = [(parts[f"{e}_V"], parts[f"{e}_F"]) for e in ("eye_l", "eye_r")]
    return V, F, fields, {k: int(v["vid"]) for k, v in lms.items()}


def prepare_template(V, F, fields, lvid, interior=False):
    t0 = time.perf_counter()
    outer, check = core.outer_skin_mask(V, F, is_cap=fields["is_cap"], eyes=fields["eyes"])
    fields["check"] = check
    curves = synthetic.template_curves(V, F, lvid, outer, hm08_vid=fields["hm08_vid"])
    cons = core.curve_constraints(V, F, synthetic.interior_curves(F, curves) if interior else curves)
    t1 = time.perf_counter()
    system = core.template_system(V, F, cons)
    t2 = time.perf_counter()
    return outer, curves, cons, system, {"constraints_s": t1 - t0, "factorize_s": t2 - t1}


def head_case(data, spec):
    import dataclasses
    from anatomorph.tasks.target.clean.core import clean_mesh
    from anatomorph.tasks.levelset import shrinkwrap_levelset
    from anatomorph.tasks.heads.core import make_head

    h = make_head(data, spec)
    h0 = make_head(data, dataclasses.replace(spec, remesh_edge=None)) if spec.remesh_edge else h
    T = h.T_canonical_to_target
    A, t = T[:3, :3], T[:3, 3]
    c = clean_mesh(h.V, h.F)
    ls = shrinkwrap_levelset(c.V, c.F, resolution=96)
    Vc = np.linalg.solve(A, (c.V - t).T).T
    gt_lm = {k: np.linalg.solve(A, p - t) for k, p in h.landmarks.items()}
    return dict(Vt=Vc, Ft=c.F, ls=ls, T=T, gt_lm=gt_lm, Vc0=h0.canonical(), hm0=h0.hm08_vid,
                n_skin0=h0.n_skin)


def normal_fn_of(ls, T):
    from anatomorph.tasks.target.surface_morph.task import levelset_fns

    return levelset_fns(ls, T)[0]


def phi_fn_of(ls, T):
    from anatomorph.tasks.target.surface_morph.task import levelset_fns

    return levelset_fns(ls, T)[1]


def run_case(tpl, case, *, with_boxes=True, curv=None):
    from anatomorph.tasks.target.curvature.core import stencil_curvature

    V, F, fields, lvid, outer, curves, cons, system = tpl
    tc = synthetic.target_curves(curves, fields["hm08_vid"], case["hm0"], case["Vc0"])
    t0 = time.perf_counter()
    boxes = {}
    tcurv = 0.0
    if with_boxes:
        tb = time.perf_counter()
        k = stencil_curvature(case["Vt"], case["Ft"]).abs_sum if curv is None else curv
        tcurv = time.perf_counter() - tb
        boxes = core.ear_boxes(case["Vt"], case["Ft"], k, case["gt_lm"])
    r = core.morph_surface(V, F, system, cons, tc, case["Vt"], case["Ft"], outer=outer,
                           check=fields["check"], normal_fn=normal_fn_of(case["ls"], case["T"]),
                           phi_fn=phi_fn_of(case["ls"], case["T"]),
                           boxes=boxes)
    dt = time.perf_counter() - t0 - tcurv
    return r, dt


def metrics(tpl, case, r):
    V, F, fields, lvid, outer, *_ = tpl
    mm = 1000.0
    m_out = outer & ~r.in_ear_box
    d_skin = r.distance[m_out] * mm
    d_ear = r.distance[outer & r.in_ear_box] * mm
    # target -> skin over the face
    L = np.array([case["gt_lm"][k] for k in FACE_LMS])
    from scipy.spatial import cKDTree
    dl, _ = cKDTree(L).query(case["Vt"])
    face = dl <= 0.030
    # the visible face: the target's outer shell (the cleaned HM08 heads keep parts of
    # their mouth bag and eye pockets, deep inside the shrink-wrap)
    phi = phi_fn_of(case["ls"], case["T"])(case["Vt"])
    face &= phi > -0.002
    dts, _, _, _ = core.closest_points(case["Vt"][face], r.V, F)
    dts *= mm
    # landmark transfer (fixed landmarks)
    le = [np.linalg.norm(r.V[lvid[k]] - case["gt_lm"][k]) * mm for k in FACE_LMS if lvid.get(k, -1) >= 0]
    # hm08 vertex error over the outer skin
    hm = fields["hm08_vid"]
    inv = np.full(max(hm.max(), case["hm0"].max()) + 1, -1)
    inv[case["hm0"][: case["n_skin0"]]] = np.arange(case["n_skin0"])
    sel = np.flatnonzero((hm >= 0) & m_out)
    hv = inv[hm[sel]]
    ok = hv >= 0
    ve = np.linalg.norm(r.V[sel[ok]] - case["Vc0"][hv[ok]], axis=1) * mm
    return dict(s2t_mean=d_skin.mean(), s2t_p95=np.percentile(d_skin, 95),
                ear_mean=d_ear.mean() if len(d_ear) else np.nan,
                t2s_mean=dts.mean(), t2s_p95=np.percentile(dts, 95),
                inv0=r.inverted_per_iter[0], inv_rep=r.info["inverted_snapped_after_repair"],
                inv=r.inverted_final,
                lm_med=np.median(le), lm_max=np.max(le), vert_med=np.median(ve),
                vert_p95=np.percentile(ve, 95), boxes=len(r.boxes))


def truth_inversions(tpl, case, r):
    """The inversion test on the exact correspondence: every template vertex with an HM08
    id at the head's vertex with that id, the others (refinement vertices) by harmonic
    interpolation of the offsets. Returns (level-set test alone, with the template prior)."""
    V, F, fields, lvid, outer, *_ = tpl
    hm = fields["hm08_vid"]
    inv = np.full(max(hm.max(), case["hm0"].max()) + 1, -1)
    inv[case["hm0"][: case["n_skin0"]]] = np.arange(case["n_skin0"])
    known = (hm >= 0) & (inv[np.maximum(hm, 0)] >= 0)
    D = np.zeros_like(V)
    D[known] = case["Vc0"][inv[hm[known]]] - V[known]
    G = V + core._harmonic_fill(D, core.adjacency(F, len(V)), known, np.ones(len(V), bool))
    nf = core.reference_normals(normal_fn_of(case["ls"], case["T"]), case["Vt"], case["Ft"])
    phi = phi_fn_of(case["ls"], case["T"])
    fo = outer[F].all(1) & ~r.in_ear_box[F].any(1) & fields["check"]
    a = int(core.inverted_faces(G, F, nf, fo, phi_fn=phi).sum())
    b = int(core.inverted_faces(G, F, nf, fo, phi_fn=phi, prior=core.face_normals(V, F)).sum())
    return a, b


from _common import SHARED_DATA  # noqa: E402
DATA = SHARED_DATA


def _run_pipeline(scan, out, extra=()):
    """``anatomorph run SCAN --until surface_morph`` (default cache, so the template is a
    cache hit); returns the published folder."""
    import subprocess

    cmd = [sys.executable, "-m", "anatomorph.flows.cli", "run", str(scan), "--out", str(out),
           "--until", "surface_morph", *extra]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{scan}: {(r.stderr or r.stdout).strip().splitlines()[-1]}")
    return Path(out) / Path(scan).stem


def real_metrics(folder, scan, gt, lvid, outer, F):
    """Fit of a published surface.ply (target frame and units) against the scan, in mm."""
    import json
    import trimesh
    from scipy.spatial import cKDTree
    from anatomorph.tasks.store import decode_ply

    upm = float(gt["target_units_per_mm"]) if gt else None
    Vs, _, fl = decode_ply((folder / "surface.ply").read_bytes())
    Vh, Fh, _ = decode_ply((folder / "head.ply").read_bytes())
    rep = json.loads((folder / "report.json").read_text())["surface_morph"]
    if upm is None:   # no ground truth: template-size millimetres (the canonical frame)
        upm = rep["target_scale"] / 1000.0
    box = fl["in_ear_box"].astype(bool)
    sn = fl["snapped"].astype(bool)
    d = core.closest_points(Vs[outer & ~box], Vh, Fh)[0] / upm
    dsn = core.closest_points(Vs[sn], Vh, Fh)[0] / upm
    out = dict(s2t_mean=d.mean(), s2t_p95=np.percentile(d, 95), snap_mean=dsn.mean(),
               snap_p95=np.percentile(dsn, 95), snapped=int(sn.sum()),
               ear_mean=float(np.mean(core.closest_points(Vs[outer & box], Vh, Fh)[0] / upm))
               if (outer & box).any() else np.nan,
               inv=int(rep["inverted_triangles"]["final"]),
               inv_ls=rep["inverted_triangles"].get("final_levelset_test"),
               step_s=float((rep.get("timings_s") or {}).get("total", np.nan)),
               boxes={k: (np.round(np.asarray(v["lo"]) * 1000).astype(int).tolist(),
                          np.round(np.asarray(v["hi"]) * 1000).astype(int).tolist())
                      for k, v in (rep.get("ear_boxes") or {}).items()})
    if gt:
        names = [k for k in FACE_LMS if k in gt["landmarks"] and lvid.get(k, -1) >= 0]
        L = np.array([gt["landmarks"][k] for k in names], np.float64)
        le = np.linalg.norm(Vs[[lvid[k] for k in names]] - L, axis=1) / upm
        t = trimesh.load(scan, process=False)
        Vt = np.asarray(t.vertices, np.float64)
        face = cKDTree(L).query(Vt)[0] / upm <= 30.0
        # the visible face, as for the HM08 heads: at most 2 mm (template size) inside the
        # target's shrink-wrap (not the nostrils' or the mouth's insides)
        face &= _target_phi(folder)(Vt) > -0.002
        dts = core.closest_points(Vt[face], Vs, F[outer[F].all(1)])[0] / upm
        out.update(t2s_mean=dts.mean(), t2s_p95=np.percentile(dts, 95), lm_med=np.median(le),
                   lm_max=le.max(), per_lm=dict(zip(names, np.round(le, 1).tolist())))
    return out


def region_breakdown(folder, V, lvid, outer, upm=None):
    """Where a published morph's skin->target distance comes from: per template region
    (``face`` within 30 mm of a face landmark, ``ears`` within 35 mm of a side extreme,
    ``neck`` more than 10 mm below the chin, ``cranium`` the rest; outer skin outside the
    ear boxes; ``ears+box`` the ear region with the vertices inside the boxes), split into snapped and not snapped vertices. Rows ``(region, n, mean, p95,
    share of the summed distance, snapped n, snapped mean, unsnapped mean)`` in mm."""
    import json
    from scipy.spatial import cKDTree
    from anatomorph.tasks.store import decode_ply

    Vs, _, fl = decode_ply((folder / "surface.ply").read_bytes())
    Vh, Fh, _ = decode_ply((folder / "head.ply").read_bytes())
    if upm is None:
        upm = json.loads((folder / "report.json").read_text())["surface_morph"]["target_scale"] / 1000.0
    m = outer & ~fl["in_ear_box"].astype(bool)
    sn = fl["snapped"].astype(bool)
    d = np.zeros(len(Vs))
    d[outer] = core.closest_points(Vs[outer], Vh, Fh)[0] / upm
    L = np.array([V[lvid[k]] for k in FACE_LMS if lvid.get(k, -1) >= 0])
    neck = V[:, 1] < V[lvid["chin"], 1] - 0.010
    ear = np.zeros(len(V), bool)
    for k in ("side_extreme_left", "side_extreme_right"):
        if lvid.get(k, -1) >= 0:
            ear |= np.linalg.norm(V - V[lvid[k]], axis=1) < 0.035
    ear &= ~neck
    face = (cKDTree(L).query(V)[0] < 0.030) & ~neck & ~ear
    tot = d[m].sum()
    rows = []
    for name, g in (("face", face), ("ears", ear), ("neck", neck), ("cranium", ~(face | ear | neck)),
                    ("ears+box", ear & outer)):   # the last: ear region with its boxed vertices
        g = g & (outer if name == "ears+box" else m)
        if not g.any():
            continue
        rows.append((name, int(g.sum()), d[g].mean(), np.percentile(d[g], 95), d[g].sum() / tot,
                     int((g & sn).sum()), d[g & sn].mean() if (g & sn).any() else np.nan,
                     d[g & ~sn].mean() if (g & ~sn).any() else np.nan))
    return rows


def _target_phi(folder):
    """Target points (target frame) -> the target's shrink-wrap signed distance (canonical m)."""
    import json
    from anatomorph.tasks.store import decode_npz
    from anatomorph.tasks.levelset import LevelSet
    from anatomorph.tasks.target.surface_morph.task import levelset_fns

    la = decode_npz((folder / "levelset.npz").read_bytes())
    ls = LevelSet(origin=np.asarray(la["origin"], np.float64),
                  spacing=float(np.asarray(la["spacing"]).reshape(-1)[0]), phi=np.asarray(la["phi"]))
    o = json.loads((folder / "orientation.json").read_text())
    T = np.asarray(o["T_canonical_to_target"], np.float64)
    Ti = np.asarray(o["T_target_to_canonical"], np.float64)
    phi = levelset_fns(ls, T)[1]
    return lambda P: phi(P @ Ti[:3, :3].T + Ti[:3, 3])


def front_cut(scan, gt, dst, behind_cm=9.0):
    """A face-only version of an ICT head: the part in front of a plane ``behind_cm``
    behind the outer eye corners (ICT frame, +Z forward), down to 4 cm below the chin."""
    import trimesh

    m = trimesh.load(scan, process=False)
    T = np.asarray(gt["T_ict_cm_to_target"], np.float64)
    Ti = np.linalg.inv(T)
    V = np.asarray(m.vertices, np.float64)
    P = V @ Ti[:3, :3].T + Ti[:3, 3]
    L = {k: Ti[:3, :3] @ np.asarray(v) + Ti[:3, 3] for k, v in gt["landmarks"].items()}
    z0 = 0.5 * (L["eye_outer_left"][2] + L["eye_outer_right"][2]) - behind_cm
    keep = ((P[m.faces][:, :, 2] > z0).all(1) & (P[m.faces][:, :, 1] > L["chin"][1] - 4.0).all(1))
    sub = trimesh.Trimesh(V, m.faces[keep], process=False)
    sub.remove_unreferenced_vertices()
    sub.export(dst)
    return dst


def gt_frame(gt, V, lvid):
    """Target -> canonical similarity fitted to the ground-truth landmarks (Umeyama)."""
    from anatomorph.tasks.template.bones.core import similarity_fit

    names = [k for k in FACE_LMS if k in gt["landmarks"] and lvid.get(k, -1) >= 0]
    s, R, t = similarity_fit(np.array([gt["landmarks"][k] for k in names], np.float64),
                             V[[lvid[k] for k in names]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = s * R, t
    return T


def real_heads(V, F, fields, lvid, folders=None, breakdown=False):
    """The pipeline (orient -> ... -> surface_morph) on every head in shared/data; then a
    face-only cut of ict_dev_0, automatic and with the ground-truth frame given."""
    import json
    import tempfile

    outer, _ = core.outer_skin_mask(V, F, is_cap=fields["is_cap"], eyes=fields["eyes"])
    cols = ("s2t_mean", "s2t_p95", "t2s_mean", "t2s_p95", "lm_med", "lm_max", "inv", "inv_ls",
            "ear_mean", "snap_mean", "snapped", "step_s")
    print("\nreal heads (the whole pipeline from the scan; mm; ICT: gt.json units; statue and "
          "creature: template-size mm)")
    print(f"{'head':<26}" + "".join(f"{c:>10}" for c in cols))
    tmp = Path(tempfile.mkdtemp(prefix="surface_fit_"))
    cases = []
    for d in sorted(DATA.iterdir()) if DATA.exists() else []:
        if (d / "target.ply").exists() and (folders is None or d.name in folders):
            gt = json.loads((d / "gt.json").read_text()) if (d / "gt.json").exists() else None
            scan = tmp / f"{d.name}.ply"
            scan.write_bytes((d / "target.ply").read_bytes())
            cases.append((d.name, scan, gt, ()))
    g0 = DATA / "ict_dev_0" / "gt.json"
    if g0.exists() and (folders is None or "front" in folders):
        gt = json.loads(g0.read_text())
        cut = front_cut(DATA / "ict_dev_0" / "target.ply", gt, tmp / "ict_dev_0_front.ply")
        cases.append(("ict_dev_0 front (auto)", cut, gt, ()))
        fr = json.dumps(gt_frame(gt, V, lvid).tolist())
        cut2 = tmp / "ict_dev_0_front_gtframe.ply"
        cut2.write_bytes(cut.read_bytes())
        cases.append(("ict_dev_0 front (gt frame)", cut2, gt, ("--set", f"orient.frame={fr}")))
    rows = []
    for name, scan, gt, extra in cases:
        try:
            folder = _run_pipeline(scan, tmp / "out", extra)
            m = real_metrics(folder, scan, gt, lvid, outer, F)
        except Exception as exc:  # noqa: BLE001 - a failure is a result here
            print(f"{name:<26} failed: {exc}")
            continue
        rows.append((name, m))
        print(f"{name:<26}" + "".join(
            f"{'-':>10}" if m.get(c) is None else (f"{m[c]:10d}" if isinstance(m[c], int) else f"{m[c]:10.3f}")
            for c in cols), flush=True)
        print(" " * 26 + "ear boxes (canonical mm, lo..hi): " + (", ".join(
            f"{k} {lo}..{hi}" for k, (lo, hi) in sorted(m["boxes"].items())) or "none"))
        if "per_lm" in m:
            print(" " * 26 + "landmarks: " + ", ".join(f"{k} {v}" for k, v in m["per_lm"].items()))
        if breakdown:
            upm = float(gt["target_units_per_mm"]) if gt else None
            print(" " * 26 + "s2t by template region: region n mean p95 share | snapped n mean | unsnapped mean")
            for row in region_breakdown(folder, V, lvid, outer, upm):
                print(" " * 28 + f"{row[0]:<8}{row[1]:6d}{row[2]:8.2f}{row[3]:8.2f}{row[4]:6.2f} |"
                      f"{row[5]:6d}{row[6]:7.2f} |{row[7]:7.2f}")
    return rows


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--front", action="store_true", help="also a front-only cut of head 0")
    ap.add_argument("--front-only", action="store_true", help="only the front-only case")
    ap.add_argument("--real", action="store_true",
                    help="also the real heads in shared/data through the pipeline, and a "
                         "face-only cut of ict_dev_0")
    ap.add_argument("--real-only", nargs="*", default=None, metavar="FOLDER",
                    help="only the real heads (all, or these shared/data folders; 'front' for "
                         "the face-only cut)")
    ap.add_argument("--breakdown", action="store_true",
                    help="with --real/--real-only: the skin->target distance per template "
                         "region (face, ears, neck, cranium), snapped and not")
    ap.add_argument("--truth", action="store_true",
                    help="also count the inversion test's hits on the exact correspondence")
    ap.add_argument("--interior", action="store_true",
                    help="curves through face interiors (Gibou crossings) instead of along edges")
    a = ap.parse_args(argv)
    res = Result("surface_fit").tee()
    run(a, res.figures)
    return res.publish()


def run(a, fig: dict) -> None:
    """The cases ``a`` asks for; the per-head figures go into ``fig``."""
    from anatomorph.tasks.heads.core import load_head_data, random_spec
    from anatomorph.tasks.sources.core import acquire

    V, F, fields, lvid = load_template()
    if a.real_only is not None:
        fig["real"] = real_heads(V, F, fields, lvid, folders=a.real_only or None, breakdown=a.breakdown)
        return
    outer, curves, cons, system, tt = prepare_template(V, F, fields, lvid, interior=a.interior)
    print(f"template {len(V)} v / {len(F)} f, {len(curves)} curves, {len(cons.crossings.edges)} "
          f"crossings, {len(cons.dvert)} curve vertices; constraints {tt['constraints_s']:.1f} s, "
          f"factorize {tt['factorize_s']:.2f} s")
    tpl = (V, F, fields, lvid, outer, curves, cons, system)
    from _common import sources_dir
    data = load_head_data(acquire("anny", sources_dir()))
    if a.front_only:
        return front_case(tpl, data)
    rows = fig["heads"] = []
    cols = ("s2t_mean", "s2t_p95", "ear_mean", "t2s_mean", "t2s_p95", "inv0", "inv_rep", "inv", "lm_med",
            "lm_max", "vert_med", "vert_p95", "boxes")
    print("   i  remesh " + " ".join(f"{c:>9}" for c in cols) + "   step_s  poisson_s")
    for i in range(a.n):
        spec = random_spec(1000 + i, remesh=(i % 2 == 1), pose="random", modifiers=data.modifiers)
        case = head_case(data, spec)
        r, dt = run_case(tpl, case)
        m = metrics(tpl, case, r)
        m["step_s"] = dt
        m["poisson_s"] = r.timings["poisson"]
        m["inv_ls"] = r.info["inverted_final_levelset_test"]
        if a.truth:
            m["truth_ls"], m["truth"] = truth_inversions(tpl, case, r)
        rows.append(m)
        print(f"{i:4d}  {str(spec.remesh_edge is not None):>6} " + " ".join(
            f"{m[c]:9.3f}" if isinstance(m[c], float) else f"{m[c]:9d}" for c in cols)
              + f"  {dt:7.1f}  {m['poisson_s']:8.3f}  inv(level-set test alone) {m['inv_ls']}"
              + (f"  truth: {m['truth_ls']} / {m['truth']}" if a.truth else ""), flush=True)
    if rows:
        print("mean  " + "       " + " ".join(
            f"{np.nanmean([r_[c] for r_ in rows]):9.3f}" for c in cols)
              + f"  {np.mean([r_['step_s'] for r_ in rows]):7.1f}")
        print("max   " + "       " + " ".join(
            f"{np.nanmax([r_[c] for r_ in rows]):9.3f}" for c in cols)
              + f"  {np.max([r_['step_s'] for r_ in rows]):7.1f}")
    t0 = time.perf_counter()
    core.template_system(V, F, cons)
    print(f"factorising anew: {time.perf_counter() - t0:.2f} s (cached solve above: poisson_s)")
    fig["factorize_anew_s"] = time.perf_counter() - t0
    if a.front:
        front_case(tpl, data)
    if a.real:
        fig["real"] = real_heads(V, F, fields, lvid, breakdown=a.breakdown)


def front_case(tpl, data):
    """Front-only cut (X > cut) of one HM08 head: completes to a whole head."""
    from anatomorph.tasks.target.clean.core import clean_mesh
    from anatomorph.tasks.levelset import shrinkwrap_levelset
    from anatomorph.tasks.heads.core import random_spec, make_head

    V, F, fields, lvid, outer, curves, cons, system = tpl
    spec = random_spec(1000, pose="identity", modifiers=data.modifiers)
    h = make_head(data, spec)
    Vc = h.canonical()
    c = clean_mesh(Vc, h.F)            # outer shell first (as the pipeline does)
    Vcl, hm_cl = c.V, np.where(c.orig_vid >= 0, h.hm08_vid[np.maximum(c.orig_vid, 0)], -1)
    Fk = c.F[(Vcl[c.F][:, :, 0] > 0.0).all(1)]
    used = np.unique(Fk)
    remap = np.full(len(Vcl), -1); remap[used] = np.arange(len(used))
    Vt, Ft = Vcl[used], remap[Fk]
    # the level set of the front scan closed by clean's hole filling (§4 closes the
    # surface); the snap target is the open scan (its boundary marks what is missing)
    cc = clean_mesh(Vt, Ft)
    ls = shrinkwrap_levelset(cc.V, cc.F, resolution=96)
    case = dict(Vt=Vt, Ft=Ft, ls=ls, T=np.eye(4),
                gt_lm={k: v for k, v in h.landmarks.items()}, Vc0=Vc, hm0=h.hm08_vid, n_skin0=h.n_skin)
    tc = synthetic.target_curves(curves, fields["hm08_vid"], hm_cl[used], Vt)
    tc = {k: v for k, v in tc.items() if (v[:, 0] > 0.0).all()}
    t0 = time.perf_counter()
    r = core.morph_surface(V, F, system, cons, tc, Vt, Ft, outer=outer, check=fields["check"],
                           normal_fn=normal_fn_of(ls, np.eye(4)), phi_fn=phi_fn_of(ls, np.eye(4)))
    dt = time.perf_counter() - t0
    m = metrics(tpl, case, r)
    part = r.snapped
    print(f"front-only: {len(tc)}/{len(cons.names)} curves, snapped {part.sum()} of {outer.sum()} outer "
          f"vertices; fit on the part that exists: mean {r.distance[part].mean()*1000:.3f} mm; "
          f"t2s face mean {m['t2s_mean']:.3f} p95 {m['t2s_p95']:.3f}; landmarks med {m['lm_med']:.2f} mm; "
          f"inverted {r.inverted_per_iter} -> {r.inverted_final} (outer skin); whole-head HM08 vertex error "
          f"median {m['vert_med']:.2f} p95 {m['vert_p95']:.2f} mm; {dt:.1f} s")
    print("  ", {k: v for k, v in r.info.items() if k.startswith("inverted") or k.startswith("unsnap") or k.startswith("curve")})


if __name__ == "__main__":
    sys.exit(main())
