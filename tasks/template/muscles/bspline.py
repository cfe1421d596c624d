"""Tensor-product B-spline solids (pure numpy).

A solid is a control lattice ``L : (nu, nv, nw, 3)`` and three knot vectors; the degree
of each axis is ``len(knots) - n - 1``. Parameters ``u, v, w`` are given in ``[0, 1]``
and mapped linearly onto each axis' valid knot span ``[t_p, t_n]`` (for clamped knots
that is ``[0, 1]`` itself). A periodic axis is stored as its ``n`` distinct control
points; :func:`wrap` appends the first ``p`` again and :func:`periodic_knots` gives the
matching uniform (unclamped) knots, so every routine here only ever sees open lattices.
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.errors import MeshError

__all__ = ["clamped_knots", "periodic_knots", "wrap", "basis", "basis_deriv", "evaluate",
           "derivative", "degree_of"]


def clamped_knots(n: int, p: int) -> np.ndarray:
    """Uniform clamped knots for ``n`` control points of degree ``p``: ``(n + p + 1,)``."""
    if n < p + 1 or p < 0:
        raise MeshError(f"need at least {p + 1} control points for degree {p}, got {n}")
    inner = np.linspace(0.0, 1.0, n - p + 1)
    return np.concatenate([np.zeros(p), inner, np.ones(p)])


def periodic_knots(n: int, p: int) -> np.ndarray:
    """Uniform knots for a periodic axis of ``n`` distinct control points, degree ``p``
    (used with the wrapped ``n + p`` points): ``(n + 2 p + 1,)``, valid span ``[0, 1]``."""
    if n < p + 1:
        raise MeshError(f"a periodic axis needs at least {p + 1} control points, got {n}")
    return (np.arange(n + 2 * p + 1, dtype=np.float64) - p) / n


def wrap(L: np.ndarray, p: int, axis: int = 0) -> np.ndarray:
    """Append the first ``p`` control points along ``axis`` (periodic lattice -> open)."""
    idx = np.concatenate([np.arange(L.shape[axis]), np.arange(p)])
    return np.take(L, idx, axis=axis)


def degree_of(knots: np.ndarray, n: int) -> int:
    p = len(knots) - n - 1
    if p < 0:
        raise MeshError(f"{len(knots)} knots cannot serve {n} control points")
    return p


def _span_param(knots, n, p, t):
    t = np.asarray(t, np.float64)
    a, b = knots[p], knots[n]
    return a + np.clip(t, 0.0, 1.0) * (b - a)


def basis(knots: np.ndarray, n: int, t) -> np.ndarray:
    """B-spline basis matrix ``(len(t), n)`` (Cox-de Boor), ``t`` in ``[0, 1]`` mapped onto
    the valid span; the right end of the span belongs to the last interval."""
    knots = np.asarray(knots, np.float64)
    p = degree_of(knots, n)
    x = _span_param(knots, n, p, np.atleast_1d(t))
    m = len(knots) - 1
    # degree 0: half-open intervals, last non-empty interval closed on the right
    N = ((knots[None, :-1] <= x[:, None]) & (x[:, None] < knots[None, 1:])).astype(np.float64)
    last = np.flatnonzero(knots[:-1] < knots[1:])
    last = last[last < n].max()
    N[x >= knots[last + 1], :] = 0.0
    N[x >= knots[last + 1], last] = 1.0
    for k in range(1, p + 1):
        Nk = np.zeros((len(x), m - k))
        for i in range(m - k):
            d1 = knots[i + k] - knots[i]
            d2 = knots[i + k + 1] - knots[i + 1]
            if d1 > 0:
                Nk[:, i] += (x - knots[i]) / d1 * N[:, i]
            if d2 > 0:
                Nk[:, i] += (knots[i + k + 1] - x) / d2 * N[:, i + 1]
        N = Nk
    return N[:, :n]


def basis_deriv(knots: np.ndarray, n: int, t) -> np.ndarray:
    """d/dt of :func:`basis` with respect to the *unit* parameter ``t`` in ``[0, 1]``."""
    knots = np.asarray(knots, np.float64)
    p = degree_of(knots, n)
    scale = knots[n] - knots[p]
    if p == 0:
        return np.zeros((len(np.atleast_1d(t)), n))
    Nm = basis(knots[1:-1], n - 1, _unit_for_sub(knots, n, p, t))  # degree p - 1
    D = np.zeros((Nm.shape[0], n))
    for i in range(n):
        if i - 1 >= 0:
            d = knots[i + p] - knots[i]
            if d > 0:
                D[:, i] += p / d * Nm[:, i - 1]
        if i < n - 1:
            d = knots[i + p + 1] - knots[i + 1]
            if d > 0:
                D[:, i] -= p / d * Nm[:, i]
    return D * scale


def _unit_for_sub(knots, n, p, t):
    """The unit parameter of the degree p-1 sub-basis (knots[1:-1], n-1 functions) that
    denotes the same knot value as ``t`` does for the full basis."""
    x = _span_param(knots, n, p, np.atleast_1d(t))
    sub = knots[1:-1]
    a, b = sub[p - 1], sub[n - 1]
    return (x - a) / (b - a)


def evaluate(lattice: np.ndarray, knots, u, v, w) -> np.ndarray:
    """Points of the solid at parameters ``u, v, w`` (broadcast together, each in [0, 1]).

    Parameters
    ----------
    lattice : (nu, nv, nw, 3) float64 (open: wrap periodic axes first)
    knots : sequence of three 1-D knot vectors
    u, v, w : array_like, broadcastable

    Returns
    -------
    X : (..., 3) float64
    """
    return _tensor(lattice, knots, u, v, w, (0, 0, 0))


def derivative(lattice, knots, u, v, w, axis: int = 0) -> np.ndarray:
    """Partial derivative ``dX/du`` (axis 0), ``dX/dv`` (1) or ``dX/dw`` (2)."""
    d = [0, 0, 0]
    d[axis] = 1
    return _tensor(lattice, knots, u, v, w, tuple(d))


def _tensor(L, knots, u, v, w, der):
    L = np.asarray(L, np.float64)
    if L.ndim != 4 or L.shape[3] != 3:
        raise MeshError(f"lattice must be (nu, nv, nw, 3), got {L.shape}")
    u, v, w = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float), np.asarray(w, float))
    shape = u.shape
    fns = [basis_deriv if d else basis for d in der]
    Bu = fns[0](knots[0], L.shape[0], u.ravel())
    Bv = fns[1](knots[1], L.shape[1], v.ravel())
    Bw = fns[2](knots[2], L.shape[2], w.ravel())
    X = np.einsum("pi,pj,pk,ijkc->pc", Bu, Bv, Bw, L, optimize=True)
    return X.reshape(shape + (3,))
