"""Geometry primitives shared by several steps: one home, so a step's cache key covers the
code it runs and no step imports another step's private helpers.

Pure functions: arrays in, arrays out.
"""

from __future__ import annotations

import itertools

import numpy as np

from anatomorph.tasks.errors import MeshError

__all__ = ["TET_FACES", "triangle_areas", "surface_moments", "face_normals", "vertex_normals", "signed_volume",
           "winding_number", "closest_points", "point_triangle_closest", "segment_segment_closest", "MeshTree", "closest_on_mesh", "barycentric", "edges", "segment_triangle_pairs",
           "components", "boundary_loops", "plane_section_z0", "profile_front_at", "apply_transform", "sample_surface", "self_intersecting_faces", "validate_mesh",
           "validate_tets"]

#: the four faces of a tet (v0, v1, v2, v3), each opposite its vertex of the same index and
#: wound outward for a positively oriented tet
TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


def closest_on_mesh(V: np.ndarray, F: np.ndarray, P: np.ndarray):
    """(distance, face, closest point, barycentric) of points ``P`` on (V, F)."""
    d, fi, C = closest_points(V, F, np.asarray(P, np.float64).reshape(-1, 3))
    C = np.asarray(C, np.float64)
    return d, fi, C, barycentric(np.asarray(V)[np.asarray(F)[fi]], C)


def barycentric(Tri: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of ``P`` (m, 3) in triangles ``Tri`` (m, 3, 3)."""
    a, b, c = Tri[:, 0], Tri[:, 1], Tri[:, 2]
    v0, v1, v2 = b - a, c - a, P - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-300, den, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    B = np.stack([1.0 - v - w, v, w], axis=1)
    return np.clip(B, 0.0, 1.0) / np.clip(B, 0.0, 1.0).sum(1, keepdims=True).clip(1e-300)


def triangle_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(m,) areas of the triangles F of (V, F)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def surface_moments(V: np.ndarray, F: np.ndarray, *, what: str = "the mesh"):
    """``(c, C, area)`` of the surface (V, F) taken as a thin shell: the area centroid, the
    second moments ``C = ∫ r rᵀ dA`` about it (exact per triangle: A/12 (Σ v vᵀ + s sᵀ)
    with s the sum of the corners) and the area. Its eigenvectors are the shell's principal
    axes; the inertia tensor is ``tr(C) 1 - C``. :class:`MeshError` (naming ``what``) for a
    surface of zero area."""
    ar = triangle_areas(V, F)
    A = float(ar.sum())
    if not A > 0:
        raise MeshError(f"{what} has zero surface area")
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cen = ((a + b + c) / 3.0 * ar[:, None]).sum(0) / A
    a, b, c = a - cen, b - cen, c - cen
    s = a + b + c
    C = sum(np.einsum("f,fi,fj->ij", ar, x, x) for x in (a, b, c, s)) / 12.0
    return cen, C, A


def closest_points(V, F, P):
    """(distance, face, closest point) of points ``P`` (k, 3) on the mesh (V, F)."""
    import igl

    d2, fi, C = igl.point_mesh_squared_distance(np.ascontiguousarray(P, np.float64),
                                                np.ascontiguousarray(V, np.float64),
                                                np.ascontiguousarray(F, np.int64))
    return np.sqrt(np.maximum(d2, 0.0)), np.asarray(fi, np.int64), np.asarray(C)


def point_triangle_closest(P, A, B, C):
    """Distance and closest point of points ``P`` (m, 3) to triangles ``(A, B, C)`` (each
    (m, 3)), pair by pair: ``(d (m,), W (m, 3))``, the closest point ``W[:, 0] A + W[:, 1]
    B + W[:, 2] C`` (weights >= 0, summing to 1). The Voronoi-region walk of Ericson's
    *Real-Time Collision Detection* (5.1.5), vectorised: vertex, edge or face region from
    signs of dot products, tested in that order (the first region that holds wins), so the
    answer is exact for every triangle (a degenerate one falls to its vertices and edges)."""
    P, A, B, C = (np.asarray(x, np.float64).reshape(-1, 3) for x in (P, A, B, C))

    def dot(x, y):
        return np.einsum("ij,ij->i", x, y)

    def safe(x):
        return np.where(np.abs(x) > 1e-300, x, 1.0)

    ab, ac = B - A, C - A
    ap, bp, cp = P - A, P - B, P - C
    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    conds = [(d1 <= 0) & (d2 <= 0),  # vertex A
             (d3 >= 0) & (d4 <= d3),  # vertex B
             (d6 >= 0) & (d5 <= d6),  # vertex C
             (vc <= 0) & (d1 >= 0) & (d3 <= 0),  # edge AB
             (vb <= 0) & (d2 >= 0) & (d6 <= 0),  # edge AC
             (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)]  # edge BC
    region = np.select(conds, np.arange(6), 6)  # 6: the face
    tab = d1 / safe(d1 - d3)
    tac = d2 / safe(d2 - d6)
    tbc = (d4 - d3) / safe((d4 - d3) + (d5 - d6))
    den = safe(va + vb + vc)
    v, w = vb / den, vc / den
    one, zero = np.ones(len(P)), np.zeros(len(P))
    w1 = np.choose(region, [zero, one, zero, tab, zero, 1 - tbc, v])
    w2 = np.choose(region, [zero, zero, one, zero, tac, tbc, w])
    W = np.stack([1.0 - w1 - w2, w1, w2], axis=1)
    W[region == 5, 0] = 0.0  # on edge BC exactly (not 1 - (1 - t) - t)
    Q = W[:, :1] * A + W[:, 1:2] * B + W[:, 2:] * C
    return np.linalg.norm(P - Q, axis=1), W


def segment_segment_closest(P0, P1, Q0, Q1):
    """Distance and closest points of segments ``P0 P1`` and ``Q0 Q1`` (each (m, 3)), pair
    by pair: ``(d (m,), s (m,), t (m,))``, the closest points ``P0 + s (P1 - P0)`` and ``Q0
    + t (Q1 - Q0)`` (``s, t`` in [0, 1]). Ericson's *Real-Time Collision Detection*
    (5.1.9), vectorised: the lines' closest parameters clamped to [0, 1] one after the
    other (each clamp followed by the other's best answer), which is exact for segments;
    a degenerate segment (a point) or parallel segments fall to the endpoint cases."""
    P0, P1, Q0, Q1 = (np.asarray(x, np.float64).reshape(-1, 3) for x in (P0, P1, Q0, Q1))

    def dot(x, y):
        return np.einsum("ij,ij->i", x, y)

    d1, d2, r = P1 - P0, Q1 - Q0, P0 - Q0
    a, e, f = dot(d1, d1), dot(d2, d2), dot(d2, r)
    c, b = dot(d1, r), dot(d1, d2)
    tiny = 1e-300
    den = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(den > 1e-12 * np.maximum(a * e, tiny), np.clip((b * f - c * e) / den, 0, 1), 0.0)
        s = np.where(a > tiny, s, 0.0)
        t = np.where(e > tiny, (b * s + f) / np.where(e > tiny, e, 1.0), 0.0)
        # t outside [0, 1]: clamp it and take the best s for that t
        s = np.where((e > tiny) & (t < 0), np.clip(-c / np.where(a > tiny, a, 1.0), 0, 1), s)
        s = np.where((e > tiny) & (t > 1), np.clip((b - c) / np.where(a > tiny, a, 1.0), 0, 1), s)
        s = np.where(a > tiny, s, 0.0)
        t = np.clip(t, 0, 1)
        t = np.where(e > tiny, t, 0.0)
        s = np.where((a > tiny) & (e <= tiny), np.clip(-c / np.where(a > tiny, a, 1.0), 0, 1), s)
    d = np.linalg.norm((P0 + s[:, None] * d1) - (Q0 + t[:, None] * d2), axis=1)
    return d, s, t


class MeshTree:
    """One triangle mesh (V, F) with its query trees built once (libigl's AABB for closest
    points, its fast-winding-number hierarchy for the sign), for many query sets against
    the same mesh. Each answer equals the module function's on the same points, bit for
    bit (:func:`closest_points`, :func:`winding_number`, :func:`signed_distance` with
    ``sign="winding"``): those build the same trees per call and query each point on its
    own, so a point's answer depends on that point alone. The trees are built on first use."""

    def __init__(self, V, F):
        self.V = np.ascontiguousarray(V, np.float64)
        self.F = np.ascontiguousarray(F, np.int64)
        self._aabb = None
        self._fwn = None

    def _tree(self):
        if self._aabb is None:
            import igl

            self._aabb = igl.AABB()
            self._aabb.init(self.V, self.F)
        return self._aabb

    def _squared(self, P):
        P = np.ascontiguousarray(np.asarray(P, np.float64).reshape(-1, 3))
        if len(P) == 0:
            return np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 3))
        d2, fi, C = self._tree().squared_distance(self.V, self.F, P)
        return np.asarray(d2), np.asarray(fi, np.int64), np.asarray(C)

    def closest_points(self, P):
        """(distance, face, closest point) of ``P`` (k, 3), as :func:`closest_points`."""
        d2, fi, C = self._squared(P)
        return np.sqrt(np.maximum(d2, 0.0)), fi, C

    def winding_number(self, P) -> np.ndarray:
        """(k,) generalized winding number at ``P``, as :func:`winding_number`."""
        P = np.ascontiguousarray(np.asarray(P, np.float64).reshape(-1, 3))
        if len(P) == 0:
            return np.zeros(0)
        if self._fwn is None:
            import igl

            self._fwn = igl.FastWindingNumberBVH()
            self._fwn.init(self.V, self.F, 2)
        return np.asarray(self._fwn.winding_number(P, 2.0))

    def signed_distance(self, P, *, unsigned: bool = False):
        """(distance, face, closest point) of ``P`` to the closed mesh, negative inside, as
        :func:`signed_distance` (``sign="winding"``): libigl scales the distance by
        ``1 - 2 |w|`` with ``w`` the single-precision fast winding number (so the sign
        flips inside and the magnitude is good to about 1e-4). ``unsigned``: also the
        plain distance, as :func:`closest_points` (a fourth array)."""
        d2, fi, C = self._squared(P)
        w = self.winding_number(P).astype(np.float32).astype(np.float64)
        dist = np.sqrt(np.maximum(d2, 0.0))
        d = (1.0 - 2.0 * np.abs(w)) * np.sqrt(d2)
        return (d, fi, C, dist) if unsigned else (d, fi, C)


def _ball_pairs(Pq, rq, Pt, r_extra):
    """(query index, tree index) pairs with ``|Pq[i] - Pt[j]| <= rq[i] + r_extra`` (a k-d
    tree of ``Pt``; the queries in chunks)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(Pt)
    qi, tj = [], []
    for j0 in range(0, len(Pq), 4096):
        sel = np.arange(j0, min(j0 + 4096, len(Pq)))
        lists = tree.query_ball_point(Pq[sel], rq[sel] + r_extra, return_sorted=False)
        n = np.fromiter(map(len, lists), np.int64, len(lists))
        if n.sum():
            qi.append(sel.repeat(n))
            tj.append(np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(n.sum())))
    if not qi:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(qi), np.concatenate(tj)


def segment_triangle_pairs(V, F, A, B, *, eps: float = 1e-12):
    """(segment index, triangle index) pairs where segment A[i]-B[i] crosses triangle F[j]
    of (V, F) strictly inside both (Moller-Trumbore, vectorised), ordered by triangle, then
    segment. Candidates: a segment can only cross a triangle whose centre is within the
    triangle's radius plus the segment's half length of its midpoint; the k-d tree is
    queried from the side with the larger radii, each with its own, so one long edge
    does not widen every query."""
    A = np.asarray(A, np.float64)
    B = np.asarray(B, np.float64)
    if len(A) == 0 or len(F) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    T = V[F]
    slo, shi = np.minimum(A, B), np.maximum(A, B)
    tlo, thi = T.min(1), T.max(1)
    tk = np.flatnonzero(((thi >= slo.min(0)) & (tlo <= shi.max(0))).all(1))
    sk = np.flatnonzero(((shi >= tlo.min(0)) & (slo <= thi.max(0))).all(1)) if len(tk) else tk
    if len(tk) == 0 or len(sk) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    c = T[tk].mean(1)
    rt = np.linalg.norm(T[tk] - c[:, None], axis=2).max(1)
    mid = 0.5 * (A[sk] + B[sk])
    hs = 0.5 * np.linalg.norm(B[sk] - A[sk], axis=1)
    if rt.max() >= hs.max():
        it, js = _ball_pairs(c, rt, mid, float(hs.max()))
    else:
        js, it = _ball_pairs(mid, hs, c, float(rt.max()))
    near = np.linalg.norm(c[it] - mid[js], axis=1) <= (rt[it] + hs[js]) * (1 + 1e-9)
    it, js = it[near], js[near]
    order = np.lexsort((js, it))
    si, ti = sk[js[order]], tk[it[order]]
    o, dvec = A[si], B[si] - A[si]
    v0, e1, e2 = T[ti, 0], T[ti, 1] - T[ti, 0], T[ti, 2] - T[ti, 0]
    p = np.cross(dvec, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > eps * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) * np.linalg.norm(dvec, axis=1)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = o - v0
    u = np.einsum("ij,ij->i", tv, p) * inv
    q = np.cross(tv, e1)
    w = np.einsum("ij,ij->i", dvec, q) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u > 0) & (w > 0) & (u + w < 1) & (t > 0) & (t < 1)
    return si[hit], ti[hit]


def edges(F, *, inverse: bool = False):
    """Unique undirected edges (k, 2) of triangles F, each sorted, in lexicographic order.
    ``inverse``: also, for each of the 3m half-edges ``F[:, [0, 1]], F[:, [1, 2]],
    F[:, [2, 0]]`` (stacked in that order), its row in the edges. (One integer key per
    edge, ``a * n + b``, sorts as the pairs do.)"""
    F = np.asarray(F)
    S = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    n = int(S.max()) + 1 if S.size else 1
    key = S[:, 0].astype(np.int64) * n + S[:, 1]
    u, inv = np.unique(key, return_inverse=True)
    E = np.stack([u // n, u % n], axis=1).astype(S.dtype, copy=False)
    return (E, inv.ravel()) if inverse else E


def components(F: np.ndarray, n: int) -> np.ndarray:
    """Connected-component label (n,) of every vertex of triangles F over n vertices."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return connected_components(A, directed=False)[1]


def plane_section_z0(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Points of the surface on Z = 0: vertices with z == 0 and edge crossings. (k, 3)."""
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    E = np.unique(np.sort(E, axis=1), axis=0)
    za, zb = V[E[:, 0], 2], V[E[:, 1], 2]
    cross = (za * zb) < 0
    a, b = V[E[cross, 0]], V[E[cross, 1]]
    t = (a[:, 2] / (a[:, 2] - b[:, 2]))[:, None]
    P = a + t * (b - a)
    P[:, 2] = 0.0
    on = np.unique(F)[V[np.unique(F), 2] == 0.0]
    return np.concatenate([V[on], P])


def profile_front_at(V: np.ndarray, F: np.ndarray, y: float) -> np.ndarray:
    """Front-most (max X) point of the Z = 0 section at height ``y``. (3,)."""
    z = V[F, 2]
    # generic robust approach: per triangle compute up to 2 points on Z=0
    pts = np.full((len(F), 2, 3), np.nan)
    cnt = np.zeros(len(F), dtype=np.int64)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        zi, zj = z[:, i], z[:, j]
        vi, vj = V[F[:, i]], V[F[:, j]]
        m = (zi * zj < 0) & (cnt < 2)
        t = np.where(m, zi / np.where(m, zi - zj, 1.0), 0.0)[:, None]
        p = vi + t * (vj - vi)
        idx = np.flatnonzero(m)
        pts[idx, cnt[idx]] = p[idx]
        cnt[idx] += 1
        m0 = (zi == 0) & (cnt < 2)
        idx = np.flatnonzero(m0)
        pts[idx, cnt[idx]] = vi[idx]
        cnt[idx] += 1
    ok = cnt == 2
    a, b = pts[ok, 0], pts[ok, 1]
    ya, yb = a[:, 1] - y, b[:, 1] - y
    m = (ya * yb <= 0) & (ya != yb)
    if not m.any():
        raise MeshError(f"profile curve does not reach height {y:.4f}")
    t = (ya[m] / (ya[m] - yb[m]))[:, None]
    P = a[m] + t * (b[m] - a[m])
    P[:, 2] = 0.0
    return P[np.argmax(P[:, 0])]


def face_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(m, 3) unit face normals, right-handed in the face's vertex order (zero for a
    degenerate face)."""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(n, 3) unit area-weighted vertex normals (outward for outward faces; zero for a
    vertex with no area). The face normals are summed in the order of F's columns, so
    the result is the same bytes on every call."""
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # length: twice the area
    N = np.zeros_like(V)
    for k in range(3):
        np.add.at(N, F[:, k], n)
    return N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300)


def signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    """Signed volume of a closed triangle mesh (positive when its faces point outward):
    the divergence theorem over the tetrahedra from the origin to each face."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def signed_distance(V: np.ndarray, F: np.ndarray, P: np.ndarray, *, sign: str = "winding",
                    normals: bool = False):
    """(distance, face, closest point[, normal]) of points ``P`` (k, 3) to the closed mesh
    (V, F), negative inside. ``sign="winding"``: the sign from the generalized winding
    number (robust to small holes and self-crossings; libigl computes this variant in single
    precision, so its distances are good to about 1e-4 of the mesh size); ``"pseudonormal"``: from the angle-
    weighted normal at the closest feature, which also gives that normal (``normals``:
    the outward direction there, for pushing a point off the surface)."""
    import igl

    kind = {"winding": igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER,
            "pseudonormal": igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_PSEUDONORMAL}[sign]
    d, fi, C, N = igl.signed_distance(np.ascontiguousarray(P, np.float64), np.ascontiguousarray(V, np.float64),
                                      np.ascontiguousarray(F, np.int64), kind)
    out = (np.asarray(d), np.asarray(fi, np.int64), np.asarray(C))
    return out + (np.asarray(N),) if normals else out


def barycentric_coordinates(P: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """(k, 3) barycentric coordinates of points ``P`` in the triangles ``(A, B, C)`` (each
    (k, 3); libigl's, unclamped)."""
    import igl

    return np.asarray(igl.barycentric_coordinates(*(np.ascontiguousarray(x, np.float64) for x in (P, A, B, C))))


def line_hits(X: np.ndarray, N: np.ndarray, V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(k, 3) ``[face, u, v]`` of the nearest hit of each line ``X + t N`` (either way) on
    (V, F), face -1 for none (libigl/Embree: float32 BVH)."""
    import igl.embree

    return np.asarray(igl.embree.line_mesh_intersection(np.ascontiguousarray(X, np.float64),
                                                        np.ascontiguousarray(N, np.float64),
                                                        np.ascontiguousarray(V, np.float64),
                                                        np.ascontiguousarray(F, np.int64)))


def first_ray_hits(origins: np.ndarray, dirs: np.ndarray, V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(k,) face of the first hit of each ray ``origin + t dir`` (t >= 0) on (V, F), -1 for
    none (libigl/Embree, float32 throughout)."""
    import igl.embree

    o = np.asarray(origins, np.float32)
    n = np.asarray(dirs, np.float32)
    ei = igl.embree.EmbreeIntersector()
    ei.init(np.asfortranarray(V, np.float32), np.asfortranarray(F, np.int32))
    return np.fromiter((ei.intersectRay_first(o[i], n[i], 0.0)[0] for i in range(len(o))),
                       dtype=np.int64, count=len(o))


def orient_components(F: np.ndarray):
    """``(F', component)``: the faces with a consistent winding within each edge-connected
    component (breadth-first, libigl) and each face's component id; which of the two
    windings a component gets is arbitrary (fix it with :func:`signed_volume`)."""
    import igl

    FF, C = igl.bfs_orient(np.ascontiguousarray(F, dtype=np.int64))
    return np.array(FF, dtype=np.int64), np.asarray(C, dtype=np.int64).ravel()


def winding_number(V: np.ndarray, F: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(k,) generalized winding number of the mesh at the points P (1 inside a closed
    outward mesh, 0 outside, fractional near holes; libigl's fast approximation)."""
    import igl

    return np.asarray(igl.fast_winding_number(np.ascontiguousarray(V, np.float64),
                                              np.ascontiguousarray(F, np.int64),
                                              np.ascontiguousarray(P, np.float64)))


def boundary_loops(F: np.ndarray) -> list[np.ndarray]:
    """Boundary loops of a triangle mesh as vertex index arrays (edges used once).

    Parameters
    ----------
    F : (m, 3) int64

    Returns
    -------
    list of (k,) int64, longest first.
    """
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = np.sort(E, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    B = E[cnt[inv.ravel()] == 1]
    nxt: dict[int, list[int]] = {}
    for a, b in B.tolist():
        nxt.setdefault(a, []).append(b)
    loops = []
    seen: set[int] = set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        cur = start
        while True:
            cand = [c for c in nxt.get(cur, []) if c not in seen]
            if not cand:
                break
            cur = cand[0]
            seen.add(cur)
            loop.append(cur)
        loops.append(np.asarray(loop, dtype=np.int64))
    loops.sort(key=len, reverse=True)
    return loops


def apply_transform(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Points ``P`` ((3,) or (n, 3)) mapped by the 4x4 affine ``T`` (rows are points, so
    ``P @ A.T + t``); one home, so every frame change rounds alike."""
    T = np.asarray(T, np.float64)
    return np.asarray(P, np.float64) @ T[:3, :3].T + T[:3, 3]


def sample_surface(V: np.ndarray, F: np.ndarray, n: int, seed: int = 0):
    """``(P, fi)``: ``n`` area-weighted random points on the surface (``(n, 3)``) and the
    face of each; uniform in each triangle (a reflected unit-square sample), fixed seed."""
    ar = triangle_areas(V, F)
    rng = np.random.default_rng(seed)
    fi = rng.choice(len(F), size=n, p=ar / ar.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    a, b, c = V[F[fi, 0]], V[F[fi, 1]], V[F[fi, 2]]
    return a + u[:, None] * (b - a) + v[:, None] * (c - a), fi


def self_intersecting_faces(V, F) -> np.ndarray:
    """``(m,) bool``: the triangles that cross another triangle of the same mesh
    (pymeshlab's per-face self-intersection test; triangles sharing a vertex or an edge
    count only when they overlap beyond it)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.ascontiguousarray(V, np.float64), np.ascontiguousarray(F, np.int32)))
    ms.compute_selection_by_self_intersections_per_face()
    return np.asarray(ms.current_mesh().face_selection_array(), bool)


def _named(name: str) -> str:
    return f"{name}: " if name else ""


def validate_mesh(V, F, *, name: str = "", min_vertices: int = 1, min_faces: int = 1,
                  needs: str = "", nondegenerate: bool = False):
    """``(V, F)`` as contiguous float64 ``(n, 3)`` / int64 ``(m, 3)`` arrays, or
    :class:`MeshError` with one line ``"<name>: <what is wrong>"`` (``name`` says which
    mesh: "skin", "render", ...; empty for a core whose wrapper names the file).

    The rules, in this order (the first one broken is reported):

    1. ``V`` is an (n, 3) array and ``F`` an (m, 3) array (an empty ``F`` of any width
       is reported as rule 6, a point cloud);
    2. ``V`` holds real numbers and ``F`` integers (by dtype: a float face array is a
       wrong file, not indices);
    3. at least ``min_vertices`` vertices (none: "has no vertices");
    4. every vertex finite (the count and the first bad vertex are named);
    5. every face index in ``[0, n)`` (a negative one and one past the end are named);
    6. at least ``min_faces`` triangles (none: "a point cloud"; ``needs`` says what the
       mesh is for: "a head surface");
    7. with ``nondegenerate``: not every triangle of zero area (some may be: clean
       removes them).
    """
    pre = _named(name)
    V = np.asarray(V)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3:
        raise MeshError(f"{pre}vertices must be an (n, 3) array, got shape {V.shape}")
    if F.ndim != 2 or (F.shape[1] != 3 and F.size):
        raise MeshError(f"{pre}faces must be an (m, 3) array of triangles, got shape {F.shape}")
    _check_real(V, pre, "vertex")
    if F.size and not np.issubdtype(F.dtype, np.integer):
        raise MeshError(f"{pre}face indices must be integers, got dtype {F.dtype}")
    if len(V) == 0:
        raise MeshError(f"{pre}mesh has no vertices")
    if len(V) < min_vertices:
        raise MeshError(f"{pre}mesh has only {len(V)} vertices; at least {min_vertices} needed")
    _check_finite(V, pre, "vertices", "vertex")
    if F.size == 0:
        raise MeshError(f"{pre}mesh has {len(V)} points but no faces (a point cloud, not a "
                        "surface mesh)")
    lo, hi = int(F.min()), int(F.max())
    if lo < 0:
        raise MeshError(f"{pre}faces hold a negative vertex index ({lo}; face index out of range)")
    if hi >= len(V):
        raise MeshError(f"{pre}faces refer to vertex {hi} but the mesh has only {len(V)} "
                        "vertices (face index out of range)")
    if len(F) < min_faces:
        raise MeshError(f"{pre}mesh has only {len(F)} triangles; "
                        f"{needs or 'it'} needs at least {min_faces}")
    V = np.ascontiguousarray(V, np.float64)
    F = np.ascontiguousarray(F, np.int64)
    if nondegenerate:
        area2 = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
        diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
        if diag == 0.0 or not (area2 > (1e-12 * diag) ** 2).any():
            raise MeshError(f"{pre}all {len(F)} triangles are degenerate (zero area)")
    return V, F


def _check_real(X, pre: str, what: str) -> None:
    """MeshError unless ``X`` holds real numbers (``what``: "vertex", "tet node")."""
    if not np.issubdtype(X.dtype, np.number) or np.issubdtype(X.dtype, np.complexfloating):
        raise MeshError(f"{pre}{what} coordinates must be real numbers, got dtype {X.dtype}")


def _check_finite(X, pre: str, rows: str, row: str) -> None:
    """MeshError naming how many rows of ``X`` are not finite, and the first one."""
    finite = np.isfinite(X).all(axis=1)
    if not finite.all():
        raise MeshError(f"{pre}{int((~finite).sum())} {rows} have NaN or infinite coordinates "
                        f"(first is {row} {int(np.flatnonzero(~finite)[0])})")


def validate_tets(TV, TT, *, name: str = "", positive: bool = False):
    """``(TV, TT)`` as contiguous float64 ``(n, 3)`` / int64 ``(t, 4)`` arrays, or
    :class:`MeshError` ``"<name>: <what is wrong>"``. Rules, in order: ``TV`` an (n, 3)
    array of finite real numbers, ``TT`` a non-empty (t, 4) integer array ("no tets"),
    every node index in ``[0, n)``; with ``positive``, every tet of positive signed volume
    (the count of degenerate or inverted ones is named: a simulation divides by them)."""
    pre = _named(name)
    TV = np.asarray(TV)
    TT = np.asarray(TT)
    if TV.ndim != 2 or TV.shape[1] != 3:
        raise MeshError(f"{pre}tet nodes must be an (n, 3) array, got shape {TV.shape}")
    _check_real(TV, pre, "tet node")
    _check_finite(TV, pre, "tet nodes", "node")
    if TT.size == 0:
        raise MeshError(f"{pre}no tets")
    if TT.ndim != 2 or TT.shape[1] != 4:
        raise MeshError(f"{pre}tets must be a (t, 4) array, got shape {TT.shape}")
    if not np.issubdtype(TT.dtype, np.integer):
        raise MeshError(f"{pre}tet node indices must be integers, got dtype {TT.dtype}")
    if int(TT.min()) < 0 or int(TT.max()) >= len(TV):
        raise MeshError(f"{pre}a tet refers to node {int(TT.max()) if TT.max() >= len(TV) else int(TT.min())} "
                        f"but there are {len(TV)} nodes (tet index out of range)")
    TV = np.ascontiguousarray(TV, np.float64)
    TT = np.ascontiguousarray(TT, np.int64)
    if positive:
        a, b, c, d = (TV[TT[:, i]] for i in range(4))
        vol = np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a))
        if not (vol > 0).all():
            raise MeshError(f"{pre}{int((vol <= 0).sum())} tets are degenerate or inverted "
                            "(signed volume not positive)")
    return TV, TT
