"""Bone and skin mesh helpers and the warps of the bone fit.

The source STLs are triangle soups, so a bone is welded before anything else; the skin
may be open at the neck, so it is capped before inside/outside is asked of it.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import RBFInterpolator
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import validate_mesh
from anatomorph.tasks import geometry


def prepare_bone(V, F, *, decimals: int = 7):
    """Weld identical vertices of a triangle soup and keep its largest connected part.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    decimals : int
        Positions equal after rounding to this many decimals are welded.

    Returns
    -------
    V2 : (k, 3) float64
    F2 : (l, 3) int64
    vmap : (n,) int64
        Output vertex of every input vertex (-1: dropped with a small part).
    """
    V, F = validate_mesh(V, F, name="bone mesh")
    U, first, inv = np.unique(np.round(V, decimals), axis=0, return_index=True,
                              return_inverse=True)
    inv = inv.reshape(-1)
    # keep the input position of the first vertex of each weld group (stable)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    P = V[first[order]]
    m1 = rank[inv]
    G = m1[F]
    G = G[(G[:, 0] != G[:, 1]) & (G[:, 1] != G[:, 2]) & (G[:, 2] != G[:, 0])]
    n = len(P)
    A = coo_matrix((np.ones(3 * len(G)), (G.ravel(), np.roll(G, 1, axis=1).ravel())), shape=(n, n))
    _, lab = connected_components(A, directed=False)
    cnt = np.bincount(lab[G[:, 0]], minlength=lab.max() + 1)
    big = int(np.argmax(cnt))
    Fk = G[lab[G[:, 0]] == big]
    used = np.unique(Fk)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return P[used].copy(), remap[Fk], remap[m1]


def edge_counts(F):
    """(e,) int64: how many faces use each undirected edge."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, c = np.unique(E, axis=0, return_counts=True)
    return c


def is_watertight(F) -> bool:
    """Every undirected edge is shared by exactly two faces, and directed edges are
    unique (consistent orientation)."""
    F = np.asarray(F, dtype=np.int64)
    if len(F) == 0:
        return False
    if not (edge_counts(F) == 2).all():
        return False
    D = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    return len(np.unique(D, axis=0)) == len(D)


def cap_boundaries(V, F):
    """Close every boundary loop with a fan around its centroid (for winding numbers).

    Returns
    -------
    V2 : (n + k, 3) float64
    F2 : (m + ..., 3) int64
        The input faces first, then the caps (oriented to match).
    """
    from anatomorph.tasks.geometry import boundary_loops  # loops follow the boundary edges' direction

    V2, F2 = [np.asarray(V, np.float64)], [np.asarray(F, np.int64)]
    n = len(V)
    # directed boundary edges (a -> b as they appear in a face)
    D = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = {(int(a), int(b)) for a, b in D}
    for loop in boundary_loops(F):
        loop = np.asarray(loop, dtype=np.int64)
        c = V[loop].mean(axis=0)
        nxt = np.roll(loop, -1)
        fwd = (int(loop[0]), int(nxt[0])) in key
        # a face edge a->b is on the boundary; the cap must use b->a
        tri = np.stack([nxt, loop, np.full(len(loop), n)], 1) if fwd else \
            np.stack([loop, nxt, np.full(len(loop), n)], 1)
        V2.append(c[None])
        F2.append(tri)
        n += 1
    return np.concatenate(V2), np.concatenate(F2)


def _canon_faces(F):
    """Faces rotated so the smallest index comes first (orientation kept), sorted."""
    r = np.argmin(F, axis=1)
    G = np.stack([F[np.arange(len(F)), (r + i) % 3] for i in range(3)], 1)
    return G[np.lexsort(G.T[::-1])]


def outer_faces(V, F, *, eps: float = 1e-5):
    """(m,) bool: faces that see the outside (a ray from the face centre along its
    outward normal leaves without hitting the mesh again). False for inner pockets:
    the HM08 mouth bag, eye pockets, nostrils.

    Rays are cast with libigl's Embree intersector (float32 BVH, ~0.5 s for 34k faces;
    trimesh's pure-Python ray casting took ~145 s for the same mesh)."""
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    T = V[F]
    n = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    o = (T.mean(1) + eps * n).astype(np.float32)
    return geometry.first_ray_hits(o, n.astype(np.float32), V, F) < 0


def mirror_error(V, F) -> float:
    """Largest distance between a mirrored vertex (about Z = 0) and the vertex it maps
    to; ``inf`` if the mirrored triangles are not the mesh's own triangles.

    Returns 0.0 for an exactly symmetric mesh."""
    from scipy.spatial import cKDTree

    d, j = cKDTree(V).query(V * np.array([1.0, 1.0, -1.0]))
    if not np.array_equal(_canon_faces(j[F][:, ::-1]), _canon_faces(F)):
        return float("inf")
    return float(d.max())


# ------------------------------------------------------------------ warps

def similarity_fit(P, Q):
    """Least-squares similarity ``Q ≈ s R P + t`` (Umeyama 1991).

    Returns
    -------
    s : float
    R : (3, 3) float64, det +1
    t : (3,) float64
    """
    P, Q = np.asarray(P, np.float64), np.asarray(Q, np.float64)
    mp, mq = P.mean(0), Q.mean(0)
    X, Y = P - mp, Q - mq
    U, S, Wt = np.linalg.svd(Y.T @ X / len(P))
    d = np.sign(np.linalg.det(U @ Wt))
    Dm = np.diag([1.0, 1.0, d])
    R = U @ Dm @ Wt
    s = float(np.trace(np.diag(S) @ Dm) / (X ** 2).sum(1).mean())
    return s, R, mq - s * R @ mp


def tps_warp(src, dst, X, *, smoothing: float = 0.0):
    """Thin-plate-spline warp taking ``src`` to ``dst``, applied to ``X``.

    The displacement ``dst - src`` is interpolated (kernel ``thin_plate_spline``, degree-1
    polynomial), so ``src == dst`` gives exactly the identity.

    Parameters
    ----------
    src, dst : (k, 3) float64, k >= 4 points not all coplanar
    X : (n, 3) float64

    Returns
    -------
    (n, 3) float64
    """
    src, dst, X = (np.asarray(a, np.float64) for a in (src, dst, X))
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 4:
        raise MeshError("tps_warp: src and dst must be matching (k >= 4, 3) arrays")
    U = dst - src
    if not U.any():
        return X.copy()
    rbf = RBFInterpolator(src, U, kernel="thin_plate_spline", degree=1, smoothing=smoothing)
    return X + rbf(X)
