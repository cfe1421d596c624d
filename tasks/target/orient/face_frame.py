"""The orientation's fallback when its rules fail on a head: the frame from a learned face
prior (MediaPipe BlazeFace + Face Mesh on renders, :mod:`tasks.faceprior`).

Pure core: arrays in, a :class:`~tasks.target.orient.core.Orientation` out; the two TFLite
interpreters are passed in. Used only after :func:`tasks.target.orient.core.orient` raised
(no unique symmetry plane, no nose on the profile, a nose not found reliably): a head
whose profile or symmetry the rules misread usually still shows a face a detector sees.

Rule
----
1. **Candidate frames**: the 24 axis-aligned rotations of the mesh's inertia axes (every
   proper signed permutation), about the area centroid, at a rough template scale (the
   shape model's RMS radius over the surface's). Each is rendered frontally and scored by
   :func:`tasks.faceprior.core.face_prior` (detector score times Face Mesh face score).
   A face turned up to ~45 deg from a candidate still scores, so one of the 24 sees it.
2. **Rebuild** the frame from the best candidate's detector points carried back onto
   the mesh: +Z (the subject's right) from the left eye corners to the right ones, up
   from the mouth corners to the eye corners, turned by :data:`PITCH_DEG` (the angle of
   that line in the canonical frame), scale from the spread of the seven key points (eye
   corners, mouth corners, nose tip) against the template's (:data:`TEMPLATE_SPREAD`).
   Render, detect and rebuild again until the frame moves by less than
   ``converge_deg`` (at most ``iters`` times).
3. **Symmetry plane**: refined locally (3 DOF, the point-to-plane symmetry error of
   :func:`tasks.target.orient.core.symmetry_error`, Nelder-Mead) on the face region of the
   rebuilt frame; +Z becomes its normal, up is re-projected.
4. **Shape-model polish**: the HM08 shape model (:mod:`tasks.target.orient.shape_model`, as in
   orient's step 7) fitted from that frame about the plane normal (in-plane rotation,
   X/Y translation, scale), its nose tip started on the detector's, at three scales; its
   in-plane rotation and scale replace the key points' when at least 60 % of the model
   (else of its face half alone, as in orient's step 7) lies on the surface and the fit
   turned the frame by at most 15 deg (the detector's mouth-to-eyes line varies by
   about +-5 deg between faces; the model fit does not).
   The origin is the nose tip: the front-most point of the plane's profile within 25 mm
   (template scale) of the detector's nose tip, as orient puts it.
5. **Guards** (a non-face must never become a frame): the final frame's face evidence at
   least :data:`MIN_FACE_SCORE`; the detector's left and right points mirror onto each
   other across the refined plane within :data:`MAX_MIRROR_REL` of the eye spacing, and
   its midline points lie within :data:`MAX_MIDLINE_REL` of it; the eye spacing over
   the eyes-to-mouth distance within :data:`EYE_MOUTH_RANGE`; the scale within
   :data:`SCALE_RANGE` of the rough one. Any failure: no frame, and
   :attr:`FaceFrame.reason` says what the prior saw (the caller raises the rules'
   :class:`~tasks.errors.MeshError` extended with it).

Frames: canonical = metres at template size, +X forward, +Y up, +Z the subject's right.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.faceprior import render as rnd
from anatomorph.tasks.faceprior.core import MEDIAPIPE_INDEX, face_prior
from anatomorph.tasks.faceprior.frame import (EYES, MOUTH, PITCH_DEG, axis_frames, best_axis_frame,
                                   eyes_mouth, similarity)
from anatomorph.tasks.target.orient.core import (FACE_MODEL_X, SHAPE_MODEL, Orientation, profile_loop, sample_surface,
                               symmetry_error, thin_shell_inertia)
from anatomorph.tasks.target.orient.shape_model import fit_shape_model
from anatomorph.tasks.geometry import apply_transform

__all__ = ["FaceFrame", "frame_from_face", "axis_frames", "MIN_FACE_SCORE", "MAX_MIRROR_REL",
           "MAX_MIDLINE_REL", "EYE_MOUTH_RANGE", "TEMPLATE_SPREAD", "SCALE_RANGE"]

# The guards' floors sit between what human heads (caricatures and children included) and
# non-faces (animal heads, blobs, a torus, head cuts without a face) give on the
# development set, with a margin each side; the figures are in bench/frames.py's output.
#: least face evidence (detector x Face Mesh score) of the final frame, above what any
#: non-face scored in any axis-aligned frame
MIN_FACE_SCORE = 0.75
#: largest mean mirror mismatch of the detector's left/right pairs across the refined
#: symmetry plane, over the eye spacing
MAX_MIRROR_REL = 0.15
#: largest mean distance of its midline points to that plane, over the eye spacing
MAX_MIDLINE_REL = 0.05
#: outer-eye-corner spacing over the eyes-to-mouth distance (midpoints): a plausibility
#: check of the proportions
EYE_MOUTH_RANGE = (0.85, 1.9)
#: RMS distance (canonical m) of the detector's seven key points (4 eye corners, 2 mouth
#: corners, nose tip) from their centroid on the HM08 neutral head (the template) in its
#: canonical frame
TEMPLATE_SPREAD = 0.0418
#: the key-point scale over the rough (RMS-radius) scale
SCALE_RANGE = (0.5, 2.0)

_PAIRS = [(MEDIAPIPE_INDEX[a], MEDIAPIPE_INDEX[b]) for a, b in (
    ("eye_outer_right", "eye_outer_left"), ("eye_inner_right", "eye_inner_left"),
    ("mouth_corner_right", "mouth_corner_left"), ("alar_right", "alar_left"))]
_MIDLINE = [MEDIAPIPE_INDEX[k] for k in ("nose_bridge", "nose_tip", "subnasale", "upper_lip",
                                         "lower_lip", "chin")]
_KEY = list(EYES) + list(MOUTH) + [MEDIAPIPE_INDEX["nose_tip"]]


@dataclass
class FaceFrame:
    """Output of :func:`frame_from_face`: the orientation and what the prior saw."""

    orientation: Orientation | None
    details: dict
    reason: str | None = None


def _rot_angle(R1, R2):
    return math.degrees(math.acos(float(np.clip((np.trace(R1 @ R2.T) - 1) / 2, -1, 1))))


def _frame_from_points(P, Z=None):
    """``(R, scale)`` from detector points in the target frame (R: rows X, Y, Z target ->
    canonical), or None where they are off the mesh; ``Z`` (a symmetry-plane normal, the
    subject's right) replaces the eye line when given."""
    eyes, mouth, v = eyes_mouth(P)
    key = P[_KEY]
    if not (np.isfinite(eyes).all() and np.isfinite(mouth).all() and np.isfinite(v).all()
            and np.isfinite(key).all()):
        return None
    if Z is None:
        Z = -v / max(np.linalg.norm(v), 1e-300)  # left -> right eye: +Z
    u = eyes - mouth
    u = u - (u @ Z) * Z
    if not np.linalg.norm(u) > 0:
        return None
    u /= np.linalg.norm(u)
    w = np.cross(u, Z)
    p = math.radians(PITCH_DEG)
    Y = math.cos(p) * u - math.sin(p) * w
    X = math.sin(p) * u + math.cos(p) * w
    R = np.stack([X, Y, Z])
    spread = float(np.sqrt(((key - key.mean(0)) ** 2).sum(1).mean()))
    return R, TEMPLATE_SPREAD / max(spread, 1e-300)


def _refine_plane(S, Sn, tree, R, s, origin, *, seed=0):
    """Symmetry plane refined on the face region of the frame (R, s, origin): returns
    (normal, point on the plane, error relative to the face size)."""
    L = (S - origin) @ R.T * s
    m = (L[:, 0] > -0.07) & (np.abs(L[:, 1]) < 0.09) & (np.abs(L[:, 2]) < 0.09)
    reg = S[m]
    if len(reg) > 3000:
        reg = reg[np.random.default_rng(seed + 5).choice(len(reg), 3000, replace=False)]
    X, Y, Z = R
    size = 0.1 / s  # ~ the face's size, target units
    if len(reg) < 30:
        return Z, origin, float("inf")

    def normal(x):
        n = Z + x[0] * X + x[1] * Y
        return n / np.linalg.norm(n)

    def f(x):
        return symmetry_error(reg, tree, origin + x[2] * size * Z, normal(x), normals=Sn) / size

    res = minimize(f, np.zeros(3), method="Nelder-Mead",
                   options={"initial_simplex": np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0],
                                                         [0, 0, 0.02]]),
                            "xatol": 1e-5, "fatol": 1e-9, "maxiter": 300})
    return normal(res.x), origin + res.x[2] * size * Z, float(res.fun)


def _polish_model(S, Sn, R, s, origin, *, seed=0, n_points=12000, min_frac=0.6,
                  max_turn_deg=15.0):
    """The HM08 shape model fitted from the face frame (in-plane rotation, X/Y
    translation, scale; the symmetry plane kept): (R, s, origin, figures), the frame
    unchanged when the fit is not usable (too little of the model on the surface, or it
    turned or rescaled the frame by much)."""
    rng = np.random.default_rng(seed + 9)
    k = rng.choice(len(S), size=min(n_points, len(S)), replace=False)
    Y = (S[k] - origin) @ R.T * s
    Yn = Sn[k] @ R.T
    tree = cKDTree(Y)
    M = SHAPE_MODEL["M"]
    tip = M[np.argmax(M[:, 0])]  # the model's front-most point: its nose tip
    # started with the model's nose tip on the detector's, at three scales (the key-point
    # scale is rough); the lowest cost wins
    fig = None
    # the whole model, then its face half alone (hair or a hood over the skull)
    for part in (None, np.flatnonzero(M[:, 0] > FACE_MODEL_X)):
        fits = [fit_shape_model(Y, Yn, tree, SHAPE_MODEL, np.eye(3), s0=sc, t0=-sc * tip,
                                points=part) for sc in (0.85, 1.0, 1.2)]
        r = min(fits, key=lambda q: q["cost"])
        turn = _rot_angle(r["R"], np.eye(3))
        fig = {"frac": float(r["frac"]), "turn_deg": float(turn), "scale": float(r["s"]),
               "face_half": part is not None,
               "use": bool(r["frac"] >= min_frac and turn <= max_turn_deg
                           and SCALE_RANGE[0] < r["s"] < SCALE_RANGE[1])}
        if fig["use"]:
            break
    if not fig["use"]:
        return R, s, origin, fig
    # canonical x -> Rm^T (x - tm) / sm; target: y -> s R (y - origin)
    Rn = r["R"].T @ R
    sn = s / r["s"]
    on = origin + (R.T @ r["t"]) / s
    return Rn, sn, on, fig


def _guards(P, n, p0, score):
    """Figures of the non-face guards for detector points ``P`` (target frame) and the
    plane (n, p0)."""
    eyes, mouth, _ = eyes_mouth(P)
    eo = np.linalg.norm(P[MEDIAPIPE_INDEX["eye_outer_left"]] - P[MEDIAPIPE_INDEX["eye_outer_right"]])
    em = np.linalg.norm(eyes - mouth)
    mis = []
    for a, b in _PAIRS:
        q = P[b] - 2.0 * ((P[b] - p0) @ n) * n
        mis.append(np.linalg.norm(P[a] - q))
    mid = [abs((P[i] - p0) @ n) for i in _MIDLINE]
    mirror = float(np.nanmean(mis) / max(eo, 1e-300))
    midline = float(np.nanmean(mid) / max(eo, 1e-300))
    ratio = float(eo / max(em, 1e-300))
    return {"face_score": float(score), "mirror_rel": mirror, "midline_rel": midline,
            "eye_mouth_ratio": ratio}


def frame_from_face(V: np.ndarray, F: np.ndarray, models, *, n_samples: int = 40000,
                    iters: int = 3, converge_deg: float = 1.0, refine_plane: bool = True,
                    polish_model: bool = True,
                    min_face_score: float = MIN_FACE_SCORE,
                    max_mirror_rel: float = MAX_MIRROR_REL,
                    max_midline_rel: float = MAX_MIDLINE_REL,
                    eye_mouth_range: tuple[float, float] = EYE_MOUTH_RANGE,
                    seed: int = 0) -> FaceFrame:
    """The canonical frame of a head from the face prior (see the module docstring).

    Parameters
    ----------
    V : (n, 3) float64
        Closed surface in the target frame and units.
    F : (m, 3) int64
    models : tasks.faceprior.models.Models
    iters : int
        Most render -> detect -> rebuild rounds after the candidate search.
    converge_deg : float
        Stop when a round turns the frame by less than this.
    refine_plane : bool
        Refine the symmetry plane on the face region (rule 3).
    polish_model : bool
        The shape-model polish (rule 4).
    min_face_score, max_mirror_rel, max_midline_rel, eye_mouth_range : float
        The guards (rule 5).

    Returns
    -------
    FaceFrame
        ``orientation`` None and ``reason`` set when a guard fails; ``details`` holds the
        figures either way (JSON-serialisable).
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    c, I, _ = thin_shell_inertia(V, F)
    _, evec = np.linalg.eigh(I)
    if np.linalg.det(evec) < 0:  # a rotation, not a reflection
        evec[:, 2] = -evec[:, 2]
    S, Sn = sample_surface(V, F, n_samples, seed)
    rms_t = float(np.sqrt(((S - c) ** 2).sum(1).mean()))
    M = SHAPE_MODEL["M"]
    rms_m = float(np.sqrt(((M - M.mean(0)) ** 2).sum(1).mean()))
    s0 = rms_m / max(rms_t, 1e-300)

    # 1: the 24 axis-aligned candidates
    pr, R, scores = best_axis_frame(V, F, models, evec, c, s0)
    k_best = int(np.argmax(scores))
    det = {"candidate_scores": scores, "best_candidate": int(k_best),
           "best_candidate_score": float(pr.score)}
    s, origin = s0, c
    # 2: rebuild from the detector's points, render again, until the frame settles
    moves = []
    for _ in range(max(int(iters), 1)):
        got = _frame_from_points(pr.points)
        if got is None:
            return FaceFrame(None, {**det, "rounds_deg": moves},
                             "the face detector's eye or mouth points are off the mesh")
        R_new, s_new = got
        if not (SCALE_RANGE[0] <= s_new / s0 <= SCALE_RANGE[1]):
            return FaceFrame(None, {**det, "rounds_deg": moves, "scale_rel": s_new / s0},
                             f"the face it sees is {s0 / s_new:.2f} times the head's size "
                             "relative to a human face")
        nose = pr.points[MEDIAPIPE_INDEX["nose_tip"]]
        moves.append(round(_rot_angle(R_new, R), 3))
        R, s = R_new, s_new
        origin = nose if np.isfinite(nose).all() else origin
        pr = face_prior(V, F, similarity(R, s, origin), models)
        if moves[-1] < converge_deg:
            break
    det["rounds_deg"] = moves

    # 3: the symmetry plane near the face; origin at the nose tip of its profile
    tree = cKDTree(S)
    n, p0, sym = R[2], origin, float("nan")
    if refine_plane:
        n, p0, sym = _refine_plane(S, Sn, tree, R, s, origin, seed=seed)
        got = _frame_from_points(pr.points, n)
        if got is not None:
            R = got[0]
        pr = face_prior(V, F, similarity(R, s, p0 - ((p0 - origin) @ n) * n), models)
    det["symmetry_error_face_rel"] = sym if math.isfinite(sym) else None
    if polish_model and SHAPE_MODEL is not None:
        o2 = p0 - ((p0 - origin) @ n) * n
        R2, s2, o2, fig = _polish_model(S, Sn, R, s, o2, seed=seed)
        det["model_fit"] = fig
        if fig["use"]:
            R, s = R2, s2
            pr = face_prior(V, F, similarity(R, s, o2), models)
    g = _guards(pr.points, n, p0, pr.score)
    det.update(g)
    reasons = _guard_reasons(g, min_face_score, max_mirror_rel, max_midline_rel, eye_mouth_range)
    if reasons:
        return FaceFrame(None, det, "; ".join(reasons))

    o = _published_frame(V, F, S, tree, pr, R, s, p0, n, g, det, seed)
    return FaceFrame(o, det)


def _guard_reasons(g: dict, min_face_score, max_mirror_rel, max_midline_rel, eye_mouth_range) -> list[str]:
    """Why the face seen is not a clear, mirror-symmetric face of human proportions (rule
    5); empty when every guard holds."""
    reasons = []
    if not g["face_score"] >= min_face_score:
        reasons.append(f"face evidence {g['face_score']:.2f} < {min_face_score:g}")
    if not g["mirror_rel"] <= max_mirror_rel:
        reasons.append(f"its left and right points do not mirror across the symmetry plane "
                       f"(mismatch {g['mirror_rel']:.2f} of the eye spacing > {max_mirror_rel:g})")
    if not g["midline_rel"] <= max_midline_rel:
        reasons.append(f"its midline points are off the symmetry plane ({g['midline_rel']:.2f} "
                       f"of the eye spacing > {max_midline_rel:g})")
    if not (eye_mouth_range[0] <= g["eye_mouth_ratio"] <= eye_mouth_range[1]):
        reasons.append(f"eye spacing / eyes-to-mouth {g['eye_mouth_ratio']:.2f} outside "
                       f"{eye_mouth_range[0]:g}-{eye_mouth_range[1]:g}")
    return reasons


def _published_frame(V, F, S, tree, pr, R, s, p0, n, g, det, seed) -> Orientation:
    """The published frame: origin at the nose tip of the profile in the found symmetry
    plane (the detector's nose tip only picks the profile point), with its figures added
    to ``det``."""
    P, _, _ = profile_loop(V, F, p0, n, n=800)
    nose = pr.points[MEDIAPIPE_INDEX["nose_tip"]]
    if not np.isfinite(nose).all():
        nose = p0
    nose_on = nose - ((nose - p0) @ n) * n
    Pc = (P - nose_on) @ R.T * s
    near = np.flatnonzero(np.linalg.norm(Pc, axis=1) < 0.025)
    i_tip = int(near[np.argmax(Pc[near, 0])]) if len(near) else \
        int(np.argmin(np.linalg.norm(Pc, axis=1)))
    tip = P[i_tip]
    T = similarity(R, s, tip)
    Ti = np.linalg.inv(T)
    prof = apply_transform(T, P)
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    q = S[np.random.default_rng(seed + 1).choice(len(S), size=min(1500, len(S)), replace=False)]
    det["symmetry_error_rel"] = symmetry_error(q, tree, tip, R[2]) / max(diag, 1e-300)
    det["nose_tip_from_detector_mm"] = float(np.linalg.norm((tip - nose) @ R.T) * s * 1000)
    o = Orientation(T_target_to_canonical=T, T_canonical_to_target=Ti, scale=float(s),
                    plane_point=tip.copy(), plane_normal=R[2].copy(), profile=prof,
                    nose_tip=tip.copy(), nose_tip_canonical=T[:3, :3] @ tip + T[:3, 3],
                    confidence=float(np.clip(g["face_score"], 0, 1)), details={})
    return o
