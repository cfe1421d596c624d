"""Mesh operations the surface morph's stages share: vertex adjacency and ring growth,
boundary vertices, closest points with barycentric coordinates, projection along normals."""

from __future__ import annotations

import numpy as np
from anatomorph.tasks import geometry
import scipy.sparse as sp


def adjacency(F: np.ndarray, n: int) -> sp.csr_matrix:
    """Symmetric vertex adjacency ``(n, n)`` (ones)."""
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    return A.tocsr()


def grow(mask: np.ndarray, A: sp.csr_matrix, rings: int) -> np.ndarray:
    """``mask`` grown by ``rings`` vertex rings over adjacency ``A``."""
    m = mask.copy()
    for _ in range(rings):
        m = m | (A @ m.astype(np.float64) > 0)
    return m


def boundary_vertex_mask(F: np.ndarray, n: int) -> np.ndarray:
    """Vertices on an edge used by exactly one face."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    u, c = np.unique(E, axis=0, return_counts=True)
    m = np.zeros(n, bool)
    m[u[c == 1].ravel()] = True
    return m


def closest_points(P: np.ndarray, V: np.ndarray, F: np.ndarray):
    """Closest points of ``P (k, 3)`` on mesh ``(V, F)``: ``dist (k,)``, ``face (k,)``,
    ``bary (k, 3)``, ``C (k, 3)``."""
    P = np.ascontiguousarray(P, np.float64)
    if len(P) == 0:
        return np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    d, fi, C = geometry.closest_points(V, F, P)
    fi = fi.ravel()
    C = np.asarray(C, np.float64)
    T = V[F[fi]]
    e1, e2, r = T[:, 1] - T[:, 0], T[:, 2] - T[:, 0], C - T[:, 0]
    d00 = np.einsum("ij,ij->i", e1, e1); d01 = np.einsum("ij,ij->i", e1, e2)
    d11 = np.einsum("ij,ij->i", e2, e2); d20 = np.einsum("ij,ij->i", r, e1)
    d21 = np.einsum("ij,ij->i", r, e2)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-300)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    B = np.clip(np.stack([1 - v - w, v, w], 1), 0.0, 1.0)
    B /= np.maximum(B.sum(1, keepdims=True), 1e-300)
    return d.ravel(), fi, B, C



def project_along_normals(X: np.ndarray, N: np.ndarray, Vt: np.ndarray, Ft: np.ndarray, *,
                          slack: float = 3.0, tol: float = 0.001) -> np.ndarray:
    """Move points ``X (k, 3)`` onto the mesh ``(Vt, Ft)`` along the lines ``X + t N``
    (nearest hit either way, libigl/Embree); a point whose hit is missing or more than
    ``slack * closest distance + tol`` away takes its closest point instead. Moving along
    the normals keeps the tangential spacing (closest points bunch up at creases and
    fold triangles)."""
    X = np.ascontiguousarray(X, np.float64)
    if len(X) == 0:
        return X.copy()
    d, _, _, C = closest_points(X, Vt, Ft)
    R = geometry.line_hits(X, N, Vt, Ft)
    f = R[:, 0].astype(np.int64)
    ok = f >= 0
    fs = np.where(ok, f, 0)
    # Embree works in float32: intersect the hit triangle's plane again in float64
    N = np.asarray(N, np.float64)
    T0 = Vt[Ft[fs, 0]]
    nf = np.cross(Vt[Ft[fs, 1]] - T0, Vt[Ft[fs, 2]] - T0)
    den = np.einsum("ij,ij->i", nf, N)
    good = np.abs(den) > 1e-12 * np.linalg.norm(nf, axis=1) * np.linalg.norm(N, axis=1)
    tt = np.where(good, np.einsum("ij,ij->i", nf, T0 - X) / np.where(good, den, 1.0), 0.0)
    u, v = R[:, 1:2], R[:, 2:3]
    H32 = (1 - u - v) * T0 + u * Vt[Ft[fs, 1]] + v * Vt[Ft[fs, 2]]
    H = np.where(good[:, None], X + tt[:, None] * N, H32)
    ok &= np.linalg.norm(H - X, axis=1) <= slack * d + tol
    return np.where(ok[:, None], H, C)

