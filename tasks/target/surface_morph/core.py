"""§8, §8.1, §9.1: morph the template skin onto a target surface (pure core).

Pipeline (:func:`morph_surface`), everything in the canonical frame:

1. **Curve Poisson.** Template curves are polylines on the template skin (face,
   barycentric points). :func:`curve_constraints` turns them into Dirichlet data of the
   surface Poisson system of :mod:`tasks.poisson.surface`: every edge a curve crosses
   becomes a Gibou crossing (value interpolated along the curve), and curve points that
   sit on a vertex (curves drawn along template edges) make that vertex a Dirichlet
   vertex. Each constraint carries its curve and its *normalised arc length* ``s`` on
   the template curve, so per target only the values change:
   ``u = target_curve(s) - x_template`` (:func:`constraint_values`); the factorization is
   the template's (:func:`template_system`).
2. **Two-way snap** (Fig. 10, :func:`snap`): target samples (vertices and face centroids)
   are projected onto the morphed template (barycentric correspondences); each template
   vertex moves by the barycentrically weighted mean of the offsets of the samples that
   landed on its triangles (a vertex no sample reached gets the graph-harmonic
   interpolation of its neighbours' offsets), and finally onto the target along its
   normal. Only *snappable* vertices move: outer
   skin (not the mouth bag, eye pockets or neck cap), outside the ear boxes, and (partial
   scans, §8.1) with a counterpart on the target: closest point within ``max_dist``, not
   on the scan's open boundary, normals agreeing.
3. **Inversion repair** (:func:`repair_inversions`): a triangle is inverted when its
   normal points against the target level-set normal at its barycentre; a region of a
   few rings around the inverted triangles is relaxed with zero-length springs (uniform
   graph Laplacian, region boundary fixed) and re-snapped; repeated a bounded number of
   times with a growing region.
4. **Second Poisson solve**: the snapped vertices become Dirichlet vertices; everything
   else (inner surfaces, ear boxes, the part of a partial scan that is missing) follows
   from the curve crossings and the snapped seam, so there is no discontinuity.
   Triangles still inverted are unsnapped with a growing ring and filled in again; what
   remains (a crease the template and the target fold differently) is untangled locally:
   template patch, springs, or :func:`untangle_region` (optimisation: every triangle gets
   a positive projected area along its target or template normal).
5. **Self-intersections** (:func:`separate_self_intersections`): where the skin crosses
   itself (closed lips and lids snapped onto the one surface of a closed mouth or eye,
   nostrils, ear folds), the displacement is replaced by its Gaussian mean in template
   space, so both sides of the template's gap move together.

Ear/horn boxes (§9.1, :func:`ear_boxes`): from each side-extreme landmark, the connected
set of target vertices with |k1|+|k2| > 140 (canonical 1/m) reachable from it; then the box
is lowered to the chin's Y and the high-curvature components inside it (big enough) are
merged in. A side extreme that is not on the head (a bust or full-body scan whose head cut
keeps the shoulders: the least/greatest Z above the chin is a shoulder) is replaced by the
side extreme of the head ball (:func:`head_side_extremes`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.poisson.surface import (Crossings, SurfaceSystem, build_surface_system,
                                   curve_crossings, solve)
from anatomorph.tasks.geometry import face_normals, vertex_normals

VERTEX_BARY = 1.0 - 1e-7


# ------------------------------------------------------------------ small helpers
def adjacency(F: np.ndarray, n: int) -> sp.csr_matrix:
    """Symmetric vertex adjacency ``(n, n)`` (ones)."""
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    return A.tocsr()


def grow(mask: np.ndarray, A: sp.csr_matrix, rings: int) -> np.ndarray:
    """``mask`` grown by ``rings`` vertex rings over adjacency ``A``."""
    m = mask.copy()
    for _ in range(rings):
        m = m | (A @ m.astype(np.float64) > 0)
    return m


def boundary_vertex_mask(F: np.ndarray, n: int) -> np.ndarray:
    """Vertices on an edge used by exactly one face."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    u, c = np.unique(E, axis=0, return_counts=True)
    m = np.zeros(n, bool)
    m[u[c == 1].ravel()] = True
    return m


def closest_points(P: np.ndarray, V: np.ndarray, F: np.ndarray):
    """Closest points of ``P (k, 3)`` on mesh ``(V, F)``: ``dist (k,)``, ``face (k,)``,
    ``bary (k, 3)``, ``C (k, 3)`` (libigl AABB tree)."""
    import igl

    P = np.ascontiguousarray(P, np.float64)
    if len(P) == 0:
        return np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    d2, fi, C = igl.point_mesh_squared_distance(P, np.ascontiguousarray(V, np.float64),
                                                np.ascontiguousarray(F, np.int64))
    fi = np.asarray(fi, np.int64).ravel()
    C = np.asarray(C, np.float64)
    T = V[F[fi]]
    e1, e2, r = T[:, 1] - T[:, 0], T[:, 2] - T[:, 0], C - T[:, 0]
    d00 = np.einsum("ij,ij->i", e1, e1); d01 = np.einsum("ij,ij->i", e1, e2)
    d11 = np.einsum("ij,ij->i", e2, e2); d20 = np.einsum("ij,ij->i", r, e1)
    d21 = np.einsum("ij,ij->i", r, e2)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-300)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    B = np.clip(np.stack([1 - v - w, v, w], 1), 0.0, 1.0)
    B /= np.maximum(B.sum(1, keepdims=True), 1e-300)
    return np.sqrt(np.maximum(np.asarray(d2).ravel(), 0.0)), fi, B, C


def outer_skin_mask(V: np.ndarray, F: np.ndarray, *, is_cap: np.ndarray | None = None,
                    eyes=(), tol: float = 0.002, resolution: int = 128, min_cos: float = 0.3):
    """The template's outer skin.

    Returns
    -------
    outer : (n,) bool — vertices within ``tol`` of the shrink-wrapped level set of the skin
        together with the eyeballs ``eyes`` (list of ``(V, F)``), not on the neck cap. False
        for the mouth bag and the eye pockets behind the eyeballs (they are not snapped;
        they follow the Poisson field).
    checkable : (m,) bool — outer faces whose normal agrees with that level set's normal
        (cos > ``min_cos``): only these can be tested for inversion against a target's
        level set (the inner sides of eyelids and lips face away from it on the template
        itself).
    """
    from anatomorph.tasks.target.clean.levelset import sample_normals, sample_phi, shrinkwrap_levelset

    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    VV, FF, off = [V], [F], len(V)
    for Ve, Fe in eyes:
        VV.append(np.asarray(Ve, np.float64)); FF.append(np.asarray(Fe, np.int64) + off)
        off += len(Ve)
    ls = shrinkwrap_levelset(np.vstack(VV), np.vstack(FF), resolution=resolution)
    m = np.abs(sample_phi(ls, V)) < tol
    if is_cap is not None:
        m &= ~np.asarray(is_cap, bool)
    fo = m[F].all(1)
    idx = np.flatnonzero(fo)
    c = np.einsum("ij,ij->i", face_normals(V, F[idx]), sample_normals(ls, V[F[idx]].mean(1)))
    chk = np.zeros(len(F), bool)
    chk[idx[c > min_cos]] = True
    return m, chk


def project_along_normals(X: np.ndarray, N: np.ndarray, Vt: np.ndarray, Ft: np.ndarray, *,
                          slack: float = 3.0, tol: float = 0.001) -> np.ndarray:
    """Move points ``X (k, 3)`` onto the mesh ``(Vt, Ft)`` along the lines ``X + t N``
    (nearest hit either way, libigl/Embree); a point whose hit is missing or more than
    ``slack * closest distance + tol`` away takes its closest point instead. Moving along
    the normals keeps the tangential spacing (closest points bunch up at creases and
    fold triangles)."""
    import igl.embree

    X = np.ascontiguousarray(X, np.float64)
    if len(X) == 0:
        return X.copy()
    d, _, _, C = closest_points(X, Vt, Ft)
    R = igl.embree.line_mesh_intersection(X, np.ascontiguousarray(N, np.float64),
                                          np.ascontiguousarray(Vt, np.float64),
                                          np.ascontiguousarray(Ft, np.int64))
    f = R[:, 0].astype(np.int64)
    ok = f >= 0
    fs = np.where(ok, f, 0)
    # Embree works in float32: intersect the hit triangle's plane again in float64
    N = np.asarray(N, np.float64)
    T0 = Vt[Ft[fs, 0]]
    nf = np.cross(Vt[Ft[fs, 1]] - T0, Vt[Ft[fs, 2]] - T0)
    den = np.einsum("ij,ij->i", nf, N)
    good = np.abs(den) > 1e-12 * np.linalg.norm(nf, axis=1) * np.linalg.norm(N, axis=1)
    tt = np.where(good, np.einsum("ij,ij->i", nf, T0 - X) / np.where(good, den, 1.0), 0.0)
    u, v = R[:, 1:2], R[:, 2:3]
    H32 = (1 - u - v) * T0 + u * Vt[Ft[fs, 1]] + v * Vt[Ft[fs, 2]]
    H = np.where(good[:, None], X + tt[:, None] * N, H32)
    ok &= np.linalg.norm(H - X, axis=1) <= slack * d + tol
    return np.where(ok[:, None], H, C)


# ------------------------------------------------------------------ curves
def arclength(P: np.ndarray, closed: bool = False) -> np.ndarray:
    """Normalised cumulative arc length ``(p,)`` of a polyline (0 at the first point;
    a closed curve reaches 1 back at the first point, so its last point is < 1)."""
    P = np.asarray(P, np.float64)
    Q = np.vstack([P, P[:1]]) if closed else P
    seg = np.linalg.norm(np.diff(Q, axis=0), axis=1)
    cum = np.r_[0.0, np.cumsum(seg)]
    tot = cum[-1]
    if not tot > 0:
        raise MeshError("a curve has zero length")
    return (cum / tot)[: len(P)]


def eval_curve(P: np.ndarray, s: np.ndarray, closed: bool = False) -> np.ndarray:
    """Points ``(k, 3)`` at normalised arc lengths ``s (k,)`` of polyline ``P (p, 3)``."""
    P = np.asarray(P, np.float64)
    Q = np.vstack([P, P[:1]]) if closed else P
    t = arclength(Q, closed=False)
    s = np.clip(np.asarray(s, np.float64), 0.0, 1.0)
    return np.stack([np.interp(s, t, Q[:, a]) for a in range(3)], axis=1)


@dataclass
class CurveConstraints:
    """Where the template curves constrain the template skin.

    names : curve names (order of ``curve`` indices)
    closed : (k,) bool per curve
    crossings : Crossings (edges, theta, point)
    cross_curve : (c,) int64, cross_s : (c,) float64 — curve and arc length of each crossing
    dvert : (d,) int64 sorted — vertices a curve passes through
    dvert_curve : (d,) int64, dvert_s : (d,) float64
    """

    names: list
    closed: np.ndarray
    crossings: Crossings
    cross_curve: np.ndarray
    cross_s: np.ndarray
    dvert: np.ndarray
    dvert_curve: np.ndarray
    dvert_s: np.ndarray

    def to_arrays(self) -> dict:
        return {"cc_names": np.array(self.names), "cc_closed": self.closed.astype(np.int64),
                "cc_edges": self.crossings.edges, "cc_theta": self.crossings.theta,
                "cc_point": self.crossings.point, "cc_curve": self.cross_curve,
                "cc_s": self.cross_s, "cc_dvert": self.dvert, "cc_dvert_curve": self.dvert_curve,
                "cc_dvert_s": self.dvert_s}

    @classmethod
    def from_arrays(cls, d: dict) -> "CurveConstraints":
        return cls(names=[str(x) for x in np.asarray(d["cc_names"]).ravel()],
                   closed=np.asarray(d["cc_closed"]).astype(bool),
                   crossings=Crossings(np.asarray(d["cc_edges"]).reshape(-1, 2),
                                       np.asarray(d["cc_theta"]),
                                       point=np.asarray(d["cc_point"]).reshape(-1, 3)),
                   cross_curve=np.asarray(d["cc_curve"]), cross_s=np.asarray(d["cc_s"]),
                   dvert=np.asarray(d["cc_dvert"]), dvert_curve=np.asarray(d["cc_dvert_curve"]),
                   dvert_s=np.asarray(d["cc_dvert_s"]))

    def subset(self, keep_names) -> "CurveConstraints":
        """The constraints of the curves named in ``keep_names`` only."""
        keep = np.array([nm in keep_names for nm in self.names], bool)
        newid = np.cumsum(keep) - 1
        cm = keep[self.cross_curve] if len(self.cross_curve) else np.zeros(0, bool)
        dm = keep[self.dvert_curve] if len(self.dvert_curve) else np.zeros(0, bool)
        return CurveConstraints([nm for nm, k in zip(self.names, keep) if k], self.closed[keep],
                                Crossings(self.crossings.edges[cm], self.crossings.theta[cm],
                                          point=self.crossings.point[cm]),
                                newid[self.cross_curve[cm]], self.cross_s[cm], self.dvert[dm],
                                newid[self.dvert_curve[dm]], self.dvert_s[dm])


def _edge_set(F):
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    return set(map(tuple, np.unique(E, axis=0).tolist()))


def densify_on_surface(V: np.ndarray, F: np.ndarray, FN: np.ndarray, fa: np.ndarray, ba: np.ndarray, *,
                       closed: bool, max_len: float) -> tuple[np.ndarray, np.ndarray]:
    """The curve given by ``(fa, ba)`` with points inserted so that no segment is longer than
    ``max_len``; each inserted point is the closest point of the chord on the faces that face
    the same way as the two end faces (so a lip curve stays on the outer lip, not the mouth
    bag behind it) near the segment."""
    import igl

    X = np.einsum("pi,pij->pj", ba, V[F[fa]])
    C = V[F].mean(1)
    out_f, out_b = [int(fa[0])], [ba[0]]
    n = len(fa)
    pairs = [(i, i + 1) for i in range(n - 1)] + ([(n - 1, 0)] if closed else [])
    for i, j in pairs:
        L = float(np.linalg.norm(X[j] - X[i]))
        k = int(np.ceil(L / max_len))
        if k > 1:
            t = (np.arange(1, k) / k)[:, None]
            P = X[i] + t * (X[j] - X[i])
            nref = FN[fa[i]] + FN[fa[j]]
            mid = 0.5 * (X[i] + X[j])
            cand = np.flatnonzero((FN @ nref > 0) & (np.linalg.norm(C - mid, axis=1) < 0.5 * L + 4 * max_len))
            if len(cand):
                _, fi, Q = igl.point_mesh_squared_distance(np.ascontiguousarray(P), V,
                                                           np.ascontiguousarray(F[cand]))
                fq = cand[np.asarray(fi, np.int64)]
                Tq = V[F[fq]]
                for m in range(len(P)):
                    a, b, c = Tq[m]
                    M = np.stack([b - a, c - a], 1)
                    uv = np.linalg.lstsq(M, Q[m] - a, rcond=None)[0]
                    bq = np.clip(np.array([1 - uv.sum(), uv[0], uv[1]]), 0, 1)
                    out_f.append(int(fq[m]))
                    out_b.append(bq / bq.sum())
        if j != 0 or not closed:
            out_f.append(int(fa[j]))
            out_b.append(ba[j])
    return np.asarray(out_f, np.int64), np.asarray(out_b, np.float64)


def curve_constraints(V: np.ndarray, F: np.ndarray, curves: dict) -> CurveConstraints:
    """Crossings and vertex constraints of template curves on ``(V, F)``.

    Parameters
    ----------
    V : (n, 3) float64, F : (m, 3) int64 — the template skin
    curves : {name: {"face": (p,) int, "bary": (p, 3) float, "closed": bool (optional)}}

    A point whose barycentric coordinates put it on a vertex (max ≥ 1 - 1e-7) constrains
    that vertex; a segment between two such points along a mesh edge crosses nothing;
    every other segment is walked across the triangles (:func:`curve_crossings`).
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    E = _edge_set(F)
    names = sorted(curves)
    closed = np.array([bool(curves[k].get("closed", False)) for k in names])
    ce, ct, cp, cc, cs = [], [], [], [], []
    dv: dict[int, tuple[int, float]] = {}
    FN = face_normals(V, F)
    med_edge = float(np.median(np.linalg.norm(V[F[:, 1]] - V[F[:, 0]], axis=1)))

    skipped: list[str] = []

    def one(ci, name, fa, ba, tolerant=False):
        if tolerant:  # one walk for the whole curve, leaving out pieces across folds
            ba = np.where(ba.max(1, keepdims=True) >= VERTEX_BARY, 0.98 * ba + 0.01, ba)
        ce, ct, cp, cc, cs = [], [], [], [], []
        dv: dict[int, tuple[int, float]] = {}
        X = np.einsum("pi,pij->pj", ba, V[F[fa]])
        s = arclength(X, closed=closed[ci])
        vid = np.where(ba.max(1) >= VERTEX_BARY, F[fa, np.argmax(ba, 1)], -1)
        for p in np.flatnonzero(vid >= 0):
            dv.setdefault(int(vid[p]), (ci, float(s[p])))
        p_n = len(fa)
        if (vid < 0).all():
            # one walk for the whole curve (the adjacency is built once per call)
            sk: list | None = [] if tolerant else None
            try:
                cr = curve_crossings(V, F, fa, ba, closed=bool(closed[ci]), skipped=sk)
            except MeshError as exc:
                raise MeshError(f"curve {name!r}: {exc}") from None
            skipped.extend(f"{name} {a}->{b}" for a, b in (sk or []))
            W = cr.W.tocsr()
            for r in range(len(cr.edges)):
                cols = W.indices[W.indptr[r]:W.indptr[r + 1]]
                vals = W.data[W.indptr[r]:W.indptr[r + 1]]
                a, b = int(cols.min()), int(cols.max())
                if closed[ci] and a == 0 and b == p_n - 1 and p_n > 2:
                    a, b = p_n - 1, 0
                tb = float(vals[cols == b].sum()) if a != b else 0.0
                sb = s[b] if b > a else 1.0
                ce.append(cr.edges[r]); ct.append(cr.theta[r]); cp.append(cr.point[r])
                cc.append(ci); cs.append(s[a] + tb * (sb - s[a]))
            return ce, ct, cp, cc, cs, dv
        segs = [(a, a + 1) for a in range(p_n - 1)] + ([(p_n - 1, 0)] if closed[ci] else [])
        for a, b in segs:
            sa, sb = s[a], (s[b] if b > a else 1.0)
            if vid[a] >= 0 and vid[b] >= 0 and (vid[a] == vid[b] or
                                                  (min(vid[a], vid[b]), max(vid[a], vid[b])) in E):
                continue
            fb, bb = fa[[a, b]], ba[[a, b]].copy()
            # nudge vertex points into their face so the walk has a direction
            for q in range(2):
                if bb[q].max() >= VERTEX_BARY:
                    bb[q] = 0.98 * bb[q] + 0.01
            try:
                cr = curve_crossings(V, F, fb, bb)
            except MeshError as exc:
                if not tolerant:
                    raise MeshError(f"curve {name!r}, segment {a}->{b}: {exc}") from None
                # a short piece across a fold of the mesh (an eyelid rim): its neighbours'
                # crossings constrain the field there already
                skipped.append(f"{name} {a}->{b}")
                continue
            if len(cr.edges) == 0:
                continue
            t = np.asarray(cr.W[:, 1].todense()).ravel()
            for r in range(len(cr.edges)):
                ce.append(cr.edges[r]); ct.append(cr.theta[r]); cp.append(cr.point[r])
                cc.append(ci); cs.append(sa + t[r] * (sb - sa))
        return ce, ct, cp, cc, cs, dv

    ce, ct, cp, cc, cs = [], [], [], [], []
    dv: dict[int, tuple[int, float]] = {}
    for ci, name in enumerate(names):
        c = curves[name]
        fa = np.asarray(c["face"], np.int64).ravel()
        ba = np.asarray(c["bary"], np.float64).reshape(-1, 3)
        if len(fa) != len(ba) or len(fa) < 2:
            raise MeshError(f"curve {name!r}: needs at least two points with one face and one "
                            "barycentric triple each")
        if fa.min() < 0 or fa.max() >= len(F):
            raise MeshError(f"curve {name!r}: face index out of range")
        try:
            res = one(ci, name, fa, ba)
        except MeshError:
            # points too far apart for a walk across the triangles (a curve sampled more
            # coarsely than the mesh): insert points on the surface between them, retry
            fd, bd = densify_on_surface(V, F, FN, fa, ba, closed=bool(closed[ci]), max_len=0.5 * med_edge)
            res = one(ci, name, fd, bd, tolerant=True)
        for acc, part in zip((ce, ct, cp, cc, cs), res[:5]):
            acc.extend(part)
        for k, v in res[5].items():
            dv.setdefault(k, v)
    if skipped:
        import logging

        logging.getLogger("anatomorph").info(
            f"  surface system: {len(skipped)} short curve pieces across mesh folds have no crossing "
            f"({', '.join(skipped[:4])}{' ...' if len(skipped) > 4 else ''})")
    dk = np.array(sorted(dv), np.int64)
    # a crossing on an edge touching a constrained vertex only acts on the other end (the
    # constrained vertex's row is eliminated)
    return CurveConstraints(
        names=names, closed=closed,
        crossings=Crossings(np.asarray(ce, np.int64).reshape(-1, 2), np.asarray(ct, np.float64),
                            point=np.asarray(cp, np.float64).reshape(-1, 3)),
        cross_curve=np.asarray(cc, np.int64), cross_s=np.asarray(cs, np.float64),
        dvert=dk, dvert_curve=np.array([dv[k][0] for k in dk.tolist()], np.int64),
        dvert_s=np.array([dv[k][1] for k in dk.tolist()], np.float64))


def template_system(V: np.ndarray, F: np.ndarray, cons: CurveConstraints, *,
                    method: str = "splu") -> SurfaceSystem:
    """The template's factorised curve-Poisson system (built once per template)."""
    return build_surface_system(V, F, crossings=cons.crossings, dirichlet_vertices=cons.dvert,
                                method=method)


def constraint_values(V: np.ndarray, cons: CurveConstraints, target_curves: dict):
    """Displacements at the crossings ``(c, 3)`` and constrained vertices ``(d, 3)``.

    ``target_curves``: {name: (q, 3) canonical points}, matched to the template curve of
    the same name by normalised arc length.
    """
    missing = [k for k in cons.names if k not in target_curves]
    if missing:
        raise MeshError(f"target curves missing: {', '.join(missing)}")
    gc = np.zeros((len(cons.cross_s), 3))
    gd = np.zeros((len(cons.dvert), 3))
    for ci, name in enumerate(cons.names):
        P = np.asarray(target_curves[name], np.float64).reshape(-1, 3)
        if len(P) < 2 or not np.isfinite(P).all():
            raise MeshError(f"target curve {name!r}: needs at least two finite points")
        m = cons.cross_curve == ci
        if m.any():
            gc[m] = eval_curve(P, cons.cross_s[m], closed=bool(cons.closed[ci])) - cons.crossings.point[m]
        m = cons.dvert_curve == ci
        if m.any():
            gd[m] = eval_curve(P, cons.dvert_s[m], closed=bool(cons.closed[ci])) - V[cons.dvert[m]]
    return gc, gd


# ------------------------------------------------------------------ snapping
@dataclass
class SnapResult:
    V : np.ndarray          # (n, 3) snapped positions (unsnapped vertices unchanged)
    snapped: np.ndarray     # (n,) bool
    n_samples: int          # target samples that found a correspondence
    n_fallback: int         # snapped vertices no sample reached (interpolated offsets)


_SAMPLE_BARY = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6],
                         [1 / 6, 1 / 6, 2 / 3]])


def _target_samples(Vt, Ft, valid_t):
    """Target vertices and four points per face (so a coarse target still reaches every
    template vertex), with their normals."""
    fv = valid_t[Ft].all(1)
    Fv = Ft[fv]
    C = np.einsum("sk,fkj->fsj", _SAMPLE_BARY, Vt[Fv]).reshape(-1, 3)
    fn = np.repeat(face_normals(Vt, Fv), len(_SAMPLE_BARY), axis=0)
    P = np.vstack([Vt[valid_t], C])
    N = np.vstack([vertex_normals(Vt, Ft)[valid_t], fn])
    return P, N


def envelope_faces(Vt: np.ndarray, Ft: np.ndarray, phi_fn, offset: float) -> np.ndarray:
    """(m,) bool: the target triangles on the scan's outer envelope -- the point ``offset``
    out along the face normal is outside the shrink-wrapped level set ``phi_fn`` (> 0).
    The others face an enclosed or slit-narrow space: a scan's own mouth bag, eye sockets,
    the back of a nostril. On HM08 head 7008 the cheek snapped onto the scan's mouth bag
    20 mm inside, a fold of the skin that cut the jaw (12 skin-jaw crossings; 0 when only
    these faces are snapped onto). Off by default (``surface_morph.envelope_mm`` = 0): on
    the 16 development heads it also changed the creature's morph so that its jaw and left
    eye no longer cleared the skin (and in that batch one head's lid muscle fell under its
    rule, which fTetWild's run-to-run variance also does without it)."""
    Vt = np.asarray(Vt, np.float64)
    Ft = np.asarray(Ft, np.int64)
    if len(Ft) == 0:
        return np.zeros(0, bool)
    return np.asarray(phi_fn(Vt[Ft].mean(1) + float(offset) * face_normals(Vt, Ft))) > 0.0


def envelope_target(Vt: np.ndarray, Ft: np.ndarray, phi_fn, offset: float):
    """The target cut to its outer envelope (:func:`envelope_faces`) and compacted to the
    kept faces' vertices (the snap samples every target vertex): ``(Vt, Ft, n_left_out)``.
    When no face or every face is on the envelope the target comes back unchanged."""
    env = envelope_faces(Vt, Ft, phi_fn, offset)
    if not env.any() or env.all():
        return Vt, Ft, 0
    used = np.unique(Ft[env].ravel())
    remap = np.full(len(Vt), -1, np.int64)
    remap[used] = np.arange(len(used))
    return Vt[used], remap[Ft[env]], int((~env).sum())


def _harmonic_fill(D: np.ndarray, A: sp.csr_matrix, known: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Values ``D`` on ``region & ~known`` replaced by the graph-harmonic interpolation of
    the ``known`` values (uniform weights, only through region vertices)."""
    import scipy.sparse.linalg as sla

    unk = np.flatnonzero(region & ~known)
    if len(unk) == 0:
        return D
    Ar = A.multiply(region[:, None]).multiply(region[None, :]).tocsr()
    deg = np.asarray(Ar.sum(1)).ravel()
    L = (sp.diags(deg) - Ar).tocsr()
    kn = np.flatnonzero(region & known)
    Luu = L[unk][:, unk] + sp.eye(len(unk)) * 1e-9
    rhs = -(L[unk][:, kn] @ D[kn]) + 1e-9 * D[unk]
    out = D.copy()
    out[unk] = sla.splu(Luu.tocsc()).solve(np.ascontiguousarray(rhs))
    return out


def snap(Vm: np.ndarray, F: np.ndarray, snappable: np.ndarray, Vt: np.ndarray, Ft: np.ndarray, *,
         target_valid: np.ndarray | None = None, max_dist: float = 0.02, min_cos: float = 0.0,
         boundary_clearance: float = 0.002) -> SnapResult:
    """Two-way snap of the morphed template ``(Vm, F)`` onto the target ``(Vt, Ft)``.

    Parameters
    ----------
    Vm : (n, 3) float64 — morphed template; F : (m, 3) int64
    snappable : (n,) bool — vertices allowed to move
    Vt : (nt, 3) float64, Ft : (mt, 3) int64 — target (canonical)
    target_valid : (nt,) bool — target vertices that may be used (ear boxes excluded)
    max_dist : a correspondence farther than this is ignored
    min_cos : normals of the two surfaces must agree better than this
    boundary_clearance : a template vertex whose closest target point lies within this of
        the target's open boundary has no counterpart (partial scans)
    """
    Vm = np.asarray(Vm, np.float64)
    n = len(Vm)
    if target_valid is None:
        target_valid = np.ones(len(Vt), bool)
    sf = snappable[F].all(1)
    out = Vm.copy()
    if not sf.any():
        return SnapResult(out, np.zeros(n, bool), 0, 0)
    Fs = F[sf]
    fn_m = face_normals(Vm, Fs)
    # (1) target -> morphed template: barycentric correspondences
    P, N = _target_samples(Vt, Ft, target_valid)
    d, fi, B, C = closest_points(P, Vm, Fs)
    ok = (d <= max_dist) & (np.einsum("ij,ij->i", N, fn_m[fi]) > min_cos)
    off = (P - C)[ok]
    W = B[ok]
    tri = Fs[fi[ok]]
    wsum = np.zeros(n)
    dsum = np.zeros((n, 3))
    for k in range(3):
        np.add.at(wsum, tri[:, k], W[:, k])
        np.add.at(dsum, tri[:, k], W[:, k, None] * off)
    # (2) which template vertices have a counterpart on the target
    Ftv = Ft[target_valid[Ft].all(1)]
    if len(Ftv) == 0:
        return SnapResult(out, np.zeros(n, bool), 0, 0)
    cand = np.flatnonzero(snappable)
    dt, ft, Bt, Ct = closest_points(Vm[cand], Vt, Ftv)
    vn_m = vertex_normals(Vm, F)[cand]
    has = (dt <= max_dist) & (np.einsum("ij,ij->i", vn_m, face_normals(Vt, Ftv)[ft]) > min_cos)
    bmask = boundary_vertex_mask(Ftv, len(Vt))
    if bmask.any():
        # closest point on the open boundary of the scan: no counterpart
        E = np.sort(np.concatenate([Ftv[:, [1, 2]], Ftv[:, [2, 0]], Ftv[:, [0, 1]]]), 1)
        u, inv, cnt = np.unique(E, axis=0, return_inverse=True, return_counts=True)
        bedge = (cnt[inv.ravel()] == 1).reshape(3, -1).T          # (faces, 3): edge opposite k
        on_edge = (bedge[ft] & (Bt < 1e-9)).any(1)
        corner = np.take_along_axis(Ftv[ft], np.argmax(Bt, 1)[:, None], 1)[:, 0]
        on_vert = (Bt.max(1) > 1 - 1e-9) & bmask[corner]
        near = np.zeros(len(cand), bool)
        if boundary_clearance > 0:
            be = u[cnt == 1]
            ts = np.linspace(0, 1, 9)[:, None, None]
            BP = (Vt[be[:, 0]][None] * (1 - ts) + Vt[be[:, 1]][None] * ts).reshape(-1, 3)
            db, _ = cKDTree(BP).query(Ct)
            near = db <= boundary_clearance
        has &= ~(on_edge | on_vert | near)
    snapped = np.zeros(n, bool)
    snapped[cand[has]] = True
    reached = snapped & (wsum > 1e-3)
    D = np.zeros((n, 3))
    D[reached] = dsum[reached] / wsum[reached, None]
    # vertices no sample reached: harmonic interpolation of their neighbours' offsets
    D = _harmonic_fill(D, adjacency(F, n), reached, snapped)
    out[snapped] = Vm[snapped] + D[snapped]
    # (3) onto the target surface, along the normals
    idx = np.flatnonzero(snapped)
    out[idx] = project_along_normals(out[idx], vertex_normals(out, F)[idx], Vt, Ftv)
    return SnapResult(out, snapped, int(ok.sum()), int((snapped & ~reached).sum()))


# ------------------------------------------------------------------ inversions
def inverted_faces(V: np.ndarray, F: np.ndarray, normal_fn, face_mask: np.ndarray | None = None,
                   *, phi_fn=None, depth: float = 0.003, far: float = 0.005,
                   prior: np.ndarray | None = None) -> np.ndarray:
    """(m,) bool: face normal · level-set normal at the barycentre <= 0 (within ``face_mask``).

    With ``phi_fn`` (points -> signed distance), faces whose barycentre is deeper than
    ``depth`` inside the shrink-wrap are not tested: there (the bottom of a pocket the wrap
    bridges, the mouth bag of a scan) the level-set normal is not a surface normal.

    With ``prior`` ((m, 3) face normals of the template in the same frame), a face counts
    as inverted only when it points against its prior normal too. The level-set normal
    alone is no surface normal where the skin creases more tightly than the grid resolves
    (lip line, mouth and eye corners): there the exact correspondence of an HM08 head fails
    the level-set test on 67-318 triangles, and passes the combined test with 0-1
    (bench/surface_fit.py ``--truth``). Faces more than ``far`` outside the shrink-wrap
    (with ``phi_fn``; the completed part of a partial scan) are tested against the prior
    alone.
    """
    m = np.ones(len(F), bool) if face_mask is None else face_mask.copy()
    if not m.any():
        return m
    idx = np.flatnonzero(m)
    fn = np.cross(V[F[idx, 1]] - V[F[idx, 0]], V[F[idx, 2]] - V[F[idx, 0]])
    c = V[F[idx]].mean(1)
    ln = normal_fn(c)
    bad = np.einsum("ij,ij->i", fn, ln) <= 0.0
    if phi_fn is not None:
        ph = phi_fn(c)
        bad &= ph > -depth
    if prior is not None:
        against_prior = np.einsum("ij,ij->i", fn, np.asarray(prior)[idx]) <= 0.0
        bad &= against_prior
        if phi_fn is not None:
            # away from the target (the part of a partial scan the second Poisson solve
            # completes) the level set says nothing: the prior alone decides
            bad |= against_prior & (ph > far)
    m[idx] = bad
    return m


def relax_springs(V: np.ndarray, A: sp.csr_matrix, region: np.ndarray) -> np.ndarray:
    """Zero-length springs (uniform graph Laplacian) over ``region`` with every
    non-region neighbour fixed: each free vertex goes to the mean of its neighbours."""
    free = np.flatnonzero(region)
    if len(free) == 0:
        return V.copy()
    deg = np.asarray(A.sum(1)).ravel()
    L = (sp.diags(deg) - A).tocsr()
    fixed = ~region
    Lff = L[free][:, free].tocsc()
    rhs = -(L[free][:, np.flatnonzero(fixed)] @ V[fixed])
    import scipy.sparse.linalg as sla
    X = V.copy()
    # a region without a fixed neighbour would be singular: regularise lightly
    Lff = Lff + sp.eye(len(free)) * 1e-9
    X[free] = sla.splu(Lff).solve(np.ascontiguousarray(rhs + 1e-9 * V[free]))
    return X


def repair_inversions(V: np.ndarray, F: np.ndarray, movable: np.ndarray, normal_fn, resnap, *,
                      check: np.ndarray | None = None, phi_fn=None, rings: int = 1,
                      max_iter: int = 8, grow_rings: bool = False, base: np.ndarray | None = None,
                      prior: np.ndarray | None = None):
    """Relax-and-resnap the regions around inverted faces (Fig. 10 inset).

    Parameters
    ----------
    movable : (n,) bool — vertices the repair may move (snapped outer skin)
    check : (m,) bool — faces that can be tested (default: all)
    grow_rings : widen the region by one ring per pass
    prior : (m, 3) or None — template face normals (see :func:`inverted_faces`)
    base : (n, 3) or None — relax the offsets from this shape (e.g. the Poisson morph)
        instead of the positions (zero-length springs on ``V - base``)
    normal_fn : (k, 3) canonical points -> (k, 3) unit level-set normals
    resnap : callable ``(V, region_mask) -> V`` putting the region's vertices back on the target

    Returns
    -------
    V : (n, 3) the pass with the fewest inverted faces, counts : list of inverted-face
        counts (before each pass, and after the last)
    """
    n = len(V)
    A = adjacency(F, n)
    fmask = movable[F].all(1)
    if check is not None:
        fmask &= check
    counts = []
    X = V.copy()
    best, best_n = X, None
    for it in range(max_iter):
        inv = inverted_faces(X, F, normal_fn, fmask, phi_fn=phi_fn, prior=prior)
        counts.append(int(inv.sum()))
        if best_n is None or counts[-1] < best_n:
            best, best_n = X, counts[-1]
        if not inv.any():
            break
        seed = np.zeros(n, bool)
        seed[F[inv].ravel()] = True
        region = grow(seed, A, rings + (it if grow_rings else 0)) & movable
        if base is None:
            Xr = relax_springs(X, A, region)
        else:
            Xr = base + relax_springs(X - base, A, region)
        Y = resnap(Xr, region)
        # keep the relaxed (unsnapped) position where the re-snap folds a triangle again
        bad = inverted_faces(Y, F, normal_fn, fmask & region[F].any(1), phi_fn=phi_fn, prior=prior)
        back = np.zeros(n, bool)
        back[F[bad].ravel()] = True
        back &= region
        Y[back] = Xr[back]
        X = Y
    else:
        counts.append(int(inverted_faces(X, F, normal_fn, fmask, phi_fn=phi_fn, prior=prior).sum()))
        if best_n is None or counts[-1] < best_n:
            best, best_n = X, counts[-1]
    return best, counts


def reference_normals(normal_fn, Vt: np.ndarray, Ft: np.ndarray):
    """Normal function for the inversion test: the level-set normal, except where it
    disagrees with the target's own closest face (the level-set grid cannot resolve
    folds thinner than a cell, e.g. eyelids, lip corners): there the face normal."""
    fnt = face_normals(Vt, Ft)

    def fn(P):
        n = normal_fn(P)
        _, fi, _, _ = closest_points(P, Vt, Ft)
        nt = fnt[fi]
        return np.where((np.einsum("ij,ij->i", n, nt) > 0.0)[:, None], n, nt)
    return fn


# ------------------------------------------------------------------ ear boxes
def _high_component(seed: int, high: np.ndarray, A: sp.csr_matrix) -> np.ndarray:
    allowed = high.copy()
    allowed[seed] = True
    sub = np.flatnonzero(allowed)
    As = A[sub][:, sub]
    _, lab = connected_components(As, directed=False)
    k = lab[np.searchsorted(sub, seed)]
    out = np.zeros(len(high), bool)
    out[sub[lab == k]] = True
    return out


def head_side_extremes(Vt: np.ndarray, landmarks: dict, *, head_radius: float = 0.7) -> dict:
    """``{side: (3,) point}``: the side extremes of the *head* for the ear boxes.

    The head ball is centred midway between ``chin`` and ``head_top`` with radius
    ``head_radius`` times their distance (canonical frame). A ``side_extreme_<side>``
    landmark inside the ball is kept as it is (an edited landmark is respected); one outside
    it, or a missing one, is replaced by the least (left) / greatest (right) Z among the
    target vertices inside the ball and above the chin. Measured (landmark distance to the
    centre / chin-top distance): 0.43-0.56 on ICT, statue and HM08 heads (the ears); 1.18 on
    the creature, whose head cut keeps the shoulders (the extremes land on them), and its
    pointed ears are the extremes of the ball up to a radius of 0.75 (shoulders from 0.8).
    Without ``chin`` or ``head_top`` the landmarks are returned as they are."""
    out = {s: np.asarray(landmarks[f"side_extreme_{s}"], np.float64)
           for s in ("left", "right") if f"side_extreme_{s}" in landmarks}
    if "chin" not in landmarks or "head_top" not in landmarks:
        return out
    Vt = np.asarray(Vt, np.float64)
    chin, top = (np.asarray(landmarks[k], np.float64) for k in ("chin", "head_top"))
    c, r = 0.5 * (chin + top), head_radius * float(np.linalg.norm(top - chin))
    inside = (np.linalg.norm(Vt - c, axis=1) <= r) & (Vt[:, 1] >= chin[1])
    if not inside.any():
        return out
    ids = np.flatnonzero(inside)
    for side, pick in (("left", np.argmin), ("right", np.argmax)):
        L = out.get(side)
        if L is None or np.linalg.norm(L - c) > r:
            out[side] = Vt[ids[pick(Vt[ids, 2])]].copy()
    return out


def ear_boxes(Vt: np.ndarray, Ft: np.ndarray, abs_curv: np.ndarray, landmarks: dict, *,
              threshold: float = 140.0, seed_radius: float = 0.01, max_reach: float = 0.06,
              min_region: int = 20, margin: float = 0.004, head_radius: float = 0.7) -> dict:
    """Axis-aligned ear/horn boxes (canonical) from side extrema and curvature (§9.1).

    The side extrema are the head's (:func:`head_side_extremes`, ``head_radius``).
    Returns ``{side: (lo (3,), hi (3,))}`` for ``side`` in left/right where a
    high-curvature region touches the side extreme; absent sides have no box.
    """
    Vt = np.asarray(Vt, np.float64)
    n = len(Vt)
    A = adjacency(np.asarray(Ft, np.int64), n)
    curv = np.nan_to_num(np.asarray(abs_curv, np.float64), nan=0.0)
    high = curv > threshold
    tree = cKDTree(Vt)
    chin_y = float(np.asarray(landmarks["chin"])[1]) if "chin" in landmarks else None
    extremes = head_side_extremes(Vt, landmarks, head_radius=head_radius)
    boxes = {}
    for side in ("left", "right"):
        if side not in extremes:
            continue
        L = extremes[side]
        near = np.asarray(tree.query_ball_point(L, seed_radius), np.int64)
        if len(near) == 0:
            near = np.array([tree.query(L)[1]])
        close = np.linalg.norm(Vt - L, axis=1) <= max_reach
        hi_c = high & close
        seeds = near[hi_c[near]]
        if len(seeds) == 0:
            continue
        reg = np.zeros(n, bool)
        for s in seeds:
            if not reg[s]:
                reg |= _high_component(int(s), hi_c, A)
        if reg.sum() < min_region:
            continue
        lo, hi = Vt[reg].min(0), Vt[reg].max(0)
        if chin_y is not None and chin_y < lo[1]:
            lo2 = lo.copy(); lo2[1] = chin_y
            inbox = (Vt >= lo2).all(1) & (Vt <= hi).all(1) & high
            if inbox.any():
                sub = np.flatnonzero(inbox)
                _, lab = connected_components(A[sub][:, sub], directed=False)
                cnt = np.bincount(lab)
                for k in np.flatnonzero(cnt >= min_region):
                    pts = Vt[sub[lab == k]]
                    lo = np.minimum(lo, pts.min(0)); hi = np.maximum(hi, pts.max(0))
        boxes[side] = (lo - margin, hi + margin)
    return boxes


def in_boxes(P: np.ndarray, boxes: dict) -> np.ndarray:
    m = np.zeros(len(P), bool)
    for lo, hi in boxes.values():
        m |= (P >= lo).all(1) & (P <= hi).all(1)
    return m


# ------------------------------------------------------------------ the whole morph
@dataclass
class MorphResult:
    V_poisson: np.ndarray      # (n, 3) after the curve Poisson solve
    V: np.ndarray              # (n, 3) final morphed skin (canonical)
    snapped: np.ndarray        # (n,) bool
    in_ear_box: np.ndarray     # (n,) bool
    distance: np.ndarray       # (n,) distance of each vertex to the target (canonical)
    inverted_per_iter: list
    inverted_final: int
    boxes: dict
    timings: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def _template_patch(V: np.ndarray, X: np.ndarray, A: sp.csr_matrix, region: np.ndarray) -> np.ndarray:
    """``X`` with ``region`` replaced by the template's own patch ``V[region]``, moved by the
    similarity that best fits the patch's one-ring outside the region onto ``X``, then
    blended into the surroundings by a harmonic correction of the seam mismatch. A
    similarity turning less than 90 degrees keeps every face of the patch along its
    template normal."""
    from scipy.sparse.csgraph import connected_components
    from anatomorph.tasks.template.bones.core import similarity_fit

    Y = X.copy()
    idx = np.flatnonzero(region)
    if len(idx) == 0:
        return Y
    _, lab = connected_components(A[idx][:, idx], directed=False)
    for c in range(lab.max() + 1):                  # one similarity per patch
        reg = np.zeros(len(X), bool)
        reg[idx[lab == c]] = True
        ring = grow(reg, A, 1) & ~reg
        if ring.sum() < 3:
            continue
        s, R, t = similarity_fit(V[ring], X[ring])
        both = reg | ring
        P = s * V @ R.T + t
        # the ring's mismatch, spread harmonically into the patch (ring vertices stay on X)
        D = np.zeros_like(X)
        D[ring] = X[ring] - P[ring]
        D = _harmonic_fill(D, A, ring, both)
        Y[reg] = P[reg] + D[reg]
    return Y



def untangle_region(V: np.ndarray, X: np.ndarray, F: np.ndarray, region: np.ndarray,
                    face_normal_fn, *, prior: np.ndarray | None = None,
                    min_area_frac: float = 0.25, smooth: float = 0.1,
                    rounds: int = 3, maxiter: int = 300) -> np.ndarray:
    """``X`` with the ``region`` vertices moved so that every triangle touching them faces
    its reference direction: a direct untangling by optimisation (in the spirit of
    Knupp's and Escobar's mesh untangling), for folds no relaxation removes.

    Minimises, over the free vertices (everything outside ``region`` fixed at ``X``),
    ``sum_f max(0, eps_f - a_f)^2 / eps_f^2 + smooth * sum_edges |d_ij - d0_ij|^2 / h^2``
    where ``a_f`` is triangle ``f``'s area projected on its reference normal
    (``face_normal_fn(centroids, face_ids)``: unit vectors, re-evaluated each round),
    ``eps_f = min_area_frac`` times its template area (``V``), ``d_ij`` the edge vectors
    and ``d0_ij`` those of ``X`` (the fold is pulled out with a smooth displacement, the
    rest of the patch keeps its shape), ``h`` the median template edge. L-BFGS-B with the
    analytic gradient; ``rounds`` restarts with the normals re-evaluated where the
    triangles moved to.

    With ``prior`` ((m, 3) template face normals), ``a_f`` is the larger of the two
    projected areas (on the reference normal and on the prior): the inversion test
    (:func:`inverted_faces` with ``prior``) flags a triangle only when it points against
    both, and inside a crease the target's reference normal flips between the two sides
    of the crease as the triangle moves (the lips of a mouth corner thinner than the
    level-set grid: the closest target face is on the opposite lip), while the prior does
    not move. The margin ``eps_f`` makes the repaired triangle face that way by a real
    amount (a quarter of its template area projected), not by a rounding error.
    """
    from scipy.optimize import minimize

    Y = np.asarray(X, np.float64).copy()
    free = np.flatnonzero(region)
    if len(free) == 0:
        return Y
    fsel = np.flatnonzero(region[F].any(1))
    Fr = F[fsel]
    tv = np.cross(V[Fr[:, 1]] - V[Fr[:, 0]], V[Fr[:, 2]] - V[Fr[:, 0]])
    eps = min_area_frac * 0.5 * np.linalg.norm(tv, axis=1)
    eps = np.maximum(eps, 1e-12)
    E = np.unique(np.sort(np.concatenate([Fr[:, [0, 1]], Fr[:, [1, 2]], Fr[:, [2, 0]]]), 1), axis=0)
    h2 = float(np.median(np.sum((V[E[:, 0]] - V[E[:, 1]]) ** 2, 1)))
    Np = None if prior is None else np.asarray(prior, np.float64)[fsel]
    for _ in range(rounds):
        Nf = face_normal_fn(Y[Fr].mean(1), fsel)
        D0 = Y[E[:, 0]] - Y[E[:, 1]]
        base = Y.copy()

        def fun(z):
            P = base.copy()
            P[free] = z.reshape(-1, 3)
            e1 = P[Fr[:, 1]] - P[Fr[:, 0]]
            e2 = P[Fr[:, 2]] - P[Fr[:, 0]]
            cr = np.cross(e1, e2)
            a = 0.5 * np.einsum("ij,ij->i", Nf, cr)
            Nu = Nf
            if Np is not None:   # either orientation passes: pull towards the nearer one
                ap = 0.5 * np.einsum("ij,ij->i", Np, cr)
                use_p = ap > a
                a = np.where(use_p, ap, a)
                Nu = np.where(use_p[:, None], Np, Nf)
            viol = np.maximum(eps - a, 0.0) / eps
            f = float(np.sum(viol ** 2))
            ga = -2.0 * viol / eps                      # d f / d a
            g1 = 0.5 * np.cross(e2, Nu) * ga[:, None]
            g2 = 0.5 * np.cross(Nu, e1) * ga[:, None]
            G = np.zeros_like(P)
            np.add.at(G, Fr[:, 1], g1)
            np.add.at(G, Fr[:, 2], g2)
            np.add.at(G, Fr[:, 0], -(g1 + g2))
            R = (P[E[:, 0]] - P[E[:, 1]]) - D0
            f += smooth * float(np.sum(R ** 2)) / h2
            gr = 2.0 * smooth * R / h2
            np.add.at(G, E[:, 0], gr)
            np.add.at(G, E[:, 1], -gr)
            return f, G[free].ravel()

        res = minimize(fun, Y[free].ravel(), jac=True, method="L-BFGS-B",
                       options={"maxiter": maxiter})
        Y[free] = res.x.reshape(-1, 3)
    return Y


def self_intersecting_faces(V, F) -> np.ndarray:
    """``(m,) bool``: the triangles that cross another triangle of the same mesh
    (pymeshlab's per-face self-intersection test; triangles sharing a vertex or an edge
    count only when they overlap beyond it)."""
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.ascontiguousarray(V, np.float64), np.ascontiguousarray(F, np.int32)))
    ms.compute_selection_by_self_intersections_per_face()
    return np.asarray(ms.current_mesh().face_selection_array(), bool)


def _smoothed_displacement(V: np.ndarray, D: np.ndarray, idx: np.ndarray, sigma: float,
                           tree: cKDTree) -> np.ndarray:
    """Gaussian mean (in template space, width ``sigma``) of the displacements ``D`` around
    the template vertices ``V[idx]``."""
    out = np.empty((len(idx), 3))
    for k, js in enumerate(tree.query_ball_point(V[idx], 3.0 * sigma)):
        js = np.asarray(js, np.int64)
        w = np.exp(-np.sum((V[js] - V[idx[k]]) ** 2, 1) / (2.0 * sigma * sigma))
        out[k] = w @ D[js] / w.sum()
    return out


def separate_self_intersections(V: np.ndarray, X: np.ndarray, F: np.ndarray, *,
                                sigma: float = 1e-3, rings: int = 2, max_iter: int = 8,
                                A: sp.csr_matrix | None = None) -> tuple[np.ndarray, list[int]]:
    """``(Y, counts)``: the morphed skin ``X`` with its self-intersections removed by
    smoothing the displacement ``X - V`` *in template space* where they are.

    The template skin ``V`` does not cross itself, but its closed lips and eyelids are
    0.07 mm apart (and its nostrils and ear folds a few mm): where both sides snap onto
    the one surface of a target's closed mouth or eyes (or onto a crease the level set
    does not resolve), a displacement that differs across that gap by more than the gap
    pushes one side through the other. A map ``x -> x + d(x)`` is one-to-one where the
    gradient of ``d`` is small, so in a region around the crossing triangles (``rings``
    rings of their vertices, growing by one per pass) the displacement is replaced by
    its Gaussian mean over every template vertex within 3 ``sigma`` *in space* (both lips,
    both lids: they then move together and keep their template gap), blended back into
    the unchanged displacement over two more rings. Repeated while triangles still cross
    (pymeshlab's test, :func:`self_intersecting_faces`), ``sigma`` 1.5x wider per pass,
    up to ``max_iter`` passes; the pass with the fewest crossings is returned. A skin
    that does not cross itself comes back unchanged (the same array values).
    ``counts``: crossing triangles before each pass (and after the last)."""
    V = np.asarray(V, np.float64)
    Y = np.asarray(X, np.float64).copy()
    A = adjacency(F, len(V)) if A is None else A
    tree = cKDTree(V)
    si = self_intersecting_faces(Y, F)
    counts = [int(si.sum())]
    best = (counts[0], Y.copy())
    for it in range(max_iter if si.any() else 0):
        seed = np.zeros(len(V), bool)
        seed[F[si].ravel()] = True
        core_ = grow(seed, A, rings + it)
        r1 = grow(core_, A, 1) & ~core_
        r2 = grow(core_ | r1, A, 1) & ~(core_ | r1)
        idx = np.flatnonzero(core_ | r1 | r2)
        D = Y - V
        Ds = _smoothed_displacement(V, D, idx, sigma * 1.5 ** it, tree)
        a = np.where(core_[idx], 1.0, np.where(r1[idx], 2.0 / 3.0, 1.0 / 3.0))[:, None]
        Y[idx] = V[idx] + a * Ds + (1.0 - a) * D[idx]
        si = self_intersecting_faces(Y, F)
        counts.append(int(si.sum()))
        if counts[-1] < best[0]:
            best = (counts[-1], Y.copy())
        if not si.any():
            break
    return best[1], counts


def _fill_unsnapped(V, F, Vs, snapped, cons, gc, gd, method, released=None):
    """Second Poisson solve: the snapped vertices (and curve vertices) are Dirichlet data,
    everything else (inner surfaces, ear boxes, a partial scan's missing part, unsnapped
    repairs) follows from them and the curve crossings. ``released`` (n,) bool: curve
    vertices and crossings there lose their curve value (inside a fold's repair region)."""
    if snapped.all():
        return Vs.copy()
    rel = np.zeros(len(V), bool) if released is None else released
    keep_d = ~snapped[cons.dvert] & ~rel[cons.dvert]   # curve vertices keep their curve value
    dv = np.union1d(np.flatnonzero(snapped), cons.dvert[keep_d])
    cr = cons.crossings
    ck = ~(rel[cr.edges].any(1)) if len(cr.edges) else np.zeros(0, bool)
    if len(cr.edges) and not ck.all():
        cr = type(cr)(**{f: (None if getattr(cr, f) is None else getattr(cr, f)[ck])
                         for f in cr.__dataclass_fields__})
        gc = gc[ck]
    sys2 = build_surface_system(V, F, crossings=cr, dirichlet_vertices=dv, method=method)
    vals = Vs - V
    vals[cons.dvert[keep_d]] = gd[keep_d]
    U2 = solve(sys2, gc if len(gc) else None, vals[sys2.dvert])
    Vf = V + U2
    Vf[snapped] = Vs[snapped]
    return Vf


def morph_surface(V: np.ndarray, F: np.ndarray, system: SurfaceSystem, cons: CurveConstraints,
                  target_curves: dict, Vt: np.ndarray, Ft: np.ndarray, *, outer: np.ndarray,
                  check: np.ndarray | None = None, normal_fn, phi_fn=None,
                  boxes: dict | None = None, max_dist: float = 0.02,
                  min_cos: float = 0.0, rings: int = 1, max_iter: int = 8,
                  relax_offsets: bool = False, grow_rings: bool = False,
                  unsnap_residual: bool = True, max_unsnap: int = 6, max_untangle: int = 4,
                  use_prior: bool = True, self_x_sigma: float = 1e-3, self_x_passes: int = 8,
                  method: str = "splu") -> MorphResult:
    """Morph the template skin ``(V, F)`` onto the target ``(Vt, Ft)`` (canonical frame).

    Parameters
    ----------
    system, cons : the template's factorised system and its curve constraints
    target_curves : {name: (q, 3)} target curves (canonical); a template curve the target
        lacks is dropped (then the system is rebuilt and factorised here)
    outer : (n,) bool — outer skin vertices (snappable); the rest follow the Poisson field
    check : (m,) bool — faces testable for inversion (:func:`outer_skin_mask`)
    normal_fn : points (k, 3) -> unit outward target level-set normals (k, 3)
    phi_fn : points (k, 3) -> target signed distance (k,) (canonical), or None
    boxes : ear boxes from :func:`ear_boxes` (no snapping inside)
    unsnap_residual : triangles still inverted after the second Poisson solve are unsnapped
        (with k rings at pass k, at most ``max_unsnap`` passes) and filled in again
    max_untangle : passes (growing region) over what is still inverted after that: the
        template patch fitted to the region's surroundings, zero-length springs, or the
        untangling by optimisation (:func:`untangle_region`), whichever leaves fewer, kept
        only if fewer triangles are inverted
    use_prior : a triangle is inverted only if it also points against its template normal
        (see :func:`inverted_faces`)
    self_x_sigma, self_x_passes : last, the skin's own crossings are removed by smoothing
        the displacement in space there (:func:`separate_self_intersections`: width, passes;
        0 passes: not done)
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    Vt = np.asarray(Vt, np.float64)
    Ft = np.asarray(Ft, np.int64)
    boxes = boxes or {}
    tm = {}
    t0 = time.perf_counter()
    info = {}
    present = [k for k in cons.names if k in target_curves]
    if not present:
        raise MeshError("no target curve matches a template curve")
    if len(present) < len(cons.names):
        info["curves_missing"] = [k for k in cons.names if k not in target_curves]
        cons = cons.subset(set(present))
        system = template_system(V, F, cons, method=method)
        tm["refactorize"] = time.perf_counter() - t0
    gc, gd = constraint_values(V, cons, target_curves)
    U = solve(system, gc if len(gc) else None, gd if len(gd) else None)
    Vp = V + U
    tm["poisson"] = time.perf_counter() - t0
    # snap
    t1 = time.perf_counter()
    box_t = in_boxes(Vt, boxes)
    box_m = in_boxes(Vp, boxes)
    snappable = outer & ~box_m
    sr = snap(Vp, F, snappable, Vt, Ft, target_valid=~box_t, max_dist=max_dist, min_cos=min_cos)
    info["snap_samples"] = sr.n_samples
    info["snap_fallback_vertices"] = sr.n_fallback
    tm["snap"] = time.perf_counter() - t1
    # inversions
    t2 = time.perf_counter()
    Ftv = Ft[(~box_t)[Ft].all(1)]
    raw_normal_fn = normal_fn
    normal_fn = reference_normals(raw_normal_fn, Vt, Ft)

    def resnap(X, region):
        idx = np.flatnonzero(region & sr.snapped)
        Y = X.copy()
        if len(idx):
            Y[idx] = project_along_normals(X[idx], vertex_normals(X, F)[idx], Vt, Ftv)
        return Y

    prior = face_normals(V, F) if use_prior else None
    fsn0 = sr.snapped[F].all(1) & (check if check is not None else True)
    inv_poisson = int(inverted_faces(Vp, F, normal_fn, fsn0, phi_fn=phi_fn, prior=prior).sum())
    info["inverted_poisson"] = inv_poisson
    Vs, counts = repair_inversions(sr.V, F, sr.snapped, normal_fn, resnap, check=check,
                                   phi_fn=phi_fn, rings=rings, max_iter=max_iter,
                                   grow_rings=grow_rings, base=Vp if relax_offsets else None,
                                   prior=prior)
    snapped = sr.snapped.copy()
    fsn = snapped[F].all(1) & (check if check is not None else True)
    info["inverted_snapped_after_repair"] = int(
        inverted_faces(Vs, F, normal_fn, fsn, phi_fn=phi_fn, prior=prior).sum())
    tm["inversions"] = time.perf_counter() - t2
    # second Poisson solve: snapped vertices are Dirichlet data. Last resort: triangles of
    # the outer skin still inverted (snapped or filled in) are unsnapped with a growing
    # ring and filled in again from their snapped surroundings, a bounded number of times
    t3 = time.perf_counter()
    fo = outer[F].all(1) & ~box_m[F].any(1) & (check if check is not None else True)
    A = adjacency(F, len(V))
    unsnap_counts = []
    released = np.zeros(len(V), bool)
    for k in range(max(1, max_unsnap + 1 if unsnap_residual else 1)):
        Vf = _fill_unsnapped(V, F, Vs, snapped, cons, gc, gd, method, released)
        left = inverted_faces(Vf, F, normal_fn, fo, phi_fn=phi_fn, prior=prior)
        unsnap_counts.append(int(left.sum()))
        if not left.any() or not unsnap_residual or k == max_unsnap:
            break
        seed = np.zeros(len(V), bool)
        seed[F[left].ravel()] = True
        region = grow(seed, A, k + 1)
        snapped &= ~region
        released |= region
    # what is still inverted (creases the template and the target fold differently, e.g. a
    # mouth corner): a small region around it is replaced by the template's own patch fitted
    # to its surroundings, relaxed with zero-length springs, or untangled by optimisation
    # (whichever leaves fewer), kept only if the count goes down
    untangle = []

    def untangle_normals(C, fids, far=0.005):
        # the reference of the inversion test: the target's normal, the prior alone away
        # from the target (see :func:`inverted_faces`)
        n = normal_fn(C)
        if phi_fn is not None and prior is not None:
            n = np.where((phi_fn(C) > far)[:, None], prior[fids], n)
        return n

    # ``left``: the unsnap loop's last count, of this ``Vf``
    for k in range(max_untangle if left.any() else 0):
        seed = np.zeros(len(V), bool)
        seed[F[left].ravel()] = True
        region = grow(seed, A, 1 + k) & outer & ~box_m
        best_y = None
        for Y in (_template_patch(V, Vf, A, region), relax_springs(Vf, A, region),
                  untangle_region(V, Vf, F, region, untangle_normals, prior=prior)):
            ly = inverted_faces(Y, F, normal_fn, fo, phi_fn=phi_fn, prior=prior)
            if best_y is None or ly.sum() < best_y[1].sum():
                best_y = (Y, ly)
        Y, left_y = best_y
        untangle.append(int(left_y.sum()))
        if left_y.sum() < left.sum():
            Vf, left = Y, left_y
            snapped &= ~region
        if not left.any():
            break
    # the skin must not cross itself (closed lips and lids both snapped onto the one
    # target surface, nostrils, ear folds): the displacement is smoothed in space there
    if self_x_passes:
        t4 = time.perf_counter()
        Y, sx = separate_self_intersections(V, Vf, F, sigma=self_x_sigma, max_iter=self_x_passes, A=A)
        moved = np.any(Y != Vf, axis=1)
        info["self_intersecting_per_pass"] = sx
        info["self_intersecting_final"] = min(sx)
        info["self_intersection_moved_vertices"] = int(moved.sum())
        info["self_intersection_max_move"] = float(np.linalg.norm(Y - Vf, axis=1).max())
        # triangles the smoothing turned against the target (a fold smoothed across):
        # untangled by optimisation, kept only if the skin still does not cross itself more
        # (``left``: the triangles inverted before the smoothing, as the untangle left them)
        inv_y = inverted_faces(Y, F, normal_fn, fo, phi_fn=phi_fn, prior=prior)
        info["self_intersection_inverted"] = [int(inv_y.sum())]
        for k in range(2 if inv_y.sum() > left.sum() else 0):
            seed = np.zeros(len(V), bool)
            seed[F[inv_y].ravel()] = True
            region = grow(seed, A, 1 + k) & outer & ~box_m
            Z = untangle_region(V, Y, F, region, untangle_normals, prior=prior)
            inv_z = inverted_faces(Z, F, normal_fn, fo, phi_fn=phi_fn, prior=prior)
            if inv_z.sum() < inv_y.sum() and self_intersecting_faces(Z, F).sum() <= min(sx):
                Y, inv_y = Z, inv_z
                moved |= region
            info["self_intersection_inverted"].append(int(inv_y.sum()))
            if inv_y.sum() <= left.sum():
                break
        Vf, left = Y, inv_y
        snapped &= ~moved
        tm["self_intersections"] = time.perf_counter() - t4
    info["inverted_per_untangle"] = untangle
    info["inverted_per_unsnap"] = unsnap_counts
    info["curve_vertices_released"] = int(released[cons.dvert].sum())
    info["unsnapped_by_repair"] = int((sr.snapped & ~snapped).sum())
    tm["poisson2"] = time.perf_counter() - t3
    # the test applies to the outer skin outside the ear boxes (snapped, or filled in)
    inv_final = int(left.sum())   # ``left`` follows ``Vf`` through the untangle and the smoothing
    info["inverted_final_snapped"] = int(inverted_faces(
        Vf, F, normal_fn, fo & snapped[F].all(1), phi_fn=phi_fn, prior=prior).sum())
    # the level-set test alone (no prior): includes creases the grid cannot resolve
    info["inverted_final_levelset_test"] = int(inverted_faces(Vf, F, normal_fn, fo,
                                                              phi_fn=phi_fn).sum())
    info["inverted_final_levelset_only"] = int(inverted_faces(Vf, F, raw_normal_fn, fo,
                                                              phi_fn=phi_fn).sum())
    # the rest (inner surfaces, ear boxes): flipped against the Poisson morph
    rest = ~fo
    info["flipped_rest_vs_poisson"] = int(
        (rest & (np.einsum("ij,ij->i", face_normals(Vf, F), face_normals(Vp, F)) < 0)).sum())
    dist, _, _, _ = closest_points(Vf, Vt, Ft)
    tm["total"] = time.perf_counter() - t0
    info["free_after_snap"] = int((~snapped).sum())
    return MorphResult(V_poisson=Vp, V=Vf, snapped=snapped, in_ear_box=box_m, distance=dist,
                       inverted_per_iter=counts, inverted_final=inv_final, boxes=boxes,
                       timings=tm, info=info)
