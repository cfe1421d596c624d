"""What the template skin's surface morph is constrained by (§8), shared by the template's
``template_surface_system`` step and the per-target ``surface_morph`` step.

* **Curve constraints.** Template curves are polylines on the template skin (face,
  barycentric points). :func:`curve_constraints` turns them into Dirichlet data of the
  surface Poisson system of :mod:`tasks.poisson.surface`: every edge a curve crosses
  becomes a Gibou crossing, and curve points that sit on a vertex make that vertex a
  Dirichlet vertex. Each constraint keeps its curve and its *normalised arc length* on
  the template curve, so the template factorises the system once
  (:func:`template_system`) and a target only changes the values
  (:func:`constraint_values`).
* **Outer skin** (:func:`outer_skin_mask`): the vertices that may snap onto a target and
  the faces whose inversion against a target's level set can be tested.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.geometry import face_normals
from anatomorph.tasks.poisson.surface import (Crossings, SurfaceSystem, build_surface_system,
                                              curve_crossings)
from anatomorph.tasks import geometry

#: a barycentric coordinate at least this large puts a curve point on that vertex
VERTEX_BARY = 1.0 - 1e-7


def template_curve_dict(obj: dict, where: str = "template curves") -> dict:
    """``{name: {"face", "bary", "closed"}}`` from a curves JSON."""
    cs = obj.get("curves", obj) if isinstance(obj, dict) else None
    if not isinstance(cs, dict) or not cs:
        raise InputError(where, "no curves")
    out = {}
    for k in sorted(cs):
        c = cs[k]
        if not isinstance(c, dict) or "face" not in c or "bary" not in c:
            raise InputError(where, f"curve {k!r} has no face/bary points on the template skin")
        out[k] = {"face": c["face"], "bary": c["bary"], "closed": bool(c.get("closed", False))}
    return out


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
    from anatomorph.tasks.levelset import sample_normals, sample_phi, shrinkwrap_levelset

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
                _, fi, Q = geometry.closest_points(V, F[cand], P)
                fq = cand[fi]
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



def _walk_whole_curve(V, F, ci, name, fa, ba, s, closed, skipped, tolerant):
    """Crossings of a curve with no point on a vertex: one walk across the triangles (the
    adjacency is built once per call); each crossing's arc length is interpolated between
    the two curve points its weights use. With ``tolerant``, pieces across folds are left
    out (and listed in ``skipped``)."""
    ce, ct, cp, cc, cs = [], [], [], [], []
    p_n = len(fa)
    sk: list | None = [] if tolerant else None
    try:
        cr = curve_crossings(V, F, fa, ba, closed=bool(closed), skipped=sk)
    except MeshError as exc:
        raise MeshError(f"curve {name!r}: {exc}") from None
    skipped.extend(f"{name} {a}->{b}" for a, b in (sk or []))
    W = cr.W.tocsr()
    for r in range(len(cr.edges)):
        cols = W.indices[W.indptr[r]:W.indptr[r + 1]]
        vals = W.data[W.indptr[r]:W.indptr[r + 1]]
        a, b = int(cols.min()), int(cols.max())
        if closed and a == 0 and b == p_n - 1 and p_n > 2:
            a, b = p_n - 1, 0
        tb = float(vals[cols == b].sum()) if a != b else 0.0
        sb = s[b] if b > a else 1.0
        ce.append(cr.edges[r]); ct.append(cr.theta[r]); cp.append(cr.point[r])
        cc.append(ci); cs.append(s[a] + tb * (sb - s[a]))
    return ce, ct, cp, cc, cs


def _walk_segments(V, F, E, ci, name, fa, ba, s, vid, closed, skipped, tolerant):
    """Crossings of a curve with points on vertices, segment by segment: a segment between
    two vertex points along a mesh edge crosses nothing; every other one is walked (its
    vertex ends nudged into their faces so the walk has a direction)."""
    ce, ct, cp, cc, cs = [], [], [], [], []
    p_n = len(fa)
    segs = [(a, a + 1) for a in range(p_n - 1)] + ([(p_n - 1, 0)] if closed else [])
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
    return ce, ct, cp, cc, cs


def _one_curve(V, F, E, ci, name, fa, ba, closed, skipped, tolerant=False):
    """The constraints of one curve: ``(edges, thetas, points, curve ids, arc lengths)``
    of its crossings and ``{vertex: (curve id, arc length)}`` of its vertex points."""
    if tolerant:  # one walk for the whole curve, leaving out pieces across folds
        ba = np.where(ba.max(1, keepdims=True) >= VERTEX_BARY, 0.98 * ba + 0.01, ba)
    dv: dict[int, tuple[int, float]] = {}
    X = np.einsum("pi,pij->pj", ba, V[F[fa]])
    s = arclength(X, closed=closed)
    vid = np.where(ba.max(1) >= VERTEX_BARY, F[fa, np.argmax(ba, 1)], -1)
    for p in np.flatnonzero(vid >= 0):
        dv.setdefault(int(vid[p]), (ci, float(s[p])))
    if (vid < 0).all():
        return (*_walk_whole_curve(V, F, ci, name, fa, ba, s, closed, skipped, tolerant), dv)
    return (*_walk_segments(V, F, E, ci, name, fa, ba, s, vid, closed, skipped, tolerant), dv)


def _curve_points(name, c, n_faces):
    """``(face (p,), bary (p, 3))`` of a template curve; MeshError when malformed."""
    fa = np.asarray(c["face"], np.int64).ravel()
    ba = np.asarray(c["bary"], np.float64).reshape(-1, 3)
    if len(fa) != len(ba) or len(fa) < 2:
        raise MeshError(f"curve {name!r}: needs at least two points with one face and one "
                        "barycentric triple each")
    if fa.min() < 0 or fa.max() >= n_faces:
        raise MeshError(f"curve {name!r}: face index out of range")
    return fa, ba


def curve_constraints(V: np.ndarray, F: np.ndarray, curves: dict) -> CurveConstraints:
    """Crossings and vertex constraints of template curves on ``(V, F)``.

    Parameters
    ----------
    V : (n, 3) float64, F : (m, 3) int64 — the template skin
    curves : {name: {"face": (p,) int, "bary": (p, 3) float, "closed": bool (optional)}}

    A point whose barycentric coordinates put it on a vertex (max ≥ 1 - 1e-7) constrains
    that vertex; a segment between two such points along a mesh edge crosses nothing;
    every other segment is walked across the triangles (:func:`curve_crossings`). A curve
    sampled more coarsely than the mesh (points too far apart for a walk) gets points
    inserted on the surface and is walked again, leaving out pieces across folds.
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    E = _edge_set(F)
    names = sorted(curves)
    closed = np.array([bool(curves[k].get("closed", False)) for k in names])
    FN = face_normals(V, F)
    med_edge = float(np.median(np.linalg.norm(V[F[:, 1]] - V[F[:, 0]], axis=1)))
    skipped: list[str] = []
    ce, ct, cp, cc, cs = [], [], [], [], []
    dv: dict[int, tuple[int, float]] = {}
    for ci, name in enumerate(names):
        fa, ba = _curve_points(name, curves[name], len(F))
        try:
            res = _one_curve(V, F, E, ci, name, fa, ba, closed[ci], skipped)
        except MeshError:
            # points too far apart for a walk across the triangles (a curve sampled more
            # coarsely than the mesh): insert points on the surface between them, retry
            fd, bd = densify_on_surface(V, F, FN, fa, ba, closed=bool(closed[ci]), max_len=0.5 * med_edge)
            res = _one_curve(V, F, E, ci, name, fd, bd, closed[ci], skipped, tolerant=True)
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

