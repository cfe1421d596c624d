"""Fits of the HM08 head-shape model to a target (orient steps 7 and 8).

The model (mean head and principal deformations, symmetric) is fitted by a similarity
about the symmetry-plane normal from several in-plane starts on both sides of the plane,
because the profile rules leave the in-plane rotation and up/forward uncertain; a fit
replaces them only when enough of the model lies on the surface and the best start is
clearly better than any start ending far away (else the rules stand).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from anatomorph.tasks.target.orient.plane import _areas_normals, _basis, _sample_faces
from anatomorph.tasks.target.orient.shape_model import fit_shape_model, load_shape_model, rodrigues

#: HM08 head-shape model (mean + principal deformations), see tasks.target.orient.shape_model
SHAPE_MODEL = load_shape_model()

#: *a model fit is usable only with a scale (model -> profile-fit estimate) in this range
MODEL_SCALE_RANGE = (0.6, 1.7)
#: *face half of the shape model (canonical X above this, m) for partial scans
FACE_MODEL_X = 0.02

#: the four frames that keep the symmetry plane: identity and the 180° turns about Z
#: (upside down and backward), X (upside down) and Y (backward)
_FLIPS = (np.eye(3), np.diag([-1.0, -1.0, 1.0]), np.diag([1.0, -1.0, -1.0]),
          np.diag([-1.0, 1.0, -1.0]))


# ------------------------------------------------------------------ shape-model fit
def _fit_model_multistart(S, Sn, A0, t0, *, n_angles=8, screen_iters=8, seed=0,
                          n_points=12000, min_frac=0.6, min_ratio=1.5, points=None):
    """Fit :data:`SHAPE_MODEL` to the surface samples ``S``/``Sn`` (target frame) mapped
    by the estimate ``x -> A0 x + t0``. Screens ``n_angles`` in-plane angles on both sides
    of the symmetry plane (every frame that keeps the plane; this covers the flips) on a
    quarter of the model points, then polishes the best. Returns the fit (model ->
    estimate frame), whether the estimate's up/forward was flipped, whether to use the
    fit (enough of the model lies on the surface and the best start is clearly better
    than any start that ends more than 30° away) and a confidence."""
    model = SHAPE_MODEL
    s0 = float(np.cbrt(np.linalg.det(A0)))
    rng = np.random.default_rng(seed + 3)
    k = rng.choice(len(S), size=min(n_points, len(S)), replace=False)
    Y = S[k] @ A0.T + t0
    Yn = Sn[k] @ (A0 / s0).T
    tree = cKDTree(Y)
    allp = np.arange(len(model["M"])) if points is None else np.asarray(points)
    pts = allp[::4]
    screen = []
    for Fl in (_FLIPS[0], _FLIPS[2]):
        for ang in np.arange(n_angles) * 360.0 / n_angles:
            R0 = rodrigues(np.radians(ang) * np.array([0, 0, 1.0])) @ Fl
            r = fit_shape_model(Y, Yn, tree, model, R0, iters=screen_iters, points=pts)
            screen.append((r["cost"], r))
    screen.sort(key=lambda q: q[0])
    r0 = screen[0][1]
    r = fit_shape_model(Y, Yn, tree, model, r0["R"], s0=r0["s"], t0=r0["t"], a0=r0["a"],
                        points=None if points is None else allp)
    far = [c for c, q in screen
           if np.trace(q["R"].T @ r0["R"]) < 1 + 2 * np.cos(np.radians(30))]
    other = min(far, default=np.inf)
    ratio = float(other / max(r0["cost"], 1e-300))
    conf = float(np.clip((r["frac"] - 0.4) / 0.5, 0, 1) * np.clip((ratio - 1) / 2, 0, 1))
    # *a fit that shrinks the model (toward a point on the surface) is no fit
    use = bool(r["frac"] >= min_frac and ratio > min_ratio
               and MODEL_SCALE_RANGE[0] < r["s"] < MODEL_SCALE_RANGE[1])
    flipped = bool(np.trace(r["R"]) < 1 + 2 * np.cos(np.radians(10)))  # tip to redo
    return {**r, "flip": int(flipped), "use": use, "conf": conf,
            "cost_rel_other_flips": ratio if np.isfinite(ratio) else None}



def _target_to_model_cost(Yr, p, pn, keep=0.85):
    """Trimmed mean of min(d, 1 cm)² from real target samples ``Yr`` to the model points
    ``p`` (point-to-plane on the closest model point's normal ``pn`` when it is within
    1.5 cm, else point-to-point), and the fraction within 4 mm."""
    d, j = cKDTree(p).query(Yr)
    dp = np.abs(((Yr - p[j]) * pn[j]).sum(1))
    d = np.minimum(np.where(d < 0.015, dp, d), 0.01)
    q = np.sort(d)[: max(int(keep * len(d)), 1)]
    return float(np.mean(q ** 2)), float(np.mean(d < 0.004))


def _orient_face_only(V, F, filled, S_all, n_sym, p_sym, *, seed=0, n_angles=12,
                      screen_iters=8, n_points=12000, min_frac=0.5, min_ratio=1.3,
                      full_rot=True, rim=0.008, y_min=None, sigma=0.002):
    """*Orientation of a face-only (front-only) scan from the shape model alone.

    ``filled`` (m,) bool: faces that hole filling added (the open back, closed). The
    symmetry plane (``n_sym``, ``p_sym``) stands; the in-plane rotation, scale and
    translation come from a multi-start fit of :data:`SHAPE_MODEL` (12 in-plane angles x
    both sides x 3 scales) in which model points whose closest scan sample lies on a
    filled face are left out, ranked by a two-way cost (model -> real scan samples, and
    real scan samples -> model, so that the model cannot drift off the data). The
    opening is a cue: the face looks away from it, so starts whose forward axis points
    into the opening's half-space are dropped. ``rim`` (canonical m): samples this close
    to a filled one are not trusted either; ``y_min``: fit only model points above this
    canonical height; ``sigma``: residual scale against the shape prior; ``full_rot``:
    a last polish in all rotations (the symmetry plane too). Returns a dict (``A``, ``t``
    target -> canonical, ``use``, figures) or None when the fit is unusable."""
    model = SHAPE_MODEL
    M = model["M"]
    Z = n_sym / np.linalg.norm(n_sym)
    ar, nf = _areas_normals(V, F)
    n_open = (nf[filled] * ar[filled, None]).sum(0)
    o = n_open - (n_open @ Z) * Z
    cue = bool(np.linalg.norm(o) > 0.3 * max(np.linalg.norm(n_open), 1e-300))
    if cue:
        X0 = -o / np.linalg.norm(o)
    else:
        X0 = _basis(Z)[0]
    Y0 = np.cross(Z, X0)
    Rf = np.stack([X0, Y0, Z])
    S, Sn, fi = _sample_faces(V, F, n_points, seed + 7)
    ok = ~filled[fi]
    if ok.sum() < 200:
        return None
    cr = S[ok].mean(0)
    cr = cr - ((cr - p_sym) @ Z) * Z
    # rough scale: RMS radius of the real data against that of the model's front half
    front = M[:, 0] > M[:, 0].max() - 0.55 * (M[:, 0].max() - M[:, 0].min())
    rms_m = np.sqrt(((M[front] - M[front].mean(0)) ** 2).sum(1).mean())
    rms_t = np.sqrt(((S[ok] - S[ok].mean(0)) ** 2).sum(1).mean())
    s0 = rms_m / max(rms_t, 1e-300)
    A0 = s0 * Rf
    t0 = -A0 @ cr
    Y = S @ A0.T + t0
    Yn = Sn @ Rf.T
    tree = cKDTree(Y)
    if rim > 0 and (~ok).any():  # samples near the opening's rim are not trusted either
        ok &= cKDTree(Y[~ok]).query(Y, distance_upper_bound=rim)[0] > rim
    rng = np.random.default_rng(seed + 8)
    Yr = Y[ok][rng.choice(int(ok.sum()), size=min(3000, int(ok.sum())), replace=False)]
    cMf = M[front].mean(0)
    allp = np.arange(len(M)) if y_min is None else np.flatnonzero(M[:, 1] > y_min)
    pts = allp[::4]

    def cost(r):
        m = model["M"] + np.tensordot(r["a"], model["B"], 1)
        p = r["s"] * m @ r["R"].T + r["t"]
        c2, f2 = _target_to_model_cost(Yr, p, model["Mn"] @ r["R"].T)
        return r["cost"] + c2, f2

    screen = []
    for Fl in (_FLIPS[0], _FLIPS[2]):
        for ang in np.arange(n_angles) * 360.0 / n_angles:
            R0 = rodrigues(np.radians(ang) * np.array([0, 0, 1.0])) @ Fl
            if cue and R0[0, 0] < 0.2:  # model forward (R0 @ e_x) into the opening side
                continue
            for sc in (0.8, 1.0, 1.25):
                r = fit_shape_model(Y, Yn, tree, model, R0, s0=sc, t0=-sc * R0 @ cMf,
                                    iters=screen_iters, points=pts, Yok=ok,
                                    sigma=sigma)
                if cue and r["R"][0, 0] < 0.2:
                    continue
                screen.append((cost(r)[0], r))
    if not screen:
        return None
    screen.sort(key=lambda q: q[0])
    r0 = screen[0][1]
    r = fit_shape_model(Y, Yn, tree, model, r0["R"], s0=r0["s"], t0=r0["t"], a0=r0["a"],
                        Yok=ok, points=allp, sigma=sigma)
    if full_rot:
        r = fit_shape_model(Y, Yn, tree, model, r["R"], s0=r["s"], t0=r["t"], a0=r["a"],
                            Yok=ok, full_rot=True, points=allp, sigma=sigma)
    c_best, frac_t = cost(r)
    far = [c for c, q in screen
           if np.trace(q["R"].T @ r0["R"]) < 1 + 2 * np.cos(np.radians(30))]
    other = min(far, default=np.inf)
    ratio = float(other / max(screen[0][0], 1e-300))
    frac = min(r["frac"], frac_t)
    conf = float(np.clip((frac - 0.4) / 0.5, 0, 1) * np.clip((ratio - 1) / 1.5, 0, 1))
    use = bool(frac >= min_frac and ratio > min_ratio and 0.5 < r["s"] < 2.0)
    Rm, sm, tm = r["R"], r["s"], r["t"]
    A = (Rm.T / sm) @ A0
    t = Rm.T @ (t0 - tm) / sm
    return {"A": A, "t": t, "use": use, "conf": conf, "frac": float(r["frac"]),
            "frac_target": frac_t, "cost_rel_other_starts": ratio if np.isfinite(ratio) else None,
            "opening_cue": cue, "starts": len(screen)}
