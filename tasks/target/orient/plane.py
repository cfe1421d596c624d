"""Symmetry plane of a surface and its sections (orient steps 1-3).

The symmetry error of a plane is the mean distance from reflected surface samples to the
closest dense sample: zero for a mirror-symmetric surface, and it grows with the tilt and
offset of the plane, so the plane that minimises it is the left/right plane of a head.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import sample_surface as _sample_surface, surface_moments

HAND_HINT = ("supply the landmarks by hand: write OUT/<name>/landmarks.json ({\"landmarks\": "
             "{name: [x, y, z]}} in the scan's own frame and units, the 18 names of "
             "shared/DESIGN.md) and run `anatomorph rerun OUT/<name>`")


# ------------------------------------------------------------------ geometry helpers
def _areas_normals(V, F):
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    n = np.cross(b - a, c - a)
    ar = 0.5 * np.linalg.norm(n, axis=1)
    return ar, n / (2.0 * ar[:, None] + 1e-300)


def thin_shell_inertia(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Thin-shell (surface) inertia tensor about the area centroid.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    c : (3,) float64
        Area centroid.
    I : (3, 3) float64
        ``∫ (|r|² 1 - r rᵀ) dA`` with ``r`` relative to ``c`` (exact per triangle).
    area : float
    """
    c, C, A = surface_moments(V, F)
    return c, np.trace(C) * np.eye(3) - C, A


def sample_surface(V, F, n, seed=0):
    """``n`` area-weighted random points on the surface and their face normals."""
    P, N, _ = _sample_faces(V, F, n, seed)
    return P, N


def _reflect(P, p0, n):
    d = (P - p0) @ n
    return P - 2.0 * d[:, None] * n


def symmetry_error(P: np.ndarray, tree: cKDTree, point: np.ndarray, normal: np.ndarray,
                   *, normals: np.ndarray | None = None) -> float:
    """Mean distance from the reflection of ``P`` (k, 3) across the plane (point, normal)
    to the closest point of ``tree`` (dense surface samples). With ``normals`` (the samples'
    normals), the point-to-plane distance to the closest sample (smooth; for refinement)."""
    n = normal / np.linalg.norm(normal)
    Q = _reflect(P, point, n)
    d, i = tree.query(Q)
    if normals is None:
        return float(d.mean())
    return float(np.abs(np.einsum("ij,ij->i", Q - tree.data[i], normals[i])).mean())


def _fibonacci_hemisphere(k):
    i = np.arange(k) + 0.5
    z = i / k  # z in (0, 1]
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def _angles_to_normal(n0, u, w, a, b):
    n = n0 + a * u + b * w
    return n / np.linalg.norm(n)


def _basis(n):
    t = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(n, t)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


# ------------------------------------------------------------------ plane section
def plane_section(V: np.ndarray, F: np.ndarray, point: np.ndarray, normal: np.ndarray):
    """Loops of the intersection of the surface with a plane.

    Returns
    -------
    list of (k, 3) float64
        Polylines, longest first; closed loops do not repeat their first point.
    list of bool
        Whether each is closed.
    """
    n = normal / np.linalg.norm(normal)
    d = (V - point) @ n
    scale = np.abs(d).max() + 1e-300
    d = np.where(np.abs(d) < 1e-12 * scale, 1e-12 * scale, d)  # nothing exactly on the plane
    s = d[F] > 0
    cross = s.any(1) & ~s.all(1)
    Fc = F[cross]
    if len(Fc) == 0:
        return [], []
    E = np.stack([Fc[:, [0, 1]], Fc[:, [1, 2]], Fc[:, [2, 0]]], 1)  # (k, 3, 2)
    ec = (d[E[..., 0]] > 0) != (d[E[..., 1]] > 0)  # exactly two per face
    Es = np.sort(E, axis=2)
    key = Es[..., 0].astype(np.int64) * (len(V) + 1) + Es[..., 1]
    segs = key[ec].reshape(-1, 2)
    uk, inv = np.unique(segs, return_inverse=True)
    inv = inv.reshape(-1, 2)
    ea, eb = uk // (len(V) + 1), uk % (len(V) + 1)
    t = (d[ea] / (d[ea] - d[eb]))[:, None]
    X = V[ea] + t * (V[eb] - V[ea])
    # adjacency: node -> up to two segments
    adj: dict[int, list[int]] = {}
    for si, (p, q) in enumerate(inv.tolist()):
        adj.setdefault(p, []).append(q)
        adj.setdefault(q, []).append(p)
    seen = np.zeros(len(uk), bool)
    loops, closed = [], []
    # start open chains at degree-1 nodes first, then loops
    order = sorted(adj, key=lambda k: (len(adj[k]) != 1, k))
    for st in order:
        if seen[st]:
            continue
        chain = [st]
        seen[st] = True
        prev, cur = -1, st
        is_closed = False
        while True:
            nxt = [q for q in adj[cur] if q != prev and (not seen[q] or (q == st and len(chain) > 2))]
            if not nxt:
                break
            q = nxt[0]
            if q == st:
                is_closed = True
                break
            seen[q] = True
            chain.append(q)
            prev, cur = cur, q
        loops.append(X[chain])
        closed.append(is_closed)
    L = [np.linalg.norm(np.diff(np.vstack([p, p[:1]]) if c else p, axis=0), axis=1).sum()
         for p, c in zip(loops, closed)]
    o = np.argsort(-np.asarray(L), kind="stable")
    return [loops[i] for i in o], [closed[i] for i in o]


def _resample(P, closed, n):
    Q = np.vstack([P, P[:1]]) if closed else P
    seg = np.linalg.norm(np.diff(Q, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    t = np.linspace(0, s[-1], n, endpoint=not closed)
    return np.stack([np.interp(t, s, Q[:, k]) for k in range(3)], 1), s[-1]


def profile_loop(V, F, point, normal, *, n=1200):
    """The largest section loop of the plane, resampled to ``n`` points by arc length."""
    loops, closed = plane_section(V, F, point, normal)
    if not loops:
        raise MeshError("the symmetry plane does not cut the mesh; " + HAND_HINT)
    P, length = _resample(loops[0], closed[0], n)
    return P, bool(closed[0]), length



def _sample_faces(V, F, n, seed=0):
    """``n`` area-weighted random points on the surface, their face normals and faces."""
    P, fi = _sample_surface(V, F, n, seed)
    return P, _areas_normals(V, F)[1][fi], fi



# ------------------------------------------------------------------ steps 1-2: the plane
def _polish_plane(Pq, tree, diag, n0, p0):
    """Nelder-Mead on the symmetry error of the plane through ``p0`` with normal near
    ``n0`` (two tilts and the offset along the normal): (normal, point, error)."""
    u, w = _basis(n0)
    f = lambda x: symmetry_error(Pq, tree, p0 + x[2] * diag * n0,  # noqa: E731
                                 _angles_to_normal(n0, u, w, x[0], x[1])) / diag
    res = minimize(f, np.zeros(3), method="Nelder-Mead",
                   options={"initial_simplex": np.array([[0, 0, 0], [0.06, 0, 0],
                                                         [0, 0.06, 0], [0, 0, 0.015]]),
                            "xatol": 3e-4, "fatol": 1e-7, "maxiter": 200})
    x = res.x
    return _angles_to_normal(n0, u, w, x[0], x[1]), p0 + x[2] * diag * n0, float(res.fun)


def find_symmetry_plane(c, evec, tree, Pq, Pscan, diag, *, n_directions, max_symmetry_error,
                        ambiguity_ratio):
    """The best symmetry plane: the inertia axes ``evec`` and ``n_directions`` hemisphere
    directions through the centroid ``c`` scored on ``Pscan``, the best three distinct
    ones (more than 20° apart) polished on ``Pq``. Returns ``(normal, point, error,
    error of the best plane more than 25° away)``; MeshError when the best error is above
    ``max_symmetry_error`` or a far plane is within ``ambiguity_ratio`` of it (no unique
    plane: a sphere, a cube, a cylinder)."""
    cands = np.vstack([evec.T, _fibonacci_hemisphere(n_directions)])
    dP = (Pscan - c) @ cands.T  # (k, d)
    Q = Pscan[None, :, :] - 2.0 * dP.T[:, :, None] * cands[:, None, :]
    dist, _ = tree.query(Q.reshape(-1, 3))
    errs = dist.reshape(len(cands), -1).mean(1) / diag
    order = np.argsort(errs, kind="stable")
    polished = []
    for j in order:
        n0 = cands[j]
        if any(abs(n0 @ q[0]) > np.cos(np.radians(20)) for q in polished):
            continue
        polished.append(_polish_plane(Pq, tree, diag, n0, c))
        if len(polished) >= 3:
            break
    polished.sort(key=lambda q: q[2])
    n_sym, p_sym, e_sym = polished[0]
    # the best other local minimum (polished plane) far from the winner
    others = [q[2] for q in polished[1:] if abs(q[0] @ n_sym) < np.cos(np.radians(25))]
    e_second = min(others) if others else np.inf
    if e_sym > max_symmetry_error:
        raise MeshError(f"no left/right symmetry plane found (best symmetry error "
                        f"{100 * e_sym:.1f} % of the size); " + HAND_HINT)
    if e_second < ambiguity_ratio * e_sym:
        raise MeshError("no unique left/right symmetry plane (planes far apart fit equally "
                        f"well: errors {100 * e_sym:.2f} % and {100 * e_second:.2f} % of the "
                        "size); " + HAND_HINT)
    return n_sym, p_sym, e_sym, e_second


def refine_plane(V, Rf, origin, c, tree, Sn, diag, *, seed):
    """Step 5: the 3-DOF refinement (two tilts, the offset) of the point-to-plane symmetry
    error of the vertices in the forward 30 % of the box and within ±20 % of its height
    (the nose and cheeks: the most symmetric, least posed part of a head). Returns the
    refined ``(point, normal)`` (the point is the centroid projected onto the plane), or
    None when the region holds too few vertices."""
    X, Y, Z = Rf
    L = (V - origin) @ Rf.T
    lo, hi = L.min(0), L.max(0)
    m = (L[:, 0] >= hi[0] - 0.3 * (hi[0] - lo[0])) & (np.abs(L[:, 1]) <= 0.2 * (hi[1] - lo[1]))
    reg = V[m]
    if len(reg) > 3000:
        reg = reg[np.random.default_rng(seed + 2).choice(len(reg), 3000, replace=False)]
    if len(reg) < 30:
        return None

    def f(x):
        n = _angles_to_normal(Z, X, Y, x[0], x[1])
        return symmetry_error(reg, tree, origin + x[2] * diag * Z, n, normals=Sn) / diag
    res = minimize(f, np.zeros(3), method="Nelder-Mead",
                   options={"initial_simplex": np.array([[0, 0, 0], [0.03, 0, 0],
                                                         [0, 0.03, 0], [0, 0, 0.01]]),
                            "xatol": 1e-5, "fatol": 1e-10, "maxiter": 300})
    n_new = _angles_to_normal(Z, X, Y, res.x[0], res.x[1])
    p_new = origin + res.x[2] * diag * Z
    return c - ((c - p_new) @ n_new) * n_new, n_new
