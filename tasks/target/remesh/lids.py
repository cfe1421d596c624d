"""Eyelid and lip gaps of the closed skin: which skin may fuse, how the lids are pushed
apart for the re-tetrahedralization, and which new tets reach into (or bridge) a gap.

Pure core: arrays in, arrays out.
"""

from __future__ import annotations


import numpy as np
import scipy.sparse as sp

from anatomorph.tasks import geometry, tetmesh
from anatomorph.tasks.geometry import vertex_normals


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
    over a lid margin; pushing each vertex along its own normal folds the skin there).
    With ``max_fold_deg``: where a skin triangle of the opened
    skin turns by more than that against the closed one (a fold), the push of the lifted
    vertices within two rings of it is halved, up to ``fold_iters`` times; only triangles
    whose smallest altitude is at least ``fold_min_altitude`` times ``delta`` count (a
    sliver of the lid margin turns far under any push that varies over it, and halving
    the push around such slivers would leave the lids hardly apart). Returns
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
        # optional fade-out towards the ends of the lifted region (off by default: a lid
        # margin's own non-lifted vertices are very close, so this taper all but cancels
        # the push)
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
        # ``max_fold_deg`` (a lid crease pushed next to skin that hardly moves), the push
        # of the lifted vertices around it is halved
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
    BF, _, _ = tetmesh.boundary_faces(TT)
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
    return geometry.winding_number(SV, SF, SV + gap * VN) > 0.5


def facing_partners(SV, SF, idx, gap: float, *, iters: int = 14, min_facing: float = 0.2):
    """The skin across the gap from the vertices ``idx``: for each whose outward normal ray
    re-enters the skin within ``gap`` (found by bisection of the winding number along
    the ray), the three vertices of the skin triangle it re-enters through, when that
    triangle faces back (its normal against the ray's by more than ``min_facing``).
    :func:`fusion_risk` is one-sided: across an eyelid slit the facing lid's own normals
    often miss the other lid (the lid facing the vertices at risk may have none at risk
    itself), so lifting only the vertices at risk would move one lid.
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
    ok = geometry.winding_number(SV, SF, P0 + hi[:, None] * n) > 0.5
    ok &= geometry.winding_number(SV, SF, P0 + lo[:, None] * n) < 0.5
    if not ok.any():
        return out
    P0, n, lo, hi = P0[ok], n[ok], lo[ok], hi[ok]
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        w = geometry.winding_number(SV, SF, P0 + mid[:, None] * n) > 0.5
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
