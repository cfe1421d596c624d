"""Collision repair between the flesh's outer surface (the morphed skin) and the inner
surfaces (cranium, jaw, eyes, teeth, tongue) — §8 end, issue 6 item 2.

Pure core: arrays in, arrays out.

Only the inner surface moves (the paper: "we only modify the displacements of the
interior surface"). Each inner surface lies on one side of the closed skin: the bones
*inside* its volume (in the flesh), the eyes, teeth and tongue *outside* it (in the eye
pockets and the mouth bag, which are part of the closed skin surface); the side is the
majority vote of the generalized winding number of its vertices, or given.

:func:`separate`: every vertex must lie on its side of the skin by at least ``margin``
(signed distance from libigl, sign by the fast winding number). A violating vertex is
moved along the line from its closest skin point through itself (or along the skin
normal when it sits on the skin) to ``margin`` on its side; the corrections are spread
over the inner mesh by a few Jacobi smoothing passes (so the bone is dented smoothly,
never spiked; a smoothed correction never undoes a needed one: per vertex the larger
one along its own direction is kept) and repeated until no vertex violates; then, if a triangle's centroid or an edge midpoint
is still closer than ``margin / 2`` (or across), the margin of its vertices is doubled
(at most 8x) and the loop goes on, up to ``max_iter`` passes in all. The check
(:func:`violations`) also samples each triangle's centroid and edge midpoints, so a
triangle whose vertices clear the skin but whose interior crosses it is counted.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from tasks.errors import MeshError

__all__ = ["signed_distance", "side_of", "violations", "separate"]


def signed_distance(SV, SF, P):
    """``(d (k,), C (k, 3), face (k,))``: signed distance (negative inside the closed
    skin), closest points and triangles."""
    import igl

    P = np.ascontiguousarray(np.asarray(P, np.float64).reshape(-1, 3))
    if len(P) == 0:
        return np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.int64)
    d, fi, C, _ = igl.signed_distance(P, np.ascontiguousarray(SV, np.float64),
                                      np.ascontiguousarray(SF, np.int64),
                                      sign_type=igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)
    return np.asarray(d), np.asarray(C), np.asarray(fi, np.int64)


def side_of(SV, SF, V) -> int:
    """-1 when most of ``V`` is inside the closed skin, +1 when outside."""
    import igl

    w = np.asarray(igl.fast_winding_number(np.ascontiguousarray(SV, np.float64),
                                           np.ascontiguousarray(SF, np.int64),
                                           np.ascontiguousarray(V, np.float64)))
    return -1 if np.median(w) > 0.5 else 1


def _samples(V, F):
    E = np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    return np.vstack([V, V[F].mean(1), V[E].mean(1)])


def violations(SV, SF, V, F, side: int, *, margin: float = 0.0) -> dict:
    """How far an inner surface crosses to the wrong side of the skin (or comes closer
    than ``margin``): counts over vertices and over all samples (vertices, centroids,
    edge midpoints), and the worst depth (m, positive = violation)."""
    Ps = _samples(np.asarray(V, np.float64), np.asarray(F, np.int64))
    d, _, _ = signed_distance(SV, SF, Ps)
    depth = side * -d + margin          # > 0: violation (too close or across)
    across = side * d < 0               # on the wrong side of the skin
    nv = len(V)
    return {"vertices_across": int(across[:nv].sum()), "samples_across": int(across.sum()),
            "vertices_within_margin": int((depth[:nv] > 0).sum()),
            "worst_m": float(max(depth.max(), 0.0)) if len(depth) else 0.0}


def _adjacency(F, n):
    E = np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    deg = np.asarray(A.sum(1)).ravel()
    return sp.diags(1.0 / np.maximum(deg, 1)) @ A


def separate(SV, SF, V, F, *, side: int | None = None, margin: float = 5e-4,
             max_iter: int = 20, smooth_passes: int = 3):
    """Move the inner surface ``(V, F)`` to its side of the skin ``(SV, SF)`` by at least
    ``margin`` (module docstring). Returns ``(V_new (n, 3), report)``; the report has the
    violations before and after, the side, iterations and the largest vertex move."""
    SV = np.asarray(SV, np.float64)
    SF = np.asarray(SF, np.int64)
    V0 = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if len(V0) == 0:
        raise MeshError("inner surface has no vertices")
    if side is None:
        side = side_of(SV, SF, V0)
    before = violations(SV, SF, V0, F, side, margin=margin)
    Wm = _adjacency(F, len(V0))
    fn = np.cross(SV[SF[:, 1]] - SV[SF[:, 0]], SV[SF[:, 2]] - SV[SF[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    X = V0.copy()
    mv = np.full(len(X), float(margin))   # per-vertex margin, raised where a triangle's
    it = 0                                # interior still crosses (checked at samples)
    E = np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    for it in range(1, max_iter + 1):
        d, C, fi = signed_distance(SV, SF, X)
        bad = side * d < mv * 0.999
        if not bad.any():
            # vertices clear: do the triangles' centroids and edge midpoints clear too?
            dc, _, _ = signed_distance(SV, SF, np.vstack([X[F].mean(1), X[E].mean(1)]))
            bs = side * dc < 0.5 * margin
            if not bs.any():
                it -= 1
                break
            nf = len(F)
            verts = np.unique(np.concatenate([F[bs[:nf]].ravel(), E[bs[nf:]].ravel()]))
            mv[verts] = np.minimum(mv[verts] * 2.0, 8.0 * margin)   # at most 8x the margin
            bad = side * d < mv * 0.999
        r = X - C
        nr = np.linalg.norm(r, axis=1, keepdims=True)
        # unit direction from the skin towards the vertex's own side
        u = np.where(nr > 1e-9 * (1 + margin), r / np.maximum(nr, 1e-300) * np.sign(d)[:, None] * side,
                     side * fn[fi])
        u = np.where((np.abs(d) < 1e-12)[:, None], side * fn[fi], u)
        target = C + (mv[:, None] * 1.05) * u
        D = np.zeros_like(X)
        D[bad] = target[bad] - X[bad]
        need = D.copy()
        for _ in range(smooth_passes):
            S = Wm @ D
            # keep, per vertex, the larger of its own needed move and the smoothed one
            keep = np.linalg.norm(S, axis=1) > np.linalg.norm(need, axis=1)
            D = np.where(keep[:, None], S, need)
        X = X + D
    after = violations(SV, SF, X, F, side, margin=0.0)
    return X, {"side": "inside" if side < 0 else "outside", "margin_m": margin,
               "before": before, "after": after, "iterations": it,
               "max_move_m": float(np.linalg.norm(X - V0, axis=1).max()),
               "moved_vertices": int((np.linalg.norm(X - V0, axis=1) > 0).sum())}
