"""Feature-curve accuracy (§7): distance (mm) from ground-truth contour points to
the detected curve of the same name, median / p95 per curve.

(a) HM08 varied heads (random pose, not remeshed: the HM08 topology gives exact ground
    truth): put into the canonical frame with their ground-truth transform (as
    bench/landmarks.py), landmarks DETECTED (tasks.target.landmarks.core.detect_landmarks), curves
    detected (tasks.featurecurves.core.detect_curves) against the default template's curves.
    Ground truth per curve: every template curve point, written as a barycentric point of
    the unrefined HM08 triangle mesh of the template (closest point), mapped to the same
    HM08 triangle of the head. Distance = GT point to the detected polyline.
(b) ICT heads (shared/data/ict_dev_*, bench/landmarks.py's ict_case: canonical frame and
    template scale by a profile fit): only landmarks are known, so the table gives the
    distance of each ground-truth landmark that lies on a curve to that curve (e.g. eye
    corners to the eyelid curves), in the subject's own mm.
Also (a) gets the same landmark-to-curve table with the HM08 ground-truth landmarks.

Run: ``nice -n 10 .venv/bin/python bench/curves.py [--n 30] [--no-ict] [--png DIR]``;
``--scan MESH --png DIR`` runs ingest..landmarks and the curves step on a scan (main cache)
and writes its preview PNGs.

Goal: every curve's median <= 3 mm in each table (the tables mark a curve ``ok`` or
``MISS``). Records bench/results/curves.json / .md (bench/harness.py); the exit code is 1
when a goal is missed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from anatomorph.tasks.featurecurves import core  # noqa: E402

#: ground-truth landmarks that lie on curves, and the curves they lie on
ON_CURVE = {
    "eye_inner_left": ("eye_upper_left", "eye_lower_left"),
    "eye_outer_left": ("eye_upper_left", "eye_lower_left"),
    "eye_inner_right": ("eye_upper_right", "eye_lower_right"),
    "eye_outer_right": ("eye_upper_right", "eye_lower_right"),
    "mouth_corner_left": ("mouth_upper_left", "mouth_lower_left"),
    "mouth_corner_right": ("mouth_upper_right", "mouth_lower_right"),
    "upper_lip": ("profile_upper_lip",), "lower_lip": ("profile_lower_lip",),
    "nose_tip": ("profile_nose", "profile_columella", "nose_left", "nose_right"),
    "subnasale": ("profile_columella", "profile_upper_lip"),
    "nose_bridge": ("profile_forehead", "profile_nose"),
    "chin": ("profile_lower_lip", "profile_neck", "jaw_left", "jaw_right"),
}
# (the alar points are not on a curve since they follow Multi-PIE-68's alar base, 31/35,
# under the nose wings: the nose curves' plane passes above them, tasks/target/curves
# NOSE_ALAR_LIFT)


def point_polyline_dist(Q, P):
    """Distance of each point of ``Q (k, 3)`` to the polyline ``P (p, 3)``."""
    A, B = P[:-1], P[1:]
    D = B - A
    L2 = np.maximum((D * D).sum(1), 1e-300)
    t = np.clip(((Q[:, None] - A[None]) * D[None]).sum(2) / L2[None], 0, 1)
    X = A[None] + t[..., None] * D[None]
    return np.linalg.norm(X - Q[:, None], axis=2).min(1)


def template():
    """The default template's curves (template_curves step on the main cache)."""
    from anatomorph.flows.build_template import template_steps  # noqa: F401  (ensures the same wiring)
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.store import Store
    from anatomorph.tasks.sources.task import pin_params, sources
    from anatomorph.tasks.template.bones.task import template_bones
    from anatomorph.tasks.template.curves.task import template_curves
    from anatomorph.tasks.template.skin.task import template_skin
    st = Store()
    with run_context(st, "template", mode="direct"):
        anny = sources(**pin_params("anny"))["manifest"]
        myo = sources(**pin_params("myo-sim"))["manifest"]
        skin = template_skin(sources=anny)
        bones = template_bones(skin=skin["skin"], landmarks=skin["landmarks"], parts=skin["parts"],
                               sources={"anny": anny, "myo-sim": myo})
        tc = template_curves(skin=bones["skin"], landmarks=skin["landmarks"], parts=skin["parts"],
                             mirror=skin["mirror"])
    V, F, f = st.load_mesh(bones["skin"])
    return dict(V=V, F=F, hm08_vid=f["hm08_vid"], curves=st.load_json(tc["curves"])["curves"],
                image=st.load_json(tc["image"]),
                system=core.image_system_from_arrays(st.load_arrays(tc["image_system"])))


def hm08_gt(T, h, Vc):
    """{curve: (k, 3)} ground-truth points on the head ``Vc`` (canonical, head vertex order)."""
    inv = {int(v): i for i, v in enumerate(T["hm08_vid"]) if v >= 0}
    hv = np.asarray(h.hm08_vid)
    ok = np.array([all(int(hv[j]) in inv for j in f) for f in h.F])
    Fh = h.F[ok]
    Vt = np.zeros((len(hv), 3))
    for i, v in enumerate(hv):
        if int(v) in inv:
            Vt[i] = T["V"][inv[int(v)]]
    out = {}
    for k, c in T["curves"].items():
        P = np.asarray(c["canonical"])
        fi, C = core.closest_points(Vt, Fh, P)
        W = core.barycentric(Vt, Fh, fi, C)
        out[k] = np.einsum("kj,kjd->kd", W, Vc[Fh[fi]])
    return out


def table(rows, title, goal=3.0) -> dict:
    """Print the per-curve table; returns {curve: {n, median, p95, max}}."""
    out = {}
    print(f"\n{title}")
    print(f"{'curve':22s} {'n':>4s} {'median':>7s} {'p95':>7s} {'max':>7s}  goal")
    for k in sorted({k for r in rows for k in r}):
        e = np.concatenate([np.atleast_1d(r[k]) for r in rows if k in r])
        if len(e) == 0:
            continue
        med = np.median(e)
        out[k] = {"n": len(e), "median": float(med), "p95": float(np.percentile(e, 95)), "max": float(e.max())}
        print(f"{k:22s} {len(e):4d} {med:7.2f} {np.percentile(e, 95):7.2f} {e.max():7.2f}  "
              f"{'ok' if med <= goal else 'MISS'}")
    return out


def landmark_rows(curves, gt, s):
    r = {}
    for lm, names in ON_CURVE.items():
        if lm not in gt:
            continue
        ds = [point_polyline_dist(np.asarray(gt[lm])[None], np.asarray(curves[n]["canonical"]))[0]
              for n in names if n in curves]
        if ds:
            r[lm] = 1000.0 * min(ds) / s
    return r


def scan_previews(scan: Path, out: Path):
    """ingest .. landmarks (flows/build_model.py) and the curves step on one scan."""
    from anatomorph.flows.build_model import model_steps
    from anatomorph.tasks.steps import FileInput, run_context
    from anatomorph.tasks.store import Store
    from anatomorph.tasks.target.curves.task import curves
    from anatomorph.tasks.template.curves.task import template_curves
    from anatomorph.tasks.sources.task import pin_params, sources
    from anatomorph.tasks.template.bones.task import template_bones
    from anatomorph.tasks.template.skin.task import template_skin
    st = Store()
    out.mkdir(parents=True, exist_ok=True)
    name = scan.parent.name if scan.stem == "target" else scan.stem
    t0 = time.perf_counter()
    with run_context(st, "template", mode="direct"):
        anny = sources(**pin_params("anny"))["manifest"]
        myo = sources(**pin_params("myo-sim"))["manifest"]
        skin = template_skin(sources=anny)
        bones = template_bones(skin=skin["skin"], landmarks=skin["landmarks"], parts=skin["parts"],
                               sources={"anny": anny, "myo-sim": myo})
        tc = template_curves(skin=bones["skin"], landmarks=skin["landmarks"], parts=skin["parts"],
                             mirror=skin["mirror"])
    with run_context(st, name, mode="direct"):
        R = model_steps(FileInput.of(scan), {})
        cu = curves(mesh=R["head"], orientation=R["orientation"], landmarks=R["landmarks"],
                    template_curves=tc["curves"], template_image=tc["image"],
                    image_system=tc["image_system"])
    (out / f"{name}_curves.png").write_bytes(st.get_bytes(cu["preview"]))
    (out / f"{name}_curves_2d.png").write_bytes(st.get_bytes(cu["preview_2d"]))
    rep = st.load_json(cu["report"])
    print(f"{name}: {len(rep['curves'])} curves in {time.perf_counter() - t0:.0f} s, "
          f"omitted: {rep['warnings'] or 'none'}; previews in {out}")
    for k, r in sorted(rep["curves"].items()):
        print(f"   {k:20s} {r['points']:4d} pts  length {r['length']:8.2f}  conf {r['confidence']:.2f}")


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--no-ict", action="store_true")
    ap.add_argument("--no-hm08", action="store_true")
    ap.add_argument("--png", default="")
    ap.add_argument("--scan", action="append", default=[],
                    help="run the per-target steps and the curves step on this mesh (main cache) "
                         "and write its previews to --png (default /tmp)")
    a = ap.parse_args(argv)
    res = Result("curves").tee()
    fig = res.figures

    def tab(key, rows, title):
        fig[key] = table(rows, title)
        res.goal(f"{key}: curves with median over 3 mm", sum(v["median"] > 3.0 for v in fig[key].values()), "<=", 0)

    if a.scan:
        for sc in a.scan:
            scan_previews(Path(sc), Path(a.png or "/tmp"))
        return res.publish()
    from anatomorph.tasks.target.clean.core import clean_mesh
    from anatomorph.tasks.target.landmarks.core import detect_landmarks
    T = template()
    pngdir = Path(a.png) if a.png else None
    if pngdir:
        pngdir.mkdir(parents=True, exist_ok=True)
    omitted = {}
    times = []

    def run_one(name, V, F, L, conf):
        t0 = time.perf_counter()
        C, rep, warn, tr = core.detect_curves(V, F, L, T["curves"], T["image"], T["system"], confidence=conf)
        times.append(time.perf_counter() - t0)
        for k in warn:
            omitted[k] = omitted.get(k, 0) + 1
        if pngdir:
            from anatomorph.tasks.previews import curves as preview
            preview.render_curves(V, F, C, L, pngdir / f"{name}.png")
            (pngdir / f"{name}_2d.png").write_bytes(preview.render_transfer_png(T["image"], tr))
        return C

    if not a.no_hm08:
        from anatomorph.tasks.heads.core import load_head_data, make_head, random_spec
        from anatomorph.tasks.sources.core import acquire
        from _common import sources_dir
        data = load_head_data(acquire("anny", sources_dir()))
        rows, lrows = [], []
        for i in range(a.n):
            spec = random_spec(1000 + i, remesh=False, pose="random", modifiers=data.modifiers)
            h = make_head(data, spec)
            A, t = h.T_canonical_to_target[:3, :3], h.T_canonical_to_target[:3, 3]
            Vc = np.linalg.solve(A, (h.V - t).T).T
            gtl = {k: np.linalg.solve(A, p - t) for k, p in h.landmarks.items()}
            c = clean_mesh(Vc, h.F)
            try:
                Ld = detect_landmarks(c.V, c.F, filled=c.orig_fid < 0)
                L = {k: v.position for k, v in Ld.items()}
                C = run_one(f"hm08_{i}", c.V, c.F, L, {k: v.confidence for k, v in Ld.items()})
            except Exception as e:  # noqa: BLE001 - a bench reports every failure
                print(f"  hm08_{i}: FAILED {type(e).__name__}: {e}")
                continue
            gt = hm08_gt(T, h, Vc)
            rows.append({k: 1000.0 * point_polyline_dist(gt[k], np.asarray(C[k]["canonical"]))
                         for k in C if k in gt})
            lrows.append(landmark_rows(C, gtl, 1.0))
        tab("hm08_curves", rows, f"(a) HM08 heads ({len(rows)}): GT contour points -> detected curve (mm)")
        tab("hm08_landmarks", lrows, f"(a) HM08 heads ({len(lrows)}): GT landmarks -> their curve (mm)")
    if not a.no_ict:
        from landmarks import DATA, FILLED, ict_case
        rows = []
        for f in sorted(DATA.glob("ict_dev_*")):
            V, F, gt, s = ict_case(f)
            try:
                # with the triangles clean's hole filling added, as the flow passes them
                Ld = detect_landmarks(V, F, filled=FILLED.get(id(F)))
                L = {k: v.position for k, v in Ld.items()}
                C = run_one(f.name, V, F, L, {k: v.confidence for k, v in Ld.items()})
            except Exception as e:  # noqa: BLE001
                print(f"  {f.name}: FAILED {type(e).__name__}: {e}")
                continue
            rows.append(landmark_rows(C, gt, s))
        tab("ict_landmarks", rows, f"(b) ICT heads ({len(rows)}): GT landmarks -> their curve (subject mm)")
    if times:
        print(f"\ndetect_curves per head: median {np.median(times):.2f} s, max {np.max(times):.2f} s")
    print("omitted curves (count over all heads):", json.dumps(omitted, sort_keys=True) or "none")
    fig["omitted"] = omitted
    fig["detect_curves_s"] = {"median": float(np.median(times)), "max": float(np.max(times))} if times else None
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
