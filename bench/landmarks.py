"""Landmark detection error per landmark (median / 95th percentile, mm).

(a) 30 varied HM08 heads (half remeshed, random pose), put into the canonical frame with
    their ground-truth transform, cleaned with ``clean_mesh``; ground truth = their fixed
    vertex ids / geometric rules (tasks/heads).
(b) the ICT heads in ../shared/data (14 landmarks each), rotated into the canonical frame
    with the inverse of ``T_ict_cm_to_target`` and the ICT->canonical axis change, then
    scaled and shifted the way orient does it: a trimmed 2-D similarity ICP (scale +
    translation, no rotation) of the head's Z = 0 profile onto the HM08 neutral reference
    profile (``tasks/target/orient/reference_profile.json``). Size measure = the scale of that
    profile fit. Errors for (b) are reported in the subject's own millimetres (canonical
    error / fitted scale).

Both pass ``filled`` (the triangles clean's hole filler added, ``orig_fid < 0``) the way
flows do (the landmarks step gets clean's and headcut's ``maps``).

Each head is measured twice in the same process: **rules** (``detect_landmarks`` alone, as
before the face detector) and **rules + detector** (what the landmarks step publishes: the
face prior on a frontal render in the canonical frame, its nose points as seeds where the
profile rule finds no nose, then :func:`tasks.target.landmarks.detector.reconcile`). Needs the
pinned ``mediapipe`` wheel (fetched once into ``cache/sources``); ``--no-detector`` skips
the second.

Goals (over all landmarks of both sets pooled, rules + detector): median <= 1.2 mm, 90th
percentile <= 3 mm. Figures and goals go to bench/results/landmarks.json / .md
(bench/harness.py); the exit code is 1 when a goal is missed.

Run: ``nice -n 10 .venv/bin/python bench/landmarks.py [--n 30] [--no-ict] [--no-detector]``.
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

from anatomorph.tasks.target.clean.core import clean_mesh  # noqa: E402
from anatomorph.tasks.target.landmarks.core import LANDMARK_NAMES, detect_landmarks, profile_loops  # noqa: E402

from _common import SHARED_DATA  # noqa: E402
DATA = SHARED_DATA


def hm08_case(data, spec):
    from anatomorph.tasks.heads.core import make_head
    h = make_head(data, spec)
    T = h.T_canonical_to_target
    A, t = T[:3, :3], T[:3, 3]
    Vc = np.linalg.solve(A, (h.V - t).T).T
    gt = {k: np.linalg.solve(A, p - t) for k, p in h.landmarks.items()}
    c = clean_mesh(Vc, h.F)
    FILLED[id(c.F)] = c.orig_fid < 0
    return c.V, c.F, gt, 1.0


def _icp_scale_shift(P, R, tip_p, tip_r, iters=40, keep=0.8):
    """Scale s and shift t with s*P + t ~ R (2-D, trimmed nearest neighbours)."""
    from scipy.spatial import cKDTree
    tree = cKDTree(R)
    s, t = 1.0, tip_r - tip_p
    # only the face part of the target profile near the reference's extent
    for _ in range(iters):
        X = s * P + t
        d, j = tree.query(X)
        m = d <= np.quantile(d, keep)
        A, B = P[m], R[j[m]]
        ma, mb = A.mean(0), B.mean(0)
        s = float(np.sum((A - ma) * (B - mb)) / np.sum((A - ma) ** 2))
        t = mb - s * ma
    return s, t


_REF = None
FILLED = {}  #: id(F) -> triangles added by clean's hole filling (as flows pass them)


def reference_profile():
    """orient's REFERENCE_PROFILE; when it is missing or broken, our own: the Z = 0 profile
    of the HM08 neutral head in the canonical frame (same keys: ``P``, ``nose_tip``)."""
    global _REF
    if _REF is not None:
        return _REF
    try:
        from anatomorph.tasks.target.orient.core import REFERENCE_PROFILE as R
        R = {"P": np.asarray(R["P"], dtype=np.float64)[:, :2],
             "nose_tip": np.asarray(R["nose_tip"], dtype=np.float64)[:2]}
        if len(R["P"]) < 10 or not np.isfinite(R["P"]).all():
            raise ValueError("degenerate reference profile")
    except Exception as e:  # noqa: BLE001 - fall back to our own scale reference
        print(f"  (orient's REFERENCE_PROFILE unusable: {type(e).__name__}: {e}; "
              "using the HM08 neutral head's profile)")
        from anatomorph.tasks.heads.core import NEUTRAL_SPEC, load_head_data
        from anatomorph.tasks.sources.core import acquire
        from _common import sources_dir
        data = load_head_data(acquire("anny", sources_dir()))
        V, F, _, _ = hm08_case(data, NEUTRAL_SPEC)
        P = profile_loops(V, F)[0][0][:, :2]
        R = {"P": P, "nose_tip": P[np.argmax(P[:, 0])]}
    _REF = R
    return R


def ict_case(folder):
    import trimesh
    REFERENCE_PROFILE = reference_profile()
    d = json.loads((folder / "gt.json").read_text())
    m = trimesh.load(folder / "target.ply", process=False)
    V = np.asarray(m.vertices, dtype=np.float64)
    F = np.asarray(m.faces, dtype=np.int64)
    T = np.array(d["T_ict_cm_to_target"])
    A, t = T[:3, :3], T[:3, 3]

    def to_can(X):
        Xi = np.linalg.solve(A, (np.atleast_2d(X) - t).T).T
        return np.c_[Xi[:, 2], Xi[:, 1], -Xi[:, 0]] * 0.01

    Vc = to_can(V)
    gt = {k: to_can(np.array(p))[0] for k, p in d["landmarks"].items()}
    c = clean_mesh(Vc, F)
    Vc, F = c.V, c.F
    FILLED[id(F)] = c.orig_fid < 0
    Q, _ = profile_loops(Vc, F)[0]
    P = Q[:, :2]
    R = REFERENCE_PROFILE["P"]
    # start: nose tips (forward-most points), restrict the target to the reference's height
    tip_p = P[np.argmax(P[:, 0])]
    tip_r = REFERENCE_PROFILE["nose_tip"]
    sel = (P[:, 1] > tip_p[1] + R[:, 1].min() - tip_r[1]) & (P[:, 1] < tip_p[1] + R[:, 1].max() - tip_r[1])
    s, sh = _icp_scale_shift(P[sel], R, tip_p, tip_r)
    Vc = Vc * s
    Vc[:, :2] += sh
    gt = {k: np.r_[p[:2] * s + sh, p[2] * s] for k, p in gt.items()}
    return Vc, F, gt, s


OUT: list[str] = []  #: every printed line, for the harness's record


def say(line: str = "") -> None:
    print(line)
    OUT.append(line)


def table(rows, rows_det, names, title) -> dict:
    """Per-landmark median / p90 / p95 / max of the rules and of rules + detector."""
    say(f"\n{title}")
    say(f"{'landmark':22s} {'n':>3s} {'median':>7s} {'p90':>7s} {'p95':>7s} {'max':>7s}"
        + ("   | rules + detector: median  p90  p95  max" if rows_det else ""))
    out = {}
    for k in names:
        e = np.array([r[k] for r in rows if k in r])
        if len(e) == 0:
            continue
        st = [float(np.median(e)), float(np.percentile(e, 90)), float(np.percentile(e, 95)), float(e.max())]
        line = f"{k:22s} {len(e):3d} " + " ".join(f"{x:7.2f}" for x in st)
        out[k] = {"n": len(e), "rules": st}
        if rows_det:
            d = np.array([r[k] for r in rows_det if k in r])
            sd = [float(np.median(d)), float(np.percentile(d, 90)), float(np.percentile(d, 95)), float(d.max())]
            out[k]["detector"] = sd
            line += "   |                  " + " ".join(f"{x:5.2f}" for x in sd)
        say(line)
    return out


def _with_detector(V, F, filled, models):
    """What the landmarks step publishes on a head already in the canonical frame."""
    from anatomorph.tasks.faceprior.core import face_prior
    from anatomorph.tasks.target.landmarks.detector import detect_with_detector

    pr = face_prior(V, F, np.eye(4), models)
    L, _, agr = detect_with_detector(V, F, pr.points_canonical, pr.score, filled=filled)
    return L, sum(a["source"] == "detector" for a in agr.values())


def run(cases, label, models=None):
    rows, rows_det, times, swapped = [], [], [], 0
    for name, (V, F, gt, s) in cases:
        t0 = time.perf_counter()
        filled = FILLED.get(id(F))
        try:
            L = detect_landmarks(V, F, filled=filled)
        except Exception as e:  # noqa: BLE001 - a bench reports every failure
            say(f"  {name}: rules FAILED {type(e).__name__}: {e}")
            L = None
        times.append(time.perf_counter() - t0)
        if L is not None:
            rows.append({k: 1000.0 * np.linalg.norm(L[k].position - gt[k]) / s for k in gt if k in L})
        if models is not None:
            try:
                Ld, n = _with_detector(V, F, filled, models)
                swapped += n
                rows_det.append({k: 1000.0 * np.linalg.norm(Ld[k].position - gt[k]) / s for k in gt if k in Ld})
            except Exception as e:  # noqa: BLE001
                say(f"  {name}: rules + detector FAILED {type(e).__name__}: {e}")
    per = table(rows, rows_det, LANDMARK_NAMES, f"{label}: error (mm), {len(rows)} heads")
    if models is not None:
        say(f"landmarks taken from the detector: {swapped} of {sum(len(r) for r in rows_det)}")
    if times:
        say(f"time per head (detect_landmarks incl. curvature): median {np.median(times):.2f} s, "
            f"max {np.max(times):.2f} s")
    return rows, rows_det, per


def pooled(rows) -> list[float]:
    e = np.array([x for r in rows for x in r.values()])
    return [float(np.median(e)), float(np.percentile(e, 90))] if len(e) else [float("nan")] * 2


def main(argv=None):
    from harness import Result

    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--no-ict", action="store_true")
    ap.add_argument("--no-hm08", action="store_true")
    ap.add_argument("--no-detector", action="store_true", help="the rules alone")
    a = ap.parse_args(argv)
    res = Result("landmarks")
    models = None
    if not a.no_detector:
        from anatomorph.tasks.faceprior.models import load_models
        from _common import sources_dir
        models = load_models(sources_dir())
    allr, alld = [], []
    if not a.no_hm08:
        from anatomorph.tasks.heads.core import load_head_data, random_spec
        from anatomorph.tasks.sources.core import acquire
        from _common import sources_dir
        data = load_head_data(acquire("anny", sources_dir()))

        def gen():
            for i in range(a.n):
                spec = random_spec(1000 + i, remesh=(i % 2 == 1), pose="random",
                                   modifiers=data.modifiers)
                yield f"hm08_{i}", hm08_case(data, spec)
        r, d, per = run(gen(), "(a) HM08 varied heads (half remeshed)", models)
        allr += r
        alld += d
        res.figures["hm08"] = {"per_landmark": per, "rules": pooled(r), "detector": pooled(d) if d else None}
    if not a.no_ict and DATA.exists():
        folders = sorted(DATA.glob("ict_dev_*"))
        r, d, per = run(((f.name, ict_case(f)) for f in folders), "(b) ICT heads (shared/data)", models)
        allr += r
        alld += d
        res.figures["ict"] = {"per_landmark": per, "rules": pooled(r), "detector": pooled(d) if d else None}
    pr, pd = pooled(allr), (pooled(alld) if alld else None)
    say(f"\nall landmarks pooled: rules median {pr[0]:.2f} / p90 {pr[1]:.2f} mm"
        + (f"; rules + detector median {pd[0]:.2f} / p90 {pd[1]:.2f} mm" if pd else ""))
    res.figures["pooled"] = {"rules": pr, "detector": pd}
    # the rule-defined landmarks (head top, side extremes, neck start) have the rule itself
    # as their truth on a generated head: the pool without them shows the rest alone
    from anatomorph.tasks.heads.core import GEOMETRIC_LANDMARKS
    defined = [{k: v for k, v in r.items() if k not in GEOMETRIC_LANDMARKS} for r in (alld or allr)]
    pf = pooled(defined)
    say(f"without the rule-defined landmarks ({', '.join(GEOMETRIC_LANDMARKS)}): "
        f"median {pf[0]:.2f} / p90 {pf[1]:.2f} mm")
    res.figures["pooled_defined_only"] = pf
    best = pd if pd else pr
    res.goal("median over all landmarks (mm)", best[0], "<=", 1.2)
    res.goal("90th percentile over all landmarks (mm)", best[1], "<=", 3.0)
    res.text = OUT
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
