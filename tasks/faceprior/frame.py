"""Frame geometry shared by the steps that use the face prior (orient's face-prior
fallback, the analysis check): the canonical tilt of a face and the detector's key
points.

Pure: arrays in, arrays out.
"""

from __future__ import annotations

import math

import numpy as np

from tasks.faceprior.core import MEDIAPIPE_INDEX

__all__ = ["PITCH_DEG", "EYES", "MOUTH", "face_tilt", "eyes_mouth"]

#: angle (deg) of the line from the mouth corners' midpoint to the eye corners' midpoint
#: in the canonical frame's symmetry plane, measured from +Y towards +X (forward): the
#: detector's points on generated HM08 heads in their true frames give -13.5 to -4.1
#: (the same constant as ``tasks.analysis.core.PITCH_DEG``)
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
