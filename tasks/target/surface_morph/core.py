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

Modules: :mod:`tasks.surface_constraints` (curve constraints and the outer-skin mask,
shared with the template's ``template_surface_system`` step), :mod:`.snap`,
:mod:`.inversions`, :mod:`.ears`, :mod:`.meshops`; :func:`morph_surface` here runs the
pipeline as named stages.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import face_normals, vertex_normals  # noqa: F401  (re-exported)
from anatomorph.tasks.geometry import self_intersecting_faces
from anatomorph.tasks.poisson.surface import SurfaceSystem, build_surface_system, solve
from anatomorph.tasks.surface_constraints import (  # noqa: F401  (re-exported)
    VERTEX_BARY, CurveConstraints, arclength, constraint_values, curve_constraints,
    densify_on_surface, eval_curve, outer_skin_mask, template_system)
from anatomorph.tasks.target.surface_morph.ears import (  # noqa: F401  (re-exported)
    ear_boxes, head_side_extremes, in_boxes)
from anatomorph.tasks.target.surface_morph.inversions import (  # noqa: F401  (re-exported)
    _template_patch, inverted_faces, reference_normals, relax_springs, repair_inversions,
    separate_self_intersections, untangle_region)
from anatomorph.tasks.target.surface_morph.meshops import (  # noqa: F401  (re-exported)
    adjacency, boundary_vertex_mask, closest_points, grow, project_along_normals)
from anatomorph.tasks.target.surface_morph.snap import (  # noqa: F401  (re-exported)
    SnapResult, _harmonic_fill, envelope_faces, envelope_target, snap)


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


@dataclass(frozen=True)
class MorphOptions:
    """The keyword parameters of :func:`morph_surface` that tune its stages (documented
    there)."""

    max_dist: float = 0.02
    min_cos: float = 0.0
    rings: int = 1
    max_iter: int = 8
    relax_offsets: bool = False
    grow_rings: bool = False
    unsnap_residual: bool = True
    max_unsnap: int = 6
    max_untangle: int = 4
    use_prior: bool = True
    self_x_sigma: float = 1e-3
    self_x_passes: int = 8
    method: str = "splu"


@dataclass
class _InversionTest:
    """The inversion test of the morph's later stages: the faces ``fo`` it applies to (the
    outer skin outside the ear boxes, testable), the reference normals, the target's signed
    distance and the template normals (the prior)."""

    F: np.ndarray
    fo: np.ndarray
    normal_fn: object
    phi_fn: object
    prior: np.ndarray | None

    def inverted(self, X):
        return inverted_faces(X, self.F, self.normal_fn, self.fo, phi_fn=self.phi_fn,
                              prior=self.prior)

    def untangle_normals(self, C, fids, far=0.005):
        """The reference of the inversion test for :func:`untangle_region`: the target's
        normal, the prior alone away from the target (see :func:`inverted_faces`)."""
        n = self.normal_fn(C)
        if self.phi_fn is not None and self.prior is not None:
            n = np.where((self.phi_fn(C) > far)[:, None], self.prior[fids], n)
        return n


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
    opt = MorphOptions(max_dist=max_dist, min_cos=min_cos, rings=rings, max_iter=max_iter,
                       relax_offsets=relax_offsets, grow_rings=grow_rings,
                       unsnap_residual=unsnap_residual, max_unsnap=max_unsnap,
                       max_untangle=max_untangle, use_prior=use_prior,
                       self_x_sigma=self_x_sigma, self_x_passes=self_x_passes, method=method)
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    Vt = np.asarray(Vt, np.float64)
    Ft = np.asarray(Ft, np.int64)
    boxes = boxes or {}
    tm = {}
    t0 = time.perf_counter()
    info = {}
    # 1. curve Poisson
    cons, gc, gd, Vp = _curve_poisson(V, F, system, cons, target_curves, opt, info, tm, t0)
    # 2. two-way snap (not inside the ear boxes)
    t1 = time.perf_counter()
    box_t = in_boxes(Vt, boxes)
    box_m = in_boxes(Vp, boxes)
    snappable = outer & ~box_m
    sr = snap(Vp, F, snappable, Vt, Ft, target_valid=~box_t, max_dist=opt.max_dist,
              min_cos=opt.min_cos)
    info["snap_samples"] = sr.n_samples
    info["snap_fallback_vertices"] = sr.n_fallback
    tm["snap"] = time.perf_counter() - t1
    # 3. inversion repair of the snapped vertices
    t2 = time.perf_counter()
    Ftv = Ft[(~box_t)[Ft].all(1)]
    raw_normal_fn = normal_fn
    normal_fn = reference_normals(raw_normal_fn, Vt, Ft)
    prior = face_normals(V, F) if opt.use_prior else None
    Vs, counts = _repair_snapped(V, F, Vp, sr, Vt, Ftv, normal_fn, phi_fn, prior, check, opt,
                                 info)
    snapped = sr.snapped.copy()
    tm["inversions"] = time.perf_counter() - t2
    # 4. second Poisson solve: snapped vertices are Dirichlet data. Last resort: triangles of
    # the outer skin still inverted (snapped or filled in) are unsnapped with a growing
    # ring and filled in again from their snapped surroundings, a bounded number of times
    t3 = time.perf_counter()
    fo = outer[F].all(1) & ~box_m[F].any(1) & (check if check is not None else True)
    test = _InversionTest(F=F, fo=fo, normal_fn=normal_fn, phi_fn=phi_fn, prior=prior)
    A = adjacency(F, len(V))
    Vf, left, snapped, released, unsnap_counts = _fill_and_unsnap(V, F, Vs, snapped, cons, gc,
                                                                  gd, A, test, opt)
    # what is still inverted: untangled locally
    region_ok = outer & ~box_m
    Vf, left, snapped, untangle = _untangle(V, F, Vf, left, snapped, A, region_ok, test, opt)
    # 5. the skin must not cross itself (closed lips and lids both snapped onto the one
    # target surface, nostrils, ear folds): the displacement is smoothed in space there
    if opt.self_x_passes:
        t4 = time.perf_counter()
        Vf, left, snapped = _separate_self_crossings(V, F, Vf, left, snapped, A, region_ok, test,
                                                     opt, info)
        tm["self_intersections"] = time.perf_counter() - t4
    info["inverted_per_untangle"] = untangle
    info["inverted_per_unsnap"] = unsnap_counts
    info["curve_vertices_released"] = int(released[cons.dvert].sum())
    info["unsnapped_by_repair"] = int((sr.snapped & ~snapped).sum())
    tm["poisson2"] = time.perf_counter() - t3
    inv_final = int(left.sum())   # ``left`` follows ``Vf`` through the untangle and the smoothing
    _final_figures(Vf, F, Vp, snapped, test, raw_normal_fn, info)
    dist, _, _, _ = closest_points(Vf, Vt, Ft)
    tm["total"] = time.perf_counter() - t0
    info["free_after_snap"] = int((~snapped).sum())
    return MorphResult(V_poisson=Vp, V=Vf, snapped=snapped, in_ear_box=box_m, distance=dist,
                       inverted_per_iter=counts, inverted_final=inv_final, boxes=boxes,
                       timings=tm, info=info)


# ------------------------------------------------------------------ stages of morph_surface
def _curve_poisson(V, F, system, cons, target_curves, opt, info, tm, t0):
    """Stage 1: the template displaced by the curve Poisson solve (the system refactorised
    here when the target lacks a template curve). Returns ``(cons, gc, gd, Vp)``."""
    present = [k for k in cons.names if k in target_curves]
    if not present:
        raise MeshError("no target curve matches a template curve")
    if len(present) < len(cons.names):
        info["curves_missing"] = [k for k in cons.names if k not in target_curves]
        cons = cons.subset(set(present))
        system = template_system(V, F, cons, method=opt.method)
        tm["refactorize"] = time.perf_counter() - t0
    gc, gd = constraint_values(V, cons, target_curves)
    U = solve(system, gc if len(gc) else None, gd if len(gd) else None)
    Vp = V + U
    tm["poisson"] = time.perf_counter() - t0
    return cons, gc, gd, Vp


def _repair_snapped(V, F, Vp, sr, Vt, Ftv, normal_fn, phi_fn, prior, check, opt, info):
    """Stage 3: the inversion repair of the snapped vertices (relax a few rings, re-snap
    along the normals onto the target outside the ear boxes). Returns ``(Vs, counts)``."""

    def resnap(X, region):
        idx = np.flatnonzero(region & sr.snapped)
        Y = X.copy()
        if len(idx):
            Y[idx] = project_along_normals(X[idx], vertex_normals(X, F)[idx], Vt, Ftv)
        return Y

    fsn0 = sr.snapped[F].all(1) & (check if check is not None else True)
    inv_poisson = int(inverted_faces(Vp, F, normal_fn, fsn0, phi_fn=phi_fn, prior=prior).sum())
    info["inverted_poisson"] = inv_poisson
    Vs, counts = repair_inversions(sr.V, F, sr.snapped, normal_fn, resnap, check=check,
                                   phi_fn=phi_fn, rings=opt.rings, max_iter=opt.max_iter,
                                   grow_rings=opt.grow_rings,
                                   base=Vp if opt.relax_offsets else None, prior=prior)
    fsn = sr.snapped[F].all(1) & (check if check is not None else True)
    info["inverted_snapped_after_repair"] = int(
        inverted_faces(Vs, F, normal_fn, fsn, phi_fn=phi_fn, prior=prior).sum())
    return Vs, counts


def _fill_and_unsnap(V, F, Vs, snapped, cons, gc, gd, A, test, opt):
    """Stage 4: the second Poisson solve; triangles still inverted are unsnapped with
    ``k + 1`` rings at pass ``k`` (their curve values released) and filled in again.
    Returns ``(Vf, inverted faces, snapped, released, inverted count per pass)``."""
    unsnap_counts = []
    released = np.zeros(len(V), bool)
    for k in range(max(1, opt.max_unsnap + 1 if opt.unsnap_residual else 1)):
        Vf = _fill_unsnapped(V, F, Vs, snapped, cons, gc, gd, opt.method, released)
        left = test.inverted(Vf)
        unsnap_counts.append(int(left.sum()))
        if not left.any() or not opt.unsnap_residual or k == opt.max_unsnap:
            break
        seed = np.zeros(len(V), bool)
        seed[F[left].ravel()] = True
        region = grow(seed, A, k + 1)
        snapped &= ~region
        released |= region
    return Vf, left, snapped, released, unsnap_counts


def _untangle(V, F, Vf, left, snapped, A, region_ok, test, opt):
    """Stage 4, last: what is still inverted (creases the template and the target fold
    differently, e.g. a mouth corner) -- a small region around it is replaced by the
    template's own patch fitted to its surroundings, relaxed with zero-length springs, or
    untangled by optimisation (whichever leaves fewer), kept only if the count goes down.
    Returns ``(Vf, inverted faces, snapped, inverted count per pass)``."""
    untangle = []
    # ``left``: the unsnap loop's last count, of this ``Vf``
    for k in range(opt.max_untangle if left.any() else 0):
        seed = np.zeros(len(V), bool)
        seed[F[left].ravel()] = True
        region = grow(seed, A, 1 + k) & region_ok
        best_y = None
        for Y in (_template_patch(V, Vf, A, region), relax_springs(Vf, A, region),
                  untangle_region(V, Vf, F, region, test.untangle_normals, prior=test.prior)):
            ly = test.inverted(Y)
            if best_y is None or ly.sum() < best_y[1].sum():
                best_y = (Y, ly)
        Y, left_y = best_y
        untangle.append(int(left_y.sum()))
        if left_y.sum() < left.sum():
            Vf, left = Y, left_y
            snapped &= ~region
        if not left.any():
            break
    return Vf, left, snapped, untangle


def _separate_self_crossings(V, F, Vf, left, snapped, A, region_ok, test, opt, info):
    """Stage 5: the displacement smoothed in space where the skin crosses itself; triangles
    the smoothing turned against the target (a fold smoothed across) are untangled by
    optimisation, kept only if the skin still does not cross itself more. Returns
    ``(Vf, inverted faces, snapped)``."""
    Y, sx = separate_self_intersections(V, Vf, F, sigma=opt.self_x_sigma,
                                        max_iter=opt.self_x_passes, A=A)
    moved = np.any(Y != Vf, axis=1)
    info["self_intersecting_per_pass"] = sx
    info["self_intersecting_final"] = min(sx)
    info["self_intersection_moved_vertices"] = int(moved.sum())
    info["self_intersection_max_move"] = float(np.linalg.norm(Y - Vf, axis=1).max())
    # (``left``: the triangles inverted before the smoothing, as the untangle left them)
    inv_y = test.inverted(Y)
    info["self_intersection_inverted"] = [int(inv_y.sum())]
    for k in range(2 if inv_y.sum() > left.sum() else 0):
        seed = np.zeros(len(V), bool)
        seed[F[inv_y].ravel()] = True
        region = grow(seed, A, 1 + k) & region_ok
        Z = untangle_region(V, Y, F, region, test.untangle_normals, prior=test.prior)
        inv_z = test.inverted(Z)
        if inv_z.sum() < inv_y.sum() and self_intersecting_faces(Z, F).sum() <= min(sx):
            Y, inv_y = Z, inv_z
            moved |= region
        info["self_intersection_inverted"].append(int(inv_y.sum()))
        if inv_y.sum() <= left.sum():
            break
    snapped &= ~moved
    return Y, inv_y, snapped


def _final_figures(Vf, F, Vp, snapped, test, raw_normal_fn, info):
    """The report's inversion counts of the final skin: the test applies to the outer skin
    outside the ear boxes (snapped, or filled in); the level-set test alone (no prior)
    includes creases the grid cannot resolve; the rest (inner surfaces, ear boxes) is
    compared with the Poisson morph."""
    fo, normal_fn, phi_fn, prior = test.fo, test.normal_fn, test.phi_fn, test.prior
    info["inverted_final_snapped"] = int(inverted_faces(
        Vf, F, normal_fn, fo & snapped[F].all(1), phi_fn=phi_fn, prior=prior).sum())
    info["inverted_final_levelset_test"] = int(inverted_faces(Vf, F, normal_fn, fo,
                                                              phi_fn=phi_fn).sum())
    info["inverted_final_levelset_only"] = int(inverted_faces(Vf, F, raw_normal_fn, fo,
                                                              phi_fn=phi_fn).sum())
    rest = ~fo
    info["flipped_rest_vs_poisson"] = int(
        (rest & (np.einsum("ij,ij->i", face_normals(Vf, F), face_normals(Vp, F)) < 0)).sum())
