"""§7: 2D image-plane Poisson ``∇²u = 0`` with Dirichlet data on correspondence polylines.

A regular grid covers the image rectangle; every 5-point-stencil arm that crosses a
polyline gets a Gibou et al. (2002) Dirichlet condition whose value is linearly
interpolated between the polyline's vertices (the per-target 2D displacements). All grid
nodes are unknowns; the image border has the natural zero-flux condition. The curves are
interior cuts: the two sides of a curve are decoupled, so the field is continuous across a
curve but has a kink there, and regions enclosed by curves never see the border. Precompute
once (template image curves), solve per target for both displacement components, and
interpolate bilinearly at points (the template curve vertices of Fig. 8a).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.poisson import _grid
from anatomorph.tasks.poisson.linsolve import SPDSolver, csr_from_arrays, csr_to_arrays


@dataclass
class ImageSystem:
    """Precomputed 2D grid Poisson system.

    origin : (2,) float64, h : float, shape : (2,) int64 — node ``(i, j)`` at ``origin + h (i, j)``
    solver : SPDSolver on ``K (nx*ny, nx*ny)``
    R : (nx*ny, p) csr — polyline point values → RHS
    n_points : number of polyline points (all polylines concatenated)
    """

    origin: np.ndarray
    h: float
    shape: np.ndarray
    solver: SPDSolver
    R: sp.csr_matrix
    n_crossings: int = 0

    @property
    def n_points(self) -> int:
        return self.R.shape[1]

    def to_arrays(self) -> dict:
        d = {"origin": np.asarray(self.origin, np.float64), "h": np.array(float(self.h)),
             "shape": np.asarray(self.shape, np.int64), "n_crossings": np.array(self.n_crossings)}
        d.update(self.solver.to_arrays("K"))
        d.update(csr_to_arrays(self.R, "R"))
        return d

    @classmethod
    def from_arrays(cls, d: dict) -> "ImageSystem":
        return cls(origin=np.asarray(d["origin"]), h=float(d["h"]), shape=np.asarray(d["shape"]),
                   solver=SPDSolver.from_arrays(d, "K"), R=csr_from_arrays(d, "R"),
                   n_crossings=int(d["n_crossings"]))


def polyline_crossings(polylines, origin, h: float, shape):
    """Crossings of polylines with the grid arms.

    Returns ``arm_a, axis, s, W``: lower node, arm axis, fraction from the lower node, and
    ``W (c, p)`` linear weights from the concatenated polyline points to each crossing.
    """
    origin = np.asarray(origin, np.float64)
    shape = np.asarray(shape, np.int64)
    st = _grid.strides(shape)
    P_all, segs = [], []
    off = 0
    for pl in polylines:
        pl = np.asarray(pl, np.float64)
        if pl.ndim != 2 or pl.shape[1] != 2 or len(pl) < 2 or not np.isfinite(pl).all():
            raise MeshError("each polyline must be (p, 2) finite points with p >= 2")
        P_all.append(pl)
        segs.append(np.stack([off + np.arange(len(pl) - 1), off + np.arange(1, len(pl))], 1))
        off += len(pl)
    P = np.vstack(P_all)
    S = np.vstack(segs)
    A, B = P[S[:, 0]], P[S[:, 1]]
    out_a, out_ax, out_s, wr, wc, wv = [], [], [], [], [], []
    c0 = 0
    for ax in range(2):
        o = 1 - ax               # arms along ax lie on lines where coordinate o is fixed
        lo = np.minimum(A[:, o], B[:, o]); hi = np.maximum(A[:, o], B[:, o])
        j0 = np.ceil((lo - origin[o]) / h).astype(np.int64)
        j1 = np.ceil((hi - origin[o]) / h).astype(np.int64) - 1     # half-open [lo, hi)
        cnt = np.maximum(j1 - j0 + 1, 0)
        seg = np.repeat(np.arange(len(S)), cnt)
        loc = np.arange(len(seg)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        jj = j0[seg] + loc
        yl = origin[o] + jj * h
        t = (yl - A[seg, o]) / (B[seg, o] - A[seg, o])
        x = A[seg, ax] + t * (B[seg, ax] - A[seg, ax])
        fx = (x - origin[ax]) / h
        ii = np.floor(fx).astype(np.int64)
        ok = (ii >= 0) & (ii < shape[ax] - 1) & (jj >= 0) & (jj < shape[o])
        seg, jj, t, fx, ii = seg[ok], jj[ok], t[ok], fx[ok], ii[ok]
        ij = np.zeros((len(ii), 2), np.int64)
        ij[:, ax], ij[:, o] = ii, jj
        out_a.append(ij @ st); out_ax.append(np.full(len(ii), ax)); out_s.append(fx - ii)
        r = c0 + np.arange(len(ii))
        wr += [r, r]; wc += [S[seg, 0], S[seg, 1]]; wv += [1 - t, t]
        c0 += len(ii)
    W = sp.csr_matrix((np.concatenate(wv), (np.concatenate(wr), np.concatenate(wc))),
                      shape=(c0, len(P)))
    return np.concatenate(out_a), np.concatenate(out_ax), np.concatenate(out_s), W


def build_image_system(polylines, *, origin, spacing: float, shape, method: str = "splu",
                       rtol: float = 1e-12) -> ImageSystem:
    """Precompute the image Poisson system.

    Parameters
    ----------
    polylines : sequence of (p_k, 2) float64 — the template's 2D correspondence curves
    origin : (2,) — position of node (0, 0); spacing : grid spacing; shape : (nx, ny)
    """
    shape = np.asarray(shape, np.int64)
    if shape.shape != (2,) or (shape < 2).any():
        raise MeshError("image grid shape must be two integers >= 2")
    if not spacing > 0:
        raise MeshError("grid spacing must be positive")
    h = float(spacing)
    arm_a, axis, s, W = polyline_crossings(polylines, origin, h, shape)
    if len(arm_a) == 0:
        raise MeshError("no polyline crosses the image grid")
    N = int(np.prod(shape))
    K, B, _, _ = _grid.assemble(shape, np.ones(N, bool), arm_a, axis, s, np.arange(len(arm_a)),
                                len(arm_a))
    return ImageSystem(origin=np.asarray(origin, np.float64), h=h, shape=shape,
                       solver=SPDSolver(K, method=method, rtol=rtol), R=(B @ W).tocsr(),
                       n_crossings=len(arm_a))


def solve(system: ImageSystem, point_values: np.ndarray) -> np.ndarray:
    """Field at every grid node ``(nx*ny, k)`` from the polyline point values ``(p, k)``."""
    g = np.asarray(point_values, np.float64)
    one = g.ndim == 1
    g2 = g[:, None] if one else g
    if g2.shape[0] != system.n_points or not np.isfinite(g2).all():
        raise MeshError(f"expected finite values for {system.n_points} polyline points, "
                        f"got shape {g.shape}")
    u = system.solver.solve(system.R @ g2)
    return u[:, 0] if one else u


def interpolate(system: ImageSystem, field: np.ndarray, P: np.ndarray, *,
                outside: str = "nan") -> np.ndarray:
    """Bilinear interpolation of ``field`` at ``P (m, 2)``; outside the grid → NaN or raise."""
    vid = np.arange(int(np.prod(system.shape)))
    return _grid.interpolate(system.origin, system.h, tuple(system.shape), vid, field, P,
                             outside=outside)


def node_positions(system: ImageSystem) -> np.ndarray:
    """``(nx*ny, 2)`` node positions, rows as the field."""
    ij = np.stack(np.unravel_index(np.arange(int(np.prod(system.shape))), tuple(system.shape)), 1)
    return ij * system.h + system.origin
