"""Shared regular-grid machinery for the 2D and 3D Gibou-Fedkiw Poisson systems.

Nodes of a grid of ``shape`` (C order) are numbered ``flat = ravel_multi_index(ijk)``.
An *arm* is the segment between a node ``a`` and its ``+axis`` neighbour ``b``. A
*crossing* is a point on an arm where the Dirichlet set (skin or polyline) cuts it, given
by the lower node ``a``, the ``axis``, the fraction ``s`` from ``a`` and a *source* index
into the per-target Dirichlet value vector ``g``.

Gibou, Fedkiw, Cheng & Kang (2002), second order: for an unknown node whose arm is cut
at distance ``theta * h``, the ghost value on the far side is the linear extrapolation
through the node and the interface value, so the arm contributes
``(g - u_i) / theta`` instead of ``u_j - u_i``: ``1/theta`` on the diagonal, ``g/theta``
on the right-hand side; the matrix stays symmetric positive definite. If an arm is cut
several times, each end uses its nearest crossing.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from anatomorph.tasks.errors import MeshError

THETA_MIN = 1e-6


def strides(shape) -> np.ndarray:
    return np.array([int(np.prod(shape[a + 1:])) for a in range(len(shape))], dtype=np.int64)


def assemble(shape, unknown: np.ndarray, arm_a: np.ndarray, axis: np.ndarray, s: np.ndarray,
             src: np.ndarray, n_src: int, *, theta_min: float = THETA_MIN):
    """Assemble ``K u = B g`` over the unknown nodes.

    Parameters
    ----------
    shape : grid shape (d ints)
    unknown : (prod(shape),) bool — the nodes that are unknowns
    arm_a, axis, s, src : (c,) — the crossings (lower node, axis, fraction from it, source)
    n_src : number of entries of the Dirichlet value vector ``g``

    Returns
    -------
    K : (n_unk, n_unk) csr SPD, B : (n_unk, n_src) csr, uid : (prod(shape),) int64 unknown
    id of each node (-1 if not unknown), n_dropped : arms joining an unknown and a
    non-unknown node without a crossing (treated as zero flux; 0 for consistent input).
    """
    shape = tuple(int(x) for x in shape)
    d = len(shape)
    st = strides(shape)
    N = int(np.prod(shape))
    uid = np.full(N, -1, dtype=np.int64)
    uid[unknown] = np.arange(int(unknown.sum()))
    n_unk = int(unknown.sum())
    arm_a = np.asarray(arm_a, np.int64)
    axis = np.asarray(axis, np.int64)
    s = np.clip(np.asarray(s, np.float64), 0.0, 1.0)
    src = np.asarray(src, np.int64)

    # nearest crossing from each end of every cut arm
    key = arm_a * d + axis
    order = np.lexsort((s, key))
    k_sorted = key[order]
    first = np.r_[True, k_sorted[1:] != k_sorted[:-1]]
    last = np.r_[k_sorted[1:] != k_sorted[:-1], True]
    lo = order[first]      # smallest s per arm: nearest to a
    hi = order[last]       # largest s per arm: nearest to b
    cut_keys = k_sorted[first]

    rows, cols, vals = [], [], []
    diag = np.zeros(n_unk)
    brow, bcol, bval = [], [], []
    n_dropped = 0
    coords = np.unravel_index(np.arange(N), shape)
    for ax in range(d):
        a = np.flatnonzero(coords[ax] < shape[ax] - 1)
        b = a + st[ax]
        ka = a * d + ax
        is_cut = np.isin(ka, cut_keys, assume_unique=False)
        ua, ub = uid[a], uid[b]
        both = (~is_cut) & (ua >= 0) & (ub >= 0)
        rows += [ua[both], ub[both]]
        cols += [ub[both], ua[both]]
        vals += [np.full(2 * both.sum(), -1.0)]
        np.add.at(diag, ua[both], 1.0)
        np.add.at(diag, ub[both], 1.0)
        n_dropped += int(((~is_cut) & ((ua >= 0) != (ub >= 0))).sum())
    # cut arms
    a_lo = arm_a[lo]
    b_hi = arm_a[hi] + st[axis[hi]]
    th_a = np.maximum(s[lo], theta_min)
    th_b = np.maximum(1.0 - s[hi], theta_min)
    for node, th, sr in ((a_lo, th_a, src[lo]), (b_hi, th_b, src[hi])):
        u = uid[node]
        m = u >= 0
        np.add.at(diag, u[m], 1.0 / th[m])
        brow.append(u[m]); bcol.append(sr[m]); bval.append(1.0 / th[m])
    rows.append(np.arange(n_unk)); cols.append(np.arange(n_unk)); vals.append(diag)
    K = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n_unk, n_unk)).tocsr()
    B = sp.coo_matrix((np.concatenate(bval), (np.concatenate(brow), np.concatenate(bcol))),
                      shape=(n_unk, n_src)).tocsr()
    # every connected component of unknowns needs a Dirichlet condition
    has_bc = np.zeros(n_unk, bool)
    has_bc[np.concatenate(brow)] = True
    if n_unk:
        offd = K - sp.diags(K.diagonal())
        ncomp, lab = connected_components(offd, directed=False)
        ok = np.zeros(ncomp, bool)
        ok[lab[has_bc]] = True
        if not ok.all():
            bad = int((~ok[lab]).sum())
            raise MeshError(f"{bad} grid nodes in {int((~ok).sum())} regions have no Dirichlet "
                            "condition (no crossing reaches them)")
    return K, B, uid, n_dropped


def ls_extension(Xq: np.ndarray, Xdata: np.ndarray, h: float, *, k: int = 16) -> sp.csr_matrix:
    """Weights ``E (nq, nd)`` of a weighted least-squares *linear* fit to the nearest data.

    ``E @ f_data`` is the value at each query point of the plane fitted to the ``k``
    nearest data points (weights ``1 / (r/h + 0.25)^2``): exact for linear data, second
    order for smooth data. Used to give grid nodes just outside the solved region values
    for interpolation (a Gibou ghost-value extension).
    """
    nq, dim = Xq.shape
    if nq == 0:
        return sp.csr_matrix((0, len(Xdata)))
    k = min(k, len(Xdata))
    if k < dim + 1:
        raise MeshError("too few data points for the linear extension")
    dist, idx = cKDTree(Xdata).query(Xq, k=k)
    D = (Xdata[idx] - Xq[:, None, :]) / h                       # (nq, k, dim)
    w = 1.0 / (dist / h + 0.25) ** 2
    X = np.concatenate([np.ones((nq, k, 1)), D], axis=2)        # (nq, k, dim+1)
    Xw = X * w[..., None]
    G = np.einsum("nki,nkj->nij", Xw, X)                        # (nq, dim+1, dim+1)
    # row 0 of G^-1 X^T W: solve G^T y = e0 per query
    e0 = np.zeros((nq, dim + 1)); e0[:, 0] = 1.0
    y = np.linalg.solve(G, e0[..., None])[..., 0]               # G symmetric
    coef = np.einsum("nkj,nj->nk", Xw, y)                       # (nq, k)
    rows = np.repeat(np.arange(nq), k)
    return sp.csr_matrix((coef.ravel(), (rows, idx.ravel())), shape=(nq, len(Xdata)))


def interpolate(origin, h: float, shape, vid: np.ndarray, field: np.ndarray, P: np.ndarray,
                *, outside: str = "nan") -> np.ndarray:
    """Multilinear interpolation of node values at points.

    ``vid : (prod(shape),)`` row of each node in ``field`` (-1 = no value); ``P : (m, d)``.
    Points whose cell has a corner without a value get NaN (``outside="nan"``) or raise
    :class:`MeshError` (``outside="raise"``).
    """
    P = np.asarray(P, np.float64)
    d = len(shape)
    field = np.asarray(field, np.float64)
    one = field.ndim == 1
    Fv = field[:, None] if one else field
    q = (P - np.asarray(origin)) / h
    i0 = np.floor(q).astype(np.int64)
    shp = np.asarray(shape)
    i0 = np.clip(i0, 0, shp - 2)
    t = q - i0
    valid = np.all((q >= 0) & (q <= shp - 1), axis=1)
    st = strides(shape)
    out = np.zeros((len(P), Fv.shape[1]))
    for corner in range(2 ** d):
        bits = np.array([(corner >> (d - 1 - a)) & 1 for a in range(d)])
        w = np.prod(np.where(bits, t, 1.0 - t), axis=1)
        node = ((i0 + bits) * st).sum(1)
        r = vid[node]
        bad = r < 0
        valid &= ~(bad & (w > 0))
        out += w[:, None] * Fv[np.maximum(r, 0)]
    if not valid.all():
        if outside == "raise":
            raise MeshError(f"{int((~valid).sum())} points lie in grid cells without values "
                            "(outside the solved region)")
        out[~valid] = np.nan
    return out[:, 0] if one else out
