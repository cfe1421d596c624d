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
7. *Shape-model fit* (:mod:`tasks.target.orient.shape_model`). The profile fit has a floor of
   about ±3° because head shapes differ by deformations that tilt the profile. We fit a
   symmetric HM08 shape model (mean head + 10 principal deformations, 800 points) with a
   similarity about the symmetry-plane normal (rotation, X/Y translation, scale) by
   trimmed point-to-plane Gauss-Newton, from 8 in-plane angles on both sides of the
   plane (this covers upside-down and backward frames), and keep the best. It replaces
   the in-plane rotation, the scale and up/forward when enough of the model lies on the
   surface (>= 60 % of its points within 4 mm) and the best start is clearly better
   (cost ratio > 1.5) than any start ending more than 30° away; else steps 4-6 stand
   (a creature, a statue far from human proportions).
8. *Face-only scans* (:func:`_orient_face_only`). When the caller passes
   the faces that hole filling added (``filled``) and they are a large part of the
   surface (headcut rule 0: the closed open back of a face mask), steps 3-7 are replaced
   after the symmetry plane: the profile and the inertia of a face mask say little about
   the in-plane rotation, and the closed back looks like the back of a head. The shape
   model is fitted to the real (not filled) part alone, from 12 in-plane angles x both
   sides x 3 scales, with starts facing into the opening dropped (the face looks away
   from its open back), ranked by a two-way cost, then polished in all 7 DOF.
   Measured (bench/orientation.py front): HM08 face cuts (40-70 % of the depth) <= 2°,
   ICT face cuts 1-9° (the HM08 model's face alone tilts ICT faces by up to ~9°).

Frames: canonical = metres, +X forward through the nose, +Y up, +Z the subject's right ear,
symmetry plane Z = 0 (shared/DESIGN.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.optimize import minimize
from scipy.signal import find_peaks
from scipy.spatial import cKDTree

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import surface_moments
from anatomorph.tasks.target.orient.shape_model import fit_shape_model, load_shape_model, rodrigues

__all__ = ["Orientation", "orient", "thin_shell_inertia", "symmetry_error", "plane_section",
           "profile_loop", "sample_surface", "REFERENCE_PROFILE", "reference_profile_from_head",
           "HAND_HINT"]

HAND_HINT = ("supply the landmarks by hand: write OUT/<name>/landmarks.json ({\"landmarks\": "
             "{name: [x, y, z]}} in the scan's own frame and units, the 18 names of "
             "shared/DESIGN.md) and run `anatomorph rerun OUT/<name>`")


def _load_reference():
    from anatomorph.tasks.target.orient.reference_profile import REFERENCE as d

    return {"P": np.asarray(d["profile"], dtype=np.float64),
            "nose_tip": np.asarray(d["nose_tip"], dtype=np.float64),
            "centroid": np.asarray(d["centroid"], dtype=np.float64)}


#: HM08 neutral head, canonical metres: ``P`` (k, 2) the (x, y) of its Z = 0 profile
#: (open at the neck cut), ``nose_tip`` (2,), ``centroid`` (2,) of the skin surface.
REFERENCE_PROFILE = _load_reference()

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


# ------------------------------------------------------------------ geometry helpers
def _areas_normals(V, F):
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    n = np.cross(b - a, c - a)
    ar = 0.5 * np.linalg.norm(n, axis=1)
    return ar, n / (2.0 * ar[:, None] + 1e-300)


def thin_shell_inertia(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Thin-shell (surface) inertia tensor about the area centroid.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    c : (3,) float64
        Area centroid.
    I : (3, 3) float64
        ``∫ (|r|² 1 - r rᵀ) dA`` with ``r`` relative to ``c`` (exact per triangle).
    area : float
    """
    c, C, A = surface_moments(V, F)
    return c, np.trace(C) * np.eye(3) - C, A


def sample_surface(V, F, n, seed=0):
    """``n`` area-weighted random points on the surface and their face normals."""
    P, N, _ = _sample_faces(V, F, n, seed)
    return P, N


def _reflect(P, p0, n):
    d = (P - p0) @ n
    return P - 2.0 * d[:, None] * n


def symmetry_error(P: np.ndarray, tree: cKDTree, point: np.ndarray, normal: np.ndarray,
                   *, normals: np.ndarray | None = None) -> float:
    """Mean distance from the reflection of ``P`` (k, 3) across the plane (point, normal)
    to the closest point of ``tree`` (dense surface samples). With ``normals`` (the samples'
    normals), the point-to-plane distance to the closest sample (smooth; for refinement)."""
    n = normal / np.linalg.norm(normal)
    Q = _reflect(P, point, n)
    d, i = tree.query(Q)
    if normals is None:
        return float(d.mean())
    return float(np.abs(np.einsum("ij,ij->i", Q - tree.data[i], normals[i])).mean())


def _fibonacci_hemisphere(k):
    i = np.arange(k) + 0.5
    z = i / k  # z in (0, 1]
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def _angles_to_normal(n0, u, w, a, b):
    n = n0 + a * u + b * w
    return n / np.linalg.norm(n)


def _basis(n):
    t = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(n, t)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


# ------------------------------------------------------------------ plane section
def plane_section(V: np.ndarray, F: np.ndarray, point: np.ndarray, normal: np.ndarray):
    """Loops of the intersection of the surface with a plane.

    Returns
    -------
    list of (k, 3) float64
        Polylines, longest first; closed loops do not repeat their first point.
    list of bool
        Whether each is closed.
    """
    n = normal / np.linalg.norm(normal)
    d = (V - point) @ n
    scale = np.abs(d).max() + 1e-300
    d = np.where(np.abs(d) < 1e-12 * scale, 1e-12 * scale, d)  # nothing exactly on the plane
    s = d[F] > 0
    cross = s.any(1) & ~s.all(1)
    Fc = F[cross]
    if len(Fc) == 0:
        return [], []
    E = np.stack([Fc[:, [0, 1]], Fc[:, [1, 2]], Fc[:, [2, 0]]], 1)  # (k, 3, 2)
    ec = (d[E[..., 0]] > 0) != (d[E[..., 1]] > 0)  # exactly two per face
    Es = np.sort(E, axis=2)
    key = Es[..., 0].astype(np.int64) * (len(V) + 1) + Es[..., 1]
    segs = key[ec].reshape(-1, 2)
    uk, inv = np.unique(segs, return_inverse=True)
    inv = inv.reshape(-1, 2)
    ea, eb = uk // (len(V) + 1), uk % (len(V) + 1)
    t = (d[ea] / (d[ea] - d[eb]))[:, None]
    X = V[ea] + t * (V[eb] - V[ea])
    # adjacency: node -> up to two segments
    adj: dict[int, list[int]] = {}
    for si, (p, q) in enumerate(inv.tolist()):
        adj.setdefault(p, []).append(q)
        adj.setdefault(q, []).append(p)
    seen = np.zeros(len(uk), bool)
    loops, closed = [], []
    # start open chains at degree-1 nodes first, then loops
    order = sorted(adj, key=lambda k: (len(adj[k]) != 1, k))
    for st in order:
        if seen[st]:
            continue
        chain = [st]
        seen[st] = True
        prev, cur = -1, st
        is_closed = False
        while True:
            nxt = [q for q in adj[cur] if q != prev and (not seen[q] or (q == st and len(chain) > 2))]
            if not nxt:
                break
            q = nxt[0]
            if q == st:
                is_closed = True
                break
            seen[q] = True
            chain.append(q)
            prev, cur = cur, q
        loops.append(X[chain])
        closed.append(is_closed)
    L = [np.linalg.norm(np.diff(np.vstack([p, p[:1]]) if c else p, axis=0), axis=1).sum()
         for p, c in zip(loops, closed)]
    o = np.argsort(-np.asarray(L), kind="stable")
    return [loops[i] for i in o], [closed[i] for i in o]


def _resample(P, closed, n):
    Q = np.vstack([P, P[:1]]) if closed else P
    seg = np.linalg.norm(np.diff(Q, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    t = np.linspace(0, s[-1], n, endpoint=not closed)
    return np.stack([np.interp(t, s, Q[:, k]) for k in range(3)], 1), s[-1]


def profile_loop(V, F, point, normal, *, n=1200):
    """The largest section loop of the plane, resampled to ``n`` points by arc length."""
    loops, closed = plane_section(V, F, point, normal)
    if not loops:
        raise MeshError("the symmetry plane does not cut the mesh; " + HAND_HINT)
    P, length = _resample(loops[0], closed[0], n)
    return P, bool(closed[0]), length


# ------------------------------------------------------------------ nose candidates
def _cyclic_extrema(r, prominence, closed):
    n = len(r)
    if closed:
        rr = np.concatenate([r, r, r])
        mx, _ = find_peaks(rr, prominence=prominence)
        mn, _ = find_peaks(-rr, prominence=prominence)
        mx = mx[(mx >= n) & (mx < 2 * n)] - n
        mn = mn[(mn >= n) & (mn < 2 * n)] - n
    else:
        mx, _ = find_peaks(r, prominence=prominence)
        mn, _ = find_peaks(-r, prominence=prominence)
    return np.sort(mx), np.sort(mn)


# expected nose triangle in units of the bounding-box diagonal (HM08 + ICT heads), and a
# log-tolerance: a factor of `tol` off costs one unit of score
_NOSE = {"fwd_bridge": 0.055, "fwd_base": 0.04, "up_bridge": 0.11, "down_base": 0.04}
_NOSE_TOL = np.log(2.5)


def _score_candidates(P2, closed, c2, diag, *, prominence_rel=0.004, smooth_rel=0.003,
                      length=None):
    """Score the local maxima of |p - c| along the profile as nose tips.

    ``P2`` (k, 2) profile in plane coordinates, ``c2`` (2,) centre of mass.
    Returns a list of dicts (best first).
    """
    k = len(P2)
    r = np.linalg.norm(P2 - c2, axis=1)
    ds = (length or 1.0) / k
    sig = max(smooth_rel * diag / ds, 0.5)
    rs = gaussian_filter1d(r, sig, mode="wrap" if closed else "nearest")
    mx, mn = _cyclic_extrema(rs, prominence_rel * diag, closed)
    out = []
    if len(mn) == 0:
        return out
    for i in mx:
        if closed:
            fwd = (mn - i) % k
            j1 = mn[np.argmin(np.where(fwd > 0, fwd, k))]
            j2 = mn[np.argmin(np.where((i - mn) % k > 0, (i - mn) % k, k))]
        else:
            right, left = mn[mn > i], mn[mn < i]
            if not len(right) or not len(left):
                continue
            j1, j2 = right[0], left[-1]
        if j1 == j2:
            continue
        tip = P2[i]
        x = (tip - c2) / (np.linalg.norm(tip - c2) + 1e-300)
        A, B = P2[j1], P2[j2]
        # bridge = the farther minimum (nasion ~2-3x farther from the tip than subnasale)
        if np.linalg.norm(A - tip) >= np.linalg.norm(B - tip):
            jb, ja = j1, j2
        else:
            jb, ja = j2, j1
        Bp, Ap = P2[jb], P2[ja]
        y = np.array([-x[1], x[0]])
        if (Bp - tip) @ y < 0:
            y = -y
        f = {"fwd_bridge": (tip - Bp) @ x / diag, "fwd_base": (tip - Ap) @ x / diag,
             "up_bridge": (Bp - tip) @ y / diag, "down_base": (tip - Ap) @ y / diag}
        vb, va = Bp - tip, Ap - tip
        ang = np.degrees(np.arccos(np.clip(vb @ va / (np.linalg.norm(vb) * np.linalg.norm(va)
                                                      + 1e-300), -1, 1)))
        if min(f.values()) <= 0:
            score = -np.inf
        else:
            score = -sum((np.log(f[q] / _NOSE[q]) / _NOSE_TOL) ** 2 for q in _NOSE)
            score -= ((ang - 80.0) / 35.0) ** 2
        out.append({"i": int(i), "bridge": int(jb), "base": int(ja), "score": float(score),
                    "angle_deg": float(ang), "y": y, **{q: float(v) for q, v in f.items()}})
    out.sort(key=lambda d: -d["score"])
    return out


# ------------------------------------------------------------------ 2-D similarity ICP
def _closest_on_polyline(Q, R, tree):
    """Closest points on the open polyline ``R`` (k, 2) for points ``Q``."""
    _, j = tree.query(Q)
    best = R[j].copy()
    bd = np.linalg.norm(Q - best, axis=1)
    for off in (-1, 0):
        a = np.clip(j + off, 0, len(R) - 2)
        A, B = R[a], R[a + 1]
        AB = B - A
        t = np.clip(((Q - A) * AB).sum(1) / ((AB * AB).sum(1) + 1e-300), 0, 1)
        C = A + t[:, None] * AB
        dc = np.linalg.norm(Q - C, axis=1)
        m = dc < bd
        best[m], bd[m] = C[m], dc[m]
    return best, bd


def _umeyama2(X, Y):
    """Similarity (s, R, t) minimising |s R X + t - Y|²; X, Y (k, 2)."""
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    S = Yc.T @ Xc / len(X)
    U, D, Wt = np.linalg.svd(S)
    E = np.eye(2)
    if np.linalg.det(U @ Wt) < 0:
        E[1, 1] = -1
    R = U @ E @ Wt
    s = np.trace(np.diag(D) @ E) / ((Xc ** 2).sum() / len(X))
    return s, R, my - s * R @ mx


def _profile_icp(Pt, R2, s0, rot0, t0, *, iters=40, keep=0.8):
    """Fit the target profile ``Pt`` (k, 2) onto the reference polyline ``R2``.

    Pairs are taken both ways (target -> reference and reference -> target) so the
    scale cannot collapse; the worst ``1 - keep`` of each direction are dropped."""
    tree_r = cKDTree(R2)
    s, Rm, t = s0, rot0, t0
    for _ in range(iters):
        X = s * Pt @ Rm.T + t
        tree_t = cKDTree(X)
        C1, d1 = _closest_on_polyline(X, R2, tree_r)
        d2, j2 = tree_t.query(R2)
        k1 = d1 <= np.quantile(d1, keep)
        k2 = d2 <= np.quantile(d2, keep)
        src = np.vstack([Pt[k1], Pt[j2[k2]]])
        dst = np.vstack([C1[k1], R2[k2]])
        s_new, R_new, t_new = _umeyama2(src, dst)
        done = abs(s_new / s - 1) < 1e-7 and np.abs(R_new - Rm).max() < 1e-8
        s, Rm, t = s_new, R_new, t_new
        if done:
            break
    X = s * Pt @ Rm.T + t
    _, d1 = _closest_on_polyline(X, R2, tree_r)
    return s, Rm, t, float(np.median(d1))


# ------------------------------------------------------------------ main entry
def _rot2(a):
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _fit_reference(Q2, ref, starts=(0.0,)):
    """Profile ``Q2`` (k, 2) in a nose frame (tip at 0, X toward the tip from the centroid)
    fitted to the reference: (s, R (2, 2), t (2,), median residual in canonical metres)."""
    R2 = ref["P"]
    a_ref = np.arctan2(*(ref["nose_tip"] - ref["centroid"])[::-1])
    s0 = (np.linalg.norm(R2 - ref["nose_tip"], axis=1).max()
          / max(np.linalg.norm(Q2, axis=1).max(), 1e-300))
    fits = [_profile_icp(Q2, R2, s0, _rot2(a_ref + np.radians(da)), ref["nose_tip"].copy())
            for da in starts]  # multi-start: ICP has local minima in rotation
    return min(fits, key=lambda f: f[3])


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
        from human proportions: the creature in shared/data has 0.00 with a usable frame.)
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
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    if len(F) < 4 or not np.isfinite(V).all():
        raise MeshError("orient needs a non-empty mesh with finite coordinates")
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    if not diag > 0:
        raise MeshError("orient: the mesh has no extent")
    c, I, _ = thin_shell_inertia(V, F)
    _, evec = np.linalg.eigh(I)
    S, Sn = sample_surface(V, F, n_samples, seed)
    tree = cKDTree(S)
    rng = np.random.default_rng(seed + 1)
    Pq = S[rng.choice(len(S), size=min(n_query, len(S)), replace=False)]
    Pscan = Pq[: max(len(Pq) // 2, 1)]

    # --- 1-2: candidate normals (inertia axes + hemisphere), symmetry error, polish
    cands = np.vstack([evec.T, _fibonacci_hemisphere(n_directions)])
    dP = (Pscan - c) @ cands.T  # (k, d)
    Q = Pscan[None, :, :] - 2.0 * dP.T[:, :, None] * cands[:, None, :]
    dist, _ = tree.query(Q.reshape(-1, 3))
    errs = dist.reshape(len(cands), -1).mean(1) / diag
    order = np.argsort(errs, kind="stable")

    def polish(n0, p0):
        u, w = _basis(n0)
        f = lambda x: symmetry_error(Pq, tree, p0 + x[2] * diag * n0,  # noqa: E731
                                     _angles_to_normal(n0, u, w, x[0], x[1])) / diag
        res = minimize(f, np.zeros(3), method="Nelder-Mead",
                       options={"initial_simplex": np.array([[0, 0, 0], [0.06, 0, 0],
                                                             [0, 0.06, 0], [0, 0, 0.015]]),
                                "xatol": 3e-4, "fatol": 1e-7, "maxiter": 200})
        x = res.x
        return _angles_to_normal(n0, u, w, x[0], x[1]), p0 + x[2] * diag * n0, float(res.fun)

    polished = []
    for j in order:
        n0 = cands[j]
        if any(abs(n0 @ q[0]) > np.cos(np.radians(20)) for q in polished):
            continue
        polished.append(polish(n0, c))
        if len(polished) >= 3:
            break
    polished.sort(key=lambda q: q[2])
    n_sym, p_sym, e_sym = polished[0]
    # the best other local minimum (polished plane) far from the winner
    others = [q[2] for q in polished[1:] if abs(q[0] @ n_sym) < np.cos(np.radians(25))]
    e_second = min(others) if others else np.inf
    if e_sym > max_symmetry_error:
        raise MeshError(f"no left/right symmetry plane found (best symmetry error "
                        f"{100 * e_sym:.1f} % of the size); " + HAND_HINT)
    if e_second < ambiguity_ratio * e_sym:
        raise MeshError("no unique left/right symmetry plane (planes far apart fit equally "
                        f"well: errors {100 * e_sym:.2f} % and {100 * e_second:.2f} % of the "
                        "size); " + HAND_HINT)

    if filled is not None and fit_model and SHAPE_MODEL is not None:
        filled = np.asarray(filled, bool)
        if filled.shape != (len(F),):
            raise MeshError(f"orient: filled has {filled.shape} entries for {len(F)} faces")
        ar = _areas_normals(V, F)[0]
        ffrac = float(ar[filled].sum() / ar.sum())
        if ffrac >= face_only_min_filled:
            fo = _orient_face_only(V, F, filled, S, n_sym, p_sym, seed=seed)
            if fo is not None and fo["use"]:
                return _face_only_result(V, F, fo, Pq, tree, diag, e_sym, e_second,
                                         max_symmetry_error, min_confidence, ffrac)

    def section(p0, n):
        P, closed, length = profile_loop(V, F, p0, n, n=800)
        u, w = _basis(n)
        c_in = c - ((c - p0) @ n) * n
        P2 = np.stack([(P - p0) @ u, (P - p0) @ w], 1)
        c2 = np.array([(c_in - p0) @ u, (c_in - p0) @ w])
        return P, P2, c2, u, w, closed, length

    def frame(P2, c2, u, w, q, n):
        x2 = (P2[q["i"]] - c2) / np.linalg.norm(P2[q["i"]] - c2)
        X = x2[0] * u + x2[1] * w
        Y = q["y"][0] * u + q["y"][1] * w
        Y = Y - (Y @ X) * X
        Y /= np.linalg.norm(Y)
        return np.stack([X, Y, np.cross(X, Y)])

    def fit(P, Rf, tip, starts=(0.0,)):
        if not (align_to_reference and REFERENCE_PROFILE is not None):
            return None
        Q2 = ((P[::2] - tip) @ Rf.T)[:, :2]
        return _fit_reference(Q2, REFERENCE_PROFILE, starts)

    # --- 3-4: profile, scored nose candidates (+ the reference-profile fit of the best few)
    P, P2, c2, u, w, closed, length = section(p_sym, n_sym)
    cand = [q for q in _score_candidates(P2, closed, c2, diag, length=length)
            if np.isfinite(q["score"])]
    if not cand:
        raise MeshError("no nose found on the profile curve of the symmetry plane; " + HAND_HINT)
    for q in cand[:n_nose_fits]:
        r = fit(P, frame(P2, c2, u, w, q, n_sym), P[q["i"]])
        q["fit"] = r[3] if r is not None else 0.0
        q["total"] = q["score"] - (q["fit"] / 0.003) ** 2
    ranked = sorted(cand[:n_nose_fits], key=lambda q: -q["total"])
    best = ranked[0]
    second = ranked[1]["total"] if len(ranked) > 1 else -np.inf
    Rf = frame(P2, c2, u, w, best, n_sym)
    tip_prev = P[best["i"]]
    origin = c - ((c - p_sym) @ Rf[2]) * Rf[2]

    # --- 5: 3-DOF refinement on the forward 30 % / ±20 % height region
    if refine:
        X, Y, Z = Rf
        L = (V - origin) @ Rf.T
        lo, hi = L.min(0), L.max(0)
        m = (L[:, 0] >= hi[0] - 0.3 * (hi[0] - lo[0])) & (np.abs(L[:, 1]) <= 0.2 * (hi[1] - lo[1]))
        reg = V[m]
        if len(reg) > 3000:
            reg = reg[np.random.default_rng(seed + 2).choice(len(reg), 3000, replace=False)]
        if len(reg) >= 30:
            def f(x):
                n = _angles_to_normal(Z, X, Y, x[0], x[1])
                return symmetry_error(reg, tree, origin + x[2] * diag * Z, n, normals=Sn) / diag
            res = minimize(f, np.zeros(3), method="Nelder-Mead",
                           options={"initial_simplex": np.array([[0, 0, 0], [0.03, 0, 0],
                                                                 [0, 0.03, 0], [0, 0, 0.01]]),
                                    "xatol": 1e-5, "fatol": 1e-10, "maxiter": 300})
            n_new = _angles_to_normal(Z, X, Y, res.x[0], res.x[1])
            p_new = origin + res.x[2] * diag * Z
            origin = c - ((c - p_new) @ n_new) * n_new
            P, P2, c2, u, w, closed, length = section(origin, n_new)
            cand2 = [q for q in _score_candidates(P2, closed, c2, diag, length=length)
                     if np.isfinite(q["score"])]
            near = [q for q in cand2 if np.linalg.norm(P[q["i"]] - tip_prev) < 0.03 * diag]
            if near:
                q = min(near, key=lambda q: np.linalg.norm(P[q["i"]] - tip_prev))
                q["y"] = np.array([Y @ u, Y @ w])  # keep the chosen up side
                best = {**best, **{k: q[k] for k in ("i", "bridge", "base", "y")}}
                Rf = frame(P2, c2, u, w, best, n_new)
            else:  # keep the old axes, projected onto the new plane
                X = X - (X @ n_new) * n_new
                X /= np.linalg.norm(X)
                Rf = np.stack([X, np.cross(n_new, X), n_new])
                best = {**best, "i": int(np.argmin(np.linalg.norm(P - tip_prev, axis=1)))}
    Ptip = P[best["i"]]
    sym_err_final = symmetry_error(Pq, tree, origin, Rf[2]) / diag

    # --- 6: in-plane alignment and scale
    r = fit(P, Rf, Ptip, starts=(-10.0, 0.0, 10.0))
    if r is not None:
        s, R2d, t2, fit_res = r
        R3 = np.eye(3)
        R3[:2, :2] = R2d
        A = s * R3 @ Rf  # target -> canonical linear part
        t = -A @ Ptip + np.array([t2[0], t2[1], 0.0])
    else:
        fit_res = np.nan
        s = 0.2 / np.linalg.norm(P - Ptip, axis=1).max()  # HM08: ~0.2 m tip to back
        A = s * Rf
        t = -A @ Ptip
    # --- 7: the shape-model fit (in-plane rotation, scale, flips)
    mfit = None
    if fit_model and SHAPE_MODEL is not None:
        mfit = _fit_model_multistart(S, Sn, A, t, seed=seed)
        mfit["partial"] = False
        if not mfit["use"]:
            # *a partial (front-only) scan: fit the face half of the model alone
            face = np.flatnonzero(SHAPE_MODEL["M"][:, 0] > FACE_MODEL_X)
            m2 = _fit_model_multistart(S, Sn, A, t, seed=seed, points=face)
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
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = A, t
    Ti = np.linalg.inv(T)

    # --- confidence
    c_sym = float(np.clip(1 - sym_err_final / (0.5 * max_symmetry_error), 0, 1))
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
        if parts[part] < min_confidence:
            raise MeshError(f"{what} was not found reliably (confidence {parts[part]:.2f} < "
                            f"orient.min_confidence {min_confidence:g}); " + HAND_HINT)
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


# ------------------------------------------------------------------ face-only scans
def _sample_faces(V, F, n, seed=0):
    """``n`` area-weighted random points on the surface, their face normals and faces."""
    ar, nf = _areas_normals(V, F)
    rng = np.random.default_rng(seed)
    fi = rng.choice(len(F), size=n, p=ar / ar.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    a, b, c = V[F[fi, 0]], V[F[fi, 1]], V[F[fi, 2]]
    return a + u[:, None] * (b - a) + v[:, None] * (c - a), nf[fi], fi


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
