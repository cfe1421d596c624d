"""Ours vs trimesh's ``nricp_amberg`` vs MeshMonk: the same template skin registered onto
the same targets, measured the same way.

    nice -n 10 .venv/bin/python bench/peers.py [--n 30] [--no-real] [--methods ours nricp meshmonk]

Needs the ``bench`` extra (``pip install -e .[bench]``: meshmonk). Targets: N varied HM08
heads (tasks/heads ``random_spec(2000 + i)``, odd ones remeshed, random pose, exact
ground truth) and the real heads in /work/shared/data (ict_dev_0..3 with gt.json;
statue_igea and creature_beast without ground truth: distances only).

Methods (the template is the default template's skin from the store; its outer skin --
the ``outer`` mask of the template surface system: no mouth bag, eye pockets or neck cap
-- is what is registered and measured):

* ``ours`` -- the real per-target pipeline from the scan file in its **random pose**:
  ingest -> clean -> headcut -> levelset -> orient -> curvature -> landmarks -> curves ->
  surface_morph (the cached step functions, direct mode, bench/_common.py). Its result
  is ``surface.ply`` (target frame), mapped into the ground-truth canonical frame.
* ``nricp`` -- ``trimesh.registration.nricp_amberg`` (trimesh 5.2), template outer skin
  -> the target head, **started from the ground-truth pose** (their best case), no
  landmark constraints.
* ``meshmonk`` -- meshmonk 0.3.0 ``rigid_register`` then ``pyramid_register`` (its
  viscoelastic non-rigid pyramid), also **from the ground-truth pose**, no landmarks.

The peers' target is the pipeline's own ``head`` mesh (cleaned, closed, head cut) in the
ground-truth canonical frame: the same surface ours snaps to. The metric frame: HM08 --
the generator's canonical frame; ICT -- the similarity (Umeyama, with scale) that maps
the 14 template landmarks onto the 14 gt.json landmarks. The peers' start ("ground-truth
pose", row ``start``): that Umeyama similarity of the template landmarks onto the
ground-truth landmarks, for HM08 too (the generator's exact similarity leaves the head's
size out). statue/creature --
no ground truth, so the peers start from *our* estimated orientation there.

Metrics (all methods, same code): ``lm`` landmark transfer -- the template landmark
vertices (14 face landmarks) on the registered skin vs ground truth, median / p95 / max;
``s2t`` registered outer skin -> target (closest point), mean / p95, outside our ear boxes
(the same vertex set for every method); ``t2s`` target -> registered skin over the face
(target points within 30 mm of a ground-truth landmark, at most 2 mm inside the target's
shrink-wrap); ``inv`` inverted triangles: ``tasks/target/surface_morph/core.py inverted_faces``
with the surface morph's own reference normals (target level-set normal, the target's
face normal where they disagree), over the template's checkable outer faces outside our
ear boxes (what our report calls ``final``), counting a triangle only if it also points
against its template normal (the surface morph's test: the level-set normal alone is no
surface normal at creases the grid cannot resolve), ``inv_all`` the same with the ear
boxes, ``inv_ls`` the level-set test alone (no template normal);
``s`` wall seconds per target (ours: the whole chain from the file, every step computed
-- a fresh per-target cache --, and ``sm_s`` its surface_morph step alone; peers: the
registration call only). Units: millimetres -- HM08 in the generator's canonical frame
(metres at the head's own size), ICT in real millimetres (``target_units_per_mm`` of gt.json).

Peer parameters (tuned on HM08 heads 2000-2001):
nricp: units decimetres (head ~2.5 units), steps (ws, wl, wn, iters) =
``NRICP_STEPS`` below (softer than trimesh's default schedule, which fitted worse, as did
stiffer ones), distance_threshold 0.5 dm, gamma 1, closest points on the target faces,
vertex normals.
meshmonk: units mm, rigid 40 iterations (no scaling), pyramid 90 iterations over 3
layers, downsampling float 50 % / target 70 % -> 0 %, sigma 3, viscous/elastic 200 -> 1
(its defaults), symmetric correspondences with 3 neighbours, inlier kappa 12.

Records bench/results/peers.json / .md (bench/harness.py): every per-target figure and
the summaries.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _common import SHARED_DATA, load, surface_template, target_chain  # noqa: E402
from anatomorph.tasks.store import Store, encode_ply  # noqa: E402

DATA = SHARED_DATA
FACE_LMS = ("nose_bridge", "nose_tip", "subnasale", "upper_lip", "lower_lip", "chin",
            "eye_inner_left", "eye_inner_right", "eye_outer_left", "eye_outer_right",
            "mouth_corner_left", "mouth_corner_right", "alar_left", "alar_right")
NRICP_UNIT = 10.0  # canonical metres -> decimetres
NRICP_STEPS = [[0.03, 0, 0.5, 10], [0.01, 0, 0.5, 10], [0.003, 0, 0.5, 10], [0.001, 0, 0.0, 10]]
MM_RIGID = dict(num_iterations=40)
MM_PYRAMID = dict(num_iterations=90, num_pyramid_layers=3)


# ----------------------------------------------------------------------------- geometry
def apply(T, P):
    T = np.asarray(T, np.float64)
    return np.asarray(P, np.float64) @ T[:3, :3].T + T[:3, 3]


def umeyama(X, Y):
    """Similarity T (4x4) minimising |s R X + t - Y|."""
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    U, S, Vt = np.linalg.svd(Yc.T @ Xc / len(X))
    d = np.ones(3)
    d[-1] = np.sign(np.linalg.det(U @ Vt))
    R = U @ np.diag(d) @ Vt
    s = (S * d).sum() / (Xc ** 2).sum() * len(X)
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = my - s * R @ mx
    return T


# ----------------------------------------------------------------------------- template
class Template:
    def __init__(self, store, T):
        self.refs = T
        V, F, fields = store.load_mesh(T["skin"])
        self.V, self.F = V, F
        lms = store.load_json(T["landmarks"])["landmarks"]
        self.lvid = {k: int(v["vid"]) for k, v in lms.items()}
        sa = store.load_arrays(T["surface_system"])
        self.outer = np.asarray(sa["outer"]).astype(bool)
        self.check = np.asarray(sa["check"]).astype(bool)
        fo = self.outer[F].all(1)
        used = np.unique(F[fo])
        remap = np.full(len(V), -1)
        remap[used] = np.arange(len(used))
        self.sub_vid = used                     # submesh vertex -> template vertex
        self.Fsub = remap[F[fo]]
        self.Vsub = V[used]


# ----------------------------------------------------------------------------- targets
def hm08_targets(n, folder):
    from anatomorph.tasks.heads.core import load_head_data, make_head, random_spec
    from anatomorph.tasks.sources.core import acquire

    from _common import sources_dir
    data = load_head_data(acquire("anny", sources_dir()))
    out = []
    for i in range(n):
        spec = random_spec(2000 + i, remesh=(i % 2 == 1), pose="random", modifiers=data.modifiers)
        h = make_head(data, spec)
        p = Path(folder) / f"hm08_{i:02d}.ply"
        p.write_bytes(encode_ply(h.V, h.F))
        T = np.asarray(h.T_canonical_to_target, np.float64)
        lm = {k: apply(np.linalg.inv(T), np.asarray(v)[None])[0] for k, v in h.landmarks.items()}
        out.append(dict(name=f"hm08_{i:02d}", set="HM08", path=p, T=T, gt=lm, mm=1000.0,
                        ntri=len(h.F), remeshed=spec.remesh_edge is not None,
                        gt_target={k: np.asarray(v, np.float64) for k, v in h.landmarks.items()}))
    return out


def real_targets(tpl):
    out = []
    L = np.array([tpl.V[tpl.lvid[k]] for k in FACE_LMS])
    for i in range(4):
        d = DATA / f"ict_dev_{i}"
        if not (d / "gt.json").exists():
            continue
        g = json.loads((d / "gt.json").read_text())
        G = np.array([g["landmarks"][k] for k in FACE_LMS], np.float64)
        T = umeyama(L, G)
        s = float(np.cbrt(np.linalg.det(T[:3, :3])))
        Ti = np.linalg.inv(T)
        lm = {k: apply(Ti, np.asarray(g["landmarks"][k])[None])[0] for k in FACE_LMS}
        # canonical m -> target units (s) -> real mm (/ units_per_mm)
        out.append(dict(name=f"ict_dev_{i}", set="ICT", path=d / "target.ply", T=T, gt=lm,
                        mm=s / float(g["target_units_per_mm"]), ntri=int(g["n_faces"]),
                        remeshed=bool(g.get("remeshed")),
                        gt_target={k: np.asarray(g["landmarks"][k], np.float64) for k in FACE_LMS}))
    for nm in ("statue_igea", "creature_beast"):
        if (DATA / nm / "target.ply").exists():
            out.append(dict(name=nm, set="no-gt", path=DATA / nm / "target.ply", T=None, gt=None,
                            mm=None, ntri=None, remeshed=None, gt_target=None))
    return out


# ----------------------------------------------------------------------------- peers
def start_pose(tpl, case, T):
    """The peers' start: the template outer skin in the metric frame. With ground truth:
    the similarity (Umeyama, with scale) of the 14 template landmarks onto the
    ground-truth landmarks (for ICT that *is* the metric frame; for HM08 it adds the
    head's size and the landmark fit to the generator's exact pose); without: identity
    in our estimated canonical frame."""
    if case["gt_target"] is None:
        return tpl.Vsub.copy()
    L = np.array([tpl.V[tpl.lvid[k]] for k in FACE_LMS])
    G = np.array([case["gt_target"][k] for k in FACE_LMS])
    S = np.linalg.inv(T) @ umeyama(L, G)
    return apply(S, tpl.Vsub)


def run_start(tpl, X0, Vt, Ft):
    return X0, 0.0


def run_nricp(tpl, X0, Vt, Ft):
    import trimesh
    from trimesh.registration import nricp_amberg

    src = trimesh.Trimesh(X0 * NRICP_UNIT, tpl.Fsub, process=False)
    tgt = trimesh.Trimesh(Vt * NRICP_UNIT, Ft, process=False)
    # zero-area target faces (a few on remeshed heads) give NaN barycentric normals and a
    # singular system ("Factor is exactly singular"): drop them for nricp
    tgt = trimesh.Trimesh(tgt.vertices, Ft[tgt.area_faces > 1e-12], process=False)
    t0 = time.perf_counter()
    X = nricp_amberg(src, tgt, steps=NRICP_STEPS, distance_threshold=0.5, gamma=1.0,
                     use_faces=True, use_vertex_normals=True)
    return np.asarray(X, np.float64) / NRICP_UNIT, time.perf_counter() - t0


def run_meshmonk(tpl, X0, Vt, Ft):
    import meshmonk

    meshmonk.set_log_level("silent")
    fl = meshmonk.features_from_vertices(X0 * 1000.0, tpl.Fsub)
    tg = meshmonk.features_from_vertices(Vt * 1000.0, Ft)
    Ff, Fg = tpl.Fsub.astype(np.int32), Ft.astype(np.int32)
    ff = np.ones(len(fl), np.float32)
    tf = np.ones(len(tg), np.float32)
    t0 = time.perf_counter()
    r = meshmonk.rigid_register(floating_features=fl, target_features=tg, floating_faces=Ff,
                                target_faces=Fg, floating_flags=ff, target_flags=tf, **MM_RIGID)
    fl2 = np.ascontiguousarray(r.aligned_features, np.float32)
    p = meshmonk.pyramid_register(floating_features=fl2, target_features=tg, floating_faces=Ff,
                                  target_faces=Fg, floating_flags=ff, target_flags=tf, **MM_PYRAMID)
    X = np.asarray(p.aligned_features[:, :3], np.float64) / 1000.0
    return X, time.perf_counter() - t0


# ----------------------------------------------------------------------------- metrics
def metrics(tpl, case, Vreg_sub, Vt, Ft, normal_fn, phi_fn, box_v):
    """Vreg_sub: (n_sub, 3) registered outer skin in the gt canonical frame."""
    from scipy.spatial import cKDTree
    from anatomorph.tasks.target.surface_morph import core

    mm = case["mm"] or 1000.0
    V = tpl.V.copy()
    V[tpl.sub_vid] = Vreg_sub
    box_sub = box_v[tpl.sub_vid]
    d, _, _, _ = core.closest_points(Vreg_sub[~box_sub], Vt, Ft)
    d *= mm
    out = dict(s2t_mean=float(d.mean()), s2t_p95=float(np.percentile(d, 95)))
    nf = core.reference_normals(normal_fn, Vt, Ft)
    fo = tpl.outer[tpl.F].all(1) & tpl.check
    prior = core.face_normals(tpl.V, tpl.F)    # the same test as surface_morph's own count
    out["inv"] = int(core.inverted_faces(V, tpl.F, nf, fo & ~box_v[tpl.F].any(1), phi_fn=phi_fn,
                                         prior=prior).sum())
    out["inv_all"] = int(core.inverted_faces(V, tpl.F, nf, fo, phi_fn=phi_fn, prior=prior).sum())
    out["inv_ls"] = int(core.inverted_faces(V, tpl.F, nf, fo & ~box_v[tpl.F].any(1),
                                            phi_fn=phi_fn).sum())
    if case["gt"] is not None:
        L = np.array([case["gt"][k] for k in FACE_LMS])
        le = np.array([np.linalg.norm(V[tpl.lvid[k]] - case["gt"][k]) for k in FACE_LMS]) * mm
        out.update(lm_med=float(np.median(le)), lm_p95=float(np.percentile(le, 95)),
                   lm_max=float(le.max()))
        dl, _ = cKDTree(L).query(Vt)
        face = (dl * mm <= 30.0) & (phi_fn(Vt) * mm > -2.0)
        dts, _, _, _ = core.closest_points(Vt[face], Vreg_sub, tpl.Fsub)
        dts *= mm
        out.update(t2s_mean=float(dts.mean()), t2s_p95=float(np.percentile(dts, 95)))
    return out


# ----------------------------------------------------------------------------- main
def run_target(store, tpl, case, methods):
    from anatomorph.tasks.levelset import LevelSet
    from anatomorph.tasks.target.surface_morph.task import levelset_fns

    res = {}
    t0 = time.perf_counter()
    refs, ev = target_chain(store, case["path"], slot=f"bench-peers-{case['name']}")
    t_ours = time.perf_counter() - t0
    ran = [e.step for e in ev if e.status == "ran"]
    sm_s = sum(e.seconds for e in ev if e.step == "surface_morph")
    o = store.load_json(refs["orientation"])
    T = case["T"] if case["T"] is not None else np.asarray(o["T_canonical_to_target"], np.float64)
    if case["mm"] is None:   # no ground truth: our canonical frame, template-size mm
        case = dict(case, mm=1000.0)
    Ti = np.linalg.inv(T)
    Vh, Fh, _ = store.load_mesh(refs["head"])
    Vt = apply(Ti, Vh)
    la = store.load_arrays(refs["levelset"])
    ls = LevelSet(origin=np.asarray(la["origin"], np.float64),
                  spacing=float(np.asarray(la["spacing"]).reshape(-1)[0]), phi=np.asarray(la["phi"]))
    normal_fn, phi_fn = levelset_fns(ls, T)
    Vs, _, sf = store.load_mesh(refs["surface_canonical"])
    box_v = np.asarray(sf.get("in_ear_box", np.zeros(len(Vs))), bool)
    Vo, _, _ = store.load_mesh(refs["surface"])
    if "ours" in methods:
        m = metrics(tpl, case, apply(Ti, Vo)[tpl.sub_vid], Vt, Fh, normal_fn, phi_fn, box_v)
        m.update(s=t_ours, sm_s=sm_s, ran=len(ran))
        res["ours"] = m
    X0 = start_pose(tpl, case, T)
    for name, fn in (("start", run_start), ("nricp", run_nricp), ("meshmonk", run_meshmonk)):
        if name not in methods:
            continue
        try:
            X, dt = fn(tpl, X0, Vt, Fh)
            m = metrics(tpl, case, X, Vt, Fh, normal_fn, phi_fn, box_v)
            m["s"] = dt
        except Exception as exc:  # a peer failing is a result, not a crash
            m = {"error": f"{type(exc).__name__}: {exc}"[:200]}
        res[name] = m
    return res, len(Fh)


COLS = ("lm_med", "lm_p95", "lm_max", "s2t_mean", "s2t_p95", "t2s_mean", "t2s_p95", "inv", "inv_all", "inv_ls", "s")


def fmt_row(label, m):
    if "error" in m:
        return f"{label:<22} failed: {m['error']}"
    cells = []
    for c in COLS:
        v = m.get(c)
        cells.append(f"{'-':>9}" if v is None else (f"{v:9d}" if isinstance(v, int) else f"{v:9.2f}"))
    return f"{label:<29}" + "".join(cells)


def summary(rows, methods, dataset):
    sel = [r for r in rows if r["set"] == dataset]
    if not sel:
        return
    n = len(sel)
    print(f"\n== {dataset}: {n} targets (mm; per-target values aggregated: median over targets; "
          f"'max' rows: worst target) ==")
    print(f"{'method':<29}" + "".join(f"{c:>9}" for c in COLS))
    agg = {}
    for meth in methods:
        ok = [r["res"][meth] for r in sel if meth in r["res"] and "error" not in r["res"][meth]]
        nf = sum(1 for r in sel if "error" in r["res"].get(meth, {}))
        if not ok:
            print(f"{meth:<22} all {nf} failed")
            continue
        med = {c: (float(np.median([m[c] for m in ok if c in m])) if any(c in m for m in ok) else None)
               for c in COLS}
        mx = {c: (float(np.max([m[c] for m in ok if c in m])) if any(c in m for m in ok) else None)
              for c in COLS}
        for c in ("inv", "inv_all", "inv_ls"):
            med[c] = None if med[c] is None else int(round(med[c]))
            mx[c] = None if mx[c] is None else int(mx[c])
        agg[meth] = med
        print(fmt_row(f"{meth} median" + (f" ({nf} {'failed' if meth == 'ours' else 'not run'})" if nf else ""), med))
        print(fmt_row(f"{meth} max", mx))
        if meth == "ours":
            print(f"{'ours: surface_morph step':<29}" + " " * 9 * (len(COLS) - 1)
                  + f"{np.median([m['sm_s'] for m in ok]):9.2f}")
    if "ours" in agg:
        for meth in agg:
            if meth in ("ours", "start"):
                continue
            cells = []
            for c in COLS:
                a, b = agg["ours"].get(c), agg[meth].get(c)
                cells.append(f"{'-':>9}" if a is None or b is None or b == 0 else f"{a / b:9.2f}")
            print(f"{'ours/' + meth + ' (medians)':<29}" + "".join(cells))


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10, help="number of HM08 heads (30 takes ~1 h here)")
    ap.add_argument("--no-real", action="store_true", help="skip /work/shared/data")
    ap.add_argument("--only-real", action="store_true")
    ap.add_argument("--methods", nargs="+", default=["ours", "start", "nricp", "meshmonk"])
    ap.add_argument("--cache", default=None, help="store (default: a fresh temp store with the "
                    "template linked in, so every per-target step is computed)")
    ap.add_argument("--json", default="", help="write every per-target figure here")
    ap.add_argument("--from-json", default="", help="only print the summaries of a saved --json")
    a = ap.parse_args(argv)
    result = Result("peers").tee()
    if a.from_json:
        rows = json.loads(Path(a.from_json).read_text())
        for ds in ("HM08", "ICT", "no-gt"):
            summary(rows, a.methods, ds)
        result.figures = {"from_json": a.from_json, "targets": rows}
        return result.publish()
    from _common import template_store

    print(f"start {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}, {load()}", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="anatomorph-peers-"))
    if a.cache:
        store = Store(a.cache)
    else:
        store, _ = template_store(tmp / "cache")
    T, _ = surface_template(store)
    tpl = Template(store, T)
    print(f"template skin {len(tpl.V)} v / {len(tpl.F)} f; outer skin registered by the peers "
          f"{len(tpl.Vsub)} v / {len(tpl.Fsub)} f (full resolution, no decimation)", flush=True)
    cases = [] if a.only_real else hm08_targets(a.n, tmp)
    if not a.no_real:
        cases += real_targets(tpl)
    rows = []
    print(f"{'target':<29}" + "".join(f"{c:>9}" for c in COLS), flush=True)
    for case in cases:
        try:
            res, ntri = run_target(store, tpl, case, a.methods)
        except Exception as exc:  # our pipeline failed on this target: report it, go on
            print(f"-- {case['name']}: ours failed ({type(exc).__name__}: {exc}); peers not run", flush=True)
            rows.append(dict(name=case["name"], set=case["set"], ntri=None,
                             res={m: {"error": f"ours failed: {exc}"[:200]} for m in a.methods}))
            continue
        rows.append(dict(name=case["name"], set=case["set"], ntri=ntri, res=res))
        print(f"-- {case['name']} ({case['set']}, head {ntri} triangles"
              + (", remeshed" if case["remeshed"] else "")
              + ("; peers start from OUR orientation: no ground truth" if case["T"] is None else
                 "; peers start from the ground-truth pose") + ")", flush=True)
        for meth in a.methods:
            print(fmt_row(f"   {meth}", res[meth]), flush=True)
        if a.json:
            Path(a.json).write_text(json.dumps(rows, indent=1))
    for ds in ("HM08", "ICT", "no-gt"):
        summary(rows, a.methods, ds)
    print(f"\nend {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}, {load()}")
    result.figures = {"methods": a.methods, "targets": rows}
    return result.publish()


if __name__ == "__main__":
    sys.exit(main())
