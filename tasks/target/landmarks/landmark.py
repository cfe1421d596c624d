"""The landmark record and the 18 names (an interface: landmarks.json, the template's
table and the analysis use them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anatomorph.tasks.landmark_defs import LANDMARK_NAMES  # noqa: F401  (the interface, re-exported)




HAND_HINT = ("give the landmarks by hand: edit OUT/<name>/landmarks.json (\"landmarks\": "
             "{name: [x, y, z]} in the scan's own frame and units) and run "
             "`anatomorph rerun OUT/<name>`")


@dataclass(frozen=True)
class Landmark:
    """One detected landmark.

    Attributes
    ----------
    position : (3,) float64
        Canonical frame.
    vertex : int
        Index of the mesh vertex it sits on, or -1 (a point on an edge / a guess).
    confidence : float
        In [0, 1]; below 0.3 means a fallback was used.
    rule : str
        Which rule (or fallback) produced it.
    """

    position: np.ndarray
    vertex: int
    confidence: float
    rule: str


def _lm(p, v=-1, c=1.0, rule=""):
    return Landmark(np.asarray(p, dtype=np.float64).copy(), int(v), float(np.clip(c, 0, 1)), rule)
