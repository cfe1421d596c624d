"""Ears and horns from the target's shrink-wrapped level set (§9.1) — first part only.

Pure core: arrays in, arrays out.

:func:`flood_fill`: the cells of the target's level set that are inside the target,
outside the morphed template skin and inside an ear/horn box, connected (6-neighbour) to a
seed: a cell of that set next to the morphed skin. :func:`region_surface`: the closed
surface of that region (marching cubes of the mask, canonical frame), which the remesh
can take as part of the flesh.

Not done yet (issue 6 item 4): tetrahedralizing the region, binding it to the flesh, and
remeshing it together with the flesh.
"""

from __future__ import annotations

import numpy as np

from tasks.errors import MeshError

__all__ = ["grid_points", "box_mask", "flood_fill", "region_surface"]


def grid_points(origin, spacing, shape) -> np.ndarray:
    """Node coordinates ``(nx, ny, nz, 3)`` of a level-set grid (target frame)."""
    ax = [np.asarray(origin, float)[a] + float(spacing) * np.arange(shape[a]) for a in range(3)]
    return np.stack(np.meshgrid(*ax, indexing="ij"), -1)


def box_mask(P, boxes) -> np.ndarray:
    """``P (..., 3)`` inside any of ``boxes`` ({name: [min xyz, max xyz]})."""
    m = np.zeros(P.shape[:-1], bool)
    for lo, hi in boxes.values():
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        m |= np.all((P >= lo) & (P <= hi), axis=-1)
    return m


def flood_fill(inside_target, inside_skin, in_box) -> np.ndarray:
    """Ear/horn node mask (module docstring); all inputs ``(nx, ny, nz) bool``."""
    from scipy import ndimage

    inside_target = np.asarray(inside_target, bool)
    cand = inside_target & ~np.asarray(inside_skin, bool) & np.asarray(in_box, bool)
    seeds = cand & ndimage.binary_dilation(np.asarray(inside_skin, bool))
    lab, n = ndimage.label(cand)
    keep = np.unique(lab[seeds])
    keep = keep[keep > 0]
    return np.isin(lab, keep)


def region_surface(mask, origin, spacing, *, T=None):
    """Closed outward surface ``(V, F)`` of a node mask (marching cubes at 0.5 of the
    padded mask); ``T`` optional 4x4 applied to the vertices (e.g. target -> canonical)."""
    from skimage.measure import marching_cubes

    mask = np.asarray(mask, bool)
    if not mask.any():
        raise MeshError("no ear/horn region")
    pad = np.pad(mask.astype(np.float32), 1)
    V, F, _, _ = marching_cubes(pad, 0.5)
    V = (V - 1.0) * float(spacing) + np.asarray(origin, float)
    F = F[:, ::-1].astype(np.int64)   # skimage's faces point to increasing values (inward)
    if T is not None:
        T = np.asarray(T, float)
        V = V @ T[:3, :3].T + T[:3, 3]
        if np.linalg.det(T[:3, :3]) < 0:
            F = F[:, ::-1]
    return V.astype(np.float64), F
