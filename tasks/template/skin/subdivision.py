"""Catmull-Clark subdivision of the HM08 quads that keeps the vertex order and the mirror.

Vertex order after one step: ``[original vertices | edge points | face points]``, so
every input vertex keeps its index; each sub-quad is split along the diagonal that maps
to itself under the mirror, so the triangle mesh is topologically symmetric too.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.template.skin.mirror import _polys_to_halfedges, mirror_faces


# ------------------------------------------------------------------ Catmull-Clark
@dataclasses.dataclass
class CCResult:
    """One Catmull-Clark step.

    Attributes
    ----------
    V : (n + e + f, 3) float64
        ``[vertex points | edge points | face points]``.
    Q : (sum of corners, 4) int64
        Sub-quads ``(v, e_next, f, e_prev)``, same orientation as the input polygons, in
        order of input polygon then corner.
    edges : (e, 2) int64
        Input vertex pair of each edge point (sorted pair, lexicographic order).
    mirror : (n + e + f,) int64 or None
        Mirror table of the output when an input one was given.
    """

    V: np.ndarray
    Q: np.ndarray
    edges: np.ndarray
    mirror: np.ndarray | None


def catmull_clark(V: np.ndarray, P: np.ndarray, mirror: np.ndarray | None = None) -> CCResult:
    """One Catmull-Clark subdivision step of a triangle/quad mesh, keeping vertex ids.

    Interior rules: face point = corner mean; edge point = mean of the two ends and the two
    face points; vertex point = ``(Q + 2 R + (n - 3) P) / n`` (Q: mean adjacent face point,
    R: mean incident edge midpoint, n: valence). Boundary rules (crease): edge point = edge
    midpoint; vertex point = ``(a + 6 P + b) / 8`` with ``a, b`` its boundary neighbours.

    Parameters
    ----------
    V : (n, 3) float64
    P : (m, 4) int64
        Polygons; triangles padded with -1 in the last column.
    mirror : (n,) int64, optional
        Mirror table; the output's is derived (edges and faces map to their mirror images).

    Returns
    -------
    CCResult
        Vertices ``[0, n)`` are the input vertices (moved), in the same order.
    """
    V = np.asarray(V, dtype=np.float64)
    P = np.asarray(P, dtype=np.int64)
    if P.ndim != 2 or P.shape[1] not in (3, 4):
        raise MeshError("catmull_clark needs (m, 3) or (m, 4) polygons")
    if P.shape[1] == 3:
        P = np.concatenate([P, np.full((len(P), 1), -1, dtype=np.int64)], axis=1)
    if len(P) == 0 or (P[:, :3] < 0).any() or P.max() >= len(V):
        raise MeshError("catmull_clark: polygon vertex index out of range")
    n, m = len(V), len(P)
    a, b, f, c, k = _polys_to_halfedges(P)
    # face points
    fp = np.zeros((m, 3))
    for j in range(P.shape[1]):
        msk = P[:, j] >= 0
        fp[msk] += V[P[msk, j]]
    fp /= k[:, None]
    # edges
    key = np.sort(np.stack([a, b], 1), axis=1)
    edges, he_edge, ecount = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    he_edge = he_edge.ravel()
    if (ecount > 2).any():
        raise MeshError(f"catmull_clark: {int((ecount > 2).sum())} non-manifold edges")
    ne = len(edges)
    bnd = ecount == 1
    fsum = np.zeros((ne, 3))
    np.add.at(fsum, he_edge, fp[f])
    mid = 0.5 * (V[edges[:, 0]] + V[edges[:, 1]])
    ep = np.where(bnd[:, None], mid, 0.25 * (V[edges[:, 0]] + V[edges[:, 1]] + fsum))
    # vertex points (interior)
    val = np.bincount(edges.ravel(), minlength=n).astype(np.float64)
    R = np.zeros((n, 3))
    np.add.at(R, edges[:, 0], mid)
    np.add.at(R, edges[:, 1], mid)
    nf = np.bincount(a, minlength=n).astype(np.float64)  # faces around a vertex
    Qs = np.zeros((n, 3))
    np.add.at(Qs, a, fp[f])
    used = val > 0
    vp = V.copy()
    nn = val[used][:, None]
    vp[used] = (Qs[used] / nf[used][:, None] + 2.0 * R[used] / nn + (nn - 3.0) * V[used]) / nn
    # boundary vertices
    be = edges[bnd]
    if len(be):
        nb = np.bincount(be.ravel(), minlength=n)
        if (nb[nb > 0] != 2).any():
            raise MeshError("catmull_clark: a boundary vertex does not have exactly two "
                            "boundary edges")
        S = np.zeros((n, 3))
        np.add.at(S, be[:, 0], V[be[:, 1]])
        np.add.at(S, be[:, 1], V[be[:, 0]])
        bv = nb > 0
        vp[bv] = 0.75 * V[bv] + 0.125 * S[bv]
    Vout = np.concatenate([vp, ep, fp])
    # sub-quads: corner c of face f -> (v_c, e(v_c, v_c+1), face point, e(v_c-1, v_c))
    hid = np.arange(len(a))
    # half-edges are sorted by (face, corner): previous half-edge of the same face
    start = np.concatenate([[0], np.cumsum(k)[:-1]])
    prev = np.where(c == 0, start[f] + k[f] - 1, hid - 1)
    Q = np.stack([a, n + he_edge, n + ne + f, n + he_edge[prev]], axis=1)
    mir = None
    if mirror is not None:
        mirror = np.asarray(mirror, dtype=np.int64)
        if mirror.shape != (n,):
            raise MeshError(f"mirror table has shape {mirror.shape}, expected ({n},)")
        me = np.sort(mirror[edges], axis=1)
        eid = _lookup_rows(edges, me)
        if (eid < 0).any():
            raise MeshError("mesh is not topologically mirror symmetric (edge without mirror)")
        fm = mirror_faces(P, mirror)
        mir = np.concatenate([mirror, n + eid, n + ne + fm])
    return CCResult(V=Vout, Q=Q, edges=edges, mirror=mir)


def _lookup_rows(table: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Index of each of ``rows`` in the lexicographically sorted unique ``table`` (-1 if absent)."""
    keys = table[:, 0] * (int(table.max()) + 1) + table[:, 1]
    q = rows[:, 0] * (int(table.max()) + 1) + rows[:, 1]
    i = np.searchsorted(keys, q)
    i = np.clip(i, 0, len(keys) - 1)
    return np.where(keys[i] == q, i, -1)


def split_quads(Q: np.ndarray) -> np.ndarray:
    """Split quads ``(a, b, c, d)`` along ``a - c`` into ``(a, b, c), (a, c, d)``.

    For Catmull-Clark sub-quads ``(v, e, f, e')`` this is the ``v - f`` diagonal, which the
    mirror maps to itself. Triangles (``d == -1``) stay.

    Returns
    -------
    (t, 3) int64, the two triangles of quad ``i`` at rows ``2 i, 2 i + 1`` when all are quads.
    """
    Q = np.asarray(Q, dtype=np.int64)
    quad = Q[:, 3] >= 0
    t1 = Q[:, [0, 1, 2]]
    t2 = Q[:, [0, 2, 3]]
    F = np.empty((len(Q) + int(quad.sum()), 3), dtype=np.int64)
    n_per = 1 + quad.astype(np.int64)
    start = np.concatenate([[0], np.cumsum(n_per)[:-1]])
    F[start] = t1
    F[start[quad] + 1] = t2[quad]
    return F
