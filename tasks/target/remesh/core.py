"""Remeshing of the morphed flesh (§9): open, re-tetrahedralize, close, relax.

Pure core: arrays in, arrays out.

The volume morph keeps the template's tet connectivity, so thin features (ears, lips,
eyelids) come out with inverted tets and slivers. The flesh is rebuilt from its surfaces:

1. **Open** (optional, :func:`open_flesh`): when the target's mouth / eyes are closed the
   lips or eyelids may touch, and the re-tetrahedralization (whose envelope lets the
   output boundary move by ``epsilon``) could fuse them. A quasistatic mass-spring system
   on the morphed tets (edge springs + tet altitude springs, :class:`Springs`, solved by
   local-global iterations, :func:`relax`) opens them: the jaw-bound nodes are rotated
   about the joint axis by a small angle (the cranium-bound nodes stay), and the springs
   inside an eyelid region may get shorter rest lengths (``shrink``). The eyelids are
   lifted apart (:func:`lid_push`): the skin vertices of ``lid_region`` at fusion risk
   and the skin facing them across the gap (:func:`facing_partners`) move by a small displacement (along ``lid_axis``, the up direction, or against their
   normal: the upper lid up, the lower lid down), extended harmonically over the rest of
   the region on the skin; the old tets' boundary nodes next to the moved skin are
   Dirichlet nodes of the same spring solve, and the opened skin takes the displacement
   exactly in the region (closed again exactly by the skin binding, step 3).
2. **Re-tetrahedralize** (:func:`remesh`): the skin (the morphed skin, moved by the
   opening displacement carried from the tets) and the bones (cranium; jaw rotated) are
   meshed anew by :func:`tasks.template.tets.core.flesh_tets` (fTetWild, sliver peeling,
   boundary labels, skin and bone bindings). Labels and bindings come from that call:
   the skin keeps the template's topology, so ``skin_face`` / ``skin_bary`` are valid for
   the closed skin too.
3. **Close**: skin-bound nodes go to their bound point on the closed skin, jaw nodes
   are rotated back exactly, cranium nodes stay; every other node
   moves by the inverse opening displacement interpolated in the opened old tets.
4. **Relax** the interior with the boundary fixed (mass-spring, rest lengths of the new
   opened mesh, which fTetWild made well shaped).
   Tets that closing flattens or inverts (and slivers) on the boundary are peeled
   (:func:`peel_bad`), the boundary relabelled and rebound. What is still under
   ``min_dihedral_deg`` (tets with no free node, e.g. four skin nodes at the lips) is
   repaired locally (:mod:`tasks.target.remesh.repair`: edge removal / flips, boundary nodes slid
   along their own surface), and :func:`remesh` re-runs fTetWild (bounded, deterministic
   settings) or fails loudly when a tet is still under the threshold: the result has 0
   inverted tets and every minimum dihedral angle >= ``min_dihedral_deg``.
5. Per-tet data of the old tets (muscle ids, weights, fibres) is carried to each new tet
   from the old tet containing its centroid (nearest when none).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks import geometry
from anatomorph.tasks.template.tets import core as tets_core
from anatomorph.tasks.geometry import vertex_normals

__all__ = ["Springs", "springs", "relax", "rotation_about", "locate_bary", "interpolate",
           "open_flesh", "lid_push", "vertex_normals", "improve_quality", "facing_partners", "fusion_risk", "RemeshResult", "remesh", "LABEL_EARS"]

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


def lid_push(TV, TT, SV, SF, lift, delta: float, *, region=None, exclude_nodes=(),
             taper: float = 0.0, axis=None, max_fold_deg: float | None = 60.0,
             fold_iters: int = 6, fold_min_altitude: float = 0.3):
    """Eyelid opening constraints: the skin vertices ``lift`` (bool (n_s,), those at fusion
    risk in the eyelid region) move by ``-delta`` along their outward normal (two lids
    facing each other across a closed slit move apart, ``2 delta`` wider). With
    ``region`` (bool (n_s,), containing ``lift``) that push is extended harmonically
    over the region's other vertices on the skin's edge graph (zero on the region's
    border), so each lid moves as a whole (the two lids' pushes do not mix: they are
    apart on the skin). The Dirichlet nodes for the spring solve are the boundary nodes
    of the old tets ``(TV, TT)`` (not ``exclude_nodes``, e.g. bone nodes) within ``4
    delta`` of a moved skin vertex, with the displacement of their nearest skin vertex.
    With ``taper > 0`` the push is scaled by ``min(1, d / (taper delta))``, ``d`` the
    distance to the nearest skin vertex not lifted. With ``axis`` (3,) (the head's up
    direction) every lifted vertex moves by ``delta`` along ``+axis`` or ``-axis`` (the
    side its normal faces away from: the upper lid up, the lower lid down) instead of
    along its own normal, and lifted vertices whose normal is within 17 degrees of
    perpendicular to ``axis`` are left to the harmonic extension (normals vary fast
    over a lid margin; pushing each vertex along its own normal was measured to fold
    the skin on HM08 head 1). With ``max_fold_deg``: where a skin triangle of the opened
    skin turns by more than that against the closed one (a fold), the push of the lifted
    vertices within two rings of it is halved, up to ``fold_iters`` times; only triangles
    whose smallest altitude is at least ``fold_min_altitude`` times ``delta`` count (a
    sliver of the lid margin, 0.2 mm across, turns by 60-170 degrees under any push that
    varies over it: on HM08 head 7006 all 40 folds were such slivers, and halving the
    push around them left the lids 0.35 mm apart instead of 1.4 mm). Returns
    ``(nodes (k,), node_disp (k, 3), skin_disp (n_s, 3))`` (zero off ``region``)."""
    from scipy.spatial import cKDTree

    SV = np.asarray(SV, np.float64)
    SF = np.asarray(SF, np.int64)
    lift = np.asarray(lift, bool)
    D = np.zeros_like(SV)
    if not lift.any() or delta <= 0:
        return np.zeros(0, np.int64), np.zeros((0, 3)), D
    N = vertex_normals(SV, SF)
    if axis is not None:
        a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
        c = N @ a
        lift = lift & (np.abs(c) > 0.3)
        if not lift.any():
            return np.zeros(0, np.int64), np.zeros((0, 3)), D
        D[lift] = -float(delta) * np.sign(c[lift])[:, None] * a
    else:
        D[lift] = -float(delta) * N[lift]
    if taper > 0 and (~lift).any():
        # optional fade-out towards the ends of the lifted region (off by default: on the
        # HM08 lids the margin's own non-lifted vertices are < 1 mm away, so this taper
        # all but cancels the push)
        d, _ = cKDTree(SV[~lift]).query(SV[lift])
        D[lift] *= np.clip(d / (taper * float(delta)), 0.0, 1.0)[:, None]
    moved = lift.copy()
    D0 = D.copy()
    n = len(SV)
    E = np.unique(np.sort(SF[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    A = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n)).tocsr()
    A = (A + A.T).tocsr()
    lu = fi = ci = Lap = None
    if region is not None:
        region = np.asarray(region, bool) | lift
        free = region & ~lift
        moved = region
        if free.any():
            from scipy.sparse.linalg import splu

            Lap = (sp.diags(np.asarray(A.sum(1)).ravel()) - A).tocsr()
            fi = np.flatnonzero(free)
            ci = np.flatnonzero(~free)
            lu = splu(Lap[fi][:, fi].tocsc())

    def face_normals(X):
        nf = np.cross(X[SF[:, 1]] - X[SF[:, 0]], X[SF[:, 2]] - X[SF[:, 0]])
        return nf / np.maximum(np.linalg.norm(nf, axis=1, keepdims=True), 1e-300)

    N0 = face_normals(SV)
    T0 = SV[SF]
    alt = (np.linalg.norm(np.cross(T0[:, 1] - T0[:, 0], T0[:, 2] - T0[:, 0]), axis=1)
           / np.maximum(np.linalg.norm(T0 - np.roll(T0, 1, axis=1), axis=2).max(1), 1e-300))
    counts = alt >= float(fold_min_altitude) * float(delta)
    scale = np.ones(n)
    for _ in range(fold_iters + 1):
        D = D0 * scale[:, None]
        if lu is not None:
            rhs = -(Lap[fi][:, ci] @ D[ci])
            D[fi] = np.column_stack([lu.solve(np.ascontiguousarray(rhs[:, k])) for k in range(3)])
        if max_fold_deg is None:
            break
        # the opened skin must not fold: where a triangle turns by more than
        # ``max_fold_deg`` (a lid crease pushed 1.5 mm next to skin that hardly moves,
        # measured on HM08 head 1), the push of the lifted vertices around it is halved
        bad = counts & (np.einsum("ij,ij->i", N0, face_normals(SV + D))
                        < np.cos(np.deg2rad(max_fold_deg)))
        if not bad.any():
            break
        bv = np.zeros(n, bool)
        bv[SF[bad].ravel()] = True
        for _ in range(2):
            bv = bv | (A @ bv.astype(np.float64) > 0)
        scale[bv & lift] *= 0.5
    TT = np.asarray(TT, np.int64)
    BF, _, _ = tets_core.boundary_faces(TT)
    bn = np.setdiff1d(np.unique(BF.ravel()), np.asarray(exclude_nodes, np.int64))
    mi = np.flatnonzero(moved)
    d, j = cKDTree(SV[mi]).query(np.asarray(TV, np.float64)[bn])
    ok = d < 4.0 * float(delta)
    return bn[ok], D[mi[j[ok]]], D


def fusion_risk(SV, SF, gap: float) -> np.ndarray:
    """Skin vertices facing another part of the skin across less than ``gap`` of outside
    space (closed lips, eyelids): the point ``gap`` out along the vertex normal lies
    inside the closed skin again. Returns ``(n,) bool``."""
    SV = np.asarray(SV, np.float64)
    VN = vertex_normals(SV, SF)
    return tets_core.winding(SV, SF, SV + gap * VN) > 0.5


def facing_partners(SV, SF, idx, gap: float, *, iters: int = 14, min_facing: float = 0.2):
    """The skin across the gap from the vertices ``idx``: for each whose outward normal ray
    re-enters the skin within ``gap`` (found by bisection of the winding number along
    the ray), the three vertices of the skin triangle it re-enters through, when that
    triangle faces back (its normal against the ray's by more than ``min_facing``).
    :func:`fusion_risk` is one-sided: across an eyelid slit the facing lid's own normals
    often miss the other lid (measured on HM08 head 1: none of the 22 lid vertices at risk
    had a facing vertex at risk), so lifting only the vertices at risk moved one lid.
    Returns ``(n_s,) bool``."""
    SV = np.asarray(SV, np.float64)
    SF = np.asarray(SF, np.int64)
    out = np.zeros(len(SV), bool)
    idx = np.asarray(idx, np.int64)
    if not len(idx) or gap <= 0:
        return out
    N = vertex_normals(SV, SF)
    P0, n = SV[idx], N[idx]
    lo = np.full(len(idx), 1e-3 * gap)
    hi = np.full(len(idx), float(gap))
    ok = tets_core.winding(SV, SF, P0 + hi[:, None] * n) > 0.5
    ok &= tets_core.winding(SV, SF, P0 + lo[:, None] * n) < 0.5
    if not ok.any():
        return out
    P0, n, lo, hi = P0[ok], n[ok], lo[ok], hi[ok]
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        w = tets_core.winding(SV, SF, P0 + mid[:, None] * n) > 0.5
        hi = np.where(w, mid, hi)
        lo = np.where(w, lo, mid)
    _, fi, _ = geometry.closest_points(SV, SF, P0 + hi[:, None] * n)
    fn = np.cross(SV[SF[fi, 1]] - SV[SF[fi, 0]], SV[SF[fi, 2]] - SV[SF[fi, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    face = np.einsum("ij,ij->i", fn, n) < -min_facing
    out[SF[fi[face]].ravel()] = True
    return out


#: the widest lid / lip gap looked at (m, canonical): skin facing skin across less
#: than this along its normal is a closed slit (bench/models.py measures the same gaps)
GAP_M = 3e-3
#: points along a gap segment tested for flesh (the 5 % at either end excluded)
GAP_SAMPLES = np.linspace(0.05, 0.95, 19)


def facing_gaps(SV, SF, at):
    """For the skin vertices ``at``: the distance along the outward normal to the first
    skin triangle that faces back (the other lip or lid; inf where none), and the vertex
    normals ``(g (k,), N (n, 3))``."""
    import trimesh

    SV = np.asarray(SV, np.float64)
    SF = np.asarray(SF, np.int64)
    N = vertex_normals(SV, SF)
    g = np.full(len(at), np.inf)
    if not len(at):
        return g, N
    m = trimesh.Trimesh(SV, SF, process=False)
    loc, ri, ti = m.ray.intersects_location(SV[at] + 1e-7 * N[at], N[at], multiple_hits=True)
    for k in range(len(at)):
        s = np.flatnonzero(ri == k)
        d = np.linalg.norm(loc[s] - SV[at[k]], axis=1)
        ok = (d > 1e-6) & (m.face_normals[ti[s]] @ N[at[k]] < -0.2)
        if ok.any():
            g[k] = d[ok].min()
    return g, N


def gap_probes(SV, SF, region, gap: float = GAP_M):
    """Skin vertices in ``region`` facing other skin within ``gap`` along their normal
    (a closed lid or lip slit): the gaps as segments from the vertex to the facing skin,
    ``(start (k, 3), end (k, 3))``. Every point strictly inside a segment is outside
    the closed skin: in the air of the slit."""
    SV = np.asarray(SV, np.float64)
    at = np.flatnonzero(np.asarray(region, bool) & fusion_risk(SV, SF, gap))
    g, N = facing_gaps(SV, SF, at)
    sel = g < gap
    return SV[at[sel]], SV[at[sel]] + g[sel, None] * N[at[sel]]


def _gap_points(start, end):
    t = GAP_SAMPLES[None, :, None]
    return (start[:, None, :] * (1.0 - t) + end[:, None, :] * t).reshape(-1, 3)


def _containing_pairs(TV, TT, P, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Exact point-in-tet: the ``(point, tet)`` index pairs with the point inside the tet
    (barycentric coordinates all > ``tol``); candidates from the tets' bounding spheres."""
    from scipy.spatial import cKDTree

    TV = np.asarray(TV, np.float64)
    TT = np.asarray(TT, np.int64)
    P = np.asarray(P, np.float64).reshape(-1, 3)
    none = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if not len(P) or not len(TT):
        return none
    A = TV[TT]
    C = A.mean(1)
    R = np.linalg.norm(A - C[:, None], axis=2).max(1)
    cand = cKDTree(P).query_ball_point(C, R * (1 + 1e-9))
    ti = np.repeat(np.arange(len(TT)), [len(c) for c in cand])
    if not len(ti):
        return none
    pi = np.concatenate([np.asarray(c, np.int64) for c in cand if len(c)])
    D = np.stack([A[ti, 1] - A[ti, 0], A[ti, 2] - A[ti, 0], A[ti, 3] - A[ti, 0]], axis=-1)
    det = np.linalg.det(D)
    ok = np.abs(det) > 1e-30
    lam = np.zeros((len(ti), 3))
    lam[ok] = np.linalg.solve(D[ok], (P[pi[ok]] - A[ti[ok], 0])[..., None])[..., 0]
    b = np.column_stack([1.0 - lam.sum(1), lam])
    hit = ok & (b.min(1) > tol)
    return pi[hit], ti[hit]


def tets_containing(TV, TT, P, *, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Exact point-in-tet for every pair: ``(inside (p,) bool, tet_has (t,) bool)`` -- the
    points ``P`` inside some tet (barycentric coordinates all > ``tol``) and the tets that
    contain one of them. (:func:`locate_bary` looks only among the 16 tets with the
    nearest centroids, which can miss a point in a long tet.)"""
    P = np.asarray(P, np.float64).reshape(-1, 3)
    pi, ti = _containing_pairs(TV, TT, P, tol)
    ins = np.zeros(len(P), bool)
    has = np.zeros(len(TT), bool)
    ins[pi] = True
    has[ti] = True
    return ins, has


def gap_hits(TV, TT, start, end):
    """The gap segments ``(start, end)`` (:func:`gap_probes`) against the tets, once:
    ``(covered (k,), bridged (k,), tets_of(sel) -> (t,) bool)``. A segment is covered when
    its middle point lies in a tet and bridged when every one of :data:`GAP_SAMPLES`
    along it does (flesh spans the whole gap: the two lips or lids are joined there);
    ``tets_of(sel)`` gives the tets that contain a sample of the segments ``sel`` (bool
    (k,); None: all), the flesh in those gaps' air. Exact point-in-tet
    (:func:`tets_containing`). A gap narrower than twice fTetWild's envelope (~1.5 mm)
    can be covered at its middle by the flesh of one side bulging into it (on the
    creature, mouth gaps of 0.9-1.7 mm covered under 0.5 mm deep) without being bridged."""
    k, n_s = len(start), len(GAP_SAMPLES)
    pi, ti = _containing_pairs(TV, TT, _gap_points(start, end)) if k else (
        np.zeros(0, np.int64), np.zeros(0, np.int64))
    ins = np.zeros(k * n_s, bool)
    ins[pi] = True
    ins = ins.reshape(k, n_s)

    def tets_of(sel=None):
        out = np.zeros(len(TT), bool)
        out[ti if sel is None else ti[np.asarray(sel, bool)[pi // n_s]]] = True
        return out

    return ins[:, n_s // 2], ins.all(1), tets_of


def gap_state(TV, TT, start, end):
    """``(covered (k,) bool, bridged (k,) bool)`` per gap segment (:func:`gap_hits`)."""
    return gap_hits(TV, TT, start, end)[:2]


def gap_tets(TV, TT, start, end) -> np.ndarray:
    """``(t,) bool``: the tets that reach into the air of the gap segments ``(start,
    end)`` (:func:`gap_probes`): they contain one of its :data:`GAP_SAMPLES` points. Such
    a tet is flesh outside the closed skin, between two lids or lips; where the tets of
    both sides meet in it, the slit is bridged."""
    return gap_hits(TV, TT, start, end)[2]()


def tet_components(TT) -> np.ndarray:
    """``(t,) int``: the connected component of each tet (tets joined through shared
    faces), 0 the largest."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    TT = np.asarray(TT, np.int64)
    if not len(TT):
        return np.zeros(0, np.int64)
    key = np.sort(TT[:, geometry.TET_FACES].reshape(-1, 3), axis=1)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    owner = np.repeat(np.arange(len(TT)), 4)
    order = np.argsort(inv, kind="stable")
    a, b = order[:-1], order[1:]
    same = inv[a] == inv[b]
    A = coo_matrix((np.ones(int(same.sum())), (owner[a[same]], owner[b[same]])),
                   shape=(len(TT), len(TT)))
    nc, lab = connected_components(A, directed=False)
    rank = np.argsort(-np.bincount(lab, minlength=nc), kind="stable")
    remap = np.empty(nc, np.int64)
    remap[rank] = np.arange(nc)
    return remap[lab]


#: the most tets :func:`_remesh_once` drops as pieces cut off the flesh when it removes
#: the tets in the lid / lip gaps (more: it removes nothing)
MAX_FRAGMENT_TETS = 20


def split_pinched_nodes(TT, nodes=None) -> tuple[np.ndarray, np.ndarray]:
    """Nodes whose tets fall into several groups that share no face at the node (two
    lids left touching at one node after the tets between them were removed) are split:
    the largest group keeps the node, each other one gets its own copy. ``nodes``: the
    nodes to look at (default: all). Returns ``(TT_new, source (m,))``: ``source[j]`` is
    the old node each new node ``n + j`` copies."""
    TT = np.array(TT, np.int64)
    n = int(TT.max()) + 1 if len(TT) else 0
    look = np.arange(n) if nodes is None else np.unique(np.asarray(nodes, np.int64))
    look = look[look < n]
    src = []
    if not len(look):
        return TT, np.zeros(0, np.int64)
    want = np.zeros(n, bool)
    want[look] = True
    rows, cols = np.nonzero(want[TT])
    order = np.argsort(TT[rows, cols], kind="stable")
    rows, cols = rows[order], cols[order]
    vals = TT[rows, cols]
    cuts = np.flatnonzero(np.diff(vals)) + 1
    for tets, v in zip(np.split(rows, cuts), vals[np.r_[0, cuts]] if len(vals) else []):
        if len(tets) < 2:
            continue
        # union-find over the tets of the node, joined through shared faces at the node
        par = list(range(len(tets)))

        def find(x):
            while par[x] != x:
                par[x] = par[par[x]]
                x = par[x]
            return x

        seen = {}
        for k, t in enumerate(tets):
            others = [int(x) for x in TT[t] if x != v]
            for a in range(3):
                f = tuple(sorted(others[:a] + others[a + 1:]))
                if f in seen:
                    par[find(k)] = find(seen[f])
                else:
                    seen[f] = k
        groups = [find(k) for k in range(len(tets))]
        # the largest group keeps the node (then the one with the first tet)
        roots = sorted(set(groups), key=lambda r: (-groups.count(r), groups.index(r)))
        if len(roots) < 2:
            continue
        for r in roots[1:]:
            new = n + len(src)
            src.append(int(v))
            for k, t in enumerate(tets):
                if find(k) == r:
                    TT[t][TT[t] == v] = new
    return TT, np.asarray(src, np.int64)


def in_bone(TV, TT, bones) -> np.ndarray:
    """``(t,) bool``: tets whose centroid lies inside one of the closed ``bones``
    (``[(V, F), ...]``; generalized winding number > 0.5)."""
    C = np.asarray(TV, np.float64)[np.asarray(TT, np.int64)].mean(1)
    out = np.zeros(len(C), bool)
    for BV, BF in bones:
        if len(BF):
            out |= tets_core.winding(BV, BF, C) > 0.5
    return out


def peel_bad(TV, TT, bad, *, max_passes: int = 6):
    """Remove the tets flagged ``bad`` (inverted or slivers) that touch the boundary with
    a face, keeping the boundary a manifold (:func:`tasks.template.tets.core.peel_flagged`,
    the rule of ``peel_slivers`` for any flag). Returns ``keep (t,) bool``."""
    return tets_core.peel_flagged(TV, TT, bad, max_passes=max_passes)


#: boundary label of the ear / horn surface (after the skin 1 and the bones 2, 3)
LABEL_EARS = 4


def _label_extra(TV, info, extra, tol):
    """Unlabelled boundary faces of ``info`` that lie on the ``extra`` surface (every
    vertex and the centroid within ``tol``) get :data:`LABEL_EARS` (in place)."""
    free = np.flatnonzero(info.bface_label == tets_core.LABEL_NONE)
    if not len(free):
        return
    lab, _ = tets_core.label_faces(TV, info.bface[free], [extra], tol=tol)
    info.bface_label[free[lab == tets_core.LABEL_SKIN]] = LABEL_EARS


def _rebuild(TV, TT, surfaces, tol):
    """Drop unreferenced nodes, relabel the boundary, rebind skin / bone nodes."""
    used = np.zeros(len(TV), bool)
    used[TT.ravel()] = True
    remap = np.cumsum(used) - 1
    TV, TT = TV[used], remap[TT]
    BF, btet, _ = tets_core.boundary_faces(TT)
    label, D = tets_core.label_faces(TV, BF, surfaces, tol=tol)
    sn = np.unique(BF[label == tets_core.LABEL_SKIN].ravel())
    sf, sb, sd = tets_core.bind_points(*surfaces[0], TV[sn])
    bn, bid, bfc, bbar = [], [], [], []
    for i, (BV, BFb) in enumerate(surfaces[1:]):
        nodes = np.unique(BF[label == tets_core.LABEL_SKIN + 1 + i].ravel())
        f_, b_, _ = tets_core.bind_points(BV, BFb, TV[nodes])
        bn.append(nodes)
        bid.append(np.full(len(nodes), i, np.int64))
        bfc.append(f_)
        bbar.append(b_)
    info = tets_core.TetInfo(bface=BF, bface_tet=btet, bface_label=label, bface_dist=D,
                             skin_nodes=sn, skin_face=sf, skin_bary=sb, skin_dist=sd,
                             bone_nodes=np.concatenate(bn).astype(np.int64),
                             bone_id=np.concatenate(bid).astype(np.int64),
                             bone_face=np.concatenate(bfc).astype(np.int64),
                             bone_bary=np.concatenate(bbar),
                             tet_min_dihedral=tets_core.dihedral_angles(TV, TT).min(1))
    return TV, TT, info, used


def _peel_rebuild(NVc, NT, NVo, info, flag, surfaces, tol, extra):
    """Peel the ``flag``-ged tets that :func:`peel_bad` can take (the boundary stays a
    manifold), then relabel and rebind (:func:`_rebuild`; ``extra``: the ear / horn
    surface). Returns ``(NVc, NT, info, NVo, n_peeled)``."""
    if not np.any(flag):
        return NVc, NT, info, NVo, 0
    keep = peel_bad(NVc, NT, flag)
    n = int((~keep).sum())
    if n:
        rep0 = info.report
        NVc, NT, info, used = _rebuild(NVc, NT[keep], surfaces, tol)
        info.report = rep0
        if extra is not None:
            _label_extra(NVc, info, extra, tol)
        NVo = NVo[used]
    return NVc, NT, info, NVo, n


def _repair(NVc, NT, info, NVo, surfs, tol, min_deg, has_extra, flip_tol):
    """:func:`tasks.target.remesh.repair.repair_slivers` on the closed mesh (boundary faces keep
    their labels; a boundary node slides on its label's surface of ``surfs``), then the
    boundary relabelled and rebound when anything changed (a flipped boundary edge's new
    chord within ``flip_tol``, the fTetWild envelope, of the surface); ``NVo`` (opened positions)
    takes the same node displacements. Returns ``(NVc, NT, info, NVo, report)``."""
    from anatomorph.tasks.target.remesh import repair as rp

    key = {tuple(sorted(f)): int(l) for f, l in zip(info.bface.tolist(), info.bface_label.tolist())}

    def face_label(BF):
        return np.array([key.get(tuple(sorted(f)), 0) for f in np.asarray(BF).tolist()], np.int64)

    X, T2, rep = rp.repair_slivers(NVc, NT, surfaces=surfs, face_label=face_label,
                                   min_dihedral_deg=min_deg, surface_tol=flip_tol)
    if np.any(X != NVc) or not np.array_equal(T2, NT):
        NVo = NVo + (X - NVc)
        rep0 = info.report
        X, T2, info, used = _rebuild(X, T2, surfs[:3], tol)
        if has_extra:
            _label_extra(X, info, surfs[3], tol)
        info.report = rep0
        NVo = NVo[used]
    return X, T2, info, NVo, rep


def _tet_score(TV, TT):
    """Per tet: the minimum dihedral angle (degrees), -1 when inverted or flat."""
    s = tets_core.dihedral_angles(TV, TT).min(1)
    return np.where(tets_core.tet_volumes(TV, TT) > 0, s, -1.0)


def improve_quality(TV, TT, fixed, *, min_dihedral_deg: float = 5.0, passes: int = 8,
                    ring: int = 1, seed: int = 0):
    """Final quality pass: move the free nodes of the tets whose minimum dihedral angle is
    below ``min_dihedral_deg`` (and of their ``ring``-neighbourhood) to improve the worst
    tet around each, the ``fixed`` nodes (the boundary) untouched.

    Per node, candidates are the current position moved by 1, 1/2, 1/4 towards (a) the
    mean of the ideal apexes of its tets (over each opposite face, at the height of a
    regular tet, on the node's side) and (b) the centroid of its edge neighbours, and 18
    fixed-seed random probes at 0.3, 0.1, 0.03 of the local edge length; the best
    candidate is taken when it raises the minimum of the incident tets' scores (minimum
    dihedral; inverted counts as -1). Gauss-Seidel over the nodes, ``passes`` times.
    Monotone: no incident tet gets a worse minimum. Returns ``(TV_new, report)``.
    """
    TV = np.array(TV, np.float64)
    TT = np.asarray(TT, np.int64)
    fixed = np.asarray(fixed, bool)
    n = len(TV)
    t = len(TT)
    inc = sp.csr_matrix((np.ones(4 * t), (TT.ravel(), np.repeat(np.arange(t), 4))), shape=(n, t))
    rng = np.random.default_rng(seed)
    score = _tet_score(TV, TT)
    before = {"min_deg": float(score.min()) if t else 0.0,
              "n_below": int((score < min_dihedral_deg).sum())}
    n_moved = 0
    p = 0
    for p in range(1, passes + 1):
        bad = np.flatnonzero(score < min_dihedral_deg)
        if not len(bad):
            p -= 1
            break
        nodes = np.unique(TT[bad].ravel())
        for _ in range(ring):
            nodes = np.unique(TT[inc[nodes].indices].ravel())
        nodes = nodes[~fixed[nodes]]
        # worst first
        worst = np.full(n, np.inf)
        np.minimum.at(worst, TT.ravel(), np.repeat(score, 4))
        nodes = nodes[np.argsort(worst[nodes], kind="stable")]
        moved = 0
        for v in nodes:
            tets = inc.indices[inc.indptr[v]:inc.indptr[v + 1]]
            cur = score[tets].min()
            if cur >= 60.0:
                continue
            T4 = TT[tets]
            # ideal apexes: for each tet, over the face opposite v
            pos = np.argmax(T4 == v, axis=1)
            opp = np.array([[k for k in range(4) if k != q] for q in range(4)])[pos]
            F3 = np.take_along_axis(T4, opp, axis=1)
            A, B, C = TV[F3[:, 0]], TV[F3[:, 1]], TV[F3[:, 2]]
            nrm = np.cross(B - A, C - A)
            area2 = np.linalg.norm(nrm, axis=1)
            nrm = nrm / np.maximum(area2, 1e-300)[:, None]
            side = np.sign(np.einsum("ij,ij->i", TV[v] - A, nrm))
            side[side == 0] = 1.0
            edge = (np.linalg.norm(B - A, axis=1) + np.linalg.norm(C - B, axis=1)
                    + np.linalg.norm(A - C, axis=1)) / 3
            apex = (A + B + C) / 3 + (side * np.sqrt(2.0 / 3.0) * edge)[:, None] * nrm
            g1 = apex.mean(0)
            g2 = TV[np.unique(F3.ravel())].mean(0)
            x0 = TV[v].copy()
            best, bx = cur, None
            h = float(edge.mean())
            cands = [x0 + a * (g - x0) for g in (g1, g2) for a in (1.0, 0.5, 0.25)]
            # and a few fixed-seed random probes around the node (local search)
            cands += list(x0 + (rng.normal(size=(18, 3)) * np.repeat([0.3, 0.1, 0.03], 6)[:, None]) * h)
            for x in cands:
                TV[v] = x
                s = _tet_score(TV, T4).min()
                if s > best + 1e-9:
                    best, bx = s, x.copy()
            TV[v] = x0 if bx is None else bx
            if bx is not None:
                score[tets] = _tet_score(TV, T4)
                moved += 1
        n_moved += moved
        if not moved:
            break
    return TV, {"before": before, "after": {"min_deg": float(score.min()) if t else 0.0,
                                            "n_below": int((score < min_dihedral_deg).sum())},
                "passes": int(p), "moves": int(n_moved)}


@dataclass
class RemeshResult:
    """New flesh (closed state, canonical frame) and what was carried to it."""

    TV: np.ndarray
    TT: np.ndarray
    info: tets_core.TetInfo
    cell_data: dict
    TV_open: np.ndarray
    skin_open: np.ndarray
    jaw_open: np.ndarray
    report: dict = field(default_factory=dict)


def remesh(TV, TT, *, retries: int = 2, strict: bool = True, **kw) -> RemeshResult:
    """Rebuild the flesh tets (module docstring; the keyword arguments of
    :func:`_remesh_once`) and guarantee the quality: 0 inverted tets and every minimum
    dihedral angle >= ``min_dihedral_deg``. fTetWild's output varies from run to run (even
    with one thread), and the local repairs (quality passes, peel, :mod:`tasks.target.remesh.repair`)
    may leave a tet under the threshold; then fTetWild is re-run, up to ``retries`` times,
    with the edge length ``edge_length_m`` 3 % longer each time (deterministic settings).
    ``report["attempts"]`` lists every attempt's figures. When no attempt meets the
    threshold: MeshError with ``strict`` (the figures and where the worst tet is), else the
    last result with ``report["quality_ok"] = False``. With ``quality_pass=False`` nothing
    is enforced (one attempt)."""
    thr = float(kw.get("min_dihedral_deg", 5.0))
    e0 = float(kw.get("edge_length_m", 0.007))
    enforce = bool(kw.get("quality_pass", True))
    attempts = []
    r = None
    ok = False
    for k in range(int(retries) + 1 if enforce else 1):
        e = e0 * (1.0 + 0.03 * k)
        r = _remesh_once(TV, TT, **dict(kw, edge_length_m=e))
        q = r.report["quality"]
        s = _tet_score(r.TV, r.TT)
        ok = bool(q["n_inverted"] == 0 and (s >= thr).all())
        w = int(np.argmin(s)) if len(s) else 0
        attempts.append({"edge_length_m": e, "n_tets": int(q["n_tets"]),
                         "n_inverted": int(q["n_inverted"]),
                         "min_dihedral_deg": float(q["min_dihedral_deg"]["min"]),
                         "n_below": int((s < thr).sum()), "ok": ok,
                         "worst_tet_centroid_m": r.TV[r.TT[w]].mean(0).round(5).tolist()
                         if len(s) else None,
                         "seconds": r.report["seconds"]["total"]})
        if ok:
            break
    r.report["attempts"] = attempts
    r.report["quality_ok"] = ok
    if enforce and not ok and strict:
        a = attempts[-1]
        raise MeshError(
            f"remesh: after {len(attempts)} fTetWild runs (edge {1e3 * e0:.2f} mm + 3 % per "
            f"retry) and the local repairs, {a['n_below']} tets are still under "
            f"{thr:g} deg (worst {a['min_dihedral_deg']:.2f} deg at {a['worst_tet_centroid_m']} "
            f"m), {a['n_inverted']} inverted; per attempt: "
            + "; ".join(f"{x['n_below']} under, min {x['min_dihedral_deg']:.2f} deg"
                        for x in attempts))
    return r


def _remesh_once(TV, TT, *, skin, cranium, jaw, cranium_nodes=(), jaw_nodes=(), joint=None,
           open_deg: float = 0.0, shrink=None, cell_data=None, edge_length_m: float = 0.007,
           epsilon_rel: float = 2e-3, num_opt_iter: int = 20, stop_energy: float = 10.0,
           min_dihedral_deg: float = 5.0, relax_iters: int = 30,
           num_threads: int = 1, open_mode: str = "auto", extra=None,
           quality_pass: bool = True, lid_region=None, lid_open_rel: float = 1.0,
           lid_taper: float = 0.0, lid_axis=None, lid_partners: bool = True,
           gap_peel: bool = True) -> RemeshResult:
    """Rebuild the flesh tets once (module docstring; :func:`remesh` adds the retries).

    Parameters
    ----------
    TV : (n, 3), TT : (t, 4) — the morphed flesh (canonical metres)
    skin : (V, F) the morphed closed skin; cranium, jaw : (V, F) closed bones
    cranium_nodes, jaw_nodes : nodes of ``TT`` on the cranium / jaw (opening constraints)
    joint : ``(point (3,), axis (3,))`` of the jaw hinge; the jaw opens by ``-open_deg``
        about ``axis`` (the template joint's rule: chin down and back)
    shrink : optional edge-spring rest-length factors (eyelids), see :func:`open_flesh`
    cell_data : {name: (t, ...) array} per old tet, carried to the new tets
    edge_length_m, epsilon_rel, num_opt_iter, stop_energy, min_dihedral_deg : fTetWild and
        sliver peeling (see :func:`tasks.template.tets.core.flesh_tets`)
    open_mode : ``"auto"`` opens only when some skin vertex faces skin across less than
        twice the fTetWild envelope (:func:`fusion_risk`: closed lips or eyelids that the
        remesh could fuse); ``"always"``; ``"never"``
    lid_region : optional (n_s,) bool, the skin vertices around the eyes; those of them at
        fusion risk are pushed apart by ``lid_open_rel`` times the fTetWild envelope per
        side (:func:`lid_push`) during the opening (``open_mode`` "auto": only when some
        vertex is at risk); ``None`` or ``lid_open_rel = 0``: no eyelid opening;
        ``lid_axis``: the up direction, the lids then move along it (:func:`lid_push`);
        ``lid_taper``: the push fades out over that many pushes' lengths towards the
        region's ends (:func:`lid_push`); ``lid_partners``: the skin facing those vertices
        across their gap (:func:`facing_partners`, in the region) is lifted too, so both
        lids move apart
    gap_peel : with ``lid_region``, the tets that reach into the air of a lid or lip gap of
        the closed skin (:func:`gap_probes` of the region, :func:`gap_tets`) are peeled
        with the bad tets after closing and again after the repairs (boundary kept a
        manifold); then the tets of the gaps still bridged end to end are removed
        together (:func:`split_pinched_nodes` for the nodes the two sides then share
        alone, at most :data:`MAX_FRAGMENT_TETS` cut off); the report's ``gaps`` gives
        the gaps bridged after closing and at the end, and what was removed
    quality_pass : the final node-smoothing pass on the tets under ``min_dihedral_deg``
        (:func:`improve_quality`, boundary fixed) before the closing peel
    num_threads : fTetWild threads (1: deterministic output; with several threads
        fTetWild's result varies run to run, and was seen to come back empty once)
    extra : optional ``(V, F)`` closed surface of flesh beyond the skin (the ears / horns
        of :mod:`tasks.ears_horns`, overlapping the skin a little): meshed together with
        the flesh (the union of both volumes), its outer faces labelled
        :data:`LABEL_EARS`; the skin binding stays on the skin's own triangles
    """
    t = {}
    t0 = time.perf_counter()
    TV = np.asarray(TV, np.float64)
    TT = np.asarray(TT, np.int64)
    SV, SF = (np.asarray(skin[0], np.float64), np.asarray(skin[1], np.int64))
    CV, CF = (np.asarray(cranium[0], np.float64), np.asarray(cranium[1], np.int64))
    JV, JF = (np.asarray(jaw[0], np.float64), np.asarray(jaw[1], np.int64))
    if len(TT) == 0:
        raise MeshError("the flesh has no tets")
    EV = EF = EVo = None
    if extra is not None and len(extra[1]):
        EV, EF = np.asarray(extra[0], np.float64), np.asarray(extra[1], np.int64)
    else:
        extra = None
    allV0 = np.vstack([SV, CV, JV])
    eps_abs = epsilon_rel * float(np.linalg.norm(allV0.max(0) - allV0.min(0)))
    risk = fusion_risk(SV, SF, 2.0 * eps_abs)
    lift = np.zeros(len(SV), bool)
    n_partners = 0
    if lid_region is not None and lid_open_rel > 0 and open_mode != "never":
        lift = np.asarray(lid_region, bool) & risk     # only the lid vertices at risk move
        if lid_partners and lift.any():
            # ... and the lid facing them across the gap (both lids move apart)
            fp = np.asarray(lid_region, bool) & facing_partners(SV, SF, np.flatnonzero(lift),
                                                                2.0 * eps_abs) & ~lift
            n_partners = int(fp.sum())
            lift |= fp
    opening = bool((open_deg != 0.0 and joint is not None and len(jaw_nodes)) or shrink is not None
                   or lift.any())
    if open_mode == "never" or (open_mode == "auto" and not risk.any()):
        opening = False
    ang = -np.deg2rad(open_deg)
    # 1. open
    if opening:
        jn = np.asarray(jaw_nodes, np.int64)
        if joint is not None and len(jn) and open_deg:
            to = rotation_about(TV[jn], joint[0], joint[1], ang)
            JVo = rotation_about(JV, joint[0], joint[1], ang)
        else:
            to, JVo = TV[jn], JV
        cn = np.setdiff1d(np.asarray(cranium_nodes, np.int64), jn)
        ln, lu, SD = lid_push(TV, TT, SV, SF, lift, lid_open_rel * eps_abs,
                              region=None if lid_region is None else np.asarray(lid_region, bool),
                              exclude_nodes=np.concatenate([cn, jn]), taper=lid_taper,
                              axis=lid_axis)
        TVo, _ = open_flesh(TV, TT, fixed_nodes=cn,
                            moved_nodes=np.concatenate([jn, ln]),
                            moved_to=np.vstack([np.reshape(to, (-1, 3)), TV[ln] + lu]),
                            shrink=shrink, iters=relax_iters)
        U = TVo - TV
        st, sb, s_in = locate_bary(TV, TT, SV)
        SVo = SV + interpolate(TT, st, sb, U)
        # the eyelid region's skin takes its push exactly (the old tets, coarser than the
        # lid gap, span both lids and would mix their pushes)
        n_lifted = int((np.abs(SD[lift]).max(1) > 0).sum()) if lift.any() else 0
        if lift.any():
            reg = np.asarray(lid_region, bool) | lift
            SVo[reg] = SV[reg] + SD[reg]
        if extra is not None:
            et, eb, _ = locate_bary(TV, TT, EV)
            EVo = EV + interpolate(TT, et, eb, U)
        if not np.isfinite(SVo).all():
            raise MeshError("opening the flesh gave non-finite skin positions")
    else:
        TVo, SVo, JVo, U = TV, SV, JV, np.zeros_like(TV)
        n_lifted = 0
        s_in = np.ones(len(SV), bool)
        EVo = EV
    t["open"] = time.perf_counter() - t0
    # 2. re-tetrahedralize the opened flesh
    t1 = time.perf_counter()
    allV = np.vstack([SVo, CV, JVo])
    diag = float(np.linalg.norm(allV.max(0) - allV.min(0)))
    eps = epsilon_rel
    for attempt in range(3):
        try:
            outer = (SVo, SF) if extra is None else (np.vstack([SVo, EVo]),
                                                     np.vstack([SF, EF + len(SVo)]))
            NV, NT, info = tets_core.flesh_tets(outer, [(CV, CF), (JVo, JF)],
                                                edge_length_rel=edge_length_m / diag,
                                                epsilon_rel=eps, stop_energy=stop_energy,
                                                num_opt_iter=num_opt_iter,
                                                min_dihedral_deg=min_dihedral_deg,
                                                num_threads=num_threads)
            break
        except MeshError:
            if attempt == 2:
                raise
            eps *= 0.8   # fTetWild gave nothing usable: retry with a tighter envelope
    label_tol = float(info.report["settings"]["label_tol_m"])
    envelope_m = float(info.report["settings"]["epsilon_m"])
    if extra is not None:
        # the union's outer surface: relabel against the skin alone (binding on its own
        # triangles); what lies on the ear surface instead gets LABEL_EARS
        tol = float(info.report["settings"]["label_tol_m"])
        rep0 = info.report
        NV, NT, info, _ = _rebuild(NV, NT, [(SVo, SF), (CV, CF), (JVo, JF)], tol)
        info.report = rep0
        _label_extra(NV, info, (EVo, EF), tol)
    t["tetwild"] = time.perf_counter() - t1
    # 3. close
    t2 = time.perf_counter()
    NVo = NV.copy()
    if opening:
        ot, ob, _ = locate_bary(TVo, TT, NVo)
        NVc = NVo - interpolate(TT, ot, ob, U)
    else:
        NVc = NVo.copy()
    # 3b. opened: skin nodes onto the closed skin by their binding (the opening moved the
    # skin non-rigidly), jaw nodes rotated back exactly (rigid: their tets keep their
    # shape); cranium nodes stay where fTetWild put them (within its envelope). Projecting
    # the cranium nodes or, without opening, the skin nodes exactly onto the input surface
    # was measured to flatten tets whose four nodes lie on it (HM08 head 1: 10 inverted).
    if opening:
        if len(info.skin_nodes):
            sk = np.ones(len(info.skin_nodes), bool)
            if extra is not None:
                # skin nodes near the ear seam follow the interpolated closing like the
                # ear nodes next to them (projecting only them flattened the seam's tets)
                en = np.unique(info.bface[info.bface_label == LABEL_EARS].ravel())
                if len(en):
                    from scipy.spatial import cKDTree

                    d, _ = cKDTree(NVo[en]).query(NVo[info.skin_nodes])
                    sk = d > 2.0 * edge_length_m
            NVc[info.skin_nodes[sk]] = np.einsum("ki,kij->kj", info.skin_bary[sk],
                                                 SV[SF[info.skin_face[sk]]])
        m = info.bone_id == 1
        if m.any():
            jb = info.bone_nodes[m]
            NVc[jb] = (rotation_about(NVo[jb], joint[0], joint[1], -ang)
                       if (joint is not None and open_deg) else NVo[jb])
        m = info.bone_id == 0
        NVc[info.bone_nodes[m]] = NVo[info.bone_nodes[m]]
    # 4. relax the interior, boundary fixed, rest state = the new (opened) mesh
    fixed = np.zeros(len(NV), bool)
    fixed[np.unique(info.bface.ravel())] = True
    n_it = 0
    if np.abs(NVc - NVo).max() > 0:
        NVc, n_it = relax(springs(NVo, NT), NVc, fixed, iters=relax_iters)
    # 4b. final quality pass, boundary fixed: the free nodes of the tets under
    # ``min_dihedral_deg`` (fTetWild's output after peeling, or the relaxed closing)
    # moved to better positions (measured: HM08 heads with 1-15 tets under 5 deg)
    q_pass = None
    if quality_pass:
        NVc, q_pass = improve_quality(NVc, NT, fixed, min_dihedral_deg=min_dihedral_deg)
    # closing can flatten or invert a few tets (a lip one tet thick whose nodes are all
    # on the skin): peel those on the boundary and relabel / rebind
    bad = (tets_core.tet_volumes(NVc, NT) <= 0) | \
        (tets_core.dihedral_angles(NVc, NT).min(1) < min_dihedral_deg)
    n_bad_closed = int(bad.sum())
    # ... and the tets whose centroid lies inside a bone (fTetWild's boundary is only
    # within its envelope of the bone surface: a few per head, flat tets on the jaw or
    # cranium and interior tets a fraction of a millimetre inside it)
    surfs_closed = [(SV, SF), (CV, CF), (JV, JF)]
    bones_closed = surfs_closed[1:]
    ext_closed = None if extra is None else (EV, EF)
    inb = in_bone(NVc, NT, bones_closed)
    n_in_bone = int(inb.sum())
    bad |= inb
    # ... and the tets in the air of a closed lid or lip slit (fTetWild joined the two
    # sides across the opened gap, or a coarse tet of one side reaches over it: HM08 head
    # 7006, one tet 3.5-6 mm across with nodes on both lids of a 0.56 mm gap)
    gaps = None
    if gap_peel and lid_region is not None:
        probes = gap_probes(SV, SF, np.asarray(lid_region, bool))
        _, bri, tets_of = gap_hits(NVc, NT, *probes)
        gaps = {"probes": int(len(probes[0])), "bridged_closed": int(bri.sum())}
        gt = tets_of()
        gaps["tets_in_gaps"] = int(gt.sum())
        bad |= gt
    NVc, NT, info, NVo, n_peeled = _peel_rebuild(NVc, NT, NVo, info, bad, surfs_closed,
                                                 label_tol, ext_closed)
    # 4c. what the peel left under the threshold (tets it could not peel), with the
    # final boundary fixed
    q_pass2 = None
    if quality_pass and (tets_core.dihedral_angles(NVc, NT).min(1) < min_dihedral_deg).any():
        fixed2 = np.zeros(len(NVc), bool)
        fixed2[np.unique(info.bface.ravel())] = True
        NVc, q_pass2 = improve_quality(NVc, NT, fixed2, min_dihedral_deg=min_dihedral_deg)
    # 4d. tets still inverted after all that (a lip tet whose four nodes are skin nodes,
    # projected onto the closed skin from different sides): their skin nodes take the
    # interpolated closing (as the interior did) instead of the projection, kept only if
    # fewer tets are inverted (slivers are left to the quality passes: moving skin nodes
    # off the skin for them would narrow the openings)
    n_unprojected = 0
    if opening:
        def _bad(X):
            return tets_core.tet_volumes(X, NT) <= 0

        bad = _bad(NVc)
        if bad.any() and len(info.skin_nodes):
            ot, ob, _ = locate_bary(TVo, TT, NVo)
            gen = NVo - interpolate(TT, ot, ob, U)
            nodes = np.intersect1d(np.unique(NT[bad].ravel()), info.skin_nodes)
            trial = NVc.copy()
            trial[nodes] = gen[nodes]
            if _bad(trial).sum() < bad.sum():
                NVc, n_unprojected = trial, int(len(nodes))
    # 4e. local repair of what is left under the threshold (tets with no free node: four
    # skin nodes at the lips after closing, measured on HM08 head 0): edge removal / flips
    # and boundary nodes slid along their own surface (:mod:`tasks.target.remesh.repair`)
    q_repair = None
    if quality_pass and (_tet_score(NVc, NT) < min_dihedral_deg).any():
        tol = label_tol
        surfs = [(SV, SF), (CV, CF), (JV, JF)] + ([(EV, EF)] if extra is not None else [])
        NVc, NT, info, NVo, q_repair = _repair(NVc, NT, info, NVo, surfs, tol,
                                               min_dihedral_deg, extra is not None,
                                               envelope_m)
    # 4f. tets in a bone that the repairs left or made: peeled (boundary kept a manifold;
    # usually none, the count is reported)
    inb = in_bone(NVc, NT, bones_closed)
    late = inb.copy()
    if gaps is not None:
        gl = gap_tets(NVc, NT, *probes)
        gaps["tets_in_gaps_late"] = int((gl & ~inb).sum())
        late |= gl
    NVc, NT, info, NVo, n_peeled_bone = _peel_rebuild(NVc, NT, NVo, info, late, surfs_closed,
                                                      label_tol, ext_closed)
    n_in_bone_final = (int(in_bone(NVc, NT, bones_closed).sum()) if n_peeled_bone
                       else int(inb.sum()))
    if gaps is not None:
        # 4g. the bridges the peel could not take (one tet with a face on one lid and its
        # apex on the other: removing it alone would pinch the apex, so the manifold rule
        # keeps it; HM08 7001, a tet 5.6-9.2 mm across): the tets in the air of the gaps
        # still bridged end to end are removed at once, and a node the two sides then
        # share alone is split in two. Only those: the tets that bridge are 5-8.5 mm
        # across and 0-36 % air (measured on 3 heads); removing every tet that reaches
        # into a gap took 25 % of the statue's upper orbicularis oris out of the flesh
        _, bri, tets_of = gap_hits(NVc, NT, *probes)
        gl = tets_of(bri)
        gaps["tets_removed_together"] = 0
        gaps["nodes_split"] = 0
        gaps["fragment_tets_dropped"] = 0
        gaps["removal_skipped"] = None
        if gl.any():
            touched = np.unique(NT[gl].ravel())
            NT2, src = split_pinched_nodes(NT[~gl], touched)
            # pieces the removal cuts off the flesh they belonged to would float free in
            # a simulation: a few tets left alone in a gap are dropped (counted); a
            # larger piece (a whole lid) means the gap is not a bridge to cut: nothing
            # is removed then (the report says so)
            c0 = tet_components(NT)[~gl]
            comp = tet_components(NT2)
            frag = np.zeros(len(NT2), bool)
            for c in np.unique(comp[comp > 0]):
                m = comp == c
                if len(np.unique(c0[m])) == 1 and (comp[c0 == c0[m][0]] != c).any():
                    frag |= m
            if frag.sum() > MAX_FRAGMENT_TETS:
                gaps["removal_skipped"] = f"would cut off {int(frag.sum())} tets"
                gl[:] = False
            else:
                gaps["tets_removed_together"] = int(gl.sum())
                gaps["nodes_split"] = int(len(src))
                gaps["fragment_tets_dropped"] = int(frag.sum())
                NT2 = NT2[~frag]
        if gl.any():
            rep0 = info.report
            NVc, NT, info, used = _rebuild(np.vstack([NVc, NVc[src]]), NT2, surfs_closed, label_tol)
            info.report = rep0
            if ext_closed is not None:
                _label_extra(NVc, info, ext_closed, label_tol)
            NVo = np.vstack([NVo, NVo[src]])[used]
        _, bri, tets_of = gap_hits(NVc, NT, *probes)
        gaps["bridged"] = int(bri.sum())
        gaps["tets_in_gaps_left"] = int(tets_of().sum())
    t["close_relax"] = time.perf_counter() - t2
    # 5. per-tet data
    t3 = time.perf_counter()
    cd = {}
    if cell_data:
        ct, _, c_in = locate_bary(TVo, TT, NVo[NT].mean(1))
        for k, v in cell_data.items():
            cd[k] = np.asarray(v)[ct]
        n_cd_out = int((~c_in).sum())
    else:
        n_cd_out = 0
    t["carry"] = time.perf_counter() - t3
    q = tets_core.quality(NVc, NT)
    q_open = tets_core.quality(NVo, NT)
    t["total"] = time.perf_counter() - t0
    report = {
        "opened": bool(opening), "open_deg": float(open_deg), "open_mode": open_mode,
        "fusion_risk_vertices": int(risk.sum()),
        "lid_region_vertices": int(np.sum(lid_region)) if lid_region is not None else 0,
        "lid_risk_vertices": int((risk & np.asarray(lid_region, bool)).sum()) if lid_region is not None else 0,
        "lid_lifted_vertices": n_lifted, "lid_partner_vertices": n_partners,
        "lid_open_m": float(lid_open_rel * eps_abs) if lift.any() else 0.0,
        "lid_risk_vertices_opened": (int((fusion_risk(SVo, SF, 2.0 * eps_abs)
                                          & np.asarray(lid_region, bool)).sum())
                                     if (lid_region is not None and opening) else None),
        "bad_after_closing": n_bad_closed, "peeled_after_closing": n_peeled,
        "tets_in_bone_after_closing": n_in_bone, "tets_in_bone_peeled_late": n_peeled_bone,
        "tets_in_bone": n_in_bone_final, "gaps": gaps,
        "open_max_displacement_m": float(np.linalg.norm(U, axis=1).max()) if len(U) else 0.0,
        "skin_vertices_outside_old_tets": int((~s_in).sum()),
        "quality_open": q_open, "quality": q, "relax_iterations": int(n_it),
        "quality_pass": q_pass, "quality_pass_after_peel": q_pass2, "sliver_repair": q_repair,
        "skin_nodes_closed_by_interpolation": n_unprojected,
        "new_tets_centroid_outside_old": n_cd_out,
        "tetwild": info.report,
        "settings": {"edge_length_m": edge_length_m, "epsilon_rel": epsilon_rel,
                     "epsilon_rel_used": eps, "num_threads": num_threads,
                     "num_opt_iter": num_opt_iter, "stop_energy": stop_energy,
                     "min_dihedral_deg": min_dihedral_deg},
        "seconds": {k: round(v, 3) for k, v in t.items()},
        "ears_horns": ({"boundary_faces": int((info.bface_label == LABEL_EARS).sum()),
                        "input_triangles": int(len(EF)),
                        "tets_beyond_skin": int((tets_core.winding(SV, SF, NVc[NT].mean(1)) < 0.5).sum())}
                       if extra is not None else None),
    }
    return RemeshResult(TV=NVc, TT=NT, info=info, cell_data=cd, TV_open=NVo, skin_open=SVo,
                        jaw_open=JVo, report=report)
