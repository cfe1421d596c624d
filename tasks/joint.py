"""The jaw joint: a rotation about the condyle axis and, past the first degrees of opening,
a slide of the condyles along their tracks.

Pure functions on the ``joint`` artifact (``template_bones`` writes it; the volume morph
moves its condyles; ``model/joint.json`` is the same in the target's frame):

* ``condyle_left``, ``condyle_right``: the condyle points; ``axis``: unit, left -> right;
* ``range_deg``: the opening range;
* ``slide`` (optional): ``start_deg``, ``direction`` (unit), ``length`` (the joint's own
  units). A positive opening rotates the jaw by ``-angle`` about ``axis`` through the
  condyles' midpoint (the chin goes down and back) and then moves it by
  ``length * clip((angle - start_deg) / (range_deg[1] - start_deg), 0, 1)`` along
  ``direction``.

Why this joint: a human jaw opens by rotation alone only for about its first 20 mm of
incisal opening; beyond, the condyles glide forward and down the articular eminence, by
about 10-15 mm at a maximal opening (the paper's joint is two condyle sliding tracks and
the axis through them). A joint without ``slide`` is the pure hinge.
"""

from __future__ import annotations

import numpy as np

__all__ = ["rotation_about_axis", "slide_offset", "jaw_positions", "jaw_pivot"]


def rotation_about_axis(axis, angle_rad) -> np.ndarray:
    """Right-handed rotation matrix (3, 3) by ``angle_rad`` about unit ``axis``."""
    k = np.asarray(axis, np.float64)
    k = k / np.linalg.norm(k)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * Kx + (1 - np.cos(angle_rad)) * Kx @ Kx


def jaw_pivot(joint) -> np.ndarray:
    """The rotation centre: the midpoint of the two condyles."""
    return 0.5 * (np.asarray(joint["condyle_left"], np.float64)
                  + np.asarray(joint["condyle_right"], np.float64))


def slide_offset(joint, opening_deg: float) -> np.ndarray:
    """(3,) translation of the condyles at ``opening_deg`` (zero without ``slide``, below
    its ``start_deg`` and for a closing angle); linear in the angle from ``start_deg`` to
    the end of ``range_deg``, and held at ``length`` beyond it."""
    sl = joint.get("slide") if hasattr(joint, "get") else None
    if not sl:
        return np.zeros(3)
    a0 = float(sl["start_deg"])
    a1 = float(joint.get("range_deg", (0.0, a0 + 1.0))[1])
    if not a1 > a0:
        raise ValueError(f"joint slide starts at {a0} deg, at or past the end of the range ({a1} deg)")
    f = float(np.clip((float(opening_deg) - a0) / (a1 - a0), 0.0, 1.0))
    d = np.asarray(sl["direction"], np.float64)
    n = float(np.linalg.norm(d))
    if not n > 0:
        raise ValueError("joint slide direction is zero")
    return f * float(sl["length"]) * d / n


def jaw_positions(P, joint, opening_deg: float) -> np.ndarray:
    """Points ``P`` (n, 3) moved with the jaw opened by ``opening_deg`` degrees: rotated by
    ``-opening_deg`` about ``axis`` through :func:`jaw_pivot`, then slid by
    :func:`slide_offset`."""
    R = rotation_about_axis(joint["axis"], -np.radians(opening_deg))
    p0 = jaw_pivot(joint)
    return (np.asarray(P, np.float64) - p0) @ R.T + p0 + slide_offset(joint, opening_deg)
