"""Contact for the quasistatic solve: the skin against itself (lips on lips, lid on lid)
and against rigid inner parts (teeth, eyeballs). Pure: arrays in, arrays out.

Geometry
--------
The contact surface is the skin mesh itself (the output ``skin.ply``), not the tets'
boundary: a skin vertex ``s`` is bound to three tet nodes, ``y_s = V_s + sum_j b_sj
(x_{t_sj} - X0_{t_sj})`` (``skin_tri``, ``skin_tri_bary``), an affine map of the nodes, so
keeping the skin apart keeps exactly the surface the user sees apart. Rigid parts are
triangle meshes whose vertices are Dirichlet data (fixed with the cranium, or turned with
the jaw); they carry no unknowns.

Contact pairs are point-triangle pairs: a skin vertex against a skin triangle or a
part's triangle, and a part's vertex against a skin triangle (a tooth's corner must
not poke through the lip either); and pairs of skin edges (:meth:`Contact._near_edges`).
Left out, as decided in the rest state:

* a skin vertex and a triangle of its own 2-ring (its triangles and their neighbours);
  two skin edges with an end within two edges of an end of the other;
* a point and a triangle (two edges) whose rest normals do not face each other (``n_p .
  n_t >= facing_cos``): surfaces that can meet face each other (lip on lip, lid on lid,
  lip on tooth, lid on eyeball), while the neighbours on one smooth sheet share a normal;
  except the layers of a tight fold, much closer at rest than their elements are long
  (``fold_frac``; the lid slit) or closer than the activation distance (``fold_abs_frac``
  of ``dhat``; the corners of the lid fissure, where the mesh is that fine and the
  closing lids squash the sheet until it folds over itself), which are kept whatever
  their normals and mesh distance (the skin is bound to the tets with a fixed offset,
  so it can fold where the flesh under it does not; such a pair's activation distance,
  below half its rest distance, leaves the barrier zero at rest);
* a skin vertex inside a part at rest, against that part, and a part's vertex inside
  the skin at rest (a tooth already in the lip), against the skin: those have crossed
  before the solve starts, and a barrier would only hold them there.

Barrier (IPC, Li et al. 2020)
-----------------------------
Per pair at distance ``d``: ``k_p b(d, h)`` with ``b = -(d - h)^2 log(d / h)`` for
``d < h``, 0 above (C2 at ``h``, infinite at ``d = 0``). The activation distance of a
pair is ``h = min(dhat, rest_frac * d_rest)`` with ``d_rest`` the pair's distance in the
rest state: a pair that is close at rest (lips that touch, a lid on the eyeball, a tooth
against the lip) gets a proportionally small one, so the barrier is exactly zero at rest
and zero activation still gives exactly zero displacement. The stiffness ``k_p = stiff *
a_p / h`` (``a_p`` the point's lumped area) makes the barrier's pressure at a given
fraction of ``h`` the same, in Pa, for every pair, whatever its mesh size.

The gradient is exact: the distance's gradient is that of ``|p - sum w_k t_k|`` at the
closest point's weights ``w`` (the closest point minimises over ``w``, so moving ``w``
changes nothing to first order). The Hessian of a point-triangle pair is exact:
``k_p (b''(d) g g^T + b'(d) hess d)`` (:func:`point_triangle_distance_hessian`; ``hess
d`` takes the closest point's sliding over the triangle into account, so a point over a
face has no curvature in its plane; ``hessian="exact"``), or projected per pair onto
its positive eigenvalues (``"projected"``; a moving triangle's rotation makes it
indefinite), or the Gauss-Newton term ``k_p b'' g g^T`` alone (``"gauss_newton"``, the
edge-edge pairs always), positive semidefinite since ``b'' >= 0`` below ``h``. Near the
solution the Newton iteration tries the exact one first, as it does the flesh's: with
Gauss-Newton alone it converges only linearly once hundreds of pairs are active. Far
from it (a step from rest, pairs coming and going) it uses Gauss-Newton, which the
exact and the projected Hessians there mislead into steps that drive pairs deep into
their barriers.

Crossing-free steps
-------------------
A line search must never step across a contact, as it never accepts an inverted tet.
For a step ``Y -> Y + a D`` (``a`` in [0, 1]): the candidate pairs are those whose
swept bounding balls come within ``dhat`` (:meth:`Contact.pairs`; a pair outside stays
farther than ``dhat`` for the whole step, so the barrier on the candidates is the
barrier at every ``a``). For each candidate, the earliest time its point is coplanar
with its triangle and inside it (a cubic in ``a``, roots by bisection on its monotone
pieces) is its time of impact. Two sheets can also cross edge through edge with no
vertex passing through a triangle: the skin's edge pairs whose swept balls meet get the
same test (coplanar and touching, :func:`edge_impact_times`), with no barrier of their
own (the point-triangle barrier of their vertices keeps the sheets apart; the edge test
only forbids the step that would carry one edge through another). The step is capped at
``toi_frac`` of the smallest time (:meth:`Contact.max_step`). On top, a state with any
pair at ``d <= 0`` has infinite energy.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import (MeshTree, edges, face_normals, point_triangle_closest,
                                       segment_segment_closest, signed_volume, vertex_normals)

__all__ = ["Contact", "Pairs", "barrier", "impact_times", "edge_impact_times",
           "point_triangle_distance_hessian"]


def barrier(d, h):
    """``(b, b', b'')`` of ``b(d, h) = -(d - h)^2 log(d / h)`` for ``0 < d < h`` (0 at and
    above ``h``); arrays of the same shape."""
    d = np.asarray(d, np.float64)
    h = np.asarray(h, np.float64)
    on = d < h
    dd = np.where(on, d, h)
    x = dd - h
    lg = np.log(dd / h)
    b = np.where(on, -x * x * lg, 0.0)
    b1 = np.where(on, -2.0 * x * lg - x * x / dd, 0.0)
    b2 = np.where(on, -2.0 * lg - 4.0 * x / dd + x * x / (dd * dd), 0.0)
    return b, b1, b2


def point_triangle_distance_hessian(P, A, B, C, W, d):
    """``(k, 12, 12)``: the Hessian of the distance of points ``P`` to triangles ``(A, B,
    C)`` (each (k, 3)) with respect to ``(P, A, B, C)``, at their closest points' weights
    ``W`` (k, 3) (:func:`tasks.geometry.point_triangle_closest`) and distances ``d`` (k,)
    (> 0).

    ``d = min_w |r|``, ``r = P - sum_k w_k T_k``, the minimum over the weights free in the
    closest point's region (two in the face, one on an edge, none at a vertex). At fixed
    weights the Hessian of ``|r|`` is ``M^T (I - n n^T) M / d`` (``M = [I, -w_a I, -w_b I,
    -w_c I]``, ``n = r / d``); minimising over the free weights ``s`` takes away
    ``H_xs H_ss^-1 H_sx``, with ``H_ss = J^T J / d`` (``J`` the columns ``dr/ds = -(T_j -
    T_i)``, in the tangent plane) and ``H_xs = M^T J / d + X`` (``X``: ``d^2 r / dx ds``
    dotted with ``n``, ``+n`` at ``T_i`` and ``-n`` at ``T_j``). So a point over a face has
    no curvature in the face's plane, one by an edge curves about the edge's line only,
    and one by a vertex about the vertex."""
    P, A, B, C, W = (np.asarray(x, np.float64).reshape(-1, 3) for x in (P, A, B, C, W))
    d = np.asarray(d, np.float64).reshape(-1)
    k = len(P)
    T = np.stack([A, B, C], axis=1)  # (k, 3, 3)
    r = P - np.einsum("kj,kjd->kd", W, T)
    n = r / d[:, None]
    coef = np.concatenate([np.ones((k, 1)), -W], axis=1)  # (k, 4)
    I3 = np.eye(3)
    M = np.einsum("kj,ab->kajb", coef, I3).reshape(k, 3, 12)
    Pn = I3[None] - np.einsum("ka,kb->kab", n, n)
    H = np.einsum("kai,kab,kbj->kij", M, Pn, M) / d[:, None, None]
    # the free weights' directions: (i, j) triangle corners, s moving weight from i to j
    on = W > 0
    nfree = on.sum(1) - 1  # 2 face, 1 edge, 0 vertex
    first = np.argmax(on, axis=1)
    last = 2 - np.argmax(on[:, ::-1], axis=1)
    ii = np.stack([first, first], axis=1)  # face: (a, b), (a, c); edge: (i, j)
    jj = np.stack([np.where(nfree == 2, 1, last), np.where(nfree == 2, 2, last)], axis=1)
    Jc = np.zeros((k, 3, 2))
    X = np.zeros((k, 12, 2))
    rows = np.arange(k)
    for c in range(2):
        use = nfree > c
        u = rows[use]
        Jc[u, :, c] = -(T[u, jj[u, c]] - T[u, ii[u, c]])
        for a in range(3):
            X[u, 3 + 3 * ii[u, c] + a, c] += n[u, a]
            X[u, 3 + 3 * jj[u, c] + a, c] -= n[u, a]
    Bx = np.einsum("kai,kac->kic", M, Jc) / d[:, None, None] + X
    Cs = np.einsum("kac,kae->kce", Jc, Jc) / d[:, None, None]
    for c in range(2):  # an unused (or degenerate) direction: identity, a zero column in Bx
        unused = (nfree <= c) | (Cs[:, c, c] <= 1e-24 * np.maximum(Cs[:, 1 - c, 1 - c], 1e-300))
        Cs[unused, c, :] = 0.0
        Cs[unused, :, c] = 0.0
        Cs[unused, c, c] = 1.0
        Bx[unused, :, c] = 0.0
    H -= np.einsum("kic,kce,kje->kij", Bx, np.linalg.inv(Cs), Bx)
    return 0.5 * (H + np.transpose(H, (0, 2, 1)))


def _cubic_coefficients(p0, dp, a0, da, b0, db, c0, dc):
    """Coefficients ``(k0, k1, k2, k3)`` of ``f(t) = (p - a) . ((b - a) x (c - a))`` along
    the linear motion (six times the signed volume of the point and the triangle)."""
    q0, dq = p0 - a0, dp - da
    e0, de = b0 - a0, db - da
    g0, dg = c0 - a0, dc - da
    C0 = np.cross(e0, g0)
    C1 = np.cross(de, g0) + np.cross(e0, dg)
    C2 = np.cross(de, dg)

    def dot(x, y):
        return np.einsum("ij,ij->i", x, y)

    return dot(q0, C0), dot(q0, C1) + dot(dq, C0), dot(q0, C2) + dot(dq, C1), dot(dq, C2)


def _earliest_coplanar(k, hit, *, n_bisect: int = 60):
    """Per pair, the earliest ``t`` in [0, 1] at which the cubic with coefficients ``k =
    (k0, k1, k2, k3)`` (each (m,)) has a root where ``hit(idx, t)`` holds; ``inf`` where
    there is none. The cubic's stationary points (a quadratic's roots) split [0, 1] into
    monotone pieces, each bisected where it changes sign; the time returned is the
    bracket's start, before the root."""
    k0, k1, k2, k3 = k
    m = len(k0)
    out = np.full(m, np.inf)
    if m == 0:
        return out
    qa, qb, qc = 3 * k3, 2 * k2, k1  # f'(t) = 3 k3 t^2 + 2 k2 t + k1
    disc = qb * qb - 4 * qa * qc
    sq = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        r1 = np.where(np.abs(qa) > 0, (-qb - sq) / (2 * qa), np.where(np.abs(qb) > 0, -qc / qb, np.nan))
        r2 = np.where(np.abs(qa) > 0, (-qb + sq) / (2 * qa), np.nan)
    r1 = np.where(disc >= 0, r1, np.nan)
    r2 = np.where(disc >= 0, r2, np.nan)
    knots = np.stack([np.zeros(m), np.clip(np.fmin(r1, r2), 0, 1), np.clip(np.fmax(r1, r2), 0, 1),
                      np.ones(m)], axis=1)
    knots = np.where(np.isnan(knots), 1.0, knots)
    knots.sort(axis=1)

    def f(t):
        return k0 + t * (k1 + t * (k2 + t * k3))

    for i in range(3):  # the monotone pieces, earliest first
        lo, hi = knots[:, i].copy(), knots[:, i + 1].copy()
        flo, fhi = f(lo), f(hi)
        todo = np.isinf(out) & (hi > lo) & (flo * fhi <= 0)
        if not todo.any():
            continue
        idx = np.flatnonzero(todo)
        lo, hi, flo = lo[idx], hi[idx], flo[idx]
        for _ in range(n_bisect):
            mid = 0.5 * (lo + hi)
            fm = k0[idx] + mid * (k1[idx] + mid * (k2[idx] + mid * k3[idx]))
            left = flo * fm <= 0
            hi = np.where(left, mid, hi)
            lo = np.where(left, lo, mid)
            flo = np.where(left, flo, fm)
        ok = hit(idx, hi)
        out[idx[ok]] = lo[ok]
    return out


def impact_times(P0, DP, A0, DA, B0, DB, C0, DC, *, tol_rel: float = 1e-6, n_bisect: int = 60):
    """Earliest time ``t`` in [0, 1] at which a point moving ``P0 + t DP`` passes through
    its triangle moving ``(A0 + t DA, ...)`` (coplanar and inside: the closest point's
    distance at that time below ``tol_rel`` of the triangle's size), per pair; ``inf``
    when it does not (:func:`_earliest_coplanar`)."""
    size = np.maximum.reduce([np.linalg.norm(B0 - A0, axis=1), np.linalg.norm(C0 - A0, axis=1),
                              np.linalg.norm(B0 + DB - A0 - DA, axis=1),
                              np.linalg.norm(C0 + DC - A0 - DA, axis=1)]) if len(P0) else np.zeros(0)

    def hit(idx, t):
        tt = t[:, None]
        d, _ = point_triangle_closest(P0[idx] + tt * DP[idx], A0[idx] + tt * DA[idx],
                                      B0[idx] + tt * DB[idx], C0[idx] + tt * DC[idx])
        return d <= tol_rel * np.maximum(size[idx], 1e-300)

    return _earliest_coplanar(_cubic_coefficients(P0, DP, A0, DA, B0, DB, C0, DC), hit, n_bisect=n_bisect)


def edge_impact_times(A0, DA, B0, DB, C0, DC, E0, DE, *, tol_rel: float = 1e-6, n_bisect: int = 60):
    """Earliest time ``t`` in [0, 1] at which a moving edge ``A B`` passes through a moving
    edge ``C E`` (coplanar and touching: the segments' distance at that time below
    ``tol_rel`` of their length), per pair; ``inf`` when it does not. Two surfaces can
    cross edge through edge with no vertex passing through a triangle, so a step free of
    crossings needs both tests."""
    size = np.maximum.reduce([np.linalg.norm(B0 - A0, axis=1), np.linalg.norm(E0 - C0, axis=1),
                              np.linalg.norm(B0 + DB - A0 - DA, axis=1),
                              np.linalg.norm(E0 + DE - C0 - DC, axis=1)]) if len(A0) else np.zeros(0)

    def hit(idx, t):
        tt = t[:, None]
        d, _, _ = segment_segment_closest(A0[idx] + tt * DA[idx], B0[idx] + tt * DB[idx],
                                          C0[idx] + tt * DC[idx], E0[idx] + tt * DE[idx])
        return d <= tol_rel * np.maximum(size[idx], 1e-300)

    # coplanar: (C - A) . ((B - A) x (E - A)) = 0, the point-triangle cubic of C and (A, B, E)
    return _earliest_coplanar(_cubic_coefficients(C0, DC, A0, DA, B0, DB, E0, DE), hit, n_bisect=n_bisect)


def _size_classes(r):
    """Indices of ``r`` in size classes (cut at its 50th, 80th, 95th and 99th percentiles),
    so that a k-d tree query per pair of classes can use the class's largest radius."""
    if not len(r) or r.max() <= 0:
        return [np.arange(len(r))]
    cut = np.unique(np.percentile(r, [50, 80, 95, 99]))
    c = np.searchsorted(cut, r, side="left")
    return [i for i in (np.flatnonzero(c == k) for k in range(len(cut) + 1)) if len(i)]


def _in_sorted(keys: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``(len(q),) bool``: which of ``q`` are in the sorted ``keys`` (a binary search
    per query, the keys sorted once when the sets are built)."""
    q = np.asarray(q)
    if not len(keys):
        return np.zeros(q.shape, bool)
    pos = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
    return keys[pos] == q


@dataclasses.dataclass
class Pairs:
    """Contact pairs. Point-triangle: ``p`` (k,) point ids, ``t`` (k,) triangle ids, ``h``
    (k,) activation distances, ``k`` (k,) barrier stiffnesses. Edge-edge (skin edges,
    rows of :attr:`Contact.skin_edges`): ``ea``, ``eb`` (j,) with ``eh``, ``ek`` likewise."""

    p: np.ndarray
    t: np.ndarray
    h: np.ndarray
    k: np.ndarray
    ea: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    eb: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    eh: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    ek: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))

    def __len__(self):
        return len(self.p) + len(self.ea)

    @property
    def h_all(self):
        """(k + j,) activation distances, point-triangle pairs first."""
        return np.concatenate([self.h, self.eh])

    @property
    def k_all(self):
        return np.concatenate([self.k, self.ek])


class Contact:
    """The contact surface of one model: the bound skin and the rigid parts.

    Parameters
    ----------
    TV : (n, 3) rest tet nodes
    skin_V : (s, 3) rest skin vertices; skin_F : (f, 3) skin faces
    skin_tri : (s, 3) int, the tet nodes each skin vertex is bound to; skin_bary : (s, 3)
    parts : sequence of ``(V (k, 3), F (l, 3), moves_with_jaw)``: rigid meshes in their
        rest position (the jaw's turn of a load step is applied by the caller,
        :meth:`part_positions`)
    dhat : activation distance (m); stiffness : ``stiff`` of the module docstring (Pa)
    rest_frac : a pair activates at ``min(dhat, rest_frac * d_rest)``
    toi_frac : a step goes at most this fraction of the way to the earliest impact
    facing_cos : a pair whose rest normals have a cosine above this is left out
    margin : the Verlet list's margin (m, :meth:`pairs`)
    edge_dhat_frac : the edge-edge pairs' activation distance, as a fraction of ``dhat``:
        the point-triangle barrier keeps sheets in contact apart, so the edges' barrier
        only needs to act where edges come far closer than that (a tight fold whose layers
        share a normal, where no point-triangle pair is admissible); a small one keeps it
        out of ordinary contact, where nearly parallel edges make a rough distance
    fold_frac : a skin vertex and a skin triangle (two skin edges) closer at rest than this
        fraction of the triangle's (the longer edge's) length, not incident, are a tight
        fold's layers (the lid slit, where the bound skin can fold over its neighbours):
        admitted whatever their normals and however near on the mesh
    fold_abs_frac : likewise for pairs closer at rest than this fraction of ``dhat``,
        whatever their length (a fine mesh's neighbours that only a squashing brings
        within reach)
    """

    def __init__(self, TV, skin_V, skin_F, skin_tri, skin_bary, parts=(), *, dhat: float = 1e-3,
                 stiffness: float = 1e4, rest_frac: float = 0.5, toi_frac: float = 0.8,
                 facing_cos: float = 0.0, margin: float = 1.5e-3, edge_dhat_frac: float = 0.1,
                 fold_frac: float = 0.25, fold_abs_frac: float = 1.0):
        self.TV = np.asarray(TV, np.float64)
        SV = np.asarray(skin_V, np.float64)
        SF = np.asarray(skin_F, np.int64)
        self.tri = np.asarray(skin_tri, np.int64)
        self.bary = np.asarray(skin_bary, np.float64)
        if self.tri.shape != (len(SV), 3) or self.bary.shape != (len(SV), 3):
            raise MeshError(f"the skin binding has {len(self.tri)} rows, the skin {len(SV)} vertices")
        if not (dhat > 0 and stiffness > 0 and 0 < rest_frac < 1 and 0 < toi_frac < 1):
            raise MeshError("contact: dhat and stiffness must be > 0, rest_frac and toi_frac in (0, 1)")
        self.dhat, self.stiffness, self.rest_frac, self.toi_frac = float(dhat), float(stiffness), \
            float(rest_frac), float(toi_frac)
        self.n_skin = len(SV)
        # offset of the affine skin map: y = c0 + sum_j b_j x_{t_j}
        self.c0 = SV - np.einsum("sj,sjk->sk", self.bary, self.TV[self.tri])
        self.facing_cos = float(facing_cos)
        self.margin = float(margin)
        self.edge_dhat = float(edge_dhat_frac) * self.dhat
        self._list, self._ref, self.n_rebuilds = None, None, 0
        #: pairs below their activation distance in the last :meth:`energy` evaluation
        self.last_active = 0

        def outward(V, F):  # a closed mesh's normals, flipped when it is wound inward
            s = 1.0 if signed_volume(V, F) >= 0 else -1.0
            return s * vertex_normals(V, F), s * face_normals(V, F)

        VN, FN = outward(SV, SF)
        Vs, Fs, jaw_pt, vns, fns = [SV], [SF], [np.zeros(len(SV), bool)], [VN], [FN]
        owner = [np.full(len(SV), -1)]  # the part a point belongs to (-1: skin)
        tri_owner = [np.full(len(SF), -1)]
        skin_in = []  # per part: skin vertices inside it at rest
        part_in_skin = []
        skin_tree = MeshTree(SV, SF)
        self.part_slices = []
        off = len(SV)
        for i, (V, F, moves) in enumerate(parts):
            V = np.asarray(V, np.float64).reshape(-1, 3)
            F = np.asarray(F, np.int64).reshape(-1, 3)
            vn, fn = outward(V, F)
            Vs.append(V)
            Fs.append(F + off)
            vns.append(vn)
            fns.append(fn)
            jaw_pt.append(np.full(len(V), bool(moves)))
            owner.append(np.full(len(V), i))
            tri_owner.append(np.full(len(F), i))
            skin_in.append(MeshTree(V, F).winding_number(SV) > 0.5)
            part_in_skin.append(skin_tree.winding_number(V) > 0.5)
            self.part_slices.append((off, off + len(V), bool(moves)))
            off += len(V)
        self.Y0 = np.concatenate(Vs)
        self.F = np.concatenate(Fs)
        self.jaw_points = np.concatenate(jaw_pt)
        self.VN, self.FN = np.concatenate(vns), np.concatenate(fns)
        self.owner, self.tri_owner = np.concatenate(owner), np.concatenate(tri_owner)
        # crossed at rest: skin vertex s inside part i (column i), a part vertex inside the skin
        self.skin_in = np.stack(skin_in, axis=1) if skin_in else np.zeros((len(SV), 0), bool)
        self.part_in_skin = np.concatenate([np.zeros(len(SV), bool)] + part_in_skin)
        self.n_points = len(self.Y0)
        self.skin_tris = np.arange(len(SF))
        self.part_tris = np.arange(len(SF), len(self.F))
        # lumped vertex areas (a third of each incident triangle's)
        T = self.Y0[self.F]
        ar = 0.5 * np.linalg.norm(np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]), axis=1)
        self.area = np.bincount(self.F.ravel(), weights=np.repeat(ar / 3.0, 3), minlength=self.n_points)
        # a skin vertex's 1-ring neighbours (sorted edge keys), for the 2-ring exclusion
        E = edges(SF)
        self._ekey = np.sort(E[:, 0].astype(np.int64) * self.n_points + E[:, 1])
        self.skin_edges = np.asarray(E, np.int64)  # (e, 2) skin vertex (= point) ids
        # skin vertex pairs at most two edges apart (sorted keys), for the edge pairs' exclusion
        ns = len(SV)
        A1 = sp.csr_matrix((np.ones(2 * len(E)), (np.r_[E[:, 0], E[:, 1]], np.r_[E[:, 1], E[:, 0]])),
                           shape=(ns, ns))
        A2 = ((A1 @ A1) + A1).tocoo()
        self._hop2 = np.unique(A2.row.astype(np.int64) * ns + A2.col.astype(np.int64))
        # edge normals (the mean of their faces' rest normals) and the tight folds' edge pairs
        fk = np.sort(SF[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        ek = self.skin_edges[:, 0] * ns + self.skin_edges[:, 1]
        eorder = np.argsort(ek, kind="stable")
        fe = eorder[np.searchsorted(ek[eorder], fk[:, 0] * ns + fk[:, 1])]
        EN = np.zeros((len(E), 3))
        np.add.at(EN, fe, np.repeat(FN, 3, axis=0))
        self.EN = EN / np.maximum(np.linalg.norm(EN, axis=1, keepdims=True), 1e-300)
        self.fold_frac = float(fold_frac)
        self.fold_abs = float(fold_abs_frac) * self.dhat
        self._fold_keys = np.zeros(0, np.int64)
        self._pt_fold_keys = np.zeros(0, np.int64)
        if len(SF):  # a skin vertex and a skin triangle (not its own) closer than the folds' rule
            from scipy.spatial import cKDTree

            T = SV[SF]
            lt = np.linalg.norm(T - T[:, [1, 2, 0]], axis=2).max(1)  # longest edge
            ct = T.mean(1)
            rt = np.sqrt(((T - ct[:, None]) ** 2).sum(2).max(1)) + np.maximum(self.fold_frac * lt, self.fold_abs)
            tree = cKDTree(SV)
            ps, ts = [], []
            for cl in _size_classes(rt):
                M = cKDTree(ct[cl]).sparse_distance_matrix(tree, float(rt[cl].max()), output_type="ndarray")
                ts.append(cl[M["i"].astype(np.int64)])
                ps.append(M["j"].astype(np.int64))
            pp, tt = np.concatenate(ps), np.concatenate(ts)
            ok = (SF[tt] != pp[:, None]).all(1)
            pp, tt = pp[ok], tt[ok]
            d0, _ = point_triangle_closest(SV[pp], T[tt, 0], T[tt, 1], T[tt, 2])
            ok = d0 < np.maximum(self.fold_frac * lt[tt], self.fold_abs)
            self._pt_fold_keys = np.unique(pp[ok] * len(self.F) + tt[ok])
        if len(E):
            le = np.linalg.norm(SV[E[:, 0]] - SV[E[:, 1]], axis=1)
            ce0 = 0.5 * (SV[E[:, 0]] + SV[E[:, 1]])
            # a fold's distance is below max(fold_frac * max(la, lb), fold_abs): in the
            # balls' radii
            a, b = self._edge_candidates(ce0, 0.5 * le + np.maximum(self.fold_frac * le, self.fold_abs),
                                         0.0, one_sheet=False)
            d0, _, _ = segment_segment_closest(SV[E[a, 0]], SV[E[a, 1]], SV[E[b, 0]], SV[E[b, 1]])
            fold = d0 < np.maximum(self.fold_frac * np.maximum(le[a], le[b]), self.fold_abs)
            self._fold_keys = a[fold] * len(E) + b[fold]  # sorted (a, b are)

    # ------------------------------------------------------------------ positions
    def skin_positions(self, X):
        """(s, 3) skin vertices of the tet nodes ``X``."""
        return self.c0 + np.einsum("sj,sjk->sk", self.bary, X[self.tri])

    def part_positions(self, jaw_fn=None):
        """(k, 3) part vertices, those moving with the jaw mapped by ``jaw_fn`` (rest if None)."""
        P = self.Y0[self.n_skin:].copy()
        if jaw_fn is not None:
            m = self.jaw_points[self.n_skin:]
            if m.any():
                P[m] = jaw_fn(P[m])
        return P

    def positions(self, X, parts_Y):
        return np.concatenate([self.skin_positions(X), parts_Y])

    # ------------------------------------------------------------------ pairs
    def _adjacent(self, a, b):
        return _in_sorted(self._ekey, np.minimum(a, b) * self.n_points + np.maximum(a, b))

    def _balls(self, Y, D=None):
        """Bounding balls of the motion ``Y -> Y + D`` (``D`` None: at ``Y``): the points'
        (centre, radius: their paths') and the triangles' (the ball about the mean of the
        start and end corners through the farthest), ``(cp, rp, ct, rt)``."""
        T = Y[self.F]
        if D is None:
            ct = T.mean(1)
            return Y, np.zeros(len(Y)), ct, np.sqrt(((T - ct[:, None]) ** 2).sum(2).max(1))
        corners = np.concatenate([T, (Y + D)[self.F]], axis=1)  # (f, 6, 3)
        ct = corners.mean(1)
        return (Y + 0.5 * D, 0.5 * np.sqrt((D * D).sum(1)), ct,
                np.sqrt(((corners - ct[:, None]) ** 2).sum(2).max(1)))

    def _near(self, Y, gap, D=None) -> Pairs:
        """Every admissible pair whose bounding balls of the motion ``Y -> Y + D``
        (:meth:`_balls`; ``D`` None: at ``Y``) come within ``gap``, with its activation
        distance and stiffness; ordered by point, then triangle.

        The candidates come from k-d tree against k-d tree queries: points and triangles
        each in size classes of their balls, every pair of classes queried with its
        largest radii (so a few long paths or large triangles do not widen the query of
        all). The exact ball test goes first (a few flops per raw candidate), then the
        static admission (facing normals; the fold keys' binary search only for the
        pairs whose normals do not face)."""
        from scipy.spatial import cKDTree

        cp, rp, ct, rt = self._balls(Y, D)

        pcl, tcl = _size_classes(rp), _size_classes(rt)
        ptrees = [cKDTree(cp[i]) for i in pcl]
        n_skin_tri = len(self.skin_tris)
        ts, ps = [], []
        for ti in tcl:
            tt = cKDTree(ct[ti])
            for pi, ptree in zip(pcl, ptrees):
                M = tt.sparse_distance_matrix(ptree, float(rt[ti].max() + rp[pi].max()) + gap,
                                              output_type="ndarray")
                t = ti[M["i"].astype(np.int64)]
                p = pi[M["j"].astype(np.int64)]
                ok = (p < self.n_skin) | (t < n_skin_tri)  # no part against a part
                dd = cp[p] - ct[t]
                ok &= np.einsum("ij,ij->i", dd, dd) <= (rp[p] + rt[t] + gap) ** 2
                t, p = t[ok], p[ok]
                ok = np.einsum("ij,ij->i", self.VN[p], self.FN[t]) < self.facing_cos
                ok[~ok] = self._is_pt_fold(p[~ok], t[~ok])  # the fold keys' lookup only where needed
                ts.append(t[ok])
                ps.append(p[ok])
        t = np.concatenate(ts) if ts else np.zeros(0, np.int64)
        p = np.concatenate(ps) if ps else np.zeros(0, np.int64)
        tp = self.tri_owner[t]
        crossed = np.where(p < self.n_skin,
                           (tp >= 0) & self.skin_in[np.minimum(p, self.n_skin - 1), np.maximum(tp, 0)]
                           if self.skin_in.shape[1] else False,
                           self.part_in_skin[p])
        p, t = p[~crossed], t[~crossed]
        Ft = self.F[t]
        skin_pair = (p < self.n_skin) & (t < n_skin_tri)
        excl = np.zeros(len(p), bool)
        if skin_pair.any():
            for k in range(3):
                c = Ft[:, k]
                excl |= skin_pair & ((c == p) | self._adjacent(p, c))
        excl &= ~self._is_pt_fold(p, t)  # a tight fold's layers, however near on the mesh
        p, t = p[~excl], t[~excl]
        order = np.lexsort((t, p))
        p, t = p[order], t[order]
        Ft = self.F[t]
        d_rest, _ = point_triangle_closest(self.Y0[p], self.Y0[Ft[:, 0]], self.Y0[Ft[:, 1]], self.Y0[Ft[:, 2]])
        h = np.minimum(self.dhat, self.rest_frac * d_rest)
        ok = h > 1e-9 * self.dhat
        p, t, h = p[ok], t[ok], h[ok]
        k = self.stiffness * self.area[p] / h
        ea, eb, eh, ek = self._near_edges(Y, gap - self.dhat + self.edge_dhat, D)
        return Pairs(p=p, t=t, h=h, k=k, ea=ea, eb=eb, eh=eh, ek=ek)

    def _edge_candidates(self, ce, re, gap, admit=None, *, one_sheet: bool = True):
        """Skin edge pairs ``(a, b)``, ``a < b``, sorted, whose balls ``(ce, re)`` come within
        ``gap`` (k-d tree queries by size class, as :meth:`_near`), passing ``admit(a, b)``
        (a static test, applied after the ball test) when given. Edges sharing a
        vertex are left out, and with ``one_sheet`` also those with an end within two edges
        of an end of the other, unless they are a tight fold's layers."""
        from scipy.spatial import cKDTree

        E = self.skin_edges
        cls = _size_classes(re)
        trees = [cKDTree(ce[i]) for i in cls]
        A, B = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
        for x, (ia, ta) in enumerate(zip(cls, trees)):
            for ib, tb in zip(cls[x:], trees[x:]):
                r = float(re[ia].max() + re[ib].max()) + gap
                if tb is ta:  # one class: each unordered pair once
                    M = ta.query_pairs(r, output_type="ndarray").astype(np.int64)
                    a, b = ia[M[:, 0]], ia[M[:, 1]]
                else:  # two classes: disjoint edge sets, each pair once
                    M = ta.sparse_distance_matrix(tb, r, output_type="ndarray")
                    a, b = ia[M["i"].astype(np.int64)], ib[M["j"].astype(np.int64)]
                a, b = np.minimum(a, b), np.maximum(a, b)
                dd = ce[a] - ce[b]
                ok = np.einsum("ij,ij->i", dd, dd) <= (re[a] + re[b] + gap) ** 2
                a, b = a[ok], b[ok]
                if admit is not None:
                    ok = admit(a, b)
                    a, b = a[ok], b[ok]
                A.append(a)
                B.append(b)
        key = np.sort(np.concatenate(A) * len(E) + np.concatenate(B))  # each pair came once
        a, b = key // len(E), key % len(E)
        # left out: edges sharing a vertex; and, unless they are a tight fold's layers, an
        # end of one within two edges of an end of the other (one sheet)
        near1, near2 = np.zeros(len(a), bool), np.zeros(len(a), bool)
        ns = self.n_skin
        for i in range(2):
            for j in range(2):
                u, v = E[a, i], E[b, j]
                near1 |= u == v
                near2 |= _in_sorted(self._hop2, u * ns + v)
        near = near1 | (near2 & ~self._is_fold(a, b)) if one_sheet else near1
        return a[~near], b[~near]

    def _is_pt_fold(self, p, t):
        """Whether the point-triangle pairs ``(p, t)`` are a tight fold's layers
        (:attr:`_pt_fold_keys`)."""
        return _in_sorted(self._pt_fold_keys, p * len(self.F) + t)

    def _is_fold(self, a, b):
        """Whether the edge pairs ``(a, b)`` (``a < b``) are a tight fold's layers
        (:attr:`_fold_keys`)."""
        return _in_sorted(self._fold_keys, a * len(self.skin_edges) + b)

    def _admit_edges(self, a, b):
        """The static admission of edge pairs: rest normals facing each other (as for a
        point and a triangle), or the two layers of a tight fold (:attr:`_fold_keys`)."""
        ok = np.einsum("ij,ij->i", self.EN[a], self.EN[b]) < self.facing_cos
        ok[~ok] = self._is_fold(a[~ok], b[~ok])
        return ok

    def _near_edges(self, Y, gap, D=None):
        """The admissible skin edge pairs whose bounding balls of the motion come within
        ``gap`` (as :meth:`_near`): edges whose rest normals face each other with no end
        within two edges of an end of the other (neighbours on one sheet, which the flesh
        keeps from folding, as a point and the triangles of its 2-ring are left out), and
        the two layers of a tight fold (closer at rest than ``fold_frac`` of the longer
        edge's length, sharing no vertex: they may share a normal, be neighbours on the
        mesh, and still be carried through each other edge first); apart at rest. Activation distance ``min(edge_dhat, rest_frac *
        d_rest)``, stiffness ``stiff * a / h`` with ``a`` the mean lumped area of the four
        vertices. Returns ``(ea, eb, eh, ek)``, ``ea < eb``, ordered by ``ea``, then ``eb``."""
        E = self.skin_edges
        if not len(E):
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        corners = Y[E] if D is None else np.concatenate([Y[E], (Y + D)[E]], axis=1)
        ce = corners.mean(1)
        re = np.sqrt(((corners - ce[:, None]) ** 2).sum(2).max(1))
        a, b = self._edge_candidates(ce, re, gap, self._admit_edges)
        # the balls are loose for segments: the segments' distance at the start, less what
        # their ends can move, must be within the gap (each end moves at most its path)
        mv = np.zeros(len(E)) if D is None else np.sqrt((D * D).sum(1))[E].max(1)
        d0, _, _ = segment_segment_closest(Y[E[a, 0]], Y[E[a, 1]], Y[E[b, 0]], Y[E[b, 1]])
        ok = d0 <= gap + mv[a] + mv[b]
        a, b = a[ok], b[ok]
        d_rest, _, _ = segment_segment_closest(self.Y0[E[a, 0]], self.Y0[E[a, 1]], self.Y0[E[b, 0]],
                                               self.Y0[E[b, 1]])
        h = np.minimum(self.edge_dhat, self.rest_frac * d_rest)
        ok = h > 1e-9 * self.dhat
        a, b, h = a[ok], b[ok], h[ok]
        k = self.stiffness * 0.25 * (self.area[E[a]].sum(1) + self.area[E[b]].sum(1)) / h
        return a, b, h, k

    def pairs(self, Y, D=None) -> Pairs:
        """The admissible pairs that may come within ``dhat`` during the motion ``Y -> Y +
        D`` (``D`` None: at ``Y``), with their activation distances and stiffnesses;
        deterministic order (by point, then triangle). Every pair left out stays farther
        than ``dhat`` apart at every time of the motion.

        A motion no longer than ``margin / 2`` is served by a Verlet list: the pairs within
        ``dhat + margin`` of a reference state, kept while no point is farther than ``margin
        / 2`` from it along the motion (a pair left out was farther than ``dhat + margin``
        apart there, so it is still farther than ``dhat``), else made anew at ``Y``; from
        the list, the pairs whose bounding balls of the motion come within ``dhat``. A
        longer motion (a Newton step from rest, a load step's start) is queried directly
        (:meth:`_near` on its swept balls), so a step is never cut short for the list's sake."""
        step = 0.0 if D is None else float(np.sqrt((D * D).sum(1).max()))
        if step > 0.5 * self.margin:
            return self._near(Y, self.dhat, D)
        far = np.inf
        if self._list is not None and len(self._ref) == len(Y):
            far = float(np.sqrt(((Y - self._ref) ** 2).sum(1).max()))
            if D is not None:
                far = max(far, float(np.sqrt(((Y + D - self._ref) ** 2).sum(1).max())))
        if far > 0.5 * self.margin:
            self._list = self._near(Y, self.dhat + self.margin)
            self._ref = Y.copy()
            self.n_rebuilds += 1
        L = self._list
        if len(L) == 0:
            return L
        cp, rp, ct, rt = self._balls(Y, D)
        dd = cp[L.p] - ct[L.t]
        keep = np.einsum("ij,ij->i", dd, dd) <= (rp[L.p] + rt[L.t] + self.dhat) ** 2
        E = self.skin_edges
        corners = Y[E] if D is None else np.concatenate([Y[E], (Y + D)[E]], axis=1)
        ce = corners.mean(1)
        re = np.sqrt(((corners - ce[:, None]) ** 2).sum(2).max(1))
        de = ce[L.ea] - ce[L.eb]
        ekeep = np.einsum("ij,ij->i", de, de) <= (re[L.ea] + re[L.eb] + self.edge_dhat) ** 2
        return Pairs(p=L.p[keep], t=L.t[keep], h=L.h[keep], k=L.k[keep],
                     ea=L.ea[ekeep], eb=L.eb[ekeep], eh=L.eh[ekeep], ek=L.ek[ekeep])

    # ------------------------------------------------------------------ energy
    def distances(self, Y, P: Pairs):
        """``(d, pts, coef)`` of every pair, point-triangle pairs first: the distance, the
        four contact points (point and triangle; or the two edges' ends) and the weights
        with which they make the difference vector ``sum_j coef_j y_{pts_j}`` between the
        closest points (``1, -w`` for a point and its triangle's closest point; ``1 - s,
        s, -(1 - u), -u`` for the two edges' closest points)."""
        Ft = self.F[P.t]
        d1, W = point_triangle_closest(Y[P.p], Y[Ft[:, 0]], Y[Ft[:, 1]], Y[Ft[:, 2]])
        Ea, Eb = self.skin_edges[P.ea], self.skin_edges[P.eb]
        d2, sa, ub = segment_segment_closest(Y[Ea[:, 0]], Y[Ea[:, 1]], Y[Eb[:, 0]], Y[Eb[:, 1]])
        pts = np.concatenate([np.concatenate([P.p[:, None], Ft], axis=1),
                              np.concatenate([Ea, Eb], axis=1)])
        coef = np.concatenate([np.concatenate([np.ones((len(P.p), 1)), -W], axis=1),
                               np.stack([1 - sa, sa, ub - 1, -ub], axis=1)])
        return np.concatenate([d1, d2]), pts, coef

    def energy(self, Y, P: Pairs, *, need_grad: bool = True, need_hess: bool = True, free_map=None,
               hessian: str = "gauss_newton"):
        """``(E, g_nodes (n, 3) or None, K (free, free) csr or None, min distance)``;
        ``E = inf`` when a pair touches (``d <= 0``). ``free_map`` (3 n,) dof -> free dof
        index (-1 Dirichlet), needed for the Hessian.

        Every pair is a stencil of four contact points (:meth:`distances`): its distance's
        gradient is ``coef_j n`` at point ``j`` (``n`` the unit difference of the closest
        points; the closest points minimise the distance over their weights, so moving
        the weights changes nothing to first order)."""
        n = len(self.TV)
        self.last_active = 0
        if len(P) == 0:
            return 0.0, (np.zeros((n, 3)) if need_grad else None), None, np.inf
        d, pts, coef = self.distances(Y, P)
        dmin = float(d.min())
        if dmin <= 0:
            return np.inf, None, None, dmin
        h, kk = P.h_all, P.k_all
        b, b1, b2 = barrier(d, h)
        E = float((kk * b).sum())
        on = d < h
        self.last_active = int(on.sum())
        if not need_grad:
            return E, None, None, dmin
        g = np.zeros((n, 3))
        if not on.any():
            return E, g, None, dmin
        pts, coef, dd = pts[on], coef[on], d[on]
        diff = np.einsum("kj,kjd->kd", coef, Y[pts])
        nrm = diff / dd[:, None]
        # to the tet nodes: only skin points carry unknowns (a part's vertex is data)
        skin = pts < self.n_skin
        ps = np.where(skin, pts, 0)
        nodes = self.tri[ps]  # (k, 4, 3)
        ncoef = np.where(skin[..., None], coef[..., None] * self.bary[ps], 0.0)  # (k, 4, 3)
        m = len(pts)
        nodes = nodes.reshape(m, 12)
        ncoef = ncoef.reshape(m, 12)
        f1 = kk[on] * b1[on]
        gn = (f1[:, None, None] * ncoef[:, :, None]) * nrm[:, None, :]  # (k, 12, 3)
        np.add.at(g, nodes.ravel(), gn.reshape(-1, 3))
        K = None
        if need_hess:
            if free_map is None:
                raise MeshError("contact Hessian needs the free dof map")
            # the pair Hessians as weighted rows in the four contact points' coordinates:
            # Gauss-Newton ``k b'' g g^T`` (one row, g = coef_j n), or for a point and a
            # triangle the whole ``k (b'' g g^T + b' hess d)`` by its eigenvectors
            # (``exact``), the negative eigenvalues clamped to 0 (``projected``: definite
            # per pair; a moving triangle's rotation makes it indefinite)
            if hessian not in ("exact", "projected", "gauss_newton"):
                raise MeshError(f"contact: unknown hessian {hessian!r}")
            gy = (coef[:, :, None] * nrm[:, None, :]).reshape(m, 12)
            lam, R, owner = kk[on] * b2[on], gy, np.arange(m)
            n_pt = int(on[:len(P.p)].sum())  # point-triangle pairs come first
            if hessian != "gauss_newton" and n_pt:
                Yq = Y[pts[:n_pt]]
                Hd = point_triangle_distance_hessian(Yq[:, 0], Yq[:, 1], Yq[:, 2], Yq[:, 3],
                                                     -coef[:n_pt, 1:], dd[:n_pt])
                Hy = (lam[:n_pt, None, None] * gy[:n_pt, :, None] * gy[:n_pt, None, :]
                      + (kk[on] * b1[on])[:n_pt, None, None] * Hd)
                ev, evec = np.linalg.eigh(Hy)
                pos = ev > 0 if hessian == "projected" else ev != 0
                pi, ei = np.nonzero(pos)
                lam = np.concatenate([ev[pi, ei], lam[n_pt:]])
                R = np.concatenate([evec[pi, :, ei], gy[n_pt:]])
                owner = np.concatenate([pi, np.arange(n_pt, m)])
            nr = len(lam)
            # row vectors to the tet nodes: point j's coordinates times its binding weights
            bw = np.where(skin[..., None], self.bary[ps], 0.0)[owner]  # (r, 4, 3)
            vals = (bw[:, :, :, None] * R.reshape(nr, 4, 1, 3)).reshape(-1)
            dof = (3 * nodes[owner][:, :, None] + np.arange(3)[None, None]).reshape(-1)
            rows = np.repeat(np.arange(nr), 36)
            col = free_map[dof]
            keep = (col >= 0) & (vals != 0)
            nf = int(free_map.max()) + 1
            Wm = sp.csr_matrix((vals[keep], (rows[keep], col[keep])), shape=(nr, nf))
            K = (Wm.T @ sp.diags(lam) @ Wm).tocsr()
        return E, g, K, dmin

    # ------------------------------------------------------------------ steps
    def max_step(self, Y, D, P: Pairs | None = None) -> float:
        """The largest step ``a`` in (0, 1] of ``Y -> Y + a D`` free of crossings:
        ``toi_frac`` times the earliest time of impact of the pairs (point-triangle and
        edge-edge) that may come within ``dhat`` during the motion (1 when none does).
        ``P``: those pairs (:meth:`pairs` of the motion), if already known."""
        P = self.pairs(Y, D) if P is None else P
        t = np.inf
        if len(P.p):
            Ft = self.F[P.t]
            t = float(impact_times(Y[P.p], D[P.p], Y[Ft[:, 0]], D[Ft[:, 0]], Y[Ft[:, 1]], D[Ft[:, 1]],
                                   Y[Ft[:, 2]], D[Ft[:, 2]]).min())
        if len(P.ea):
            A, B = self.skin_edges[P.ea].T
            C, E = self.skin_edges[P.eb].T
            t = min(t, float(edge_impact_times(Y[A], D[A], Y[B], D[B], Y[C], D[C], Y[E], D[E]).min()))
        return self.toi_frac * t if np.isfinite(t) and t <= 1.0 else 1.0
