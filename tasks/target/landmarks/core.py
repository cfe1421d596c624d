"""The 18 landmarks of §6, each with a confidence: pure core, arrays in, arrays out.

Input is a cleaned target (outer shell, holes closed) already in the **canonical frame**:
metres at template size, +X forward through the nose, +Y up, +Z the subject's right ear,
symmetry plane Z = 0 ("left" = the subject's left = -Z).

:func:`detect_landmarks` runs the rules as named stages, in order: the profile (the
section with Z = 0), the nose on it, the head top, the chin, the neck start and head box,
the side extremes, the feature curvature, the eye corners, the lips, the mouth corners
and the alar points. The rules on the profile are in :mod:`.profile`, those on the
surface in :mod:`.features`; docs/landmarks.md states each rule and why it holds. A rule
without a candidate falls back to a proportional guess with a low confidence and says so
in ``rule``; when the profile or the nose cannot be found at all, :class:`MeshError`
asks for the landmarks by hand.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import validate_mesh
from anatomorph.tasks.target.landmarks.features import (
    ALAR_RULE, _alar, _alar_multipie, _eye_corners, _eye_corners_from_fill, _fill_faces, _mouth_corners)
from anatomorph.tasks.target.landmarks.landmark import HAND_HINT, LANDMARK_NAMES, Landmark, _lm
from anatomorph.tasks.target.landmarks.profile import (
    BRIDGE_BELOW_SELLION, CHIN_DIR, CHIN_FRONT, CHIN_MAX_DROP, CHIN_NORMAL_Y, CHIN_TURN, LIP_CAMERA,
    LIP_FALLBACK_OFFSET, LIP_OPEN_MAX_GAP, NECK_DROP, _chin_refine, _front_at_height, _nose_from_seeds,
    _nose_on_profile, _Profile, _stomion, _visible_2d, profile_loops)

__all__ = ["Landmark", "LANDMARK_NAMES", "detect_landmarks", "profile_loops", "HAND_HINT"]


class Nose(NamedTuple):
    """The nose on the profile: sample indices of tip, sellion and subnasale, the profile
    direction that walks up, and the three points."""

    it: int
    ib: int
    isub: int
    up: int
    tip: np.ndarray
    bridge: np.ndarray
    subn: np.ndarray


class Lips(NamedTuple):
    """``got``: both lips found on the mouth occlusion curve; ``ylip``: the mouth's
    height (or None); ``ist``: the stomion's profile sample (or -1)."""

    got: bool
    ylip: float | None
    ist: int


def detect_landmarks(V, F, *, curvature=None, profile=None, filled=None, seeds=None):
    """Detect the 18 landmarks of §6 on a head in the canonical frame.

    Parameters
    ----------
    V : (n, 3) float64
        Vertices, canonical frame (metres at template size, +X forward, +Y up, +Z right).
    F : (m, 3) int64
        Triangles (cleaned: outer shell, closed, outward).
    curvature : tasks.target.curvature.core.Curvature, optional
        Per-vertex ``abs_sum`` and ``normal``; computed with the 5 mm stencil when absent.
    profile : (k, 3) float64, optional
        Ordered closed profile polyline on Z = 0 (orient's); computed when absent.
    filled : (m,) bool or "guess", optional
        Triangles added by hole filling (``clean``'s ``orig_fid == -1``): an eye opening
        closed by the filler gives the eye corners (its rim's ends). ``"guess"``: find such
        triangles from the geometry (:func:`.features._fill_faces`; less reliable). None: no
        rule.
    seeds : dict, optional
        Name -> (3,) canonical points of a face detector (``nose_tip``, ``nose_bridge``,
        ``subnasale``): where the profile rule finds no nose, the profile points nearest
        to them stand in for its tip, sellion and base (:func:`.profile._nose_from_seeds`).

    Returns
    -------
    dict str -> Landmark
        The 18 :data:`LANDMARK_NAMES`, positions in the canonical frame.

    Raises
    ------
    MeshError
        Malformed arrays, no profile curve, or no nose on it.
    """
    V, F = validate_mesh(V, F, name="landmarks")
    prof = _profile(V, F, profile)
    used = np.unique(F)
    Vu = V[used]
    out: dict[str, Landmark] = {}
    nose = _nose(prof, np.ptp(Vu[:, 1]), seeds, out)
    _head_top(prof, out)
    ic, chin = _chin(prof, Vu, nose, out)
    D = _neck_and_head_box(V, F, used, chin, out)
    _side_extremes(V, used, chin, out)
    curvature, ks, front = _feature_curvature(V, F, used, curvature)
    _eyes(V, F, ks, front, curvature, nose.bridge, D, filled, out)
    lips = _lips(prof, nose, ic, chin, out)
    _mouth(V, F, ks, front, prof, nose, chin, D, lips, out)
    if ALAR_RULE == "multipie":
        _alar_multipie(V, F, out, nose.subn)
    else:
        _alar(V, F, out, nose.tip, prof, chin)
    return {k: out[k] for k in LANDMARK_NAMES}


def _profile(V, F, profile) -> _Profile:
    """The profile: orient's polyline when given, else the longest closed loop of the
    section with Z = 0; at least 5 cm high (else no head)."""
    if profile is not None:
        Q = np.asarray(profile, dtype=np.float64)
        if Q.ndim != 2 or Q.shape[1] != 3 or len(Q) < 8:
            raise MeshError("landmarks: profile must be a (k, 3) polyline; " + HAND_HINT)
        closed = True
    else:
        loops = profile_loops(V, F)
        if not loops:
            raise MeshError("no profile curve: the mesh does not cross the symmetry plane "
                            "Z = 0; " + HAND_HINT)
        Q, closed = loops[0]
    if np.ptp(Q[:, 1]) < 0.05:
        raise MeshError("profile curve too short for a head (under 5 cm high); " + HAND_HINT)
    return _Profile(Q, closed)


def _nose(prof, head_h, seeds, out) -> Nose:
    """Nose tip, nose bridge and subnasale on the profile; where the profile shows no
    nose shape, the face detector's nose points seed it (lower confidence)."""
    try:
        it, ib, isub, up = _nose_on_profile(prof, head_h)
        seeded = False
    except MeshError:
        got = _nose_from_seeds(prof, seeds)
        if got is None:
            raise
        it, ib, isub, up = got
        seeded = True
    tip = prof.pt3(it)
    out["nose_tip"] = _lm(tip, c=0.5 if seeded else 0.9,
                          rule="profile point nearest the face detector's nose tip (no nose "
                          "shape found on the profile)" if seeded else
                          "profile: forward-most X maximum with a nose shape")
    bridge = prof.pt3(ib)  # sellion: the eye box is placed at it
    ids_b = prof.walk(ib, -up, BRIDGE_BELOW_SELLION)
    out["nose_bridge"] = _lm(prof.pt3(ids_b[-1]) if len(ids_b) else bridge, c=0.85,
                             rule="profile: first X minimum above the tip (sellion), then "
                             f"{BRIDGE_BELOW_SELLION * 1000:g} mm down the dorsum (Multi-PIE 27)")
    subn = prof.pt3(isub)
    out["subnasale"] = _lm(subn, c=0.85, rule="profile: first X minimum below the tip")
    return Nose(it, ib, isub, up, tip, bridge, subn)


def _head_top(prof, out) -> None:
    """Orthographic front view: the highest profile point is the first one seen."""
    iht = int(np.argmax(prof.P[:, 1]))
    out["head_top"] = _lm(prof.pt3(iht), c=0.9,
                          rule="profile: first visible point from the front, top down")


def _chin(prof, Vu, nose: Nose, out):
    """(profile sample, point) of the chin: downward-facing profile points in the forward
    part of the head box, seen from front-below, farthest along the front-down direction,
    then refined by the submental tangent; a proportional guess when there are none."""
    tip, subn = nose.tip, nose.subn
    below = np.arange(prof.n)
    box_lo = Vu.min(axis=0)
    box_hi = Vu.max(axis=0)
    xfront = box_hi[0] - CHIN_FRONT * (box_hi[0] - box_lo[0])
    ids = below[(prof.P[below, 1] < subn[1] - 0.02) & (prof.P[below, 0] > xfront)
                & (prof.N[below, 1] < CHIN_NORMAL_Y) & (prof.P[below, 1] > tip[1] - CHIN_MAX_DROP)]
    if len(ids):  # seen from far in front-below (not inside the mouth)
        far = np.array([1.0, -1.0]) / np.sqrt(2.0)
        ids = ids[_visible_2d(prof, ids, None, direction=far)]
    if len(ids):
        ic = ids[np.argmax(prof.P[ids] @ CHIN_DIR)]
        rule = "farthest along the front-down direction"
        ic2, th = _chin_refine(prof, ids, ic, -nose.up)
        if th is not None:
            ic = ic2
            rule = (f"{CHIN_TURN:.2f} of the turn from the face front to the submental "
                    f"tangent ({np.degrees(th):.0f} deg)")
        chin = prof.pt3(ic)
        out["chin"] = _lm(chin, c=0.8, rule="profile: downward normal in the forward 30 %, "
                          + rule)
    else:
        ic = nose.isub
        chin = tip + np.array([-0.025, -0.075, 0.0])
        out["chin"] = _lm(chin, c=0.1, rule="fallback: no downward-facing front profile point; "
                          "typical offset from the nose tip")
    return ic, chin


def _neck_and_head_box(V, F, used, chin, out):
    """The neck start (front-most profile point NECK_DROP below the chin) and the size
    of the head box above it, which scales the eye and mouth boxes."""
    p = _front_at_height(V, F, chin[1] - NECK_DROP)
    if p is None:
        out["neck_start"] = _lm(chin - [0.0, NECK_DROP, 0.0], c=0.1,
                                rule="fallback: profile ends above; 0.02 straight below the chin")
    else:
        out["neck_start"] = _lm(p, c=0.9, rule="profile: front-most point 0.02 below the chin")
    head = used[V[used, 1] > chin[1] - NECK_DROP]
    Hlo, Hhi = V[head].min(axis=0), V[head].max(axis=0)
    return Hhi - Hlo


def _side_extremes(V, used, chin, out) -> None:
    above = used[V[used, 1] > chin[1]]
    il, ir = above[np.argmin(V[above, 2])], above[np.argmax(V[above, 2])]
    out["side_extreme_left"] = _lm(V[il], il, 0.9, "least Z above the chin")
    out["side_extreme_right"] = _lm(V[ir], ir, 0.9, "greatest Z above the chin")


def _feature_curvature(V, F, used, curvature):
    """(the curvature, |k1| + |k2| per vertex, the front vertices); the 5 mm stencil's
    curvature when none is given (its normals also serve the eye corners). The measure is symmetrised across
    Z = 0 (mean with the mirror-nearest vertex): the stencil walk is not exactly
    mirror-symmetric, and §6 assumes a left/right symmetric face, so a symmetric head
    gives mirror-image left/right points."""
    if curvature is None:
        from anatomorph.tasks.target.curvature.core import stencil_curvature
        curvature = stencil_curvature(V, F)
    ks = np.nan_to_num(np.asarray(curvature.abs_sum, dtype=np.float64), nan=0.0)
    from scipy.spatial import cKDTree
    _, mj = cKDTree(V[used]).query(V[used] * np.array([1.0, 1.0, -1.0]))
    ku = ks[used]
    ks = ks.copy()
    ks[used] = 0.5 * (ku + ku[mj])
    front = used[V[used, 0] > 0.0]
    if len(front) < 10:
        front = used
    return curvature, ks, front


def _eyes(V, F, ks, front, curvature, bridge, D, filled, out) -> None:
    """Eye corners from the curvature loops; then, where clean's hole filler closed an
    open eye, from the filled patch's rim (the opening itself)."""
    _eye_corners(V, F, ks, front, getattr(curvature, "normal", None), bridge, D, out)
    if isinstance(filled, str) and filled == "guess":
        fill = _fill_faces(V, F)
    else:
        fill = np.zeros(len(F), bool) if filled is None else np.asarray(filled, bool)
    if fill.shape != (len(F),):
        raise MeshError("landmarks: filled must be one bool per triangle")
    _eye_corners_from_fill(V, F, fill, bridge, D, out)


def _lips(prof, nose: Nose, ic, chin, out) -> Lips:
    """Upper and lower lip where the mouth occlusion curve (camera LIP_CAMERA) crosses
    the profile; else the stomion on the profile (closed lips seen entirely)."""
    isub, up = nose.isub, nose.up
    got = False
    ids_dn = prof.walk(isub, -up, 0.08)
    ids_up = prof.walk(ic, up, 0.08) if out["chin"].confidence > 0.2 else ids_dn[:0]
    if len(ids_dn) > 4 and len(ids_up) > 4:
        vd = _visible_2d(prof, ids_dn, LIP_CAMERA)
        vu = _visible_2d(prof, ids_up, LIP_CAMERA)
        s0 = int(np.argmax(vd)) if vd.any() else len(vd)
        hd = np.flatnonzero(~vd[s0:]) + s0
        hu = np.flatnonzero(~vu)
        if len(hd) and len(hu) and hd[0] > 0:
            iu = ids_dn[hd[0] - 1]
            # lower lip: walking up from the chin, the visible->hidden change just below the
            # upper lip (the labiomental fold gives an earlier one; the mouth slit this one)
            tr0 = np.flatnonzero(vu[:-1] & ~vu[1:])
            pu = prof.P[iu]
            c_low, rule_low = 0.7, ""
            tr = [ids_up[j] for j in tr0 if prof.P[ids_up[j], 1] < pu[1] + 0.002
                  and prof.P[ids_up[j], 0] > pu[0] - 0.012 and pu[1] - prof.P[ids_up[j], 1] < 0.02]
            if not tr:  # an open mouth: the lower lip is far below and behind the upper
                tr = [ids_up[j] for j in tr0 if prof.P[ids_up[j], 1] < pu[1] - 0.002
                      and prof.P[ids_up[j], 0] > pu[0] - 0.03
                      and pu[1] - prof.P[ids_up[j], 1] < LIP_OPEN_MAX_GAP]
                c_low, rule_low = 0.5, " (open mouth)"
            il2 = max(tr, key=lambda j: prof.P[j, 1]) if tr else -1
            if il2 >= 0 and prof.P[il2, 1] > chin[1] + 0.01:
                out["upper_lip"] = _lm(prof.pt3(iu), c=c_low, rule="mouth occlusion curve "
                                       "(camera (0.7,0,0)) on the profile: upper edge" + rule_low)
                out["lower_lip"] = _lm(prof.pt3(il2), c=c_low, rule="mouth occlusion curve "
                                       "(camera (0.7,0,0)) on the profile: lower edge" + rule_low)
                got = True
    ylip = (0.5 * (out["upper_lip"].position[1] + out["lower_lip"].position[1])
            if got else None)
    ist = -1
    if not got:  # closed lips the camera sees entirely: the stomion on the profile
        ist = _stomion(prof, isub, up, chin)
        if ist >= 0:
            ylip = float(prof.P[ist, 1])
    return Lips(got, ylip, ist)


def _mouth(V, F, ks, front, prof, nose: Nose, chin, D, lips: Lips, out) -> None:
    """Mouth corners (a narrower box at a found stomion); then the lips' fallbacks: 2 mm
    above / below the stomion, else between the mouth corners."""
    got, ylip, ist = lips
    corners = _mouth_corners(V, ks, front, nose.tip, nose.subn, chin, D, out, ylip=ylip, F=F,
                             band=(0.006, 0.006) if ist >= 0 else (0.012, 0.008))
    if not got and ist >= 0:
        mid = prof.pt3(ist)
        for nm, sg, what in (("upper_lip", 1.0, "up"), ("lower_lip", -1.0, "down")):
            pm = _front_at_height(V, F, mid[1] + sg * LIP_FALLBACK_OFFSET)
            q = pm if pm is not None else mid + [0, sg * LIP_FALLBACK_OFFSET, 0]
            out[nm] = _lm(q, c=0.3, rule="fallback: no mouth occlusion curve; profile "
                          f"stomion (X minimum between the lips), {LIP_FALLBACK_OFFSET * 1000:g} "
                          f"mm {what}")
    elif not got:
        mid = 0.5 * (corners["left"] + corners["right"])
        mid[2] = 0.0
        pm = _front_at_height(V, F, mid[1])
        if pm is not None:
            mid[0] = pm[0]
        out["upper_lip"] = _lm(mid + [0, LIP_FALLBACK_OFFSET, 0], c=0.2,
                               rule="fallback: no mouth occlusion curve; between the mouth corners, up")
        out["lower_lip"] = _lm(mid - [0, LIP_FALLBACK_OFFSET, 0], c=0.2,
                               rule="fallback: no mouth occlusion curve; between the mouth corners, down")
