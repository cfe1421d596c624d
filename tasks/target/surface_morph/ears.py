"""Ear/horn boxes (§9.1): regions of the target where the template is not snapped.

From each side-extreme landmark, the connected set of high-curvature target vertices
reachable from it, lowered to the chin and merged with the high-curvature components
inside: ears (and horns) are too folded for the template's ear to follow by snapping, so
they follow the Poisson field instead.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


from anatomorph.tasks.target.surface_morph.meshops import adjacency


def _high_component(seed: int, high: np.ndarray, A: sp.csr_matrix) -> np.ndarray:
    allowed = high.copy()
    allowed[seed] = True
    sub = np.flatnonzero(allowed)
    As = A[sub][:, sub]
    _, lab = connected_components(As, directed=False)
    k = lab[np.searchsorted(sub, seed)]
    out = np.zeros(len(high), bool)
    out[sub[lab == k]] = True
    return out


def head_side_extremes(Vt: np.ndarray, landmarks: dict, *, head_radius: float = 0.7) -> dict:
    """``{side: (3,) point}``: the side extremes of the *head* for the ear boxes.

    The head ball is centred midway between ``chin`` and ``head_top`` with radius
    ``head_radius`` times their distance (canonical frame). A ``side_extreme_<side>``
    landmark inside the ball is kept as it is (an edited landmark is respected); one outside
    it, or a missing one, is replaced by the least (left) / greatest (right) Z among the
    target vertices inside the ball and above the chin. Measured (landmark distance to the
    centre / chin-top distance): 0.43-0.56 on ICT, statue and HM08 heads (the ears); 1.18 on
    the creature, whose head cut keeps the shoulders (the extremes land on them), and its
    pointed ears are the extremes of the ball up to a radius of 0.75 (shoulders from 0.8).
    Without ``chin`` or ``head_top`` the landmarks are returned as they are."""
    out = {s: np.asarray(landmarks[f"side_extreme_{s}"], np.float64)
           for s in ("left", "right") if f"side_extreme_{s}" in landmarks}
    if "chin" not in landmarks or "head_top" not in landmarks:
        return out
    Vt = np.asarray(Vt, np.float64)
    chin, top = (np.asarray(landmarks[k], np.float64) for k in ("chin", "head_top"))
    c, r = 0.5 * (chin + top), head_radius * float(np.linalg.norm(top - chin))
    inside = (np.linalg.norm(Vt - c, axis=1) <= r) & (Vt[:, 1] >= chin[1])
    if not inside.any():
        return out
    ids = np.flatnonzero(inside)
    for side, pick in (("left", np.argmin), ("right", np.argmax)):
        L = out.get(side)
        if L is None or np.linalg.norm(L - c) > r:
            out[side] = Vt[ids[pick(Vt[ids, 2])]].copy()
    return out


def ear_boxes(Vt: np.ndarray, Ft: np.ndarray, abs_curv: np.ndarray, landmarks: dict, *,
              threshold: float = 140.0, seed_radius: float = 0.01, max_reach: float = 0.06,
              min_region: int = 20, margin: float = 0.004, head_radius: float = 0.7) -> dict:
    """Axis-aligned ear/horn boxes (canonical) from side extrema and curvature (§9.1).

    The side extrema are the head's (:func:`head_side_extremes`, ``head_radius``).
    Returns ``{side: (lo (3,), hi (3,))}`` for ``side`` in left/right where a
    high-curvature region touches the side extreme; absent sides have no box.
    """
    Vt = np.asarray(Vt, np.float64)
    n = len(Vt)
    A = adjacency(np.asarray(Ft, np.int64), n)
    curv = np.nan_to_num(np.asarray(abs_curv, np.float64), nan=0.0)
    high = curv > threshold
    tree = cKDTree(Vt)
    chin_y = float(np.asarray(landmarks["chin"])[1]) if "chin" in landmarks else None
    extremes = head_side_extremes(Vt, landmarks, head_radius=head_radius)
    boxes = {}
    for side in ("left", "right"):
        if side not in extremes:
            continue
        L = extremes[side]
        near = np.asarray(tree.query_ball_point(L, seed_radius), np.int64)
        if len(near) == 0:
            near = np.array([tree.query(L)[1]])
        close = np.linalg.norm(Vt - L, axis=1) <= max_reach
        hi_c = high & close
        seeds = near[hi_c[near]]
        if len(seeds) == 0:
            continue
        reg = np.zeros(n, bool)
        for s in seeds:
            if not reg[s]:
                reg |= _high_component(int(s), hi_c, A)
        if reg.sum() < min_region:
            continue
        lo, hi = Vt[reg].min(0), Vt[reg].max(0)
        if chin_y is not None and chin_y < lo[1]:
            lo2 = lo.copy(); lo2[1] = chin_y
            inbox = (Vt >= lo2).all(1) & (Vt <= hi).all(1) & high
            if inbox.any():
                sub = np.flatnonzero(inbox)
                _, lab = connected_components(A[sub][:, sub], directed=False)
                cnt = np.bincount(lab)
                for k in np.flatnonzero(cnt >= min_region):
                    pts = Vt[sub[lab == k]]
                    lo = np.minimum(lo, pts.min(0)); hi = np.maximum(hi, pts.max(0))
        boxes[side] = (lo - margin, hi + margin)
    return boxes


def in_boxes(P: np.ndarray, boxes: dict) -> np.ndarray:
    m = np.zeros(len(P), bool)
    for lo, hi in boxes.values():
        m |= (P >= lo).all(1) & (P <= hi).all(1)
    return m

