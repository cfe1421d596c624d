"""Collision repair between the flesh's outer surface (the morphed skin) and the inner
surfaces (cranium, jaw, eyes, teeth, tongue) — §8 end.

Pure core: arrays in, arrays out.

Only the inner surface moves (the paper: "we only modify the displacements of the
interior surface"). Each inner surface lies on one side of the closed skin: the bones
*inside* its volume (in the flesh), the eyes, teeth and tongue *outside* it (in the eye
pockets and the mouth bag, which are part of the closed skin surface); the side is the
majority vote of the generalized winding number of its vertices, or given.

:func:`separate`: every sample of the inner surface (vertex, triangle centroid, edge
midpoint) must lie on its side of the skin, vertices by at least ``margin``, the other
samples by ``margin / 2`` (signed distance from libigl, sign by the fast winding number).
A violating sample's target is ``margin`` beyond its closest skin point, on the line from
that point through the sample (or along the skin normal when it sits on the skin) -- except
when the sample is across the skin and that move points out of the part (the sample is in
a flesh wall thinner than its depth, closest to the wall's far face: the upper incisors
in the lip): then it is dented along the part's own inward normal by its distance to
the skin plus the margin. A sample moves exactly by its correction when all its vertices
do, so each vertex takes the largest correction asked by any of its samples; the
corrections are spread over the inner mesh by a few Jacobi smoothing passes (so the bone
is dented smoothly, never spiked; a smoothed correction never undoes a needed one: per
vertex the larger one is kept) and repeated until no sample violates, up to ``max_iter``
passes. A vertex asked to move in opposite directions by its samples (a part wedged in
a slot narrower than itself: the upper incisors' edge between lip and gum) takes the mean
of the asks instead of the largest. Options: ``prefit`` translation passes of the whole
part first (kept while the total correction shrinks), ``max_move`` a cap on any vertex's
move (neither helps the teeth, so the step uses neither; bench/end_to_end.py compares
them). The check
(:func:`violations`) samples the same points, so a triangle whose vertices clear the skin
but whose interior crosses it is counted. Samples cannot see every crossing of two
triangle meshes (a long edge of a coarse eye passing through the skin between its
samples, or a skin edge cutting a facet of the part between two skin vertices that clear
it: finished models have such edge crossings with the eyes and the cranium,
bench/models.py counts them), so each pass also tests the edges of each surface against
the other's triangles (:func:`crossings`) and moves the vertices involved by the margin
(``edge_check``); the report gives ``edge_crossings`` before and after. Where the passes
end with something still across (a thin process of a bone straddling a thin fold of the
skin, dented from both sides), ``retract_passes`` fairs the offending vertices into the
part with the umbrella operator (:func:`retract`), kept only if fewer are left.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks import geometry

__all__ = ["signed_distance", "side_of", "violations", "separate", "retract", "Skin"]


def signed_distance(SV, SF, P, *, skin: geometry.MeshTree | None = None):
    """``(d (k,), C (k, 3), face (k,))``: signed distance (negative inside the closed
    skin), closest points and triangles. ``skin``: the skin's trees, when already built
    (the same answers)."""
    P = np.asarray(P, np.float64).reshape(-1, 3)
    if len(P) == 0:
        return np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.int64)
    d, fi, C = geometry.signed_distance(SV, SF, P) if skin is None else skin.signed_distance(P)
    return d, C, fi


def side_of(SV, SF, V, *, skin: geometry.MeshTree | None = None) -> int:
    """-1 when most of ``V`` is inside the closed skin, +1 when outside (``skin``: its
    trees, when already built)."""
    w = geometry.winding_number(SV, SF, V) if skin is None else skin.winding_number(V)
    return -1 if np.median(w) > 0.5 else 1


def _samples(V, F):
    E = np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    return np.vstack([V, V[F].mean(1), V[E].mean(1)])


class _SkinAtSamples:
    """The skin's signed distance at the samples of one inner surface (:func:`_samples`),
    remembered between calls. Each distinct sample is queried once (an edge shared by two
    triangles has one midpoint, the same bits either way round), and a sample whose
    position has not changed bit for bit since the last call keeps its answer, so a pass
    that moves a few vertices queries only the samples they carry. Exact: a point's
    answer depends on that point alone (:class:`tasks.geometry.MeshTree`)."""

    def __init__(self, skin: geometry.MeshTree, F, nv: int):
        F = np.asarray(F, np.int64)
        self.Eu, inv = geometry.edges(F, inverse=True)
        self.expand = np.concatenate([np.arange(nv + len(F)), nv + len(F) + inv])
        self.skin, self.F = skin, F
        self._key = None
        self._out = None

    def __call__(self, X):
        """``(Ps, d, C, face, dist)`` at every sample of the surface at ``X``: positions,
        signed distance, closest skin point and triangle, unsigned distance."""
        X = np.asarray(X, np.float64)
        Q = np.vstack([X, X[self.F].mean(1), X[self.Eu].mean(1)])
        key = Q.view(np.uint64)
        if self._key is None:
            out = self.skin.signed_distance(Q, unsigned=True)
            self._out = tuple(np.array(a) for a in out)
        else:
            moved = np.flatnonzero((key != self._key).any(1))
            if len(moved):
                for a, b in zip(self._out, self.skin.signed_distance(Q[moved], unsigned=True)):
                    a[moved] = b
        self._key = key.copy()
        d, fi, C, dist = (a[self.expand] for a in self._out)
        return Q[self.expand], d, C, fi, dist


def _violation_counts(d, nv: int, side: int, margin: float) -> dict:
    depth = side * -d + margin          # > 0: violation (too close or across)
    across = side * d < 0               # on the wrong side of the skin
    return {"vertices_across": int(across[:nv].sum()), "samples_across": int(across.sum()),
            "vertices_within_margin": int((depth[:nv] > 0).sum()),
            "worst_m": float(max(depth.max(), 0.0)) if len(depth) else 0.0}


def violations(SV, SF, V, F, side: int, *, margin: float = 0.0) -> dict:
    """How far an inner surface crosses to the wrong side of the skin (or comes closer
    than ``margin``): counts over vertices and over all samples (vertices, centroids,
    edge midpoints), and the worst depth (m, positive = violation)."""
    Ps = _samples(np.asarray(V, np.float64), np.asarray(F, np.int64))
    d, _, _ = signed_distance(SV, SF, Ps)
    return _violation_counts(d, len(V), side, margin)


def _sample_normals(X, F, owners):
    """Unit outward normals of the inner surface at its samples (vertices: area-weighted
    vertex normals; centroids and edge midpoints: the mean of their vertices')."""
    fn = np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]])
    VN = np.zeros_like(X)
    for i in range(3):
        np.add.at(VN, F[:, i], fn)
    out = np.vstack([VN[own].sum(1) for own in owners])
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)


def _needed(at_samples, fn, X, F, owners, req, side, margin):
    """Per sample ``(bad (s,) bool, Ds (s, 3), P (s, 3), n_across)``: the move that
    brings each violating sample to ``margin`` on its side of the skin (zero elsewhere),
    and how many samples are across the skin (``at_samples``: a :class:`_SkinAtSamples`)."""
    Ps, d, C, fi, _ = at_samples(X)
    bad = side * d < req * 0.999
    n_across = int((side * d < 0).sum())
    if not bad.any():
        return bad, np.zeros_like(Ps), Ps, n_across
    r = Ps - C
    nr = np.linalg.norm(r, axis=1, keepdims=True)
    # unit direction from the skin towards the sample's own side
    u = np.where(nr > 1e-9 * (1 + margin), r / np.maximum(nr, 1e-300) * np.sign(d)[:, None] * side,
                 side * fn[fi])
    u = np.where((np.abs(d) < 1e-12)[:, None], side * fn[fi], u)
    target = C + (float(margin) * 1.05) * u
    # a sample across a flesh wall thinner than its own depth is closest to the wall's
    # far side: the move towards it would push the part through the wall (the upper
    # incisors through the lip: the passes would never clear such a sample). There, dent
    # the part instead:
    # along its own inward normal, by the distance to the skin plus the margin (the
    # distance is a lower bound along any direction; the loop repeats).
    across = side * d < 0
    inward = -_sample_normals(X, F, owners)
    flip = across & (np.einsum("ij,ij->i", u, inward) < 0)
    if flip.any():
        target[flip] = Ps[flip] + (np.abs(d[flip]) + 1.05 * float(margin))[:, None] * inward[flip]
    return bad, np.where(bad[:, None], target - Ps, 0.0), Ps, n_across


def _unique_edges(F):
    from anatomorph.tasks.geometry import edges as _edges

    return _edges(np.asarray(F, np.int64))


def _dist_to(V, F, P):
    from anatomorph.tasks.geometry import closest_points as _closest

    return _closest(V, F, np.asarray(P, np.float64).reshape(-1, 3))[0]


def _longest_edges(V, F):
    """(m,) the longest edge of each triangle."""
    T = V[F]
    return np.linalg.norm(T - np.roll(T, 1, axis=1), axis=2).max(1)


def _reach(V, F):
    """Per vertex, the longest edge of the triangles around it: the farthest from the
    other surface it can be and still matter to :func:`crossings` (an edge through it is
    no longer; a triangle on it has no longer edge)."""
    r = np.zeros(len(V))
    Lt = _longest_edges(V, F)
    for j in range(3):
        np.maximum.at(r, F[:, j], Lt)
    return r


def _near_part(X, F, SV, reach):
    """Each skin vertex's distance to the inner surface ``(X, F)``, where it can be within
    the vertex's ``reach``; inf elsewhere. A vertex farther than its reach from the part's
    bounding box is farther still from the part, so it is not queried: the test of
    :func:`crossings` (distance <= 1.0001 x an edge length no longer than the reach)
    comes out the same (the 1.001 leaves room for rounding)."""
    lo, hi = X[F].min((0, 1)), X[F].max((0, 1))
    gap = np.linalg.norm(np.maximum(np.maximum(lo - SV, SV - hi), 0.0), axis=1)
    q = np.flatnonzero(gap <= reach * 1.001)
    out = np.full(len(SV), np.inf)
    if len(q):
        out[q] = _dist_to(X, F, SV[q])
    return out


def crossings(SV, SF, X, F, *, skin_edges=None, edges=None, near_skin=None, skin_reach=None):
    """Edge/triangle crossings between the skin and an inner surface, both ways:
    ``(inner_edge_idx, skin_tri_idx, skin_edge_idx, inner_tri_idx)`` -- inner edges that
    pass through a skin triangle, and skin edges that pass through an inner triangle (a
    coarse part's facet cut by the skin between two skin vertices that clear it: no
    sample of the part sees that one). Only edges with an end closer to the other
    surface than the edge is long can cross it; the others are not tested.
    ``near_skin``: the inner vertices' distances to the skin, when already known;
    ``skin_reach``: :func:`_reach` of the skin, when already known (the same answers)."""
    from anatomorph.tasks.geometry import segment_triangle_pairs as _seg_tri_pairs

    X = np.asarray(X, np.float64)
    E = _unique_edges(F) if edges is None else edges
    SE = _unique_edges(SF) if skin_edges is None else skin_edges
    SF = np.asarray(SF, np.int64)
    F = np.asarray(F, np.int64)
    # each vertex's distance to the other surface: an edge can only cross the other
    # surface if one of its ends is closer to it than the edge is long, and a triangle can
    # only be crossed if one of its vertices is closer to the other surface than the
    # triangle's longest edge
    near = {0: _dist_to(SV, SF, X) if near_skin is None else near_skin,
            1: _near_part(X, F, SV, _reach(SV, SF) if skin_reach is None else skin_reach)}
    out = []
    for (Va, Ea, na, Vb, Fb, nb) in ((X, E, near[0], SV, SF, near[1]), (SV, SE, near[1], X, F, near[0])):
        L = np.linalg.norm(Va[Ea[:, 0]] - Va[Ea[:, 1]], axis=1)
        cand = np.flatnonzero(np.minimum(na[Ea[:, 0]], na[Ea[:, 1]]) <= L * 1.0001)
        T = Vb[Fb]
        Lt = np.linalg.norm(T - np.roll(T, 1, axis=1), axis=2).max(1)
        tsel = np.flatnonzero(nb[Fb].min(1) <= Lt * 1.0001)
        if not len(cand) or not len(tsel):
            out += [np.zeros(0, np.int64), np.zeros(0, np.int64)]
            continue
        i, j = _seg_tri_pairs(Vb, Fb[tsel], Va[Ea[cand, 0]], Va[Ea[cand, 1]])
        out += [cand[i], tsel[j]]
    return tuple(out)


_T = np.linspace(0.0, 1.0, 9)


def _crossing_asks(SV, SF, fn, SVN, SE, X, F, E, side, margin, *, skin=None, cross=None):
    """Per inner vertex, a move to the part's side of the skin for every vertex of an
    inner edge through the skin (along the crossed skin triangle's normal) and of an
    inner triangle a skin edge passes through (along that edge's mean vertex normal),
    by the margin plus the depth of the crossing: the largest distance to the surface
    crossed of 9 points along the edge that lie on its wrong side (a skin fold or a
    long chord of a coarse cap pushed into a bone); ``(moves (n, 3), n_crossings)``.
    ``skin``: the skin's trees; ``cross``: :func:`crossings` at ``X``, when already known."""
    from anatomorph.tasks.geometry import winding_number as winding

    a, b, c, d = crossings(SV, SF, X, F, skin_edges=SE, edges=E) if cross is None else cross
    ask = np.zeros_like(X)
    if len(a):
        P = X[E[a, 0]][:, None] + _T[None, :, None] * (X[E[a, 1]] - X[E[a, 0]])[:, None]
        sd, _, _ = signed_distance(SV, SF, P.reshape(-1, 3), skin=skin)
        depth = np.maximum(-side * sd, 0.0).reshape(len(a), -1).max(1)
        u = side * fn[b]
        mag = depth + 1.05 * margin
        for j in range(2):
            ask[E[a, j]] = u * mag[:, None]
    if len(c):
        u = side * (SVN[SE[c, 0]] + SVN[SE[c, 1]])
        u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
        P = (SV[SE[c, 0]][:, None] + _T[None, :, None] * (SV[SE[c, 1]] - SV[SE[c, 0]])[:, None]).reshape(-1, 3)
        inside_part = winding(X, F, P) > 0.5
        depth = np.where(inside_part, _dist_to(X, F, P), 0.0).reshape(len(c), -1).max(1)
        mag = depth + 1.05 * margin
        for j in range(3):
            ask[F[d, j]] = u * mag[:, None]
    return ask, int(len(a) + len(c))


def _adjacency(F, n):
    E = np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    deg = np.asarray(A.sum(1)).ravel()
    return sp.diags(1.0 / np.maximum(deg, 1)) @ A


def retract(SV, SF, X, F, side: int, *, margin: float = 5e-4, passes: int = 10, W=None,
            problem: "_Problem | None" = None):
    """Fair what is still across the skin into the part: every vertex that lies across
    the skin or within ``margin / 2`` of it on its side, or on an edge / triangle of a
    crossing, moves to the mean of its neighbours (the umbrella operator), repeated up to
    ``passes`` times until nothing is across and nothing crosses. This is the fallback
    for a thin process of a part straddling a thin skin fold, which the dents of
    :func:`separate` push from both sides without converging (a process of the jaw in a
    channel of skin between the cheek and the mouth bag); a few passes move a few vertices
    a little. ``problem``: the :class:`_Problem` of this surface, whose remembered
    queries it reuses (the same answers).
    Returns ``(X_new, passes_run, (samples_across, edge_crossings))``."""
    X = np.asarray(X, np.float64).copy()
    F = np.asarray(F, np.int64)
    W = _adjacency(F, len(X)) if W is None else W
    E = _unique_edges(F) if problem is None else problem.Ein

    if problem is None:
        SE = _unique_edges(SF)

        def state(Y):
            a, _, c, d = crossings(SV, SF, Y, F, skin_edges=SE, edges=E)
            sd, _, _ = signed_distance(SV, SF, _samples(Y, F))   # vertices first (as violations)
            return sd[:len(Y)], a, d, (int((side * sd < 0).sum()), int(len(a) + len(c)))
    else:
        def state(Y):
            a, _, c, d = problem.crossings(Y)
            sd = problem.at_samples(Y)[1]
            return sd[:len(Y)], a, d, (int((side * sd < 0).sum()), int(len(a) + len(c)))

    sd, a, d, score = state(X)
    k = 0
    while k < passes and score != (0, 0):
        seed = side * sd < 0.5 * margin
        seed[E[a].ravel()] = True
        seed[F[d].ravel()] = True
        if not seed.any():
            break
        X[seed] = (W @ X)[seed]
        k += 1
        sd, a, d, score = state(X)
    return X, k, score


class Skin:
    """The skin's query trees and the per-skin arrays every inner surface's repair uses
    (face and vertex normals, edges, :func:`_reach`), built once for all the surfaces
    repaired against the same skin (:func:`separate` ``skin=``)."""

    def __init__(self, SV, SF):
        SV = np.asarray(SV, np.float64)
        SF = np.asarray(SF, np.int64)
        self.SV, self.SF = SV, SF
        self.tree = geometry.MeshTree(SV, SF)
        fn = np.cross(SV[SF[:, 1]] - SV[SF[:, 0]], SV[SF[:, 2]] - SV[SF[:, 0]])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
        self.fn = fn
        self.SE = _unique_edges(SF)
        SVN = np.zeros_like(SV)
        for i in range(3):
            np.add.at(SVN, SF[:, i], fn)
        SVN /= np.maximum(np.linalg.norm(SVN, axis=1, keepdims=True), 1e-300)
        self.SVN = SVN
        self.reach = _reach(SV, SF)


class _Problem:
    """One inner surface against the skin: the samples (vertex, centroid, edge midpoint),
    the vertices that carry each (``owners``), their required clearance (``req``), the
    skin's face normals, edges and vertex normals (for the crossing check)."""

    def __init__(self, SV, SF, V0, F, side, margin, skin: "Skin | None" = None):
        skin = Skin(SV, SF) if skin is None else skin
        self.SV, self.SF, self.V0, self.F = SV, SF, V0, F
        self.side, self.margin = side, margin
        self.Wm = _adjacency(F, len(V0))
        self.fn, self.SE, self.SVN, self.reach = skin.fn, skin.SE, skin.SVN, skin.reach
        self.tree = skin.tree
        nv = len(V0)
        E = np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        self.owners = [np.arange(nv)[:, None], F, E]
        self.req = np.concatenate([np.full(nv, float(margin)),
                                   np.full(len(F) + len(E), 0.5 * margin)])
        self.at_samples = _SkinAtSamples(skin.tree, F, nv)
        self.Ein = self.at_samples.Eu     # the unique edges (geometry.edges)
        self._cross = None

    def violations(self, X, margin: float) -> dict:
        """:func:`violations` at positions ``X``."""
        return _violation_counts(self.at_samples(X)[1], len(X), self.side, margin)

    def crossings(self, X):
        """:func:`crossings` at positions ``X`` (the last answer is remembered: the passes
        ask again at the positions they end on)."""
        X = np.asarray(X, np.float64)
        if self._cross is None or not np.array_equal(self._cross[0].view(np.uint64), X.view(np.uint64)):
            near = self.at_samples(X)[4][:len(X)]
            c = crossings(self.SV, self.SF, X, self.F, skin_edges=self.SE, edges=self.Ein,
                          near_skin=near, skin_reach=self.reach)
            self._cross = (X.copy(), c)
        return self._cross[1]

    def needed(self, X):
        """:func:`_needed` at positions ``X``."""
        return _needed(self.at_samples, self.fn, X, self.F, self.owners, self.req, self.side,
                       self.margin)

    def crossing_asks(self, X):
        """:func:`_crossing_asks` at positions ``X``."""
        return _crossing_asks(self.SV, self.SF, self.fn, self.SVN, self.SE, X, self.F,
                              self.Ein, self.side, self.margin, skin=self.tree,
                              cross=self.crossings(X))

    def n_crossings(self, X) -> int:
        """Edge/triangle crossings of the surface at ``X`` with the skin, both ways."""
        c = self.crossings(X)
        return len(c[0]) + len(c[2])


def _prefit(P: _Problem, X, prefit: int):
    """Translation pre-passes (an option): the whole part moved by the mean of the
    violating samples' corrections, kept only while the total correction needed shrinks,
    so a part set slightly off moves as a whole before any local dent (a scale term would
    shrink the part). Returns ``(X, n_passes)``."""
    n_pre = 0
    bad, Ds, _, _ = P.needed(X)
    cost = float(np.linalg.norm(Ds[bad], axis=1).sum())
    for _ in range(prefit):
        if not bad.any():
            break
        Xt = X + Ds[bad].mean(0)
        bad_t, Ds_t, _, _ = P.needed(Xt)
        cost_t = float(np.linalg.norm(Ds_t[bad_t], axis=1).sum())
        if cost_t >= cost:
            break
        X, bad, Ds, cost = Xt, bad_t, Ds_t, cost_t
        n_pre += 1
    return X, n_pre


def _vertex_moves(P: _Problem, X, bad, Ds):
    """Per vertex the move its samples ask: a sample moves exactly by its correction when
    all its vertices do, so each vertex takes the largest one; a vertex asked to move in
    opposite directions (the ridge of a part wedged in a slot narrower than itself: the
    incisors' edge between lip and gum) takes the mean of the asks instead, which keeps
    only their common part (out of the slot): the largest would drive the ridge through
    the gum."""
    nv = len(X)
    need = np.zeros_like(X)
    nn = np.zeros(nv)
    acc = np.zeros_like(X)
    cnt = np.zeros(nv)
    o = 0
    for own in P.owners:
        k = len(own)
        Dk, bk = Ds[o:o + k], bad[o:o + k]
        o += k
        idx = np.flatnonzero(bk)
        if not len(idx):
            continue
        nk = np.linalg.norm(Dk[idx], axis=1)
        order = np.argsort(nk, kind="stable")     # ascending: the largest write wins
        for j in range(own.shape[1]):
            vv, n_o, D_o = own[idx, j][order], nk[order], Dk[idx][order]
            upd = n_o > nn[vv]
            need[vv[upd]] = D_o[upd]
            np.maximum.at(nn, vv[upd], n_o[upd])
            np.add.at(acc, vv, D_o)
            np.add.at(cnt, vv, 1.0)
    mean = acc / np.maximum(cnt, 1.0)[:, None]
    conflict = np.linalg.norm(mean, axis=1) < 0.5 * nn
    need[conflict] = mean[conflict]
    return need


def _smoothed(Wm, need, smooth_passes: int):
    """Jacobi smoothing of the moves; per vertex the larger of its own needed move and
    the smoothed one is kept (a smoothed move never undoes a needed one)."""
    D = need.copy()
    for _ in range(smooth_passes):
        S = Wm @ D
        keep = np.linalg.norm(S, axis=1) > np.linalg.norm(need, axis=1)
        D = np.where(keep[:, None], S, need)
    return D


def _passes(P: _Problem, X, *, max_iter, smooth_passes, max_move, edge_check):
    """The correction passes until no sample violates and no edge crosses, up to
    ``max_iter``. Returns ``(X, iterations, converged, best)``; ``best``: ``((samples
    across, edge crossings), pass, X)`` of the best state seen (crossings counted once the
    samples are clear, else inf)."""
    it = 0
    best = None
    converged = False
    for it in range(1, max_iter + 1):
        bad, Ds, Ps, n_across = P.needed(X)
        # the edge/triangle crossings no sample sees, once the samples are all clear
        ask, n_cross = (P.crossing_asks(X) if edge_check and not bad.any() else (None, None))
        score = (n_across, np.inf if n_cross is None else n_cross)
        if best is None or score < best[0]:
            best = (score, it - 1, X.copy())
        if not bad.any() and not n_cross:
            it -= 1
            converged = True
            break
        need = _vertex_moves(P, X, bad, Ds)
        if n_cross:
            # edges through the skin that no sample sees: the vertices involved move
            # by at least the margin to the part's side (the loop repeats until none)
            na = np.linalg.norm(ask, axis=1)
            more = na > np.linalg.norm(need, axis=1)
            need[more] = ask[more]
        X = X + _smoothed(P.Wm, need, smooth_passes)
        if max_move is not None:
            # no vertex further than ``max_move`` from where it started
            R_ = X - P.V0
            nR = np.linalg.norm(R_, axis=1, keepdims=True)
            X = P.V0 + R_ * np.minimum(1.0, float(max_move) / np.maximum(nR, 1e-300))
    return X, it, converged, best


def _keep_best(P: _Problem, X, best, *, edge_check):
    """Not converged (a part wedged in a slot narrower than itself): the pass with the
    fewest samples across, then the fewest edge crossings, never one worse than where it
    started (repeated dents can run a part far off; a samples-only rule would keep a pass
    with many more edge crossings). Returns ``(X, kept_pass, crossings or None)``."""
    n_across = P.needed(X)[3]
    cr = None
    if edge_check and n_across == 0:
        cr = P.n_crossings(X)
        final = (0, cr)
    else:
        final = (n_across, np.inf)
    if best[0] < final:
        return best[2], best[1], None
    return X, None, cr


def _try_retract(P: _Problem, X, after, cr, retract_passes):
    """:func:`retract` of what is still across, kept only if it leaves fewer (samples
    across, then edge crossings). Returns ``(X, after, cr, n_passes, n_vertices)``."""
    Y, n_retract, sc = retract(P.SV, P.SF, X, P.F, P.side, margin=P.margin,
                               passes=retract_passes, W=P.Wm, problem=P)
    if sc < (after["samples_across"], cr):
        retracted = int((np.linalg.norm(Y - X, axis=1) > 0).sum())
        return Y, P.violations(Y, 0.0), sc[1], n_retract, retracted
    return X, after, cr, 0, 0


def separate(SV, SF, V, F, *, side: int | None = None, margin: float = 5e-4,
             max_iter: int = 20, smooth_passes: int = 3, prefit: int = 0,
             max_move: float | None = None, edge_check: bool = True, retract_passes: int = 0,
             skin: Skin | None = None):
    """Move the inner surface ``(V, F)`` to its side of the skin ``(SV, SF)`` by at least
    ``margin`` (module docstring). ``prefit`` > 0: up to that many translation pre-passes
    of the whole part before the local moves. ``retract_passes`` > 0: when the passes end
    with samples across or edge crossings, :func:`retract` (up to that many passes), kept
    only if it leaves fewer (samples across, then edge crossings). ``skin``: the
    :class:`Skin` of ``(SV, SF)``, to share its trees between surfaces. Returns
    ``(V_new (n, 3), report)``; the report has the violations before and after, the side,
    iterations and the largest vertex move."""
    SV = np.asarray(SV, np.float64)
    SF = np.asarray(SF, np.int64)
    V0 = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if len(V0) == 0:
        raise MeshError("inner surface has no vertices")
    skin = Skin(SV, SF) if skin is None else skin
    if side is None:
        side = side_of(SV, SF, V0, skin=skin.tree)
    P = _Problem(SV, SF, V0, F, side, margin, skin)
    before = P.violations(V0, margin)
    n_cross0 = P.n_crossings(V0)
    X, n_pre = _prefit(P, V0.copy(), prefit) if prefit else (V0.copy(), 0)
    X, it, converged, best = _passes(P, X, max_iter=max_iter, smooth_passes=smooth_passes,
                                     max_move=max_move, edge_check=edge_check)
    kept_pass = None
    cr = None          # the crossings of the returned state, when already counted
    if converged and edge_check:
        cr = 0         # the loop stopped because there were none
    if not converged and max_iter > 0:
        X, kept_pass, cr = _keep_best(P, X, best, edge_check=edge_check)
    after = P.violations(X, 0.0)
    if cr is None:
        cr = P.n_crossings(X)
    n_retract, retracted = 0, 0
    if retract_passes > 0 and (after["samples_across"] or cr):
        X, after, cr, n_retract, retracted = _try_retract(P, X, after, cr, retract_passes)
    before["edge_crossings"] = n_cross0
    after["edge_crossings"] = int(cr)
    mv = np.linalg.norm(X - V0, axis=1)
    return X, {"side": "inside" if side < 0 else "outside", "margin_m": margin,
               "before": before, "after": after, "iterations": it, "prefit_passes": n_pre,
               "converged": converged, "kept_pass": kept_pass,
               "retract_passes": n_retract, "retracted_vertices": retracted,
               "max_move_m": float(mv.max()), "moved_vertices": int((mv > 0).sum())}
