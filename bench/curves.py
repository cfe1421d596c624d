"""Feature-curve accuracy (§7): distance (mm) from ground-truth contour points to
the detected curve of the same name, median / p95 per curve.

(a) HM08 varied heads (random pose, not remeshed: the HM08 topology gives exact ground
    truth): put into the canonical frame with their ground-truth transform (as
    bench/landmarks.py), landmarks DETECTED (tasks.target.landmarks.core.detect_landmarks), curves
    detected (tasks.target.curves.core.detect_curves) against the default template's curves.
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

Last figures (2026-12-13 06:05 UTC, load ~4-5 on 2 cores), median / p95 mm, before -> after
the chin rule of tasks/target/landmarks (``CHIN_TURN``) and the jaw origin lowered by the
lower-face width (tasks/target/curves/core.py ``JAW_WIDTH_DROP``, 0 on the template, so the
template's jaw curve = the ground truth is unchanged):

(a) 30 HM08 heads: jaw L/R 6.50/12.84, 6.49/12.89 (MISS) -> with the new chin only
    5.28/12.13, 5.29/12.05 (MISS) -> with the width rule 2.63/9.05, 2.73/9.15 (ok).
    Diagnosis: the ground-truth curve lies within 1.2-4.9 mm (max) of its own best
    plane; the best plane through the chin containing Z leaves 1.05 mm median residual,
    but its slope is 0.27 +- 0.13 against the paper plane's 0.48 (template 0.52): the
    ground truth ran 0.7-10.6 mm (mean per head) below our plane, the error (median per
    fifth of the curve) 0.3-6.5 mm at the chin (the chin detection), 3-15 mm in the middle
    fifth, 0.2-13 mm at the back end; the best free plane tilts 6-37 deg from ours; the slope
    correlates with gender -0.70 and the lower-face width -0.47, not with the landmark
    heights. Independent seeds 2000-2029 (same code): 5.70 -> 2.53 mm.
    Other curves: eye curves 1.04/0.99/1.88/1.79 -> 1.07/1.04/1.90/1.75 (the jaw curves
    are correspondence curves of the 2-D transfer), every other curve unchanged.
(b) 4 ICT heads, GT landmark -> curve: chin 0.88 -> 0.32, lower_lip 0.72 -> 0.71,
    eye_inner 1.79/1.85 -> 1.74/1.79, eye_outer 0.63/0.61 -> 0.81/0.67, the rest unchanged
    (upper_lip 1.50, nose_tip 0.59, nose_bridge 0.29, subnasale 0.65, mouth corners
    2.20 / 2.48).

Earlier figures (2026-12-13 03:25 UTC, load ~5 on 2 cores; landmarks now follow Multi-PIE-68:
nose bridge 27, subnasale 33, alar base 31/35). Median / p95 mm:

(a) 30 HM08 heads (seeds 1000-1029, random pose, no remesh), GT contour points -> curve:
    eye_lower L/R 1.05/2.97, 0.99/3.12   eye_upper L/R 1.87/4.14, 1.78/4.44
    jaw L/R 6.50/12.84, 6.49/12.89 (MISS) mouth_lower L/R 0.72/1.90, 0.65/1.93
    mouth_upper L/R 2.79/6.53, 2.73/6.21  nose L/R 2.12/3.42, 2.00/3.44
    profile_* 0.00-0.13 median (p95 0.3-18.6: the segment ends follow the landmarks)
    top_head L/R 2.86/8.16, 2.96/8.15 (plane at TOP_HEAD_FRACTION between the back of
    the head and the eye corners; 3.27/11.61, 3.21/11.61 MISS with a fixed 85.1 mm behind the
    eye corners, 12.8 mm with the paper's plane at head_top.x)
    omitted: none.
    GT landmarks -> their curve: all <= 1.0 mm median.
(b) 4 ICT heads, GT landmarks -> their curve (subject mm): chin 0.88, lower_lip 0.72,
    upper_lip 1.50, nose_tip 0.59, nose_bridge 0.29, subnasale 0.65, mouth corners
    2.20 / 2.48, eye_outer 0.63 / 0.61, eye_inner 1.79 / 1.85 (this bench now passes the
    hole-filled triangles to the landmarks as the flow does; without them the inner eye
    corners of the open ICT eyes were 4-30 mm off and the table gave 4.27 / 5.15 MISS).
detect_curves: median 0.16 s per head (after landmarks; template data cached).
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

from anatomorph.tasks.target.curves import core  # noqa: E402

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
# NOSE_ALAR_LIFT; measured with them, 2026-12-13: HM08 13.1 / 13.1, ICT 16.4 / 17.3 mm)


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


def table(rows, title, goal=3.0):
    print(f"\n{title}")
    print(f"{'curve':22s} {'n':>4s} {'median':>7s} {'p95':>7s} {'max':>7s}  goal")
    for k in sorted({k for r in rows for k in r}):
        e = np.concatenate([np.atleast_1d(r[k]) for r in rows if k in r])
        if len(e) == 0:
            continue
        med = np.median(e)
        print(f"{k:22s} {len(e):4d} {med:7.2f} {np.percentile(e, 95):7.2f} {e.max():7.2f}  "
              f"{'ok' if med <= goal else 'MISS'}")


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


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--no-ict", action="store_true")
    ap.add_argument("--no-hm08", action="store_true")
    ap.add_argument("--png", default="")
    ap.add_argument("--scan", action="append", default=[],
                    help="run the per-target steps and the curves step on this mesh (main cache) "
                         "and write its previews to --png (default /tmp)")
    a = ap.parse_args(argv)
    if a.scan:
        for sc in a.scan:
            scan_previews(Path(sc), Path(a.png or "/tmp"))
        return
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
            from anatomorph.tasks.target.curves import preview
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
        table(rows, f"(a) HM08 heads ({len(rows)}): GT contour points -> detected curve (mm)")
        table(lrows, f"(a) HM08 heads ({len(lrows)}): GT landmarks -> their curve (mm)")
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
        table(rows, f"(b) ICT heads ({len(rows)}): GT landmarks -> their curve (subject mm)")
    if times:
        print(f"\ndetect_curves per head: median {np.median(times):.2f} s, max {np.max(times):.2f} s")
    print("omitted curves (count over all heads):", json.dumps(omitted, sort_keys=True) or "none")


if __name__ == "__main__":
    main()
