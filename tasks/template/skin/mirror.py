"""Mirror tables of the template skin: exact symmetrization and face mirrors.

HM08 ships a vertex mirror table; carrying it through every refinement and making
``V[mirror] == V * (1, 1, -1)`` hold bitwise lets every later step rely on exact symmetry
(a left/right difference in the template would show up in every fitted model).
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.errors import MeshError

_REFLECT = np.array([1.0, 1.0, -1.0])


def symmetrize(V: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """Exactly mirror-symmetric copy of ``V`` about Z = 0.

    ``W = (V + V[mirror] * (1, 1, -1)) / 2``; vertices with ``mirror[i] == i`` get Z = 0.
    Afterwards ``W[mirror] == W * (1, 1, -1)`` holds bitwise (float addition commutes and
    the factors 1/2, -1 are exact).

    Parameters
    ----------
    V : (n, 3) float64
    mirror : (n,) int64
        An involution (``mirror[mirror] == arange(n)``).

    Returns
    -------
    (n, 3) float64
    """
    V = np.asarray(V, dtype=np.float64)
    mirror = np.asarray(mirror, dtype=np.int64)
    if mirror.shape != (len(V),):
        raise MeshError(f"mirror table has shape {mirror.shape}, expected ({len(V)},)")
    if len(V) and ((mirror < 0).any() or (mirror >= len(V)).any()
                   or (mirror[mirror] != np.arange(len(V))).any()):
        raise MeshError("mirror table is not an involution on the vertices")
    W = 0.5 * (V + V[mirror] * _REFLECT)
    W[mirror == np.arange(len(V)), 2] = 0.0
    return W


def symmetry_error(V: np.ndarray, mirror: np.ndarray) -> float:
    """``max |V[mirror] - V * (1, 1, -1)|`` (0 for an exactly symmetric mesh)."""
    if len(V) == 0:
        return 0.0
    return float(np.abs(V[mirror] - V * _REFLECT).max())


def mirror_faces(F: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """Index of the mirror image of each face, matched as vertex sets.

    Parameters
    ----------
    F : (m, k) int64
        Polygons (``-1`` padding allowed).
    mirror : (n,) int64

    Returns
    -------
    (m,) int64
        Raises :class:`MeshError` when a face has no mirror image.
    """
    F = np.asarray(F, dtype=np.int64)
    M = np.where(F >= 0, mirror[np.maximum(F, 0)], -1)
    a = np.sort(F, axis=1)
    b = np.sort(M, axis=1)
    keys, inv = np.unique(np.concatenate([a, b]), axis=0, return_inverse=True)
    inv = inv.ravel()
    ka, kb = inv[: len(F)], inv[len(F):]
    pos = np.full(len(keys), -1, dtype=np.int64)
    pos[ka] = np.arange(len(F))
    fm = pos[kb]
    if (fm < 0).any() or len(np.unique(ka)) != len(F):
        raise MeshError("mesh is not topologically mirror symmetric (a face has no mirror image)")
    return fm


# ------------------------------------------------------------------ topology helpers
def _polys_to_halfedges(P: np.ndarray):
    """Half-edges (a, b) of polygons P (m, 4) with -1 padding; also face id and corner."""
    k = (P >= 0).sum(axis=1)
    rows, cols = [], []
    for c in range(P.shape[1]):
        m = c < k
        rows.append(np.flatnonzero(m))
        cols.append(np.full(int(m.sum()), c))
    f = np.concatenate(rows)
    c = np.concatenate(cols)
    order = np.lexsort((c, f))
    f, c = f[order], c[order]
    nxt = np.where(c + 1 < k[f], c + 1, 0)
    return P[f, c], P[f, nxt], f, c, k


def edge_use_counts(F: np.ndarray) -> np.ndarray:
    """Number of faces using each undirected edge of a triangle mesh. (e,) int64."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    return np.unique(E, axis=0, return_counts=True)[1]
