"""Orientation and symmetry of a target head (§5): the similarity into the canonical frame.

Pure core: arrays in, arrays out. The input is a closed, outward-oriented surface in the
scan's own frame and units (any rotation, translation, unit).

Method (§5, with the additions marked *)
----------------------------------------
1. **Starting axes.** Thin-shell inertia tensor (area-weighted second moments of the
   surface about its area centroid, exact per triangle); its three eigenvectors are the
   paper's candidate symmetry-plane normals. *We also try a coarse set of directions on
   the hemisphere (the inertia axes are arbitrary when two moments are nearly equal, which
   happens for heads as wide as they are deep) and polish the best few with Nelder-Mead.
2. **Symmetry error** of a plane: reflect area-weighted surface samples across it and take
   the mean distance to the closest point of a denser sample set (scipy cKDTree), relative
   to the bounding-box diagonal. The least error wins. *If another plane more than 25°
   away is nearly as good (a sphere, a cube, a cylinder) there is no unique symmetry plane:
   :class:`~tasks.errors.MeshError`.
3. **Profile** = the intersection of the symmetry plane with the mesh (largest loop).
4. **Nose tip.** Local maxima of the distance to the centre of mass along the profile;
   for each, the closest local minima on either side are the bridge and the base. The
   candidate frame has X toward the maximum; the triangle bridge/base/tip, measured in
   that frame and divided by the bounding-box diagonal, is scored against a human nose
   (tip forward of both; bridge well above, base a little below; the angle at the tip).
   Up (+Y) is the bridge side: the nasion is 2-3 times farther from the tip than the
   subnasale on every human nose (*our rule; the bulk of the head is the tie-breaker).
5. **Refinement** (3 DOF: two in-plane rotations and the offset along the normal) of the
   symmetry error of the vertices in the forward 30 % of the bounding box and within ±20 %
   of its height around the origin; scipy Nelder-Mead on a point-to-plane error. The
   profile and the nose tip are recomputed on the refined plane.
6. *In-plane alignment and scale.* The paper stops at "X toward the nose tip"; the
   canonical frame of the template (HM08) has X horizontal, about 15° above the
   centroid-to-tip direction. We fit the profile to the HM08 neutral head's profile
   (:data:`REFERENCE_PROFILE`, canonical metres) with a trimmed 2-D similarity ICP
   (rotation about Z, translation in X/Y, scale), started from the nose tips. The
   scale of that fit is the scale to template size (the whole profile is a robust size).
7. *Shape-model fit* (:mod:`tasks.target.orient.model_fit`). The profile fit alone leaves
   a tilt because head shapes differ by deformations that tilt the profile. We fit a
   symmetric HM08 shape model (mean head + 10 principal deformations, 800 points) with a
   similarity about the symmetry-plane normal (rotation, X/Y translation, scale) by
   trimmed point-to-plane Gauss-Newton, from 8 in-plane angles on both sides of the
   plane (this covers upside-down and backward frames), and keep the best. It replaces
   the in-plane rotation, the scale and up/forward when enough of the model lies on the
   surface (>= 60 % of its points within 4 mm) and the best start is clearly better
   (cost ratio > 1.5) than any start ending more than 30° away; else steps 4-6 stand
   (a creature, a statue far from human proportions).
8. *Face-only scans* (:func:`~tasks.target.orient.model_fit._orient_face_only`). When the caller passes
   the faces that hole filling added (``filled``) and they are a large part of the
   surface (headcut rule 0: the closed open back of a face mask), steps 3-7 are replaced
   after the symmetry plane: the profile and the inertia of a face mask say little about
   the in-plane rotation, and the closed back looks like the back of a head. The shape
   model is fitted to the real (not filled) part alone, from 12 in-plane angles x both
   sides x 3 scales, with starts facing into the opening dropped (the face looks away
   from its open back), ranked by a two-way cost, then polished in all 7 DOF.

Modules: :mod:`~tasks.target.orient.plane` (steps 1-3, 5), :mod:`~tasks.target.orient.nose`
(steps 4, 6), :mod:`~tasks.target.orient.model_fit` (steps 7-8); :func:`orient` here runs
them as named stages.

Frames: canonical = metres, +X forward through the nose, +Y up, +Z the subject's right ear,
symmetry plane Z = 0 (shared/DESIGN.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import validate_mesh
from anatomorph.tasks.target.orient.model_fit import (FACE_MODEL_X, SHAPE_MODEL,
                                                      _fit_model_multistart, _orient_face_only)
from anatomorph.tasks.target.orient.nose import _fit_reference, _score_candidates
from anatomorph.tasks.target.orient.plane import (
    HAND_HINT, _areas_normals, _basis, _resample, find_symmetry_plane,
    plane_section, profile_loop, refine_plane, sample_surface, symmetry_error,
    thin_shell_inertia)

__all__ = ["Orientation", "orient", "thin_shell_inertia", "symmetry_error", "plane_section",
           "profile_loop", "sample_surface", "REFERENCE_PROFILE", "reference_profile_from_head",
           "HAND_HINT", "OrientOptions"]


def _load_reference():
    from anatomorph.tasks.target.orient.reference_profile import REFERENCE as d

    return {"P": np.asarray(d["profile"], dtype=np.float64),
            "nose_tip": np.asarray(d["nose_tip"], dtype=np.float64),
            "centroid": np.asarray(d["centroid"], dtype=np.float64)}


#: HM08 neutral head, canonical metres: ``P`` (k, 2) the (x, y) of its Z = 0 profile
#: (open at the neck cut), ``nose_tip`` (2,), ``centroid`` (2,) of the skin surface.
REFERENCE_PROFILE = _load_reference()


@dataclass
class Orientation:
    """Output of :func:`orient`.

    Attributes
    ----------
    T_target_to_canonical : (4, 4) float64
        Similarity ``[[s R, t], [0, 1]]``: target frame and units -> canonical metres at
        template size.
    T_canonical_to_target : (4, 4) float64
        Its inverse.
    scale : float
        ``s`` (canonical metres per target unit).
    plane_point, plane_normal : (3,) float64
        Symmetry plane in the target frame (normal = canonical +Z, the subject's right).
    profile : (k, 3) float64
        Profile polyline (closed loop, first point not repeated), canonical frame.
    nose_tip : (3,) float64
        Nose tip on the profile, target frame.
    nose_tip_canonical : (3,) float64
    confidence : float
        In [0, 1]; from the symmetry error, the nose-score margin and the profile fit.
    details : dict
        Figures behind the confidence (JSON-serialisable).
    """

    T_target_to_canonical: np.ndarray
    T_canonical_to_target: np.ndarray
    scale: float
    plane_point: np.ndarray
    plane_normal: np.ndarray
    profile: np.ndarray
    nose_tip: np.ndarray
    nose_tip_canonical: np.ndarray
    confidence: float
    details: dict = field(default_factory=dict)



@dataclass(frozen=True)
class OrientOptions:
    """The keyword parameters of :func:`orient` (documented there), passed to its stages."""

    n_samples: int = 40000
    n_query: int = 1500
    n_directions: int = 160
    ambiguity_ratio: float = 2.0
    max_symmetry_error: float = 0.03
    refine: bool = True
    align_to_reference: bool = True
    n_nose_fits: int = 3
    fit_model: bool = True
    min_confidence: float = 0.15
    face_only_min_filled: float = 0.12
    seed: int = 0


@dataclass
class _Samples:
    """What every stage measures against: the area centroid ``c`` and the inertia axes
    ``evec`` (columns), dense surface samples ``S`` / normals ``Sn`` and their tree, the
    reflected query samples ``Pq`` and the half of them the coarse scan uses."""

    c: np.ndarray
    evec: np.ndarray
    S: np.ndarray
    Sn: np.ndarray
    tree: cKDTree
    Pq: np.ndarray
    Pscan: np.ndarray


def orient(V: np.ndarray, F: np.ndarray, *, n_samples: int = 40000, n_query: int = 1500,
           n_directions: int = 160, ambiguity_ratio: float = 2.0,
           max_symmetry_error: float = 0.03, refine: bool = True, align_to_reference: bool = True,
           n_nose_fits: int = 3, fit_model: bool = True, min_confidence: float = 0.15,
           filled: np.ndarray | None = None, face_only_min_filled: float = 0.12,
           seed: int = 0) -> Orientation:
    """Find the symmetry plane, the nose and the similarity into the canonical frame.

    Parameters
    ----------
    V : (n, 3) float64
        Closed outward surface (``clean`` output), any frame and units.
    F : (m, 3) int64
    n_samples : int
        Surface samples the symmetry error measures distances to.
    n_query : int
        Reflected samples per symmetry-error evaluation (the coarse direction scan uses
        half as many).
    n_directions : int
        Extra candidate normals on the hemisphere besides the three inertia axes.
    ambiguity_ratio : float
        Another plane > 25° away with an error below ``ambiguity_ratio`` times the best
        one means there is no unique symmetry plane (MeshError).
    max_symmetry_error : float
        Largest acceptable symmetry error, relative to the bounding-box diagonal.
    refine : bool
        The 3-DOF refinement on the nose/cheek region (§5).
    align_to_reference : bool
        In-plane rotation and scale from the fit to the HM08 profile (else X toward the
        nose tip and the scale from the largest tip-to-profile distance).
    n_nose_fits : int
        The best this-many nose candidates are each fitted to the reference profile; the
        fit residual joins the nose score (chin and nose tip look alike in 2-D).
    min_confidence : float
        When the confidence of the symmetry plane or of the nose (``details
        ["confidence_parts"]``) is below this, the orientation counts as not found
        (MeshError saying which), never passed on as silent garbage. (The overall
        confidence also holds the profile and model fits, which are low for heads far
        from human proportions, which can have a usable frame.)
    filled : (m,) bool, optional
        *Faces that hole filling added (``clean``'s ``orig_fid < 0``). When they hold at
        least ``face_only_min_filled`` of the area, the scan is face-only (its open back
        was closed): after the symmetry plane, the frame comes from the partial
        shape-model fit of :func:`_orient_face_only` (the profile and nose steps 4-6
        assume a whole head); if that fit is not usable, steps 3-7 run as usual.
    face_only_min_filled : float
    seed : int

    Returns
    -------
    Orientation

    Raises
    ------
    MeshError
        No unique symmetry plane, or no nose on the profile.
    """
    opt = OrientOptions(n_samples=n_samples, n_query=n_query, n_directions=n_directions,
                        ambiguity_ratio=ambiguity_ratio, max_symmetry_error=max_symmetry_error,
                        refine=refine, align_to_reference=align_to_reference,
                        n_nose_fits=n_nose_fits, fit_model=fit_model,
                        min_confidence=min_confidence,
                        face_only_min_filled=face_only_min_filled, seed=seed)
    V, F, diag = _checked_mesh(V, F)
    smp = _surface_samples(V, F, opt)
    # --- 1-2: candidate normals (inertia axes + hemisphere), symmetry error, polish
    n_sym, p_sym, e_sym, e_second = find_symmetry_plane(
        smp.c, smp.evec, smp.tree, smp.Pq, smp.Pscan, diag, n_directions=opt.n_directions,
        max_symmetry_error=opt.max_symmetry_error, ambiguity_ratio=opt.ambiguity_ratio)
    # --- 8: a face-only scan takes its frame from the partial shape-model fit
    if filled is not None and opt.fit_model and SHAPE_MODEL is not None:
        o = _face_only_orientation(V, F, filled, smp, n_sym, p_sym, e_sym, e_second, diag,
                                   opt)
        if o is not None:
            return o
    # --- 3-4: profile, scored nose candidates (+ the reference-profile fit of the best few)
    P, cand, best, second, Rf = _nose_on_profile(V, F, smp.c, p_sym, n_sym, diag, opt)
    origin = smp.c - ((smp.c - p_sym) @ Rf[2]) * Rf[2]
    # --- 5: 3-DOF refinement on the forward 30 % / ±20 % height region
    if opt.refine:
        P, best, Rf, origin = _refined_frame(V, F, smp, P, best, Rf, origin, diag, opt)
    Ptip = P[best["i"]]
    sym_err_final = symmetry_error(smp.Pq, smp.tree, origin, Rf[2]) / diag
    # --- 6: in-plane alignment and scale
    A, t, s, fit_res = _align_in_plane(P, Rf, Ptip, opt)
    # --- 7: the shape-model fit (in-plane rotation, scale, flips)
    mfit = None
    if opt.fit_model and SHAPE_MODEL is not None:
        mfit, A, t, s, best, Ptip = _apply_shape_model(smp, P, A, t, s, best, Ptip, opt)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = A, t
    Ti = np.linalg.inv(T)
    # --- confidence
    parts, conf = _confidence(sym_err_final, best, second, fit_res, mfit, opt)
    details = {"symmetry_error_rel": float(sym_err_final), "symmetry_error_initial_rel": e_sym,
               "second_plane_error_rel": float(e_second) if np.isfinite(e_second) else None,
               "nose_score": float(best["score"]),
               "nose_total": float(best.get("total", best["score"])),
               "nose_total_second": float(second) if np.isfinite(second) else None,
               "nose_candidates": len(cand),
               "profile_fit_median_m": float(fit_res) if np.isfinite(fit_res) else None,
               "scale": float(s),
               "model_fit": None if mfit is None else
               {k: mfit[k] for k in ("use", "flip", "frac", "cost_rel_other_flips", "conf",
                                     "partial")},
               "confidence_parts": parts}
    return Orientation(T_target_to_canonical=T, T_canonical_to_target=Ti, scale=float(s),
                       plane_point=origin, plane_normal=Rf[2].copy(),
                       profile=P @ A.T + t, nose_tip=Ptip, nose_tip_canonical=Ptip @ A.T + t,
                       confidence=conf, details=details)


# ------------------------------------------------------------------ stages of orient
def _checked_mesh(V, F):
    """``V``, ``F`` as float64 / int64 and the bounding-box diagonal; MeshError for a mesh
    :func:`validate_mesh` rejects (fewer than 4 faces) or one flat to a point (every later
    measure is relative to it)."""
    V, F = validate_mesh(V, F, name="orient", min_faces=4, needs="orient")
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    if not diag > 0:
        raise MeshError("orient: the mesh has no extent")
    return V, F, diag


def _surface_samples(V, F, opt):
    """The inertia axes and the seeded surface samples every stage measures against."""
    c, I, _ = thin_shell_inertia(V, F)
    _, evec = np.linalg.eigh(I)
    S, Sn = sample_surface(V, F, opt.n_samples, opt.seed)
    tree = cKDTree(S)
    rng = np.random.default_rng(opt.seed + 1)
    Pq = S[rng.choice(len(S), size=min(opt.n_query, len(S)), replace=False)]
    Pscan = Pq[: max(len(Pq) // 2, 1)]
    return _Samples(c=c, evec=evec, S=S, Sn=Sn, tree=tree, Pq=Pq, Pscan=Pscan)


def _face_only_orientation(V, F, filled, smp, n_sym, p_sym, e_sym, e_second, diag, opt):
    """Step 8: the :class:`Orientation` of a face-only scan (``filled`` faces hold at
    least ``face_only_min_filled`` of the area and the partial model fit is usable), else
    None (the whole-head steps run)."""
    filled = np.asarray(filled, bool)
    if filled.shape != (len(F),):
        raise MeshError(f"orient: filled has {filled.shape} entries for {len(F)} faces")
    ar = _areas_normals(V, F)[0]
    ffrac = float(ar[filled].sum() / ar.sum())
    if ffrac < opt.face_only_min_filled:
        return None
    fo = _orient_face_only(V, F, filled, smp.S, n_sym, p_sym, seed=opt.seed)
    if fo is None or not fo["use"]:
        return None
    return _face_only_result(V, F, fo, smp.Pq, smp.tree, diag, e_sym, e_second,
                             opt.max_symmetry_error, opt.min_confidence, ffrac)


def _section(V, F, c, p0, n):
    """The profile of the plane (``p0``, ``n``) in 3-D and in plane coordinates (basis
    ``u``, ``w``), the centroid ``c`` projected into the plane, whether it is closed and
    its length."""
    P, closed, length = profile_loop(V, F, p0, n, n=800)
    u, w = _basis(n)
    c_in = c - ((c - p0) @ n) * n
    P2 = np.stack([(P - p0) @ u, (P - p0) @ w], 1)
    c2 = np.array([(c_in - p0) @ u, (c_in - p0) @ w])
    return P, P2, c2, u, w, closed, length


def _nose_frame(P2, c2, u, w, q):
    """Rows X (centroid toward the nose tip of candidate ``q``), Y (its up side), Z."""
    x2 = (P2[q["i"]] - c2) / np.linalg.norm(P2[q["i"]] - c2)
    X = x2[0] * u + x2[1] * w
    Y = q["y"][0] * u + q["y"][1] * w
    Y = Y - (Y @ X) * X
    Y /= np.linalg.norm(Y)
    return np.stack([X, Y, np.cross(X, Y)])


def _fit_profile(P, Rf, tip, opt, starts=(0.0,)):
    """The fit of the profile ``P`` in the frame ``Rf`` about ``tip`` to the reference
    profile, or None when the alignment to the reference is off."""
    if not (opt.align_to_reference and REFERENCE_PROFILE is not None):
        return None
    Q2 = ((P[::2] - tip) @ Rf.T)[:, :2]
    return _fit_reference(Q2, REFERENCE_PROFILE, starts)


def _nose_on_profile(V, F, c, p_sym, n_sym, diag, opt):
    """Steps 3-4: the profile of the symmetry plane and its nose candidates, the best
    ``n_nose_fits`` ranked by score minus the reference-fit residual (chin and nose tip
    look alike in 2-D). Returns ``(P, candidates, best, second total, frame rows)``;
    MeshError when the profile has no nose."""
    P, P2, c2, u, w, closed, length = _section(V, F, c, p_sym, n_sym)
    cand = [q for q in _score_candidates(P2, closed, c2, diag, length=length)
            if np.isfinite(q["score"])]
    if not cand:
        raise MeshError("no nose found on the profile curve of the symmetry plane; " + HAND_HINT)
    for q in cand[:opt.n_nose_fits]:
        r = _fit_profile(P, _nose_frame(P2, c2, u, w, q), P[q["i"]], opt)
        q["fit"] = r[3] if r is not None else 0.0
        q["total"] = q["score"] - (q["fit"] / 0.003) ** 2
    ranked = sorted(cand[:opt.n_nose_fits], key=lambda q: -q["total"])
    best = ranked[0]
    second = ranked[1]["total"] if len(ranked) > 1 else -np.inf
    return P, cand, best, second, _nose_frame(P2, c2, u, w, best)


def _refined_frame(V, F, smp, P, best, Rf, origin, diag, opt):
    """Step 5: the refined plane, its profile, and the nose candidate nearest the previous
    tip (keeping the chosen up side); with none near, the old axes projected onto the new
    plane. Returns ``(P, best, Rf, origin)`` (unchanged when the region is too small)."""
    tip_prev = P[best["i"]]
    X, Y, Z = Rf
    refined = refine_plane(V, Rf, origin, smp.c, smp.tree, smp.Sn, diag, seed=opt.seed)
    if refined is None:
        return P, best, Rf, origin
    origin, n_new = refined
    P, P2, c2, u, w, closed, length = _section(V, F, smp.c, origin, n_new)
    cand2 = [q for q in _score_candidates(P2, closed, c2, diag, length=length)
             if np.isfinite(q["score"])]
    near = [q for q in cand2 if np.linalg.norm(P[q["i"]] - tip_prev) < 0.03 * diag]
    if near:
        q = min(near, key=lambda q: np.linalg.norm(P[q["i"]] - tip_prev))
        q["y"] = np.array([Y @ u, Y @ w])  # keep the chosen up side
        best = {**best, **{k: q[k] for k in ("i", "bridge", "base", "y")}}
        Rf = _nose_frame(P2, c2, u, w, best)
    else:  # keep the old axes, projected onto the new plane
        X = X - (X @ n_new) * n_new
        X /= np.linalg.norm(X)
        Rf = np.stack([X, np.cross(n_new, X), n_new])
        best = {**best, "i": int(np.argmin(np.linalg.norm(P - tip_prev, axis=1)))}
    return P, best, Rf, origin


def _align_in_plane(P, Rf, Ptip, opt):
    """Step 6: the linear part ``A`` and translation ``t`` (target -> canonical) from the
    reference-profile fit (three starting angles), its scale and median residual; without
    the fit, X toward the tip and the scale from the largest tip-to-profile distance."""
    r = _fit_profile(P, Rf, Ptip, opt, starts=(-10.0, 0.0, 10.0))
    if r is not None:
        s, R2d, t2, fit_res = r
        R3 = np.eye(3)
        R3[:2, :2] = R2d
        A = s * R3 @ Rf  # target -> canonical linear part
        t = -A @ Ptip + np.array([t2[0], t2[1], 0.0])
    else:
        fit_res = np.nan
        s = 0.2 / np.linalg.norm(P - Ptip, axis=1).max()  # the template's tip-to-back size
        A = s * Rf
        t = -A @ Ptip
    return A, t, s, fit_res


def _apply_shape_model(smp, P, A, t, s, best, Ptip, opt):
    """Step 7: the whole-head model fit (else its face half, for a front-only scan); a
    usable fit replaces ``A``, ``t``, the scale and, when it flipped the frame, the nose
    tip (the front-most profile point at nose height). Returns ``(fit, A, t, s, best,
    Ptip)``."""
    mfit = _fit_model_multistart(smp.S, smp.Sn, A, t, seed=opt.seed)
    mfit["partial"] = False
    if not mfit["use"]:
        # *a partial (front-only) scan: fit the face half of the model alone
        face = np.flatnonzero(SHAPE_MODEL["M"][:, 0] > FACE_MODEL_X)
        m2 = _fit_model_multistart(smp.S, smp.Sn, A, t, seed=opt.seed, points=face)
        if m2["use"]:
            mfit = {**m2, "partial": True}
    if mfit["use"]:
        Rm, sm, tm = mfit["R"], mfit["s"], mfit["t"]
        A = (Rm.T / sm) @ A
        t = Rm.T @ (t - tm) / sm
        s = float(np.cbrt(np.linalg.det(A)))
        if mfit["flip"] != 0:  # the nose frame was flipped: the tip is the front-most
            Pc = P @ A.T + t  # profile point at nose height
            band = (Pc[:, 1] > -0.07) & (Pc[:, 1] < 0.01)
            cand_i = np.flatnonzero(band) if band.any() else np.arange(len(P))
            best = {**best, "i": int(cand_i[np.argmax(Pc[cand_i, 0])])}
            Ptip = P[best["i"]]
    return mfit, A, t, s, best, Ptip


def _confidence(sym_err_final, best, second, fit_res, mfit, opt):
    """The confidence parts (symmetry, nose, profile fit, model fit) and their geometric
    mean; MeshError when the plane or the nose is below ``min_confidence`` (a frame not
    found is never passed on as silent garbage)."""
    c_sym = float(np.clip(1 - sym_err_final / (0.5 * opt.max_symmetry_error), 0, 1))
    margin = best.get("total", best["score"]) - second if np.isfinite(second) else 5.0
    c_nose = float(np.clip(np.exp(best["score"] / 6.0) * (1 - np.exp(-max(margin, 0))), 0, 1))
    c_fit = float(np.clip(1 - fit_res / 0.008, 0, 1)) if np.isfinite(fit_res) else 0.5
    parts = {"symmetry": c_sym, "nose": c_nose, "profile_fit": c_fit}
    if mfit is not None:
        parts["model_fit"] = mfit["conf"]
        if mfit["use"]:  # the model fit replaces the nose score and the profile fit
            parts["nose"] = max(c_nose, mfit["conf"])
            parts["profile_fit"] = max(c_fit, mfit["conf"])
    conf = float(np.clip(np.prod(list(parts.values())) ** (1 / len(parts)), 0, 1))
    for part, what in (("symmetry", "the left/right symmetry plane"),
                       ("nose", "the nose on the symmetry-plane profile")):
        if parts[part] < opt.min_confidence:
            raise MeshError(f"{what} was not found reliably (confidence {parts[part]:.2f} < "
                            f"orient.min_confidence {opt.min_confidence:g}); " + HAND_HINT)
    return parts, conf


# ------------------------------------------------------------------ reference profile
def reference_profile_from_head(V_can: np.ndarray, F: np.ndarray, nose_tip: np.ndarray,
                                *, n: int = 400) -> dict:
    """The (x, y) Z = 0 profile of a head in the canonical frame (for REFERENCE_PROFILE).

    ``V_can`` (n, 3) canonical metres, ``F`` (m, 3) skin triangles (open at the neck),
    ``nose_tip`` (3,). Returns a JSON-ready dict."""
    loops, closed = plane_section(V_can, F, np.zeros(3), np.array([0, 0, 1.0]))
    P, _ = _resample(loops[0], closed[0], n)
    c, _, _ = thin_shell_inertia(V_can, F)
    return {"profile": P[:, :2].round(6).tolist(), "nose_tip": nose_tip[:2].round(6).tolist(),
            "centroid": c[:2].round(6).tolist(), "closed": bool(closed[0])}



def _face_only_result(V, F, fo, Pq, tree, diag, e_sym, e_second, max_symmetry_error,
                      min_confidence, ffrac):
    """The :class:`Orientation` of a usable :func:`_orient_face_only` fit."""
    A, t = fo["A"], fo["t"]
    s = float(np.cbrt(np.linalg.det(A)))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = A, t
    Ti = np.linalg.inv(T)
    Rr = A / s
    origin = Ti[:3, 3].copy()
    normal = Rr[2].copy()
    P, _, _ = profile_loop(V, F, origin, normal, n=800)
    Pc = P @ A.T + t
    band = (Pc[:, 1] > -0.07) & (Pc[:, 1] < 0.01)
    cand_i = np.flatnonzero(band) if band.any() else np.arange(len(P))
    i_tip = int(cand_i[np.argmax(Pc[cand_i, 0])])
    sym = symmetry_error(Pq, tree, origin, normal) / diag
    c_sym = float(np.clip(1 - sym / (0.5 * max_symmetry_error), 0, 1))
    parts = {"symmetry": c_sym, "nose": fo["conf"], "profile_fit": fo["conf"],
             "model_fit": fo["conf"]}
    conf = float(np.clip(np.prod(list(parts.values())) ** (1 / len(parts)), 0, 1))
    for part, what in (("symmetry", "the left/right symmetry plane"),
                       ("nose", "the face (shape-model fit of a face-only scan)")):
        if parts[part] < min_confidence:
            raise MeshError(f"{what} was not found reliably (confidence {parts[part]:.2f} < "
                            f"orient.min_confidence {min_confidence:g}); " + HAND_HINT)
    mf = {"use": True, "flip": 0, "frac": fo["frac"],
          "cost_rel_other_flips": fo["cost_rel_other_starts"], "conf": fo["conf"],
          "partial": True}
    details = {"symmetry_error_rel": float(sym), "symmetry_error_initial_rel": e_sym,
               "second_plane_error_rel": float(e_second) if np.isfinite(e_second) else None,
               "nose_score": None, "nose_total": None, "nose_total_second": None,
               "nose_candidates": 0, "profile_fit_median_m": None, "scale": s,
               "model_fit": mf,
               "face_only": {"filled_area_frac": ffrac, "frac_target": fo["frac_target"],
                             "opening_cue": fo["opening_cue"], "starts": fo["starts"]},
               "confidence_parts": parts}
    return Orientation(T_target_to_canonical=T, T_canonical_to_target=Ti, scale=s,
                       plane_point=origin, plane_normal=normal, profile=Pc,
                       nose_tip=P[i_tip], nose_tip_canonical=Pc[i_tip], confidence=conf,
                       details=details)
