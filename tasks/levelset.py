"""Shrink-wrapped signed-distance level set of a target surface (§4, after Zhao et al. 2001).

The same grid machinery also decides which triangles belong to the *outer shell*
(:func:`outer_face_mask`), which ``clean`` uses to drop occluded inner triangles.

Shrink-wrap, in the sense of Zhao, Osher & Fedkiw (2001): every triangle is
rasterised into a grid; the *outside* is the set of grid nodes reached by a
6-connected flood fill from the grid boundary through nodes farther than a band
(``band_cells`` cells) from the surface.  Gaps narrower than about twice the band
(small holes, slits) therefore do not leak, and structures enclosed by the outer
surface (inner shells, mouth bags, eyeballs) are never reached: the inside is the
complement of the outside.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from anatomorph.tasks import geometry
from scipy import ndimage

__all__ = ["LevelSet", "shrinkwrap_levelset", "sample_phi", "sample_normals",
           "outer_face_mask"]


@dataclass
class LevelSet:
    """Signed distance on a regular grid, negative inside.

    Attributes
    ----------
    origin : (3,) float64
        Position of node ``phi[0, 0, 0]``.
    spacing : float
        Grid spacing ``h`` (same on every axis).
    phi : (nx, ny, nz) float32
        Signed distance at node ``origin + spacing * (i, j, k)``.
    """

    origin: np.ndarray
    spacing: float
    phi: np.ndarray
    _grad: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.phi.shape)

    def node_coords(self, axis: int) -> np.ndarray:
        """Coordinates ``(n_axis,) float64`` of the nodes along ``axis``."""
        return _axis_coords(self.origin, self.spacing, self.phi.shape, axis)

    def normal_field(self) -> np.ndarray:
        """Normalised gradient of phi at the nodes, ``(nx, ny, nz, 3) float32`` (cached)."""
        if self._grad is None:
            g = np.stack(np.gradient(self.phi.astype(np.float64), self.spacing), axis=-1)
            n = np.linalg.norm(g, axis=-1, keepdims=True)
            self._grad = (g / np.maximum(n, 1e-12)).astype(np.float32)
        return self._grad

    def sample_phi(self, P: np.ndarray) -> np.ndarray:
        return sample_phi(self, P)

    def sample_normals(self, P: np.ndarray) -> np.ndarray:
        return sample_normals(self, P)


# ------------------------------------------------------------------ grid helpers

def _axis_coords(origin, h, shape, axis):
    # centre + h * (i - (n-1)/2): the offsets are exact half-integers, so a grid
    # centred on 0 has exactly mirror-symmetric node coordinates.
    n = shape[axis]
    c = origin[axis] + h * (n - 1) / 2.0
    return c + h * (np.arange(n, dtype=np.float64) - (n - 1) / 2.0)


def _make_grid(V: np.ndarray, resolution: int, pad: int):
    lo = V.min(axis=0)
    hi = V.max(axis=0)
    c = 0.5 * (lo + hi)
    ext = hi - lo
    h = float(ext.max()) / float(resolution)
    if not h > 0:
        raise ValueError("mesh has zero extent")
    n = np.ceil(ext / h - 1e-9).astype(np.int64) + 1 + 2 * pad
    origin = c - h * (n - 1) / 2.0
    return origin, h, tuple(int(x) for x in n)


def _grid_points(origin, h, shape, flat_index):
    ijk = np.unravel_index(flat_index, shape)
    return np.stack([_axis_coords(origin, h, shape, a)[ijk[a]] for a in range(3)], axis=1)


def _surface_samples(V, F, spacing, kmax=256):
    """Points on every triangle no farther than ``spacing`` apart, with their face ids."""
    e = np.stack([np.linalg.norm(V[F[:, (i + 1) % 3]] - V[F[:, i]], axis=1)
                  for i in range(3)], axis=1).max(axis=1)
    k = np.clip(np.ceil(e / spacing), 1, kmax).astype(np.int64)
    P_all, fid_all = [], []
    for kk in np.unique(k):
        faces = np.flatnonzero(k == kk)
        i, j = np.meshgrid(np.arange(kk + 1), np.arange(kk + 1), indexing="ij")
        m = (i + j) <= kk
        w1 = i[m] / kk
        w2 = j[m] / kk
        w0 = 1.0 - w1 - w2
        A, B, C = (V[F[faces, t]] for t in range(3))
        P = (A[:, None, :] * w0[None, :, None] + B[:, None, :] * w1[None, :, None]
             + C[:, None, :] * w2[None, :, None])
        P_all.append(P.reshape(-1, 3))
        fid_all.append(np.repeat(faces, len(w0)))
    return np.concatenate(P_all), np.concatenate(fid_all)


def _to_nodes(P, origin, h, shape):
    ijk = np.rint((P - origin) / h).astype(np.int64)
    for a in range(3):
        np.clip(ijk[:, a], 0, shape[a] - 1, out=ijk[:, a])
    return np.ravel_multi_index(ijk.T, shape)


def _rasterise(node_ids, shape):
    hit = np.zeros(int(np.prod(shape)), dtype=bool)
    hit[node_ids] = True
    return hit.reshape(shape)


def _ball_offsets(r: float) -> np.ndarray:
    """Integer offsets ``(k, 3)`` with Euclidean length <= r."""
    R = int(np.floor(r))
    o = np.stack(np.meshgrid(*[np.arange(-R, R + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    return o[(o * o).sum(axis=1) <= r * r + 1e-9]


def _shifted(ijk, o, shape):
    q = ijk + o
    for a in range(3):
        np.clip(q[:, a], 0, shape[a] - 1, out=q[:, a])
    return np.ravel_multi_index(q.T, shape)


def _flood_outside(hit_nodes: np.ndarray, shape, band_cells: float) -> np.ndarray:
    """Nodes 6-connected to the grid boundary through nodes > band from the surface.

    ``hit_nodes`` are the (flat) nodes nearest to surface samples.  "Farther than
    ``band_cells``" is exactly ``distance_transform_edt(~hit) > band_cells``,
    computed by stamping a ball around each hit node (the hit set is sparse).
    """
    u = np.unique(hit_nodes)
    ijk = np.stack(np.unravel_index(u, shape), axis=1)
    near = np.zeros(int(np.prod(shape)), dtype=bool)
    for o in _ball_offsets(band_cells):
        near[_shifted(ijk, o, shape)] = True
    lab, _ = ndimage.label(~near.reshape(shape))  # default structure: 6-connectivity
    border = np.concatenate([lab[0].ravel(), lab[-1].ravel(), lab[:, 0].ravel(),
                             lab[:, -1].ravel(), lab[:, :, 0].ravel(),
                             lab[:, :, -1].ravel()])
    border = np.unique(border[border > 0])
    return np.isin(lab, border)


def _near_outside(nodes: np.ndarray, outside: np.ndarray, radius: float) -> np.ndarray:
    """For each flat node, whether an outside node lies within ``radius`` cells."""
    u, inv = np.unique(nodes, return_inverse=True)
    ijk = np.stack(np.unravel_index(u, outside.shape), axis=1)
    flat = outside.ravel()
    hit = np.zeros(len(u), dtype=bool)
    for o in _ball_offsets(radius):
        hit |= flat[_shifted(ijk, o, outside.shape)]
    return hit[inv.ravel()]


def _pad_cells(band_cells: float) -> int:
    return int(np.ceil(band_cells)) + 3


def outer_face_mask(V: np.ndarray, F: np.ndarray, *, resolution: int = 160,
                    band_cells: float = 1.5, margin_cells: float = 2.0) -> np.ndarray:
    """Which triangles belong to the outer shell (are reachable from outside).

    A triangle is on the outer shell when some point of it lies within
    ``band_cells + margin_cells`` grid cells of the shrink-wrap outside region
    (see module docstring).  Everything else is enclosed by the outer surface, or
    at the bottom of a pocket narrower than about ``2 * band_cells`` cells, and is
    occluded.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    resolution : int
        Cells along the longest bounding-box side.
    band_cells, margin_cells : float

    Returns
    -------
    keep : (m,) bool
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    if len(F) == 0:
        return np.zeros(0, dtype=bool)
    origin, h, shape = _make_grid(V, resolution, _pad_cells(band_cells))
    P, fid = _surface_samples(V, F, h)
    nodes = _to_nodes(P, origin, h, shape)
    outside = _flood_outside(nodes, shape, band_cells)
    near = _near_outside(nodes, outside, band_cells + margin_cells)
    return np.bincount(fid, weights=near, minlength=len(F)) > 0


def _far_distance(hit, band, Cb, far, origin, h, shape):
    """Distance at far nodes: to the exact closest point of their nearest hit node.

    The nearest hit node comes from scipy's feature transform; its tie-breaking is
    not mirror symmetric, so we take the smallest candidate over the feature
    transforms of all 8 axis flips of the grid (every candidate is a surface point,
    so each is an upper bound of the true distance, and the minimum is invariant
    under flipping any axis).
    """
    closest = np.zeros((int(np.prod(shape)), 3))
    closest[band] = Cb
    closest = closest.reshape(shape + (3,))
    Pf = _grid_points(origin, h, shape, far)
    best = np.full(len(far), np.inf)
    for flips in range(8):
        axes = tuple(a for a in range(3) if flips >> a & 1)
        hf = np.flip(hit, axis=axes) if axes else hit
        idx = ndimage.distance_transform_edt(~hf, return_distances=False,
                                             return_indices=True)
        idx = idx.reshape(3, -1)[:, far] if not axes else np.flip(idx, axis=tuple(
            a + 1 for a in axes)).reshape(3, -1)[:, far]
        for a in axes:  # map indices of the flipped grid back
            idx[a] = shape[a] - 1 - idx[a]
        c = closest[idx[0], idx[1], idx[2]]
        np.minimum(best, np.linalg.norm(Pf - c, axis=1), out=best)
    return best


def orient_outward(V, F):
    """Consistent winding per component (breadth-first), flipped to positive volume."""
    FF, C = geometry.orient_components(F)
    a, b, c = V[FF[:, 0]], V[FF[:, 1]], V[FF[:, 2]]
    ctr = V.mean(axis=0)
    vol6 = np.einsum("ij,ij->i", a - ctr, np.cross(b - ctr, c - ctr))
    comp_vol = np.bincount(C, weights=vol6)
    flip = comp_vol[C] < 0
    FF[flip] = FF[flip][:, ::-1]
    return FF


def shrinkwrap_levelset(V: np.ndarray, F: np.ndarray, *, resolution: int = 96,
                        band_cells: float = 1.5, mirror_axis: int | None = None
                        ) -> LevelSet:
    """Shrink-wrapped signed distance grid of a surface (Zhao et al. 2001).

    Steps: a grid centred on the bounding-box centre with ``h = longest side /
    resolution`` and ``band_cells + 3`` cells of padding; rasterise the triangles;
    flood the outside from the grid boundary through nodes farther than
    ``band_cells`` from the surface; keep the triangles of the outer shell
    (:func:`outer_face_mask`).  Near the outer shell (within ``band_cells + 2``
    cells) the unsigned distance is exact (``geometry.closest_points``)
    and the sign comes from the fast generalized winding number of the
    consistently, outwardly oriented shell, so the zero level set follows the
    triangles and the normals are smooth; farther away the sign comes from the
    flood fill (outside = flooded, inside = the complement, so small holes and
    inner structures do not leak) and the distance is the distance to the exact
    closest point of the nearest near-surface node (an upper bound within a
    fraction of a cell of the truth).

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    resolution : int
        Cells along the longest bounding-box side.
    band_cells : float
        Flood-fill band, in cells: gaps narrower than about twice this are closed.
    mirror_axis : int or None
        If the input is mirror symmetric about the bounding-box mid-plane normal to
        this axis, pass the axis: phi is then averaged with its mirror image and is
        exactly symmetric.  Without it, phi is symmetric to rounding error.

    Returns
    -------
    LevelSet
    """
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    origin, h, shape = _make_grid(V, resolution, _pad_cells(band_cells))

    # flood fill against all triangles, then keep the outer shell only
    P, fid = _surface_samples(V, F, h)
    nodes = _to_nodes(P, origin, h, shape)
    outside = _flood_outside(nodes, shape, band_cells)
    near = _near_outside(nodes, outside, band_cells + 2.0)
    shell = np.bincount(fid, weights=near, minlength=len(F)) > 0
    Fs = orient_outward(V, F[shell])
    nodes_s = nodes[shell[fid]]

    # distance: exact in a band around the shell, propagated outwards beyond it
    hit_s = _rasterise(nodes_s, shape)
    E = ndimage.distance_transform_edt(~hit_s).ravel()
    band = np.flatnonzero(E <= band_cells + 2.0)
    Pb = _grid_points(origin, h, shape, band)
    d_b, _, Cb = geometry.closest_points(V, Fs, Pb)
    dist = np.empty(int(np.prod(shape)), dtype=np.float64)
    dist[band] = d_b
    far = np.flatnonzero(E > band_cells + 2.0)
    if len(far):
        dist[far] = _far_distance(hit_s, band, Cb, far, origin, h, shape)
    # sign: flood fill far away, winding number near the shell
    sign = np.where(outside.ravel(), 1.0, -1.0)
    nb = band[~outside.ravel()[band]]
    if len(nb):
        w = geometry.winding_number(V, Fs, _grid_points(origin, h, shape, nb))
        sign[nb] = np.where(w > 0.5, -1.0, 1.0)
    phi = (sign * dist).reshape(shape)
    if mirror_axis is not None:
        phi = 0.5 * (phi + np.flip(phi, axis=int(mirror_axis)))
    return LevelSet(origin=np.asarray(origin, dtype=np.float64), spacing=float(h),
                    phi=np.ascontiguousarray(phi, dtype=np.float32))


def _grid_coords(ls: LevelSet, P: np.ndarray) -> np.ndarray:
    P = np.asarray(P, dtype=np.float64).reshape(-1, 3)
    return ((P - ls.origin) / ls.spacing).T


def sample_phi(ls: LevelSet, P: np.ndarray) -> np.ndarray:
    """Trilinear interpolation of phi at points ``P : (k, 3)`` -> ``(k,) float64``.

    Points outside the grid get the value of the nearest boundary node.
    """
    return ndimage.map_coordinates(ls.phi.astype(np.float64), _grid_coords(ls, P),
                                   order=1, mode="nearest")


def sample_normals(ls: LevelSet, P: np.ndarray) -> np.ndarray:
    """Outward unit normals at ``P : (k, 3)`` -> ``(k, 3) float64``.

    Trilinear interpolation of the normalised node gradient of phi (central
    differences), renormalised.
    """
    G = ls.normal_field()
    X = _grid_coords(ls, P)
    N = np.stack([ndimage.map_coordinates(G[..., a].astype(np.float64), X, order=1,
                                          mode="nearest") for a in range(3)], axis=1)
    return N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
