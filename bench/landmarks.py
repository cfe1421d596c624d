"""Landmark detection error per landmark (median / 95th percentile, mm).

(a) 30 varied HM08 heads (half remeshed, random pose), put into the canonical frame with
    their ground-truth transform, cleaned with ``clean_mesh``; ground truth = their fixed
    vertex ids / geometric rules (tasks/heads).
(b) the ICT heads in ../shared/data (14 landmarks each), rotated into the canonical frame
    with the inverse of ``T_ict_cm_to_target`` and the ICT->canonical axis change, then
    scaled and shifted the way orient does it: a trimmed 2-D similarity ICP (scale +
    translation, no rotation) of the head's Z = 0 profile onto the HM08 neutral reference
    profile (``tasks/orient/reference_profile.json``). Size measure = the scale of that
    profile fit. Errors for (b) are reported in the subject's own millimetres (canonical
    error / fitted scale).

Both pass ``filled`` (the triangles clean's hole filler added, ``orig_fid < 0``) the way
flows do (the landmarks step gets clean's and headcut's ``maps``).

Run: ``.venv/bin/python bench/landmarks.py [--n 30] [--no-ict]``.

Session 11 (2026-12-13 23:20 UTC): the stomion fallback now lies at least 0.15 x the
subnasale-to-chin height below the subnasale (``STOMION_MIN_BELOW``). Every figure below
came out identical on both sets (no bench head takes the stomion fallback with a dip under
its subnasale). Where it mattered: the full-resolution statue (lips 1.9 mm under the nose,
mouth corners beside the nostrils -> lips at y -44/-48 mm canonical, as its 100k-triangle
copy has them) and HM08 head 7008 of bench/models.py's set (upper / lower lip 17.6 / 15.5 mm off its
ground truth -> 3.0 / 1.5 mm; mouth corners, a fallback before, 3.9 / 6.1 -> 3.1 / 0.6 mm).

Last figures (2026-12-13 06:08 UTC, 2 cores at load ~4-5), median / p95 mm, before -> after
the chin rule that follows the chin's underside (tasks/landmarks/core.py ``CHIN_TURN``:
the support point along 2/3 of the submental tangent's angle instead of the fixed
-50 deg direction)::

    landmark            (a) HM08 x30               (b) ICT x4
    chin                1.61/8.39 -> 1.15/5.68     3.78/4.45 -> 2.01/3.08
    neck_start          1.44/6.15 -> 0.82/3.68     (no ground truth)
    (ICT chin per head 3.36/4.19/1.25/4.49 -> 3.26/2.03/1.98/1.32 mm; ict_dev_0's ground
    truth is 3.2 mm off the symmetry plane. Every other landmark unchanged, same numbers
    as below: HM08 head_top 0.35, nose_bridge 2.27, nose_tip 2.30, subnasale 0.64,
    upper/lower_lip 0.96/1.42, side_extreme L/R 0.88/0.86, eye_inner L/R 1.98/2.14,
    eye_outer L/R 2.43/1.80, mouth_corner L/R 1.36/1.31, alar L/R 2.22/2.15; ICT
    nose_bridge 0.40, nose_tip 2.43, subnasale 1.85, upper/lower_lip 1.50/0.96, eye_inner
    L/R 1.39/1.30, eye_outer L/R 1.47/1.22, mouth_corner L/R 2.20/2.48, alar L/R
    1.92/1.58.) Every median of both sets <= 2.5 mm. On 30 other heads (tuning seeds
    100-129, not used to choose the rule) the chin went 3.32/8.17 -> 1.17/5.45 mm; the
    HM08 neutral head 0.28 -> 3.29 mm (tests/landmarks: < 4 mm).

Earlier figures (2026-12-13, 2 cores at load ~8), median / p95 mm, before -> after adopting
the Multi-PIE-68 definitions of the ICT ground truth for nose_bridge (point 27: 5.5 mm
down the dorsum from the sellion; template HM08 vertex 132 -> 133), subnasale (33: the
columella-lip junction, the profile's concave corner; 5072 -> 317) and the alar points
(31/35: the alar base at the subnasale's height; 11753/5139 -> 7121/360), and extending
a hole-filled eye opening's inner end to where its lid lines meet::

    landmark            (a) HM08 x30               (b) ICT x4
    nose_bridge         0.82/5.97 -> 2.27/5.08     5.55/6.49  -> 0.40/1.51
    subnasale           1.06/3.96 -> 0.64/2.36     2.18/7.16  -> 1.85/2.51
    eye_inner_left      1.98/10.06 (same)          3.32/4.12  -> 1.39/2.01
    eye_inner_right     2.14/11.45 (same)          2.98/4.06  -> 1.30/1.64
    alar_left           4.16/13.35 -> 2.22/4.02    13.39/18.82 -> 1.92/2.31
    alar_right          4.92/10.96 -> 2.15/3.77    13.77/19.24 -> 1.58/2.30
    (all other landmarks unchanged; every HM08 median <= 2.5 mm (nose_tip 2.30,
    eye_outer_left 2.43); ICT: every median <= 2.5 mm except chin 3.78 / 4.45: the ICT
    chin vertex is not at a fixed profile normal (-40 .. -60 deg) and on ict_dev_0 sits
    3.2 mm off the symmetry plane, see tasks/landmarks/core.py)

Earlier figures (2026-12-12), before -> after that session's changes (eye rule on
hole-filled eye openings, mouth corner moved onto the visible lip surface, mouth box from
the lip line / stomion, alar points seeded by the nose occlusion curve)::

    landmark            (a) HM08 x30               (b) ICT x4
    eye_inner_left      1.98/10.06 -> 1.98/10.06   5.26/26.31 -> 3.32/4.12
    eye_inner_right     2.14/11.45 -> 2.14/11.45   5.65/8.16  -> 2.98/4.06
    eye_outer_left      2.43/4.90  -> 2.43/4.90    3.51/4.42  -> 1.47/2.14
    eye_outer_right     1.80/6.72  -> 1.80/6.72    4.79/6.32  -> 1.22/1.60
    mouth_corner_left   1.71/14.78 -> 1.36/11.80   3.60/5.07  -> 2.20/3.84
    mouth_corner_right  1.54/14.64 -> 1.31/12.04   5.14/5.85  -> 2.48/3.33
    alar_left           8.40/15.98 -> 4.16/13.35   17.19/23.47 -> 13.39/18.82
    alar_right          8.00/15.91 -> 4.92/10.96   17.68/25.00 -> 13.77/19.24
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

from tasks.clean.core import clean_mesh  # noqa: E402
from tasks.landmarks.core import LANDMARK_NAMES, detect_landmarks, profile_loops  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
if not DATA.exists():
    DATA = Path("/work/shared/data")


def hm08_case(data, spec):
    from tasks.heads.core import make_head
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
        from tasks.orient.core import REFERENCE_PROFILE as R
        R = {"P": np.asarray(R["P"], dtype=np.float64)[:, :2],
             "nose_tip": np.asarray(R["nose_tip"], dtype=np.float64)[:2]}
        if len(R["P"]) < 10 or not np.isfinite(R["P"]).all():
            raise ValueError("degenerate reference profile")
    except Exception as e:  # noqa: BLE001 - fall back to our own scale reference
        print(f"  (orient's REFERENCE_PROFILE unusable: {type(e).__name__}: {e}; "
              "using the HM08 neutral head's profile)")
        from tasks.heads.core import NEUTRAL_SPEC, load_head_data
        from tasks.sources.core import acquire
        data = load_head_data(acquire("anny", str(ROOT / "cache" / "sources")))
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


def table(rows, names, title):
    print(f"\n{title}")
    print(f"{'landmark':22s} {'n':>3s} {'median':>7s} {'p95':>7s} {'max':>7s}  goal")
    for k in names:
        e = np.array([r[k] for r in rows if k in r])
        if len(e) == 0:
            continue
        med, p95 = np.median(e), np.percentile(e, 95)
        print(f"{k:22s} {len(e):3d} {med:7.2f} {p95:7.2f} {e.max():7.2f}  "
              f"{'ok' if med <= 2.5 else 'MISS'}")


def run(cases, label):
    rows, times, confs = [], [], []
    for name, (V, F, gt, s) in cases:
        t0 = time.perf_counter()
        try:
            L = detect_landmarks(V, F, filled=FILLED.get(id(F)))
        except Exception as e:  # noqa: BLE001 - a bench reports every failure
            print(f"  {name}: FAILED {type(e).__name__}: {e}")
            continue
        times.append(time.perf_counter() - t0)
        rows.append({k: 1000.0 * np.linalg.norm(L[k].position - gt[k]) / s
                     for k in gt if k in L})
        confs.append({k: L[k].confidence for k in L})
    table(rows, LANDMARK_NAMES, f"{label}: error (mm), {len(rows)} heads")
    if times:
        print(f"time per head (detect_landmarks incl. curvature): median {np.median(times):.2f} s, "
              f"max {np.max(times):.2f} s")
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--no-ict", action="store_true")
    ap.add_argument("--no-hm08", action="store_true")
    a = ap.parse_args(argv)
    if not a.no_hm08:
        from tasks.heads.core import load_head_data, random_spec
        from tasks.sources.core import acquire
        data = load_head_data(acquire("anny", str(ROOT / "cache" / "sources")))

        def gen():
            for i in range(a.n):
                spec = random_spec(1000 + i, remesh=(i % 2 == 1), pose="random",
                                   modifiers=data.modifiers)
                yield f"hm08_{i}", hm08_case(data, spec)
        run(gen(), "(a) HM08 varied heads (half remeshed)")
    if not a.no_ict and DATA.exists():
        folders = sorted(DATA.glob("ict_dev_*"))
        run(((f.name, ict_case(f)) for f in folders), "(b) ICT heads (shared/data)")


if __name__ == "__main__":
    main()
