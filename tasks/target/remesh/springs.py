"""The opening of the flesh: a quasistatic mass-spring system on the morphed tets.

Edge and tet-altitude springs (:class:`Springs`) solved by local-global iterations
(:func:`relax`); :func:`open_flesh` moves the jaw-bound and eyelid nodes and lets the rest
follow, and the displacement is carried to other points by barycentric interpolation in the
old tets (:func:`locate_bary`, :func:`interpolate`). Pure core: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp



_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


@dataclass
class Springs:
    """Linear difference operators of the springs: ``G @ X`` (m, 3) are the spring vectors
    (edge ``x_i - x_j``; altitude ``x_v - sum_k b_k x_k`` over the opposite face), ``L``
    (m,) rest lengths, ``w`` (m,) weights, ``edges`` (e, 2) the first ``e`` rows."""

    G: sp.csr_matrix
    L: np.ndarray
    w: np.ndarray
    edges: np.ndarray


def springs(TV, TT, *, altitude_weight: float = 1.0) -> Springs:
    """Edge and tet-altitude springs of ``(TV, TT)`` at rest in ``TV``. The altitude
    spring of vertex v joins v to its projection on the plane of the opposite face (the
    barycentric weights of that projection are fixed at rest)."""
    TV = np.asarray(TV, np.float64)
    TT = np.asarray(TT, np.int64)
    n = len(TV)
    E = np.sort(TT[:, _EDGES].reshape(-1, 2), axis=1)
    E = np.unique(E, axis=0)
    ne = len(E)
    rows = [np.repeat(np.arange(ne), 2)]
    cols = [E.ravel()]
    vals = [np.tile([1.0, -1.0], ne)]
    Le = np.linalg.norm(TV[E[:, 0]] - TV[E[:, 1]], axis=1)
    # altitudes
    r0 = ne
    La = []
    for v in range(4):
        f = [k for k in range(4) if k != v]
        A, B, C = (TV[TT[:, k]] for k in f)
        P = TV[TT[:, v]]
        nrm = np.cross(B - A, C - A)
        nn = np.maximum(np.einsum("ij,ij->i", nrm, nrm), 1e-300)
        Q = P - (np.einsum("ij,ij->i", P - A, nrm) / nn)[:, None] * nrm  # projection
        # barycentrics of Q in ABC
        def area(X, Y, Z):
            return np.einsum("ij,ij->i", np.cross(Y - X, Z - X), nrm)
        bA, bB, bC = area(Q, B, C) / nn, area(A, Q, C) / nn, area(A, B, Q) / nn
        t = len(TT)
        rr = np.arange(t) + r0
        rows += [rr, rr, rr, rr]
        cols += [TT[:, v], TT[:, f[0]], TT[:, f[1]], TT[:, f[2]]]
        vals += [np.ones(t), -bA, -bB, -bC]
        La.append(np.linalg.norm(P - Q, axis=1))
        r0 += t
    G = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(r0, n))
    L = np.concatenate([Le] + La)
    w = np.concatenate([np.ones(ne), np.full(r0 - ne, float(altitude_weight))])
    # scale-free weights: springs of different lengths pull comparably
    # (lengths floored at a tenth of the median: a degenerate tet's zero altitude must not
    # get an unbounded weight)
    med = float(np.median(L)) if len(L) else 1.0
    w = w * (med / np.maximum(L, 0.1 * med)) ** 2
    return Springs(G=G, L=L, w=w, edges=E)


def relax(S: Springs, X0, fixed, *, L=None, iters: int = 30, tol: float = 1e-9):
    """Quasistatic equilibrium of the spring system with the nodes ``fixed`` (bool (n,))
    held at their ``X0`` positions: minimise ``sum w (|G x| - L)^2`` by local-global
    iterations (local: each spring's target vector ``L g / |g|``; global: one sparse
    factorised solve). Returns ``(X (n, 3), iterations)``."""
    from scipy.sparse.linalg import splu

    X = np.array(X0, np.float64)
    fixed = np.asarray(fixed, bool)
    free = ~fixed
    if not free.any():
        return X, 0
    L = S.L if L is None else np.asarray(L, np.float64)
    W = sp.diags(S.w)
    K = (S.G.T @ W @ S.G).tocsc()
    Kff = K[free][:, free].tocsc()
    Kfc = K[free][:, fixed]
    lu = splu(Kff + sp.identity(Kff.shape[0]) * 1e-12 * Kff.diagonal().mean())
    GtW = (S.G.T @ W).tocsr()
    base = Kfc @ X[fixed]
    it = 0
    for it in range(1, iters + 1):
        g = S.G @ X
        n = np.linalg.norm(g, axis=1, keepdims=True)
        d = np.where(n > 1e-300, g / np.maximum(n, 1e-300), 0.0) * L[:, None]
        rhs = (GtW @ d)[free] - base
        Xf = lu.solve(rhs)
        step = np.abs(Xf - X[free]).max()
        X[free] = Xf
        if step < tol:
            break
    return X, it


def rotation_about(P, point, axis, angle_rad) -> np.ndarray:
    """``P (k, 3)`` rotated by ``angle_rad`` about the line ``point + s axis`` (right-hand)."""
    from scipy.spatial.transform import Rotation

    a = np.asarray(axis, np.float64)
    R = Rotation.from_rotvec(angle_rad * a / np.linalg.norm(a)).as_matrix()
    c = np.asarray(point, np.float64)
    return (np.asarray(P, np.float64) - c) @ R.T + c


def locate_bary(TV, TT, P, *, k: int = 16, clip: bool = True):
    """For every point: the tet containing it (else the candidate it is least outside of,
    among the ``k`` nearest tet centroids) and its barycentric coordinates (for a point
    outside every candidate: clipped to >= 0 and renormalised with ``clip``, i.e. the
    value at a point of that tet; else extrapolated). Returns ``(tet (p,), bary (p, 4),
    inside (p,) bool)``."""
    from scipy.spatial import cKDTree

    TV = np.asarray(TV, np.float64)
    TT = np.asarray(TT, np.int64)
    P = np.asarray(P, np.float64).reshape(-1, 3)
    tree = cKDTree(TV[TT].mean(1))
    k = min(k, len(TT))
    tet = np.zeros(len(P), np.int64)
    bary = np.zeros((len(P), 4))
    inside = np.zeros(len(P), bool)
    for s in range(0, len(P), 20000):
        Q = P[s:s + 20000]
        _, cand = tree.query(Q, k=k)
        cand = np.asarray(cand).reshape(len(Q), k)
        A = TV[TT[cand]]
        D = np.stack([A[..., 1, :] - A[..., 0, :], A[..., 2, :] - A[..., 0, :],
                      A[..., 3, :] - A[..., 0, :]], axis=-1)
        det = np.linalg.det(D)
        scale = np.abs(D).max(axis=(-1, -2)) ** 3
        degen = ~(np.abs(det) > 1e-12 * np.maximum(scale, 1e-300))
        D = np.where(degen[..., None, None], np.eye(3), D)
        l = np.linalg.solve(D, (Q[:, None, :] - A[..., 0, :])[..., None])[..., 0]
        b = np.concatenate([1 - l.sum(-1, keepdims=True), l], axis=-1)
        mb = np.where(degen, -np.inf, b.min(-1))
        best = np.argmax(mb, axis=1)
        r = np.arange(len(Q))
        tet[s:s + len(Q)] = cand[r, best]
        bary[s:s + len(Q)] = b[r, best]
        inside[s:s + len(Q)] = mb[r, best] >= -1e-9
    if clip and not inside.all():
        b = np.clip(bary[~inside], 0.0, None)
        bary[~inside] = b / np.maximum(b.sum(1, keepdims=True), 1e-300)
    return tet, bary, inside


def interpolate(TT, tet, bary, U) -> np.ndarray:
    """Per-point values ``sum_j bary[:, j] U[TT[tet, j]]``."""
    return np.einsum("pj,pj...->p...", bary, np.asarray(U)[np.asarray(TT)[tet]])


def open_flesh(TV, TT, *, fixed_nodes, moved_nodes, moved_to, shrink=None,
               altitude_weight: float = 1.0, iters: int = 30):
    """Quasistatic opening: ``moved_nodes`` go to ``moved_to``, ``fixed_nodes`` stay, the
    rest follows the springs (rest state ``TV``); ``shrink`` (e,) optional rest-length
    factors of the edge springs (eyelids: < 1 inside the eyelid region), in the order of
    ``springs(TV, TT).edges``. Returns ``(X (n, 3), Springs)``."""
    S = springs(TV, TT, altitude_weight=altitude_weight)
    X = np.array(TV, np.float64)
    fixed = np.zeros(len(TV), bool)
    fixed[np.asarray(fixed_nodes, np.int64)] = True
    mv = np.asarray(moved_nodes, np.int64)
    fixed[mv] = True
    X[mv] = moved_to
    L = S.L.copy()
    if shrink is not None:
        L[:len(S.edges)] *= np.asarray(shrink, np.float64)
    X, _ = relax(S, X, fixed, L=L, iters=iters)
    return X, S
