"""Ears and horns from the target's shrink-wrapped level set (§9.1) — first part only.

Pure core: arrays in, arrays out.

:func:`flood_fill`: the cells of the target's level set that are inside the target,
outside the morphed template skin and inside an ear/horn box, connected (6-neighbour) to a
seed: a cell of that set next to the morphed skin. :func:`region_surface`: the closed
surface of that region (marching cubes of the mask, canonical frame), which the remesh
can take as part of the flesh.

:func:`ear_region` does both for a target: the level set's sub-grid around each box,
mapped to the canonical frame, flood filled and turned into one closed surface per box
(grown a little into the morphed skin, so that the union with the skin that the remesh
tetrahedralizes has no gap at the seam).
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import apply_transform

__all__ = ["grid_points", "box_mask", "flood_fill", "region_surface", "ear_region", "EarRegion"]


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
        V = apply_transform(T, V)
        if np.linalg.det(T[:3, :3]) < 0:
            F = F[:, ::-1]
    return V.astype(np.float64), F


class EarRegion:
    """What :func:`ear_region` found: ``V (n, 3)``, ``F (m, 3)`` (canonical, closed, outward;
    empty when nothing), and ``per_box`` {side: {"nodes", "volume_m3", "components"}}."""

    def __init__(self, V, F, per_box):
        self.V, self.F, self.per_box = V, F, per_box


def ear_region(phi, origin, spacing, T_target_to_canonical, skin_V, skin_F, boxes, *,
               grow: int = 1, min_nodes: int = 8) -> EarRegion:
    """Ear/horn volume of a target outside its morphed skin (§9.1).

    Parameters
    ----------
    phi : (nx, ny, nz) signed distance of the target (negative inside), target frame
    origin : (3,), spacing : float — its grid
    T_target_to_canonical : (4, 4) similarity
    skin_V, skin_F : the morphed template skin (canonical, closed)
    boxes : {side: (lo (3,), hi (3,))} canonical axis-aligned ear/horn boxes
    grow : grid layers the region is grown into the skin (overlap for the union)
    min_nodes : regions of fewer grid nodes are ignored (noise at the seam)
    """
    from scipy import ndimage

    from anatomorph.tasks.geometry import winding_number as winding

    phi = np.asarray(phi)
    T = np.asarray(T_target_to_canonical, np.float64)
    Ti = np.linalg.inv(T)
    origin = np.asarray(origin, np.float64)
    h = float(spacing)
    shape = np.array(phi.shape)
    Vs, Fs, per = [], [], {}
    off = 0
    for side, (lo, hi) in sorted(boxes.items()):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        ct = apply_transform(Ti, corners)
        i0 = np.clip(np.floor((ct.min(0) - origin) / h).astype(int) - 1, 0, shape - 1)
        i1 = np.clip(np.ceil((ct.max(0) - origin) / h).astype(int) + 2, 1, shape)
        sub = phi[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
        P = grid_points(origin + i0 * h, h, sub.shape)
        Pc = apply_transform(T, P.reshape(-1, 3))
        in_box = box_mask(Pc, {side: (lo, hi)}).reshape(sub.shape)
        inside_skin = np.zeros(sub.shape, bool)
        # the winding number only where it matters (inside the box, inside the target)
        q = np.flatnonzero((in_box & (sub < 0)).ravel())
        if len(q):
            inside_skin.ravel()[q] = winding(skin_V, skin_F, Pc[q]) > 0.5
        m = flood_fill(sub < 0, inside_skin, in_box)
        lab, n = ndimage.label(m)
        if n:
            size = ndimage.sum(m, lab, np.arange(1, n + 1))
            m = np.isin(lab, 1 + np.flatnonzero(size >= min_nodes))
        info = {"nodes": int(m.sum()), "volume_m3": 0.0, "components": 0}
        if m.any():
            if grow > 0:
                m = m | (ndimage.binary_dilation(m, iterations=grow) & inside_skin & in_box)
            V, F = region_surface(m, origin + i0 * h, h, T=T)
            import trimesh

            t = trimesh.Trimesh(V, F, process=False)
            info["volume_m3"] = float(t.volume)
            info["components"] = int(ndimage.label(m)[1])
            Vs.append(V)
            Fs.append(F + off)
            off += len(V)
        per[side] = info
    if Vs:
        return EarRegion(np.vstack(Vs), np.vstack(Fs), per)
    return EarRegion(np.zeros((0, 3)), np.zeros((0, 3), np.int64), per)
