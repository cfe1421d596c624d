"""Frame geometry shared by the steps that use the face prior (orient's face-prior
fallback, the analysis check): the canonical tilt of a face and the detector's key
points.

Pure: arrays in, arrays out.
"""

from __future__ import annotations

import math

import numpy as np

from anatomorph.tasks.faceprior.core import MEDIAPIPE_INDEX, face_prior
from anatomorph.tasks.geometry import surface_moments

__all__ = ["PITCH_DEG", "EYES", "MOUTH", "face_tilt", "eyes_mouth", "axis_frames", "similarity",
           "inertia_axes", "best_axis_frame"]

#: angle (deg) of the line from the mouth corners' midpoint to the eye corners' midpoint
#: in the canonical frame's symmetry plane, measured from +Y towards +X (forward): the
#: detector's points on generated HM08 heads in their true frames give -13.5 to -4.1
PITCH_DEG = -8.5

#: Face Mesh indices of the four eye corners (right outer, right inner, left inner, left
#: outer; the subject's own sides) and the two mouth corners (right, left)
EYES = tuple(MEDIAPIPE_INDEX[k] for k in ("eye_outer_right", "eye_inner_right",
                                          "eye_inner_left", "eye_outer_left"))
MOUTH = tuple(MEDIAPIPE_INDEX[k] for k in ("mouth_corner_right", "mouth_corner_left"))


def eyes_mouth(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(eyes, mouth, right_to_left)`` of detector points (468, 3) in any frame: the eye
    corners' midpoint, the mouth corners' midpoint and the vector from the right eye's
    corners' midpoint to the left eye's (NaN where a point is off the mesh)."""
    P = np.asarray(points, np.float64)
    eyes = P[list(EYES)].mean(0)
    mouth = P[list(MOUTH)].mean(0)
    v = P[list(EYES[2:])].mean(0) - P[list(EYES[:2])].mean(0)
    return eyes, mouth, v


def face_tilt(points_canonical: np.ndarray) -> tuple[float, float]:
    """``(pitch, eye_line)`` in degrees from the detector's points in the canonical frame:
    the mouth-to-eyes line's angle in the symmetry plane (from +Y towards +X) and the eye
    line's angle to the plane normal (+Z). NaN where a point is off the mesh."""
    P = np.asarray(points_canonical, np.float64)
    I = MEDIAPIPE_INDEX
    eyes = P[list(EYES)].mean(0)
    mouth = P[list(MOUTH)].mean(0)
    u = eyes - mouth
    v = P[I["eye_outer_left"]] - P[I["eye_outer_right"]]
    if not (np.isfinite(u).all() and np.isfinite(v).all()) or np.linalg.norm(v) == 0:
        return float("nan"), float("nan")
    pitch = math.degrees(math.atan2(u[0], u[1]))
    eye_line = math.degrees(math.acos(min(1.0, abs(v[2]) / float(np.linalg.norm(v)))))
    return pitch, eye_line


def axis_frames() -> list[np.ndarray]:
    """The 24 proper rotations that permute and flip the coordinate axes (rows)."""
    out = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        for sx in (1, -1):
            for sy in (1, -1):
                for sz in (1, -1):
                    R = np.zeros((3, 3))
                    R[0, perm[0]], R[1, perm[1]], R[2, perm[2]] = sx, sy, sz
                    if np.linalg.det(R) > 0:
                        out.append(R)
    return out


def similarity(R: np.ndarray, s: float, origin: np.ndarray) -> np.ndarray:
    """(4, 4) ``x -> s R (x - origin)``."""
    T = np.eye(4)
    T[:3, :3] = s * np.asarray(R, np.float64)
    T[:3, 3] = -T[:3, :3] @ np.asarray(origin, np.float64)
    return T


def inertia_axes(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Area centroid (3,) and the thin-shell second-moment axes as a rotation (3, 3),
    columns the axes (a proper rotation: det +1)."""
    cen, C, _ = surface_moments(V, F)
    _, e = np.linalg.eigh(C)
    if np.linalg.det(e) < 0:
        e[:, 2] = -e[:, 2]
    return cen, e


def best_axis_frame(V: np.ndarray, F: np.ndarray, models, axes: np.ndarray,
                    center: np.ndarray, scale: float, *, stop_at: float | None = None):
    """The face prior in the 24 axis-aligned frames ``x -> scale R axes^T (x - center)``
    (R from :func:`axis_frames`): ``(best FacePrior, its rotation (3, 3) target ->
    canonical, every frame's score)``. ``scale`` maps the mesh to about metres at
    template size (the renders' slit test is in metres). ``stop_at``: return at the first
    frame scoring at least this (a caller asking only "is there a face"); the scores list
    then ends there."""
    best, scores = None, []
    for Ra in axis_frames():
        R = Ra @ np.asarray(axes, np.float64).T
        pr = face_prior(V, F, similarity(R, scale, center), models)
        scores.append(round(pr.score, 4))
        if best is None or pr.score > best[0].score:
            best = (pr, R)
        if stop_at is not None and pr.score >= stop_at:
            break
    return best[0], best[1], scores
