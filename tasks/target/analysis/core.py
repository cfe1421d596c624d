"""The analysis check: does the found frame show a face, better than any other frame of
the same symmetry plane, and do the landmark rules agree with a face detector there?

Pure core: arrays in, a :class:`Check` out. The face prior (:mod:`tasks.faceprior`) is
passed in as its two models.

Why these three signals
-----------------------
The orientation's own confidence measures how symmetric the mesh is and how well its
profile fits a human one; it is low on creatures with a usable frame and can be high on a
frame that is turned by one facial feature. A learned face prior looks at the head as a
person would:

1. **Face evidence** of the found frame (:attr:`FacePrior.score`, the detector's score
   times the landmark model's face score on a frontal render). A mesh with no face
   (an animal, a blob, the back of a head) scores low in every frame.
2. **Margin over the other frames**: the same head turned in the canonical frame about
   the symmetry-plane normal in steps of :data:`STEP_DEG`, also upside down (a rotation
   of 180 deg about the forward axis). These are the frames the orientation can mistake
   for the right one (a chin or a brow taken for the nose, up for down) without moving
   the symmetry plane. When one of them shows the face clearly better, the found frame
   is wrong. The nearest of them (the head nodded by 45 deg) still shows a face, so a
   right frame leads by little (:data:`MARGIN_FULL`); the part asks that the found frame
   be the best one, not that it be far ahead.
3. **Tilt of the face**: the face evidence hardly changes when a face is pitched by 20-30
   deg, and the alternative frames are 45 deg apart, so neither sees a frame tilted by
   less. The detector's eye and mouth points, carried back onto the mesh, do: the angle
   of the mouth-to-eyes line in the symmetry plane follows the frame's pitch one to one,
   and the eye line must be along the plane normal. :data:`PITCH_DEG` is that angle in the
   canonical frame of a human head.
4. **Agreement of the landmarks**: the distance, at template scale, between each rule
   landmark and the detector's point of the same name (:data:`MEDIAPIPE_INDEX`); when the
   frame is right but the rules latched onto the wrong feature, the median is large.

:func:`confidence` folds them into one number in [0, 1] (the smallest of the four
parts); the analysis step compares it with a threshold calibrated on labelled meshes
(bench/frames.py).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from anatomorph.tasks.faceprior import render as rnd
from anatomorph.tasks.faceprior.core import AGREE_MM, MEDIAPIPE_INDEX, apply_transform, face_prior
from anatomorph.tasks.faceprior.frame import PITCH_DEG, face_tilt

__all__ = ["STEP_DEG", "Check", "hypotheses", "check_frame", "confidence", "face_tilt", "suggest_frame",
           "AGREE_MM"]

#: rotation step of the alternative frames (degrees). The turns about the symmetry-plane
#: normal nod the head (the frontal camera looks along +X): a face nodded by 45 deg still
#: scores 0.37-0.85, so a frame 45 deg off is beaten by the neighbour that is the true one
#: (by 0.06 or more on 42 right results turned 45 deg, bench/frames.py --perturb). Frames
#: only 20-30 deg off are not told from right ones by these scores (the detector's
#: preferred nod varies by about +-20 deg between right results): the tilt part sees them.
STEP_DEG = 45
#: the margin part is 1 when the found frame's evidence leads the best other frame's by
#: this much, 0 when it trails by as much, 0.5 at a tie: right frames lead every other
#: frame tried by 0.037 or more (the closest are the 45 deg nods, which still show a
#: face), frames 45 deg off trail by 0.06 or more (bench/frames.py), so the tie sits in
#: that gap and only a frame that is clearly better says the found one is wrong
MARGIN_FULL = 0.05
#: the tilt part is 1 within PITCH_FULL_DEG of PITCH_DEG and 0 beyond PITCH_ZERO_DEG (a
#: frame pitched 20 deg moves the angle by 15-21 deg); the eye line's angle to the plane
#: normal (at most 5 deg in true frames) has its own, wider pair
PITCH_FULL_DEG, PITCH_ZERO_DEG = 10.0, 22.0
EYE_LINE_FULL_DEG, EYE_LINE_ZERO_DEG = 10.0, 25.0
#: the agreement part falls linearly from 1 at AGREE_FULL_MM to 0 at AGREE_ZERO_MM of
#: median landmark disagreement: right results' medians are 7.4 mm at most (p95 5.5), rule
#: landmarks on the wrong features gave 21.7 mm or more; 0.5 falls at 14 mm, midway
AGREE_FULL_MM = 8.0
AGREE_ZERO_MM = 20.0


def hypotheses(step_deg: int = STEP_DEG) -> list[tuple[str, np.ndarray]]:
    """``(name, R)`` of the alternative frames (canonical-frame rotations, identity
    first): about +Z (the symmetry-plane normal) by multiples of ``step_deg``, then the
    same turned upside down (180 deg about +X). All keep the symmetry plane."""
    out = []
    for flip in (False, True):
        for k in range(int(round(360 / step_deg))):
            a = k * step_deg
            R = rnd.axis_rotation("z", a)
            if flip:
                R = rnd.axis_rotation("x", 180.0) @ R
            name = (f"turned {a} deg about the symmetry-plane normal" if a else "as found") \
                if not flip else (f"upside down, turned {a} deg" if a else "upside down")
            out.append((name, R))
    return out


@dataclasses.dataclass
class Check:
    """The analysis check of one frame.

    Attributes
    ----------
    evidence : float
        Face evidence of the found frame.
    best_other : float
        The best evidence among the other frames, ``best_other_name`` which.
    scores : dict
        Evidence of every frame tried, by name.
    distance_mm : dict
        Landmark name -> distance (template-scale mm) between the rule's point and the
        detector's; NaN where the detector's point is off the mesh.
    agrees : dict
        Landmark name -> whether that distance is within :data:`AGREE_MM`.
    median_mm : float
        Median of the finite distances.
    parts : dict
        ``face``, ``margin``, ``tilt``, ``agreement`` parts of the confidence (each in
        [0, 1]).
    tilt : tuple
        :func:`face_tilt` of the detector's points: ``(pitch, eye_line)`` degrees.
    prior : tasks.faceprior.core.FacePrior
        The face prior's answer in the found frame (renders, detector points).
    suggested_frame : (4, 4) float64 or None
        Where the margin or the tilt fails and another frame shows a clear face: that
        frame levelled (:func:`suggest_frame`), for ``--set orient.frame=...``.
    """

    evidence: float
    best_other: float
    best_other_name: str
    scores: dict
    distance_mm: dict
    agrees: dict
    median_mm: float
    parts: dict
    tilt: tuple
    prior: object
    suggested_frame: np.ndarray | None = None

    @property
    def confidence(self) -> float:
        return min(self.parts.values())


def _ramp(x: float, full: float, zero: float) -> float:
    """1 at or below ``full``, 0 at or beyond ``zero`` (and for NaN), linear between."""
    if not math.isfinite(x):
        return 0.0
    return float(np.clip((zero - x) / (zero - full), 0.0, 1.0))


def confidence(evidence: float, best_other: float, median_mm: float,
               tilt: tuple[float, float] = (PITCH_DEG, 0.0)) -> dict:
    """The four parts of the analysis confidence (see the module docstring); ``tilt`` is
    :func:`face_tilt`'s ``(pitch, eye_line)``."""
    margin = float(np.clip(0.5 + 0.5 * (evidence - best_other) / MARGIN_FULL, 0.0, 1.0))
    pitch, eye_line = tilt
    frame = min(_ramp(abs(pitch - PITCH_DEG), PITCH_FULL_DEG, PITCH_ZERO_DEG),
                _ramp(eye_line, EYE_LINE_FULL_DEG, EYE_LINE_ZERO_DEG))
    if math.isfinite(median_mm):
        agree = float(np.clip((AGREE_ZERO_MM - median_mm) / (AGREE_ZERO_MM - AGREE_FULL_MM), 0.0, 1.0))
    else:  # no detector point on the mesh at all
        agree = 0.0
    return {"face": float(np.clip(evidence, 0.0, 1.0)), "margin": margin, "tilt": frame,
            "agreement": agree}


def check_frame(V: np.ndarray, F: np.ndarray, T_target_to_canonical: np.ndarray,
                landmarks_canonical: dict, models, *, step_deg: int = STEP_DEG,
                alternatives: bool = True) -> Check:
    """Check a found frame with the face prior.

    Parameters
    ----------
    V : (n, 3) float64
        Head mesh in the target frame.
    F : (m, 3) int64
    T_target_to_canonical : (4, 4) float64
        The found frame (at template scale: canonical metres x 1000 = template-scale mm).
    landmarks_canonical : dict
        Landmark name -> (3,) canonical position (the rules' result).
    models : tasks.faceprior.models.Models
    step_deg : int
        Step of the alternative frames (:func:`hypotheses`).
    alternatives : bool
        False: only the found frame (a frame the user gave is not second-guessed); the
        margin part is then 1.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    T = np.asarray(T_target_to_canonical, dtype=np.float64)
    Vc = apply_transform(T, V)
    normals = rnd.vertex_normals(Vc, F)
    hyps = hypotheses(step_deg) if alternatives else hypotheses(step_deg)[:1]
    scores, priors, frames = {}, {}, {}
    found = None
    for i, (name, R) in enumerate(hyps):
        A = np.eye(4)
        A[:3, :3] = R
        pr = face_prior(V, F, A @ T, models, normals=normals @ R.T)
        scores[name] = round(pr.score, 6)
        priors[name], frames[name] = pr, A @ T
        if i == 0:
            found = pr
    others = {k: v for k, v in list(scores.items())[1:]}
    best_name = max(others, key=lambda k: (others[k], k)) if others else ""
    best = others.get(best_name, 0.0)
    dist, agrees = {}, {}
    for name, idx in MEDIAPIPE_INDEX.items():
        if name not in landmarks_canonical:
            continue
        p = found.points_canonical[idx]
        d = float(np.linalg.norm(p - np.asarray(landmarks_canonical[name], np.float64)) * 1000.0)
        dist[name] = d if math.isfinite(d) else float("nan")
        agrees[name] = bool(math.isfinite(d) and d <= AGREE_MM[name])
    finite = [d for d in dist.values() if math.isfinite(d)]
    med = float(np.median(finite)) if finite else float("nan")
    tilt = face_tilt(found.points_canonical)
    parts = confidence(found.score, best if alternatives else 0.0, med, tilt)
    if not alternatives:
        parts["margin"] = 1.0
    # the frame a person could give instead: the best-scoring frame, levelled by the tilt of
    # the face in it, with the detector's nose tip at the origin (as orient puts it)
    top = "as found" if scores["as found"] >= best else best_name
    suggested = None
    if alternatives and (parts["margin"] < 0.5 or parts["tilt"] < 0.5) and scores[top] >= SUGGEST_MIN_FACE:
        suggested = suggest_frame(frames[top], priors[top].points_canonical)
    return Check(evidence=float(found.score), best_other=float(best), best_other_name=best_name,
                 scores=scores, distance_mm=dist, agrees=agrees, median_mm=med, parts=parts,
                 tilt=tilt, prior=found, suggested_frame=suggested)


#: a frame is suggested only from a render that shows a face this clearly (the right
#: frames of human heads score 0.8 or more, non-faces mostly below 0.2)
SUGGEST_MIN_FACE = 0.6


def suggest_frame(T: np.ndarray, points_canonical: np.ndarray) -> np.ndarray | None:
    """``T`` (target -> canonical) turned about the plane normal so that the face's
    mouth-to-eyes line is at :data:`PITCH_DEG`, and moved so that the detector's nose tip
    is the origin; the scale is kept. None where those points are off the mesh."""
    pitch, _ = face_tilt(points_canonical)
    nose = np.asarray(points_canonical[MEDIAPIPE_INDEX["nose_tip"]], np.float64)
    if not (math.isfinite(pitch) and np.isfinite(nose).all()):
        return None
    C = rnd.axis_rotation("z", pitch - PITCH_DEG)  # turns the measured line back to PITCH_DEG
    A = np.eye(4)
    A[:3, :3] = C
    A[:3, 3] = -C @ nose
    return A @ np.asarray(T, np.float64)


def reasons(check: Check, threshold: float) -> list[str]:
    """What a person should know about each part below ``threshold``, one phrase each."""
    out = []
    p = check.parts
    if p["face"] < threshold:
        # without a face, the other frames, the tilt and the detector's points say nothing
        return [f"no clear face in the oriented head (face evidence {check.evidence:.2f})"]
    if p["margin"] < threshold:
        out.append(f"the head shows a face as well or better {check.best_other_name} "
                   f"({check.best_other:.2f} against {check.evidence:.2f}): the orientation may be wrong")
    if p["tilt"] < threshold:
        pitch, eye_line = check.tilt
        if not (math.isfinite(pitch) and math.isfinite(eye_line)):
            out.append("the face detector's eye and mouth points are not on the head: the "
                       "orientation may be wrong")
        else:
            out.append(f"the face is tilted in the found frame (mouth-to-eyes line {pitch - PITCH_DEG:+.0f} deg "
                       f"from upright, eye line {eye_line:.0f} deg from level): the orientation may be wrong")
    if p["agreement"] < threshold:
        bad = sorted(k for k, a in check.agrees.items() if not a)
        out.append(f"the landmark rules and the face detector disagree (median {check.median_mm:.1f} mm; "
                   f"{', '.join(bad) or 'no detector point on the mesh'})")
    return out
