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
not poke through the lip either). Left out, as decided in the rest state:

* a skin vertex and a triangle of its own 2-ring (its triangles and their neighbours);
* a point and a triangle whose rest normals do not face each other (``n_p . n_t >=
  facing_cos``): surfaces that can meet face each other (lip on lip, lid on lid, lip on
  tooth, lid on eyeball), while the neighbours on one smooth sheet, which the flesh
  itself keeps from folding (no tet inverts), share a normal;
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
changes nothing to first order). The Hessian is the Gauss-Newton term ``k_p b''(d) g
g^T`` (``g = grad d``): positive semidefinite, since ``b'' >= 0`` below ``h``; the
dropped term ``k_p b'(d) hess(d)`` is negative semidefinite there (``b' < 0``, ``d``
convex at fixed weights), so the system stays definite and its Newton direction a
descent direction.

Crossing-free steps
-------------------
A line search must never step across a contact, as it never accepts an inverted tet.
For a step ``Y -> Y + a D`` (``a`` in [0, 1]): the candidate pairs are those whose
swept bounding balls come within ``dhat`` (:meth:`Contact.pairs`; a pair outside stays
farther than ``dhat`` for the whole step, so the barrier on the candidates is the
barrier at every ``a``). For each candidate, the earliest time its point is coplanar
with its triangle and inside it (a cubic in ``a``, roots by bisection on its monotone
pieces) is its time of impact; the step is capped at ``toi_frac`` of the smallest
(:meth:`Contact.max_step`). On top, a state with any pair at ``d <= 0`` has infinite energy.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import (MeshTree, edges, face_normals, point_triangle_closest,
                                       signed_volume, vertex_normals)

__all__ = ["Contact", "Pairs", "barrier", "impact_times"]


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


def impact_times(P0, DP, A0, DA, B0, DB, C0, DC, *, tol_rel: float = 1e-6, n_bisect: int = 60):
    """Earliest time ``t`` in [0, 1] at which a point moving ``P0 + t DP`` passes through
    its triangle moving ``(A0 + t DA, ...)`` (coplanar and inside: the closest point's
    distance at that time below ``tol_rel`` of the triangle's size), per pair; ``inf``
    when it does not. The coplanarity function is a cubic: its stationary points (a
    quadratic's roots) split [0, 1] into monotone pieces, each bisected where it changes
    sign."""
    m = len(P0)
    out = np.full(m, np.inf)
    if m == 0:
        return out
    k0, k1, k2, k3 = _cubic_coefficients(P0, DP, A0, DA, B0, DB, C0, DC)
    # stationary points of f: 3 k3 t^2 + 2 k2 t + k1 = 0
    qa, qb, qc = 3 * k3, 2 * k2, k1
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

    size = np.maximum.reduce([np.linalg.norm(B0 - A0, axis=1), np.linalg.norm(C0 - A0, axis=1),
                              np.linalg.norm(B0 + DB - A0 - DA, axis=1),
                              np.linalg.norm(C0 + DC - A0 - DA, axis=1)])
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
        t = hi
        d, _ = point_triangle_closest(P0[idx] + t[:, None] * DP[idx], A0[idx] + t[:, None] * DA[idx],
                                      B0[idx] + t[:, None] * DB[idx], C0[idx] + t[:, None] * DC[idx])
        hit = d <= tol_rel * np.maximum(size[idx], 1e-300)
        out[idx[hit]] = lo[hit]
    return out


@dataclasses.dataclass
class Pairs:
    """Point-triangle pairs: ``p`` (k,) point ids, ``t`` (k,) triangle ids, ``h`` (k,)
    activation distances, ``k`` (k,) barrier stiffnesses."""

    p: np.ndarray
    t: np.ndarray
    h: np.ndarray
    k: np.ndarray

    def __len__(self):
        return len(self.p)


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
    """

    def __init__(self, TV, skin_V, skin_F, skin_tri, skin_bary, parts=(), *, dhat: float = 1e-3,
                 stiffness: float = 1e4, rest_frac: float = 0.5, toi_frac: float = 0.8,
                 facing_cos: float = 0.0, margin: float = 1.5e-3):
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
        key = np.minimum(a, b) * self.n_points + np.maximum(a, b)
        i = np.searchsorted(self._ekey, key)
        i = np.minimum(i, len(self._ekey) - 1)
        return self._ekey[i] == key if len(self._ekey) else np.zeros(len(a), bool)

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
        all). The cheap static tests (facing normals, no part against a part) go before
        the exact ball test, on the raw candidates."""
        from scipy.spatial import cKDTree

        cp, rp, ct, rt = self._balls(Y, D)

        def classes(r):
            if not len(r) or r.max() <= 0:
                return [np.arange(len(r))]
            cut = np.unique(np.percentile(r, [50, 80, 95, 99]))
            c = np.searchsorted(cut, r, side="left")
            return [i for i in (np.flatnonzero(c == k) for k in range(len(cut) + 1)) if len(i)]

        pcl, tcl = classes(rp), classes(rt)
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
                ok = np.einsum("ij,ij->i", self.VN[p], self.FN[t]) < self.facing_cos
                ok &= (p < self.n_skin) | (t < n_skin_tri)  # no part against a part
                t, p = t[ok], p[ok]
                dd = cp[p] - ct[t]
                ok = np.einsum("ij,ij->i", dd, dd) <= (rp[p] + rt[t] + gap) ** 2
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
        p, t = p[~excl], t[~excl]
        order = np.lexsort((t, p))
        p, t = p[order], t[order]
        Ft = self.F[t]
        d_rest, _ = point_triangle_closest(self.Y0[p], self.Y0[Ft[:, 0]], self.Y0[Ft[:, 1]], self.Y0[Ft[:, 2]])
        h = np.minimum(self.dhat, self.rest_frac * d_rest)
        ok = h > 1e-9 * self.dhat
        p, t, h = p[ok], t[ok], h[ok]
        k = self.stiffness * self.area[p] / h
        return Pairs(p=p, t=t, h=h, k=k)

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
        return Pairs(p=L.p[keep], t=L.t[keep], h=L.h[keep], k=L.k[keep])

    # ------------------------------------------------------------------ energy
    def distances(self, Y, P: Pairs):
        Ft = self.F[P.t]
        return point_triangle_closest(Y[P.p], Y[Ft[:, 0]], Y[Ft[:, 1]], Y[Ft[:, 2]])

    def energy(self, Y, P: Pairs, *, need_grad: bool = True, need_hess: bool = True, free_map=None):
        """``(E, g_nodes (n, 3) or None, K (free, free) csr or None, min distance)``;
        ``E = inf`` when a pair touches (``d <= 0``). ``free_map`` (3 n,) dof -> free dof
        index (-1 Dirichlet), needed for the Hessian."""
        n = len(self.TV)
        self.last_active = 0
        if len(P) == 0:
            return 0.0, (np.zeros((n, 3)) if need_grad else None), None, np.inf
        d, W = self.distances(Y, P)
        dmin = float(d.min())
        if dmin <= 0:
            return np.inf, None, None, dmin
        b, b1, b2 = barrier(d, P.h)
        E = float((P.k * b).sum())
        self.last_active = int((d < P.h).sum())
        if not need_grad:
            return E, None, None, dmin
        on = d < P.h
        g = np.zeros((n, 3))
        if not on.any():
            return E, g, None, dmin
        pi, ti, dd, Wo = P.p[on], P.t[on], d[on], W[on]
        Ft = self.F[ti]
        pts = np.concatenate([pi[:, None], Ft], axis=1)  # (k, 4) contact points
        coef = np.concatenate([np.ones((len(pi), 1)), -Wo], axis=1)  # d(p - q)/d y_k
        q = np.einsum("kj,kjd->kd", Wo, Y[Ft])
        nrm = (Y[pi] - q) / dd[:, None]
        # to the tet nodes: only skin points carry unknowns (a part's vertex is data)
        skin = pts < self.n_skin
        ps = np.where(skin, pts, 0)
        nodes = self.tri[ps]  # (k, 4, 3)
        ncoef = np.where(skin[..., None], coef[..., None] * self.bary[ps], 0.0)  # (k, 4, 3)
        nodes = nodes.reshape(len(pi), 12)
        ncoef = ncoef.reshape(len(pi), 12)
        f1 = P.k[on] * b1[on]
        gn = (f1[:, None, None] * ncoef[:, :, None]) * nrm[:, None, :]  # (k, 12, 3)
        np.add.at(g, nodes.ravel(), gn.reshape(-1, 3))
        K = None
        if need_hess:
            if free_map is None:
                raise MeshError("contact Hessian needs the free dof map")
            rows = np.repeat(np.arange(len(pi)), 36)
            dof = (3 * nodes[:, :, None] + np.arange(3)[None, None]).reshape(-1)
            vals = (ncoef[:, :, None] * nrm[:, None, :]).reshape(-1)
            col = free_map[dof]
            keep = (col >= 0) & (vals != 0)
            nf = int(free_map.max()) + 1
            Wm = sp.csr_matrix((vals[keep], (rows[keep], col[keep])), shape=(len(pi), nf))
            h2 = P.k[on] * b2[on]
            K = (Wm.T @ sp.diags(h2) @ Wm).tocsr()
        return E, g, K, dmin

    # ------------------------------------------------------------------ steps
    def max_step(self, Y, D, P: Pairs | None = None) -> float:
        """The largest step ``a`` in (0, 1] of ``Y -> Y + a D`` free of crossings:
        ``toi_frac`` times the earliest time of impact of the pairs that may come within
        ``dhat`` during the motion (1 when none does). ``P``: those pairs (:meth:`pairs` of
        the motion), if already known."""
        P = self.pairs(Y, D) if P is None else P
        if len(P) == 0:
            return 1.0
        Ft = self.F[P.t]
        toi = impact_times(Y[P.p], D[P.p], Y[Ft[:, 0]], D[Ft[:, 0]], Y[Ft[:, 1]], D[Ft[:, 1]],
                           Y[Ft[:, 2]], D[Ft[:, 2]])
        t = float(toi.min())
        return self.toi_frac * t if np.isfinite(t) and t <= 1.0 else 1.0
