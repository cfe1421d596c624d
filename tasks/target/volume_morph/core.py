"""Volume morph (§8, end): the morphed skin's displacements carried into the whole head.

Pure core: arrays in, arrays out.

Template side (once, :func:`build_system`): the 3D grid Poisson system of
:mod:`tasks.poisson.grid3d` over the closed template skin, with an exterior band so that
the skin's cavities (eye pockets, mouth bag: outside the closed skin's volume) have a
field too, and the factorization of its matrix.

Per target (:func:`morph`): ``U = morphed_skin - template_skin`` (same vertex order);
three Poisson solves (one factor, three right-hand sides) give the displacement field on
the grid; every point of the template anatomy moves by the trilinearly interpolated field
of its own side of the skin (inside: flesh tet nodes, bone vertices, joint points;
outside: eyes, teeth, tongue; chosen by the winding number of the template skin at the
template position).

- Flesh tets: the nodes move, the connectivity is kept (quality measured after); how far
  the skin-bound nodes end up from the morphed skin is reported (``snap_skin`` moves them
  onto it, off by default: it inverts more tets where the grid misses thin lips/eyelids).
- Cranium, jaw: closed triangle meshes; their vertices move (the paper re-rasterizes its
  *implicit* bone surfaces through a tet volume; for a triangulated surface the boundary
  of any morphed conforming tet mesh of it is exactly the vertex-morphed surface, so the
  surface stays watertight with its topology). Fold indicator: the fraction of triangles
  whose normal turned by more than 90 degrees.
- Muscles (B-spline solids): dense samples on a parameter grid (more samples than
  control points per axis) are morphed and the control lattice is refitted by least
  squares. On a tensor grid the least-squares problem separates per axis
  (``pinv(Bu ⊗ Bv ⊗ Bw) = pinv(Bu) ⊗ pinv(Bv) ⊗ pinv(Bw)``), so the refit is exact for
  an unmorphed solid up to round-off. This is the paper's tet-volume route without the
  tets: the samples are points of the solid, not control points (which can lie outside
  the flesh, where the field has its kink).
- Muscles inside the flesh (``muscle_margin``, :func:`confine_lattices`): the refitted
  solids that come out outside the morphed skin or closer than the margin (a few
  percent of the surface-mesh vertices, most of them the levator palpebrae, which lie in
  the template's own eye pockets) are pulled back in by refitting to samples moved
  inside along the skin normal, then by moving control points directly where the
  least-squares fit cannot (none left outside after). A target's skin is not mirror symmetric, so no left/right pairing is
  imposed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.poisson import grid3d
from anatomorph.tasks.template.muscles import bspline
from anatomorph.tasks import tetmesh
from anatomorph.tasks.geometry import signed_volume
from anatomorph.tasks import geometry

__all__ = ["build_system", "side_of", "affine_fit", "displacement", "morph_points", "sample_grid",
           "evaluate_grid", "refit_lattice", "morph_lattice", "triangle_flips", "signed_volume",
           "confine_params", "confine_lattices",
           "MorphResult", "morph"]


def build_system(V, F, *, spacing: float, exterior_cells: int = 4, method: str = "splu",
                 rtol: float = 1e-10) -> grid3d.GridSystem:
    """The template's grid Poisson system (see :func:`tasks.poisson.grid3d.build_grid_system`).

    Parameters
    ----------
    V : (n, 3) float64, F : (m, 3) int64 — closed template skin (canonical metres)
    spacing : grid spacing (m)
    exterior_cells : exterior band width in cells (the cavities need it)
    method : linear solver (``"splu"``, ``"cg-amg"``, ``"cg-ilu"``)
    """
    S = grid3d.build_grid_system(V, F, spacing=spacing, exterior_cells=exterior_cells,
                                 method=method, rtol=rtol)
    if S.n_dropped:
        raise MeshError(f"the skin is not watertight for the grid: {S.n_dropped} stencil arms "
                        "change side without a crossing")
    return S


def side_of(V, F, P) -> np.ndarray:
    """``(k,)`` bool: points inside the closed mesh (generalized winding number > 0.5)."""
    P = np.asarray(P, np.float64).reshape(-1, 3)
    if len(P) == 0:
        return np.zeros(0, bool)
    return geometry.winding_number(V, F, P) > 0.5


def affine_fit(V, U) -> np.ndarray:
    """Least-squares affine map ``(4, 3)`` of displacements: ``U ~ [1, V] @ coef``."""
    X = np.hstack([np.ones((len(V), 1)), np.asarray(V, np.float64)])
    return np.linalg.lstsq(X, np.asarray(U, np.float64), rcond=None)[0]


def displacement(system: grid3d.GridSystem, field, P, inside, *, affine=None):
    """Displacements ``(k, 3)`` at points ``P`` from each point's side of the skin.

    ``inside : (k,) bool``. Points in a cell without values on their side use the other
    side's field; points beyond the exterior band get the affine far field ``[1, P] @ affine`` (:func:`affine_fit`; the
    same as the exterior ring's values) or raise :class:`MeshError` without it. Returns
    ``(D, n_fallback)``.
    """
    P = np.asarray(P, np.float64).reshape(-1, 3)
    D = np.empty((len(P), 3))
    inside = np.asarray(inside, bool)
    for side, m in (("inside", inside), ("outside", ~inside)):
        if m.any():
            D[m] = grid3d.interpolate(system, field, P[m], side=side)
    bad = np.isnan(D).any(1)
    if bad.any() and system.vid_out is not None:
        # a point in a cell without values on its side (a node a hair outside the skin in
        # a thin feature): the other side's field, continuous with it at the skin
        for side, m in (("outside", bad & inside), ("inside", bad & ~inside)):
            if m.any():
                D[m] = grid3d.interpolate(system, field, P[m], side=side)
    bad = np.isnan(D).any(1)
    if bad.any():
        if affine is None:
            raise MeshError(f"{int(bad.sum())} points lie outside the grid's solved region")
        D[bad] = np.hstack([np.ones((int(bad.sum()), 1)), P[bad]]) @ affine
    return D, int(bad.sum())


def morph_points(system, field, P, inside, *, affine=None):
    """``P + displacement``; returns ``(P_new (k, 3), n_fallback)``."""
    D, nb = displacement(system, field, P, inside, affine=affine)
    return np.asarray(P, np.float64) + D, nb


# ------------------------------------------------------------------ B-spline refit
def _distinct_basis(knots, n_open: int, n_distinct: int, t) -> np.ndarray:
    """Basis ``(len(t), n_distinct)``; wrapped (periodic) columns folded onto the first ones."""
    B = bspline.basis(knots, n_open, t)
    if n_open > n_distinct:
        extra = B[:, n_distinct:]
        B = B[:, :n_distinct].copy()
        B[:, : extra.shape[1]] += extra
    return B


def sample_grid(lattice_shape, degree, periodic_u: bool, *, factor: int = 2, minimum: int = 6):
    """Parameter grid ``(u, v, w)`` 1-D arrays for refitting: ``factor * n + 1`` samples per
    axis (at least ``minimum``); periodic ``u`` without the duplicated end."""
    out = []
    for a, n in enumerate(lattice_shape[:3]):
        k = max(factor * int(n) + 1, minimum)
        if a == 0 and periodic_u:
            out.append(np.arange(k) / k)
        else:
            out.append(np.linspace(0.0, 1.0, k))
    return tuple(out)


def _bases(lattice_shape, degree, periodic_u, knots, params):
    Bs = []
    for a in range(3):
        n = int(lattice_shape[a])
        n_open = n + (int(degree[0]) if (a == 0 and periodic_u) else 0)
        Bs.append(_distinct_basis(knots[a], n_open, n, params[a]))
    return Bs


def evaluate_grid(lattice, degree, periodic_u, knots, params) -> np.ndarray:
    """Points ``(ku, kv, kw, 3)`` of the solid (distinct lattice) on a parameter grid."""
    Bu, Bv, Bw = _bases(lattice.shape, degree, periodic_u, knots, params)
    return np.einsum("ai,bj,ck,ijkd->abcd", Bu, Bv, Bw, lattice, optimize=True)


def refit_lattice(X, lattice_shape, degree, periodic_u, knots, params) -> np.ndarray:
    """Least-squares control lattice ``(nu, nv, nw, 3)`` (distinct points) whose solid
    passes closest to the samples ``X (ku, kv, kw, 3)`` at the grid ``params``."""
    Bu, Bv, Bw = _bases(lattice_shape, degree, periodic_u, knots, params)
    Pu, Pv, Pw = (np.linalg.pinv(B) for B in (Bu, Bv, Bw))
    return np.einsum("ia,jb,kc,abcd->ijkd", Pu, Pv, Pw, np.asarray(X, np.float64), optimize=True)


def morph_lattice(lattice, degree, periodic_u, knots, move, *, factor: int = 2):
    """Morph a B-spline solid: samples -> ``move(P (k, 3)) -> (k, 3)`` -> refit.

    Returns ``(lattice_new, fit_rms)``, ``fit_rms`` = RMS distance of the refitted solid
    from the moved samples at the sample parameters.
    """
    lattice = np.asarray(lattice, np.float64)
    params = sample_grid(lattice.shape, degree, periodic_u, factor=factor)
    X = evaluate_grid(lattice, degree, periodic_u, knots, params)
    Y = np.asarray(move(X.reshape(-1, 3)), np.float64).reshape(X.shape)
    L = refit_lattice(Y, lattice.shape, degree, periodic_u, knots, params)
    Z = evaluate_grid(L, degree, periodic_u, knots, params)
    rms = float(np.sqrt(np.mean(np.sum((Z - Y) ** 2, axis=-1))))
    return L, rms


def confine_params(lattice_shape, periodic_u, check_res, *, factor: int = 2):
    """Fit grid for :func:`confine_lattice`: per axis the union of the refit samples
    (:func:`sample_grid`) and the parameters of the surface mesh checked afterwards
    (``check_res``, as :func:`tasks.template.muscles.core.surface_mesh` lays them out)."""
    base = sample_grid(lattice_shape, None, periodic_u, factor=factor)
    out = []
    for a, r in enumerate(check_res):
        c = np.linspace(0.0, 1.0, int(r), endpoint=not (a == 0 and periodic_u))
        out.append(np.unique(np.round(np.concatenate([base[a], c]), 12)))
    return tuple(out)


def _skin_sd(SV, SF, P):
    return geometry.signed_distance(SV, SF, P)


def confine_lattices(solids, params, SV, SF, *, margin: float, max_iter: int = 20):
    """Pull B-spline solids inside the closed skin ``(SV, SF)``.

    ``solids`` : sequence of ``(lattice, degree, periodic_u, knots)``; ``params`` : one
    tensor grid per solid (:func:`confine_params`). Each solid is sampled on its grid;
    every sample outside the skin or closer than ``margin / 2`` to it gets a target
    ``1.05 margin`` inside, at its closest skin point along the skin normal; the lattice
    is refitted to the targets (least squares, :func:`refit_lattice`) and the loop repeats
    with the corrections accumulated, so the samples that were well inside stay where the
    morph put them as far as the fit allows. All solids share one distance query per
    pass. Returns ``(lattices, reports)``, a report per solid: samples outside / within
    ``margin / 2`` before and after, passes, the largest sample move.
    """
    SV = np.ascontiguousarray(SV, np.float64)
    SF = np.ascontiguousarray(SF, np.int64)
    fn = np.cross(SV[SF[:, 1]] - SV[SF[:, 0]], SV[SF[:, 2]] - SV[SF[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    Ls = [np.asarray(s[0], np.float64) for s in solids]
    X0 = [evaluate_grid(L, s[1], s[2], s[3], p).reshape(-1, 3) for L, s, p in zip(Ls, solids, params)]
    off = np.cumsum([0] + [len(x) for x in X0])
    Y = np.vstack(X0) if X0 else np.zeros((0, 3))
    Z = Y.copy()
    passes = np.zeros(len(Ls), np.int64)
    before = None
    d = np.zeros(len(Z))
    fi = np.zeros(len(Z), np.int64)
    C = np.zeros_like(Z)
    stale = np.ones(len(Z), bool)         # samples whose solid was refitted: query again
    for _ in range(max_iter):
        if stale.any():
            d[stale], fi[stale], C[stale] = _skin_sd(SV, SF, Z[stale])
        stale[:] = False
        bad = d > -0.5 * margin
        if before is None:
            before = (d > 0, bad.copy())
        if not bad.any():
            break
        r = Z - C
        nr = np.linalg.norm(r, axis=1, keepdims=True)
        out_dir = np.where(nr > 1e-12, r / np.maximum(nr, 1e-300) * np.sign(d)[:, None], fn[fi])
        tgt = C - (1.05 * margin) * out_dir
        Y[bad] += tgt[bad] - Z[bad]
        for i, (L, s, p) in enumerate(zip(Ls, solids, params)):
            if not bad[off[i]:off[i + 1]].any():
                continue
            passes[i] += 1
            stale[off[i]:off[i + 1]] = True
            shp = tuple(len(q) for q in p) + (3,)
            Ls[i] = refit_lattice(Y[off[i]:off[i + 1]].reshape(shp), L.shape, s[1], s[2], s[3], p)
            Z[off[i]:off[i + 1]] = evaluate_grid(Ls[i], s[1], s[2], s[3], p).reshape(-1, 3)
    # what the least-squares refit could not place (a solid thicker than the flesh it
    # lies in: levator labii superioris under the nose): move the control points
    # directly, each by the largest correction asked by a sample it weighs on (> 5 %)
    # (a B-spline point is a convex combination of its control points, so a sample
    # whose weighing control points all move by D moves by D)
    n_direct = np.zeros(len(Ls), np.int64)
    for _ in range(max_iter):
        if stale.any():
            d[stale], fi[stale], C[stale] = _skin_sd(SV, SF, Z[stale])
        stale[:] = False
        bad = d > -0.5 * margin
        if not bad.any():
            break
        r = Z - C
        nr = np.linalg.norm(r, axis=1, keepdims=True)
        out_dir = np.where(nr > 1e-12, r / np.maximum(nr, 1e-300) * np.sign(d)[:, None], fn[fi])
        Dn = (C - (1.05 * margin) * out_dir) - Z
        for i, (L, s, p) in enumerate(zip(Ls, solids, params)):
            bi = np.flatnonzero(bad[off[i]:off[i + 1]])
            if not len(bi):
                continue
            n_direct[i] += 1
            Bu, Bv, Bw = _bases(L.shape, s[1], s[2], s[3], p)
            a, b, c = np.unravel_index(bi, tuple(len(q) for q in p))
            W = np.einsum("si,sj,sk->sijk", Bu[a], Bv[b], Bw[c])       # (bad, nu, nv, nw)
            Ds = Dn[off[i] + bi]
            nD = np.linalg.norm(Ds, axis=1)
            best = np.zeros(L.shape[:3])
            dL = np.zeros_like(L)
            for q in np.argsort(nD, kind="stable"):          # ascending: the largest wins
                m = W[q] > 0.05
                dL[m] = Ds[q]
                best[m] = nD[q]
            Ls[i] = L + dL
            Z[off[i]:off[i + 1]] = evaluate_grid(Ls[i], s[1], s[2], s[3], p).reshape(-1, 3)
            stale[off[i]:off[i + 1]] = True
    if stale.any():
        d[stale] = _skin_sd(SV, SF, Z[stale])[0]
    reps = []
    for i in range(len(Ls)):
        sl = slice(off[i], off[i + 1])
        reps.append({"samples": int(off[i + 1] - off[i]),
                     "before": {"outside": int(before[0][sl].sum()), "within_margin": int(before[1][sl].sum())},
                     "after": {"outside": int((d[sl] > 0).sum()),
                               "within_margin": int((d[sl] > -0.5 * margin).sum())},
                     "passes": int(passes[i]), "direct_passes": int(n_direct[i]),
                     "max_move_m": float(np.linalg.norm(Z[sl] - X0[i], axis=1).max())})
    return Ls, reps


# ------------------------------------------------------------------ checks
def triangle_flips(V0, V1, F) -> int:
    """Triangles whose normal turned by more than 90 degrees (or collapsed)."""
    def nrm(V):
        return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    return int((np.einsum("ij,ij->i", nrm(V0), nrm(V1)) <= 0).sum())


# ------------------------------------------------------------------ the morph
@dataclass
class MorphResult:
    """Morphed anatomy (canonical frame). ``muscles`` : list of (nu, nv, nw, 3) lattices in
    the input order; ``parts`` : {name: (k, 3)}; ``points`` : {name: (k, 3)}."""

    TV: np.ndarray
    cranium: np.ndarray
    jaw: np.ndarray
    parts: dict
    points: dict
    muscles: list
    field: np.ndarray
    report: dict = field(default_factory=dict)


class _Mover:
    """Points carried by the volume field (:func:`morph_points`; the side of the template
    skin by winding number unless given); how many fell back to the affine part, by
    name, in ``fallback``."""

    def __init__(self, system, fld, aff, skin_V, skin_F):
        self.system, self.fld, self.aff = system, fld, aff
        self.skin_V, self.skin_F = skin_V, skin_F
        self.fallback = {}

    def __call__(self, P, name, inside=None):
        if inside is None:
            inside = side_of(self.skin_V, self.skin_F, P)
        Pn, nb = morph_points(self.system, self.fld, P, inside, affine=self.aff)
        self.fallback[name] = nb
        return Pn


def _skin_nodes_off_skin(TV, TVn, skin_binding, U, skin_V, skin_F, mover: _Mover, snap_skin):
    """How far the field leaves the skin-bound flesh nodes from the morphed skin (the skin
    displacement at the node's projection p vs the field at the node); with ``snap_skin``
    they take the skin displacement at p plus the field's change from p to the node (exact
    for affine displacements; off by default: the coarse field misses thin lips and
    eyelids, so snapped skin nodes would leave their inner neighbours behind and invert
    tets). Returns ``(TVn, figures or None)``."""
    sn, sf, sb = (np.asarray(x) for x in skin_binding)
    Us = np.einsum("ki,kij->kj", sb, U[skin_F[sf]])
    e = np.linalg.norm((TVn[sn] - TV[sn]) - Us, axis=1)
    skin_err = {"median": float(np.median(e)), "p95": float(np.percentile(e, 95)),
                "max": float(e.max())} if len(e) else None
    if snap_skin:
        Pp = np.einsum("ki,kij->kj", sb, skin_V[skin_F[sf]])
        Dp = displacement(mover.system, mover.fld, Pp, np.ones(len(Pp), bool),
                          affine=mover.aff)[0]
        TVn[sn] = TVn[sn] + (Us - Dp)
    return TVn, skin_err


def _morph_muscles(muscles, mover: _Mover, muscle_factor):
    """Every muscle's B-spline solid sampled, the samples carried by the field (all
    muscles in one batch: one winding-number pass, one interpolation) and the lattice
    refitted to them. Returns ``(lattices, refit rms per muscle)``."""
    grids, Xs = [], []
    for L, deg, per, kn in muscles:
        L = np.asarray(L, np.float64)
        prm = sample_grid(L.shape, deg, per, factor=muscle_factor)
        grids.append(prm)
        Xs.append(evaluate_grid(L, deg, per, kn, prm))
    lats, rms = [], []
    if Xs:
        allX = np.concatenate([X.reshape(-1, 3) for X in Xs])
        allY = mover(allX, "muscles")
        o = 0
        for (L, deg, per, kn), prm, X in zip(muscles, grids, Xs):
            Y = allY[o:o + X[..., 0].size].reshape(X.shape)
            o += X[..., 0].size
            Ln = refit_lattice(Y, np.shape(L), deg, per, kn, prm)
            Z = evaluate_grid(Ln, deg, per, kn, prm)
            lats.append(Ln)
            rms.append(float(np.sqrt(np.mean(np.sum((Z - Y) ** 2, axis=-1)))))
    return lats, rms


def _confine_muscles(lats, muscles, skin_V_new, skin_F, *, muscle_margin, muscle_check_res,
                     muscle_factor):
    """The field carries muscles that hug the skin (eyelids, lips) partly outside the
    morphed skin: they are pulled back inside by ``muscle_margin``
    (:func:`confine_lattices`). Returns ``(lattices, report)``."""
    confine = {"margin_m": float(muscle_margin), "per_muscle": []}
    prms = [confine_params(np.shape(L), per, muscle_check_res, factor=muscle_factor)
            for L, deg, per, kn in muscles]
    lats, pm = confine_lattices([(Ln,) + tuple(m[1:]) for Ln, m in zip(lats, muscles)], prms,
                                skin_V_new, skin_F, margin=float(muscle_margin))
    confine["per_muscle"] = pm
    pm = confine["per_muscle"]
    confine.update({k: sum(r[w][k2] for r in pm) for k, w, k2 in (
        ("samples_outside_before", "before", "outside"), ("samples_outside_after", "after", "outside"),
        ("samples_within_margin_after", "after", "within_margin"))})
    confine["samples"] = sum(r["samples"] for r in pm)
    confine["max_move_m"] = max(r["max_move_m"] for r in pm)
    return lats, confine


def _morph_report(U, q0, q1, skin_err, bones, rms, confine, fallback, t):
    """The morph report: skin displacement, tet quality before / after, skin-node error,
    bone flips and volume ratios, muscle refit and confinement, field fallbacks, timings."""
    (CV, CVn, CF), (JV, JVn, JF) = bones
    disp = np.linalg.norm(U, axis=1)
    return {
        "skin_displacement_m": {"max": float(disp.max()), "mean": float(disp.mean())},
        "tets_before": q0, "tets_after": q1,
        "skin_nodes_off_morphed_skin_m": skin_err,
        "bones": {
            "cranium_triangle_flips": triangle_flips(CV, CVn, CF),
            "jaw_triangle_flips": triangle_flips(JV, JVn, JF),
            "cranium_volume_ratio": signed_volume(CVn, CF) / signed_volume(CV, CF),
            "jaw_volume_ratio": signed_volume(JVn, JF) / signed_volume(JV, JF),
        },
        "muscle_refit_rms_m": {"max": float(max(rms)) if rms else 0.0,
                               "mean": float(np.mean(rms)) if rms else 0.0},
        "muscles_confined": confine,
        "points_outside_band": fallback,
        "seconds": {k: round(v, 4) for k, v in t.items()},
    }


def morph(system: grid3d.GridSystem, skin_V, skin_F, skin_V_new, *, TV, TT, cranium, jaw,
          parts: dict | None = None, points: dict | None = None, muscles=(),
          skin_binding=None, snap_skin: bool = False, muscle_factor: int = 2,
          muscle_margin: float | None = None, muscle_check_res=(24, 6, 3)) -> MorphResult:
    """Morph the template anatomy by the volume field of the skin displacement.

    Parameters
    ----------
    system : the template's :class:`~tasks.poisson.grid3d.GridSystem`
    skin_V, skin_F : (n, 3), (m, 3) — template skin; ``skin_V_new`` (n, 3) morphed skin
    TV, TT : flesh tet nodes / tets; cranium, jaw : ``(V, F)`` closed meshes
    parts : {name: (k, 3) vertices} (eyes, teeth, tongue: usually in the cavities)
    points : {name: (k, 3)} loose points (joint condyles)
    muscles : sequence of ``(lattice, degree, periodic_u, knots)``
    muscle_margin : when given (m), every muscle is pulled inside the morphed skin by this
        margin after the refit (:func:`confine_lattice`, checked on a grid that contains
        the ``muscle_check_res`` surface-mesh parameters)
    skin_binding : optional ``(skin_nodes (k,), skin_face (k,), skin_bary (k, 3))`` of the
        flesh tets (template_tets): reports how far the field leaves those nodes from the
        morphed skin, and with ``snap_skin`` moves them onto it (see the code comment)

    Returns
    -------
    MorphResult (report: timings, fallback counts, tet quality, bone flips)
    """
    t = {}
    t0 = time.perf_counter()
    skin_V = np.asarray(skin_V, np.float64)
    skin_F = np.asarray(skin_F, np.int64)
    skin_V_new = np.asarray(skin_V_new, np.float64)
    if skin_V_new.shape != skin_V.shape:
        raise MeshError(f"morphed skin has {len(skin_V_new)} vertices, the template skin "
                        f"{len(skin_V)} (same vertex order expected)")
    if not np.isfinite(skin_V_new).all():
        raise MeshError("morphed skin has non-finite vertices")
    U = skin_V_new - skin_V
    fld = grid3d.solve(system, U)
    aff = affine_fit(skin_V, U)
    t["solve"] = time.perf_counter() - t0
    parts = dict(parts or {})
    points = dict(points or {})
    move = _Mover(system, fld, aff, skin_V, skin_F)
    t1 = time.perf_counter()
    TV = np.asarray(TV, np.float64)
    TVn = move(TV, "tets", np.ones(len(TV), bool))
    skin_err = None
    if skin_binding is not None:
        TVn, skin_err = _skin_nodes_off_skin(TV, TVn, skin_binding, U, skin_V, skin_F, move,
                                             snap_skin)
    CV, CF = cranium
    JV, JF = jaw
    CVn = move(CV, "cranium", np.ones(len(CV), bool))
    JVn = move(JV, "jaw", np.ones(len(JV), bool))
    pts = {k: move(np.asarray(v, np.float64).reshape(-1, 3), k, None) for k, v in points.items()}
    prt = {k: move(np.asarray(v, np.float64), k, None) for k, v in parts.items()}
    t["interpolate"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    lats, rms = _morph_muscles(muscles, move, muscle_factor)
    confine = None
    if muscle_margin is not None and lats:
        lats, confine = _confine_muscles(lats, muscles, skin_V_new, skin_F,
                                         muscle_margin=muscle_margin,
                                         muscle_check_res=muscle_check_res,
                                         muscle_factor=muscle_factor)
    t["muscles"] = time.perf_counter() - t2
    t3 = time.perf_counter()
    q0 = tetmesh.quality(np.asarray(TV, np.float64), np.asarray(TT, np.int64))
    q1 = tetmesh.quality(TVn, np.asarray(TT, np.int64))
    t["quality"] = time.perf_counter() - t3
    t["total"] = time.perf_counter() - t0
    report = _morph_report(U, q0, q1, skin_err, ((CV, CVn, CF), (JV, JVn, JF)), rms, confine,
                           move.fallback, t)
    return MorphResult(TV=TVn, cranium=CVn, jaw=JVn, parts=prt, points=pts, muscles=lats,
                       field=fld, report=report)
