"""Symmetric grids, signed distances and their exactly symmetric extraction.

A grid with a node plane exactly at Z = 0 and Z nodes symmetric about it lets a field be
averaged with its mirror node by node; extracting the Z >= 0 half and mirroring it gives
a surface that is symmetric to the last bit. Inside/outside comes from generalized winding
numbers, never parity, because the source bones are not watertight.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import signed_volume, winding_number as _winding
from anatomorph.tasks import geometry


@dataclass
class SymGrid:
    """Regular grid, node ``(i, j, k)`` at ``origin + h * (i, j, k)``; the Z nodes are
    symmetric about 0 with node ``k0 = (nz - 1) / 2`` exactly at Z = 0."""

    origin: np.ndarray
    h: float
    shape: tuple

    @property
    def k0(self) -> int:
        return (self.shape[2] - 1) // 2

    def axes(self):
        return [self.origin[a] + self.h * np.arange(self.shape[a]) for a in range(2)] + \
               [self.h * (np.arange(self.shape[2]) - self.k0)]

    def points(self, mask=None):
        x, y, z = self.axes()
        if mask is None:
            G = np.stack(np.meshgrid(x, y, z, indexing="ij"), -1).reshape(-1, 3)
            return G
        i, j, k = np.nonzero(mask)
        return np.stack([x[i], y[j], z[k]], 1)


def symmetric_grid(lo, hi, h, *, pad: float = 0.0) -> SymGrid:
    """Grid covering the box ``[lo - pad, hi + pad]``, symmetric in Z (see SymGrid)."""
    lo, hi = np.asarray(lo, np.float64) - pad, np.asarray(hi, np.float64) + pad
    h = float(h)
    if not h > 0:
        raise MeshError("grid spacing must be > 0")
    nxy = np.ceil((hi[:2] - lo[:2]) / h).astype(int) + 1
    zm = max(abs(lo[2]), abs(hi[2]))
    kz = int(np.ceil(zm / h))
    return SymGrid(origin=np.array([lo[0], lo[1], -kz * h]), h=h,
                   shape=(int(nxy[0]), int(nxy[1]), 2 * kz + 1))


def _dist(V, F, P):
    if len(P) == 0:
        return np.zeros(0)
    return geometry.closest_points(V, F, P)[0]


def mesh_sdf(V, F, grid: SymGrid, *, band_cells: float = 3.0, exact_mask=None):
    """Signed distance (negative inside) of a closed-ish surface on ``grid``.

    The sign is from generalized winding numbers (robust to small holes); the magnitude
    is exact within ``band_cells`` cells of the inside/outside boundary (and wherever
    ``exact_mask`` is true) and clamped to ``band_cells * h`` elsewhere.

    Returns
    -------
    (nx, ny, nz) float64
    """
    P = grid.points()
    inside = (_winding(V, F, P) > 0.5).reshape(grid.shape)
    r = int(np.ceil(band_cells))
    band = ndimage.binary_dilation(inside, iterations=r) & ~ndimage.binary_erosion(inside, iterations=r)
    if exact_mask is not None:
        band |= exact_mask
    cap = band_cells * grid.h
    phi = np.where(inside, -cap, cap)
    d = _dist(V, F, grid.points(band))
    s = np.where(inside[band], -1.0, 1.0)
    phi[band] = s * np.minimum(d, cap) if exact_mask is None else s * d
    return phi


def _half_mc(phi, grid: SymGrid):
    """Marching cubes on the Z >= 0 half: vertices (grid coords -> world), faces, and
    the mask of vertices on the Z = 0 plane."""
    from skimage.measure import marching_cubes

    half = np.ascontiguousarray(phi[:, :, grid.k0:])
    if half.min() >= 0 or half.max() <= 0:
        raise MeshError("bone field has no zero crossing on the grid")
    Vi, Fi, _, _ = marching_cubes(half, level=0.0, allow_degenerate=False)
    Vi = Vi.astype(np.float64)
    seam = Vi[:, 2] == 0.0
    V = np.empty_like(Vi)
    V[:, 0] = grid.origin[0] + grid.h * Vi[:, 0]
    V[:, 1] = grid.origin[1] + grid.h * Vi[:, 1]
    V[:, 2] = grid.h * Vi[:, 2]
    V[seam, 2] = 0.0
    F = Fi.astype(np.int64)
    # skimage orients faces towards increasing values for level crossing; we want
    # outward (towards phi > 0): check with the signed volume after mirroring.
    return V, F, seam


def _decimate_half(V, F, target_faces: int):
    import pymeshlab

    if len(F) <= target_faces:
        return V, F
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=F.astype(np.int32)))
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target_faces), preserveboundary=True, boundaryweight=1000.0,
        preservenormal=True, preservetopology=True, optimalplacement=True,
        planarquadric=True, qualitythr=0.3, autoclean=True)
    m = ms.current_mesh()
    V2 = np.asarray(m.vertex_matrix(), dtype=np.float64)
    F2 = np.asarray(m.face_matrix(), dtype=np.int64)
    used = np.unique(F2)
    remap = np.full(len(V2), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return V2[used], remap[F2]


def _boundary_vertices(F):
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    u, c = np.unique(E, axis=0, return_counts=True)
    return np.unique(u[c == 1])


def symmetric_extract(phi, grid: SymGrid, *, target_faces: int | None = None,
                      min_part: float = 0.01):
    """Exactly mirror-symmetric, watertight, outward surface of ``{phi < 0}``.

    ``phi`` must be symmetric (``phi == phi[:, :, ::-1]``). The Z >= 0 half is
    extracted (and decimated to ``target_faces / 2`` with its boundary locked), its
    boundary is put exactly on Z = 0, mirrored and welded; parts with fewer than
    ``min_part`` of the faces are dropped (:func:`_drop_small_parts`).

    Returns
    -------
    V : (n, 3) float64
    F : (m, 3) int64
    """
    V, F, _ = _half_mc(phi, grid)
    if target_faces:
        V, F = _decimate_half(V, F, max(int(target_faces) // 2, 100))
    b = _boundary_vertices(F)
    if len(b) and np.abs(V[b, 2]).max() > 1e-9 * grid.h + 1e-12:
        raise MeshError("half surface has an open boundary off the symmetry plane")
    V[b, 2] = 0.0
    # parts entirely on Z > 0 are kept and mirrored as they are
    n = len(V)
    idx = np.arange(n, 2 * n)
    idx[b] = b  # seam vertices are shared
    keep = np.ones(n, bool)
    keep[b] = False
    Vm = V * np.array([1.0, 1.0, -1.0])
    Fm = idx[F][:, ::-1]
    Vall = np.concatenate([V, Vm])
    Fall = np.concatenate([F, Fm])
    used = np.unique(Fall)
    remap = np.full(len(Vall), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    Vout, Fout = Vall[used], remap[Fall]
    Vout, Fout = _drop_small_parts(Vout, Fout, min_part)
    if signed_volume(Vout, Fout) < 0:
        Fout = Fout[:, ::-1].copy()
    return Vout, Fout


def _drop_small_parts(V, F, min_part: float):
    """Drop the connected parts (faces sharing a vertex) with fewer than ``min_part`` of
    the faces, and the unused vertices: the bone clip can leave crumbs in thin flesh wedges
    (4-44 faces of 40,000 on the default cranium), which are not anatomy and would count as
    the nearest bone; :func:`clip_teeth` drops cut-off teeth pieces. A mirror pair of
    parts has equal sizes, so symmetry is kept."""
    n = len(V)
    if min_part > 0 and len(F):
        A = coo_matrix((np.ones(3 * len(F)), (np.repeat(np.arange(len(F)), 3), F.ravel())),
                       shape=(len(F), n)).tocsr()
        ncomp, lab = connected_components(A @ A.T, directed=False)
        size = np.bincount(lab, minlength=ncomp)
        F = F[size[lab] >= min_part * len(F)]
    used = np.unique(F)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return V[used], remap[F]


def measure_depths(skin_pts, meshes):
    """(k,) float64: distance (m) from every skin point to the nearest bone surface point
    of any of ``meshes`` (a list of ``(V, F)``)."""
    return np.min([_dist(V, F, skin_pts) for V, F in meshes], axis=0)
