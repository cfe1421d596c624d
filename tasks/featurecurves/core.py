"""Feature curves (§7, Figs. 7-9): plane-section curves bootstrapped from the landmarks and
the hard curves (eyelids) transferred from the template's 2D image.

Pure core: arrays in, arrays / plain dicts out. The curve definitions are data
(``templates/curves.json``); the same functions run on the template skin and on a target
in the canonical frame (metres, +X forward, +Y up, +Z = subject's right; left = -Z), so
both sides get curves defined the same way.

A *chain* is a polyline on a triangle mesh: ``P (k, 3)`` points and ``seg_face (k-1,)``
the face holding each segment (every segment of a plane section lies inside one face, so
every point sampled on a chain lies exactly on the mesh). Curves are resampled uniformly
in arc length; a curve is ``{"canonical", "face", "bary", "source"}``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from anatomorph.tasks.errors import MeshError
# the chains and the camera / image transfer live in their own modules; their names are
# re-exported here, where the curve steps, tests and bench scripts find them
from anatomorph.tasks.featurecurves.chains import (  # noqa: F401
    Chain, plane_section, nearest_chain, locate, _point_at, sub_chain, _reverse, walk_until,
    midline_crossing, split_midline, resample, barycentric, curve_record)
from anatomorph.tasks.featurecurves.rays import (  # noqa: F401
    CAMERA_X, project, ray_dirs, RayCaster, cast_uv, arc_resample_points, eye_line,
    correspondence_2d, transfer_hard_curves, image_grid)
from anatomorph.tasks import geometry

#: the template's hard curves (moved by the 2D image method)
EYE_CURVES = ("eye_upper_left", "eye_lower_left", "eye_upper_right", "eye_lower_right")
#: top-of-head plane: this far (canonical m) behind the mean X of the outer eye corners:
#: head_top.x - eye_outer.x of the default template, so on the template the plane is the
#: paper's X = head_top.x; on a target the eye corners place it better than the detected
#: head_top, whose highest point slides on a flat crown (bench/curves.py measures it)
TOP_HEAD_BEHIND_EYES = 0.0851
#: *the plane's place between the back of the head and the eye corners (on the default
#: template it gives the same plane as TOP_HEAD_BEHIND_EYES; on other heads it follows
#: the head's depth as well as the eye corners)
TOP_HEAD_FRACTION = 0.5127
TOP_HEAD_MAX_SHIFT = 0.015
#: lower-jaw plane: how far (canonical m) below the mouth corners' height the jaw origin
#: sits besides the width rule below; 0 = the paper's rule (a fixed drop changed the
#: result by less than the spread between heads)
JAW_ORIGIN_DROP = 0.0
#: *lower-jaw plane: the jaw origin also drops by this times the excess of the target's
#: lower-face width (:func:`lower_face_width`) over the template's (measured on the
#: template skin by :func:`build_template_curves`, stored in the template image as
#: ``lower_face_width``, so the drop is exactly 0 on the template itself). Reason: the
#: template's jaw curve carried to a head lies in a plane through the chin that rises
#: more gently than the paper's plane from the mouth corners; the slope follows the
#: jaw's shape, not the landmark heights, and a wide, square lower face has a flatter,
#: lower jaw border (bench/curves.py measures the jaw curve against HM08 ground truth)
JAW_WIDTH_DROP = 0.75
#: *the width drop is clipped to [-0.25, 0.5] x the mouth corners' height above the chin
JAW_DROP_CLIP = (-0.25, 0.5)


# ----------------------------------------------------------------------------- landmark curves
#: *nose curves: the plane passes this fraction of the alar points' drop below the nose
#: tip above them (see :func:`landmark_curves`)
NOSE_ALAR_LIFT = 0.5


def _lm(L, k):
    return np.asarray(L[k], np.float64)


def _plane3(a, b, c):
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n)
    if nn == 0:
        raise MeshError("degenerate plane (three landmarks on a line)")
    return a, n / nn


def _top_head_x(V, L):
    """X of the top-of-head plane: :data:`TOP_HEAD_FRACTION` of the way from the back of
    the head (the rearmost point 2 cm above the eyes) to the outer eye corners, kept within
    :data:`TOP_HEAD_MAX_SHIFT` of :data:`TOP_HEAD_BEHIND_EYES` behind the eye corners (a
    face-only scan's filled back is not the back of its head)."""
    eo = 0.5 * (_lm(L, "eye_outer_left")[0] + _lm(L, "eye_outer_right")[0])
    x_eye = eo - TOP_HEAD_BEHIND_EYES
    eye_y = float(np.mean([_lm(L, k)[1] for k in ("eye_inner_left", "eye_inner_right",
                                                  "eye_outer_left", "eye_outer_right")]))
    up = V[:, 1] > eye_y + 0.02
    if not up.any():
        return x_eye
    back = float(V[up, 0].min())
    x = back + TOP_HEAD_FRACTION * (eo - back)
    return float(np.clip(x, x_eye - TOP_HEAD_MAX_SHIFT, x_eye + TOP_HEAD_MAX_SHIFT))


def section_curves(V, F, L, *, defs=None, mouth_lift=0.15, width_ref=None):
    """The landmark-bootstrapped curves (§7) as chains: ``{name: Chain}``; a curve that is
    not found is absent, ``warnings {name: reason}`` says why.

    Parameters
    ----------
    V : (n, 3) float64 canonical frame; F : (m, 3) int64
    L : {landmark name: (3,)} canonical positions
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    out, warn = {}, {}
    scale = float(np.linalg.norm(V.max(0) - V.min(0)))
    need = ("head_top", "nose_bridge", "nose_tip", "subnasale", "upper_lip", "lower_lip", "chin",
            "neck_start", "eye_inner_left", "eye_inner_right", "eye_outer_left", "eye_outer_right",
            "mouth_corner_left", "mouth_corner_right", "alar_left", "alar_right")
    missing = [k for k in need if k not in L]
    if missing:
        raise MeshError(f"landmarks missing: {', '.join(missing)}")
    # profile segments
    prof = nearest_chain(plane_section(V, F, np.zeros(3), np.array([0.0, 0.0, 1.0])), _lm(L, "nose_tip"))
    segs = (("profile_forehead", "head_top", "nose_bridge"), ("profile_nose", "nose_bridge", "nose_tip"),
            ("profile_columella", "nose_tip", "subnasale"), ("profile_upper_lip", "subnasale", "upper_lip"),
            ("profile_lower_lip", "lower_lip", "chin"), ("profile_neck", "chin", "neck_start"))
    for name, a, b in segs:
        if prof is None:
            warn[name] = "the mesh does not cross the symmetry plane Z = 0"
            continue
        sa, sb = locate(prof, _lm(L, a)), locate(prof, _lm(L, b))
        cands = []
        if prof.closed:
            cands = [sub_chain(prof, sa, sb, True), sub_chain(prof, sa, sb, False)]
        else:
            cands = [sub_chain(prof, sa, sb, sb >= sa)]
        c = min(cands, key=lambda x: x.length)
        if c.length <= 1e-9 * scale:
            warn[name] = f"{a} and {b} coincide on the profile"
            continue
        out[name] = c
    # top of head: plane x = head_top.x, above the eyes
    eye_y = float(np.mean([_lm(L, k)[1] for k in ("eye_inner_left", "eye_inner_right",
                                                  "eye_outer_left", "eye_outer_right")]))
    ht = _lm(L, "head_top")
    eye_y = eye_y + 0.1 * (ht[1] - eye_y)  # a little above the eyes: clear of the ears
    # the plane's X: TOP_HEAD_BEHIND_EYES behind the outer eye corners (= head_top.x on the
    # template); head_top itself (the highest midline point) slides along a flat crown
    xo = _top_head_x(V, L)
    _midline_pair(out, warn, V, F, "top_head", np.array([xo, 0, 0]), np.array([1.0, 0, 0]), ht,
                  lambda p: p[1] - eye_y, lambda p: p[1] - eye_y, scale)
    # lower jaw: plane through chin and the jaw origin (0, y_mouth_corner, 0), containing Z;
    # *the origin lowered on a lower face wider than the template's (JAW_WIDTH_DROP)
    ch = _lm(L, "chin")
    ymc = 0.5 * (_lm(L, "mouth_corner_left")[1] + _lm(L, "mouth_corner_right")[1])
    yo = ymc - JAW_ORIGIN_DROP - _jaw_width_drop(V, F, ch, ymc, width_ref)
    O = np.array([0.0, yo, 0.0])
    n = np.cross(ch - O, np.array([0.0, 0.0, 1.0]))
    if np.linalg.norm(n) > 0:
        n = n / np.linalg.norm(n)
        _midline_pair(out, warn, V, F, "jaw", O, n, ch, lambda p: p[0] - O[0], lambda p: p[0] - O[0], scale)
    # mouth: planes through both corners and the lip point moved off the lip line
    ml, mr = _lm(L, "mouth_corner_left"), _lm(L, "mouth_corner_right")
    lift = mouth_lift * abs(_lm(L, "subnasale")[1] - _lm(L, "upper_lip")[1])
    zl, zr = ml[2], mr[2]
    for side, key, dy in (("mouth_upper", "upper_lip", lift), ("mouth_lower", "lower_lip", -lift)):
        q = _lm(L, key) + np.array([0.0, dy, 0.0])
        try:
            p0, nrm = _plane3(ml, mr, q)
        except MeshError as e:
            warn[side + "_left"] = warn[side + "_right"] = str(e)
            continue
        _midline_pair(out, warn, V, F, side, p0, nrm, _lm(L, key),
                      lambda p, z=zl: p[2] - z, lambda p, z=zr: z - p[2], scale,
                      turn_tol=0.004 * scale, front_within=0.03 * scale)
    # nose: plane through both alar points and the nose tip; *the alar points (Multi-PIE
    # 31/35, the alar base at the subnasale's height, under the nose wings) lifted by
    # NOSE_ALAR_LIFT x their drop below the tip: a plane through them cuts the nostrils
    al, ar, tip = _lm(L, "alar_left"), _lm(L, "alar_right"), _lm(L, "nose_tip")
    lift = np.array([0.0, NOSE_ALAR_LIFT * (tip[1] - 0.5 * (al[1] + ar[1])), 0.0])
    try:
        p0, nrm = _plane3(al + lift, ar + lift, tip)
        _midline_pair(out, warn, V, F, "nose", p0, nrm, tip,
                      lambda p: p[2] - al[2], lambda p: ar[2] - p[2], scale,
                      turn_tol=0.004 * scale, front_within=0.03 * scale)
    except MeshError as e:
        warn["nose_left"] = warn["nose_right"] = str(e)
    return out, warn


def lower_face_width(V, F, chin, y_mouth) -> float | None:
    """*Width (extent in Z, m) of the front half (X > 0) of the section of the mesh with the
    horizontal plane halfway between the chin's and the mouth corners' heights; None when
    the plane misses the front of the mesh."""
    y0 = 0.5 * (float(chin[1]) + float(y_mouth))
    chs = plane_section(V, F, np.array([0.0, y0, 0.0]), np.array([0.0, 1.0, 0.0]))
    if not chs:
        return None
    P = np.concatenate([c.P for c in chs])
    P = P[P[:, 0] > 0]
    if len(P) < 2:
        return None
    return float(P[:, 2].max() - P[:, 2].min())


def _jaw_width_drop(V, F, chin, y_mouth, width_ref) -> float:
    """*How far the jaw origin drops for the lower-face width (:data:`JAW_WIDTH_DROP`) in
    excess of ``width_ref`` (the template's; None: no drop)."""
    if JAW_WIDTH_DROP == 0 or width_ref is None:
        return 0.0
    w = lower_face_width(V, F, chin, y_mouth)
    if w is None:
        return 0.0
    h = max(float(y_mouth) - float(chin[1]), 0.0)
    lo, hi = JAW_DROP_CLIP
    return float(np.clip(JAW_WIDTH_DROP * (w - float(width_ref)), lo * h, hi * h))


def _midline_pair(out, warn, V, F, base, p0, n, anchor, g_left, g_right, scale, turn_tol=None,
                  front_within=None):
    chs = plane_section(V, F, p0, n)
    ch = nearest_chain(chs, anchor)
    if front_within is not None and ch is not None:   # the chain of the front-most crossing
        best = None
        for c in chs:
            s = midline_crossing(c, anchor, front_within)
            if s is not None:
                p, _ = _point_at(c, s)
                if np.linalg.norm(p - anchor) <= front_within and (best is None or p[0] > best[0]):
                    best = (p[0], c)
        if best is not None:
            ch = best[1]
    if ch is None or np.linalg.norm(ch.P - anchor, axis=1).min() > 0.1 * scale:
        warn[base + "_left"] = warn[base + "_right"] = "its cutting plane misses the mesh near the anchor landmark"
        return
    left, right = split_midline(ch, anchor, g_left, g_right, max_len=1.5 * scale, turn_tol=turn_tol,
                                front_within=front_within)
    for side, c in (("_left", left), ("_right", right)):
        if c is None or c.length <= 1e-6 * scale:
            warn[base + side] = "the section never reaches its end condition (see templates/curves.json)"
        else:
            out[base + side] = c


def sample_curves(V, F, chains, counts, *, source="plane"):
    """Resample chains to ``counts[name]`` points; returns {name: curve record}."""
    res = {}
    for name, ch in chains.items():
        P, fc = resample(ch, int(counts[name]))
        src = "profile" if name.startswith("profile_") else source
        res[name] = curve_record(V, F, P, fc, src)
    return res


# ----------------------------------------------------------------------------- template eyes
def template_eye_curves(V, F, eyeV, eyeF, inner, outer, *, n_cols=48, n_rows=90, n_out=16,
                        cam_x: float = CAMERA_X):
    """Upper and lower eyelid margins of ONE eye of the template (§7 Fig. 8a hard curves).

    Rays from the camera over a box around the eye; the rays that reach the eyeball
    (``eyeV, eyeF``) before the skin form the eye opening; per image column its top and
    bottom ray, moved one row outward, hit the lid skin at the margin. Returns
    ``{"upper": (P (n_out,3), face (n_out,)), "lower": ...}`` on the skin, inner → outer,
    with the eye corners (landmarks, on the skin) as end points.
    """
    V = np.asarray(V, np.float64)
    nF = len(F)
    VV = np.vstack([V, eyeV])
    FF = np.vstack([F, np.asarray(eyeF) + len(V)])
    caster = RayCaster(VV, FF, keep=box_faces(VV, FF, np.vstack([inner, outer]), 0.02))
    ui, uo = project(inner, cam_x)[0], project(outer, cam_x)[0]
    w = abs(uo[0] - ui[0])
    vc = 0.5 * (ui[1] + uo[1])
    us = ui[0] + (uo[0] - ui[0]) * (np.arange(1, n_cols + 1) / (n_cols + 1))
    dv = 0.9 * w / n_rows
    vs = vc + dv * (np.arange(n_rows) - (n_rows - 1) / 2)
    UU, VV = np.meshgrid(us, vs, indexing="ij")
    face, _ = cast_uv(caster, np.stack([UU.ravel(), VV.ravel()], 1), cam_x)
    eye = (face >= nF).reshape(UU.shape)
    skin = RayCaster(V, F, keep=box_faces(V, F, np.vstack([inner, outer]), 0.02), cam_x=cam_x)
    res = {}
    for lid in ("upper", "lower"):
        uv = []
        for j in range(n_cols):
            rows = np.nonzero(eye[j])[0]
            if len(rows) == 0:
                continue
            r = rows.max() + 1 if lid == "upper" else rows.min() - 1
            if 0 <= r < n_rows and not eye[j, r]:
                uv.append([us[j], vs[r]])
        if len(uv) < 3:
            raise MeshError(f"template {lid} eyelid: the eye opening is not visible from the camera")
        uv = np.asarray(uv)
        fc, pt = cast_uv(caster, uv, cam_x)
        ok = (fc >= 0) & (fc < nF)
        P = np.vstack([inner, pt[ok], outer])
        fi = _nearest_face_ids(V, F, np.vstack([inner, outer]))
        fcs = np.r_[fi[0], fc[ok], fi[1]]
        ch = Chain(P, fcs[:-1])
        # resample: segments between hits are not on one face -> re-project onto the skin
        Q, _ = resample(ch, n_out)
        Q[0], Q[-1] = inner, outer
        fq, cq = closest_points(V, F, Q)
        # the points a target gets back: rays through their projections, on the skin
        fr, pr = skin.cast(project(cq, cam_x))
        ok = (fr >= 0) & (np.linalg.norm(np.where(np.isfinite(pr), pr, 1e9) - cq, axis=1) < 2e-3)
        cq[ok], fq[ok] = pr[ok], fr[ok]
        res[lid] = (cq, fq)
    return res


def box_faces(V, F, P, margin):
    """Faces whose centroid lies in the Y/Z box of the points ``P`` grown by ``margin``,
    in front of (larger X than) the points minus ``margin`` — what rays from the front
    camera towards those points can hit first."""
    C = V[F].mean(1)
    lo, hi = P.min(0) - margin, P.max(0) + margin
    return (C[:, 0] > lo[0]) & (C[:, 1] > lo[1]) & (C[:, 1] < hi[1]) & (C[:, 2] > lo[2]) & (C[:, 2] < hi[2])


def _nearest_face_ids(V, F, P):
    f, _ = closest_points(V, F, P)
    return f


def closest_points(V, F, P):
    """``face (k,)`` and closest points ``(k, 3)`` on the mesh."""
    _, fi, C = geometry.closest_points(V, F, np.atleast_2d(np.asarray(P, np.float64)))
    return fi, np.asarray(C, np.float64)


# ----------------------------------------------------------------------------- validation
def validate_curves(V, F, curves_json, known_names, *, max_dist=None, bary_tol=1e-3):
    """Check a (possibly user-edited) curves artifact against the mesh ``(V, F)``, in the
    frame of its ``points`` (target) — or of ``canonical`` when there are no ``points``.

    Raises ``MeshError`` naming the curve and the point index for: unknown curve name,
    fewer than 2 points, non-finite coordinates, face id out of range, bad barycentric
    coordinates, a point farther than ``max_dist`` (default 1 % of the mesh's bounding
    box diagonal) from the mesh. Returns a cleaned copy whose ``face`` / ``bary`` are
    re-derived from the points (closest point on the mesh) when they disagree with them.
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    if max_dist is None:
        max_dist = 0.01 * diag
    if not isinstance(curves_json, dict) or not isinstance(curves_json.get("curves"), dict):
        raise MeshError("curves: expected an object with a 'curves' object")
    known = set(known_names)
    out = {k: v for k, v in curves_json.items() if k != "curves"}
    out["curves"] = {}
    for name in sorted(curves_json["curves"]):
        c = curves_json["curves"][name]
        if name not in known:
            raise MeshError(f"curve '{name}': unknown curve name (known: {', '.join(sorted(known))})")
        if not isinstance(c, dict):
            raise MeshError(f"curve '{name}': expected an object")
        key = "points" if "points" in c else "canonical"
        try:
            P = np.asarray(c[key], np.float64)
        except (KeyError, TypeError, ValueError):
            raise MeshError(f"curve '{name}': '{key}' must be a list of [x, y, z] points") from None
        if P.ndim != 2 or P.shape[1] != 3:
            raise MeshError(f"curve '{name}': '{key}' must be a list of [x, y, z] points")
        if len(P) < 2:
            raise MeshError(f"curve '{name}': needs at least 2 points, has {len(P)}")
        bad = np.nonzero(~np.isfinite(P).all(1))[0]
        if len(bad):
            raise MeshError(f"curve '{name}' point {int(bad[0])}: non-finite coordinates")
        face = c.get("face")
        bary = c.get("bary")
        if face is not None:
            if len(face) != len(P):
                raise MeshError(f"curve '{name}': {len(face)} face ids for {len(P)} points")
            for i, f in enumerate(face):
                if not isinstance(f, (int, np.integer)) or isinstance(f, bool) or not 0 <= int(f) < len(F):
                    raise MeshError(f"curve '{name}' point {i}: face id {f!r} out of range "
                                    f"(the mesh has {len(F)} faces)")
        if bary is not None:
            B = np.asarray(bary, np.float64)
            if B.shape != (len(P), 3):
                raise MeshError(f"curve '{name}': 'bary' must be {len(P)} triples")
            badb = np.nonzero(~(np.isfinite(B).all(1) & (B >= -bary_tol).all(1) &
                                (np.abs(B.sum(1) - 1) <= bary_tol)))[0]
            if len(badb):
                raise MeshError(f"curve '{name}' point {int(badb[0])}: barycentric coordinates "
                                f"must be >= 0 and sum to 1")
        fi, C = closest_points(V, F, P)
        dist = np.linalg.norm(C - P, axis=1)
        far = np.nonzero(dist > max_dist)[0]
        if len(far):
            i = int(far[0])
            raise MeshError(f"curve '{name}' point {i}: {dist[i]:.4g} from the mesh "
                            f"(more than {max_dist:.4g}, 1% of its size)")
        cc = dict(c)
        if face is not None and bary is not None:
            B = np.asarray(bary, np.float64)
            fa = np.asarray(face, np.int64)
            Pb = np.einsum("kj,kjd->kd", B, V[F[fa]])
            moved = np.linalg.norm(Pb - P, axis=1) > 1e-6 * diag
        else:
            moved = np.ones(len(P), bool)
        if moved.any():
            fa = np.asarray(face if face is not None else fi, np.int64).copy()
            fa[moved] = fi[moved]
            B = np.asarray(bary, np.float64).copy() if bary is not None else np.zeros((len(P), 3))
            B[moved] = barycentric(V, F, fa[moved], C[moved])
            cc["face"], cc["bary"] = [int(x) for x in fa], B.tolist()
        out["curves"][name] = cc
    return out


# ----------------------------------------------------------------------------- template / target
#: landmarks each curve is built from (its confidence is their minimum)
CURVE_LANDMARKS = {
    "profile_forehead": ("head_top", "nose_bridge"), "profile_nose": ("nose_bridge", "nose_tip"),
    "profile_columella": ("nose_tip", "subnasale"), "profile_upper_lip": ("subnasale", "upper_lip"),
    "profile_lower_lip": ("lower_lip", "chin"), "profile_neck": ("chin", "neck_start"),
    "top_head_left": ("head_top", "eye_inner_left", "eye_outer_left"),
    "top_head_right": ("head_top", "eye_inner_right", "eye_outer_right"),
    "jaw_left": ("chin", "mouth_corner_left"), "jaw_right": ("chin", "mouth_corner_right"),
    "mouth_upper_left": ("upper_lip", "mouth_corner_left", "subnasale"),
    "mouth_upper_right": ("upper_lip", "mouth_corner_right", "subnasale"),
    "mouth_lower_left": ("lower_lip", "mouth_corner_left", "subnasale"),
    "mouth_lower_right": ("lower_lip", "mouth_corner_right", "subnasale"),
    "nose_left": ("nose_tip", "alar_left"), "nose_right": ("nose_tip", "alar_right"),
    "eye_upper_left": ("eye_inner_left", "eye_outer_left"), "eye_lower_left": ("eye_inner_left", "eye_outer_left"),
    "eye_upper_right": ("eye_inner_right", "eye_outer_right"),
    "eye_lower_right": ("eye_inner_right", "eye_outer_right"),
}
CURVE_NAMES = tuple(CURVE_LANDMARKS)


def _mirror_curve(V, F, rec, face_mirror):
    P = np.asarray(rec["canonical"]) * np.array([1.0, 1.0, -1.0])
    fm = np.asarray(face_mirror, np.int64)[np.asarray(rec["face"], np.int64)]
    return curve_record(V, F, P, fm, rec["source"])


def build_template_curves(V, F, L, eyeV, eyeF, face_mirror, defs):
    """Template curves (every name of :data:`CURVE_NAMES`), 2D image data and the cached
    image Poisson system.

    Parameters
    ----------
    V, F : template skin (canonical); L : {name: (3,)} template landmarks
    eyeV, eyeF : the template's left eyeball (the opening seen from the camera)
    face_mirror : (m,) int64 — mirrored face of each face (the right eye = mirrored left)
    defs : parsed templates/curves.json
    Returns ``(curves {name: record}, image dict (JSON-able), ImageSystem, warnings)``.
    """
    from anatomorph.tasks.poisson import image2d
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    sp = float(defs.get("spacing_mm", 2.0)) * 1e-3
    chains, warn = section_curves(V, F, L)  # no width reference: the template's own jaw plane
    ymc = 0.5 * (L["mouth_corner_left"][1] + L["mouth_corner_right"][1])
    width = lower_face_width(V, F, L["chin"], ymc)
    if warn:
        raise MeshError("template curves not found: " + "; ".join(f"{k}: {v}" for k, v in sorted(warn.items())))
    counts = {k: max(3, int(round(c.length / sp)) + 1) for k, c in chains.items()}
    curves = sample_curves(V, F, chains, counts)
    eyes = template_eye_curves(V, F, eyeV, eyeF, L["eye_inner_left"], L["eye_outer_left"])
    for lid in ("upper", "lower"):
        Q, fq = eyes[lid]
        rec = curve_record(V, F, Q, fq, "image2d")
        curves[f"eye_{lid}_left"] = rec
        curves[f"eye_{lid}_right"] = _mirror_curve(V, F, rec, face_mirror)
    im = defs.get("image2d", {})
    cam_x = float(im.get("camera", [CAMERA_X])[0])
    names = list(im.get("correspondence_curves", []))
    ccounts = {k: len(curves[k]["canonical"]) for k in names if k in curves}
    ccounts.update({k: 9 for k in names if k.startswith("eye_line_")})
    corr = correspondence_2d({k: np.asarray(v["canonical"]) for k, v in curves.items()}, L, names, ccounts, cam_x)
    hard = {k: project(np.asarray(curves[k]["canonical"]), cam_x) for k in EYE_CURVES}
    origin, h, shape = image_grid(list(corr.values()) + list(hard.values()),
                                  spacing=float(im.get("grid_spacing", 0.0015)),
                                  margin=float(im.get("margin", 0.01)))
    system = image2d.build_image_system([corr[k] for k in names], origin=origin, spacing=h, shape=shape)
    image = {"camera": [cam_x, 0.0, 0.0], "correspondence_names": names, "counts": ccounts,
             "correspondence": {k: v.tolist() for k, v in corr.items()},
             "hard": {k: v.tolist() for k, v in hard.items()},
             "grid": {"origin": origin.tolist(), "spacing": h, "shape": [int(x) for x in shape]},
             "lower_face_width": width}
    return curves, image, system, {}


def detect_curves(V, F, L, tpl_curves, image, system=None, *, confidence=None, min_hit=0.6,
                  length_ratio=(0.4, 2.5)):
    """Target curves in the canonical frame (same definitions as the template).

    Parameters
    ----------
    V, F : target head in the canonical frame (template size)
    L : {landmark: (3,)} canonical landmarks; confidence : {landmark: float} or None
    tpl_curves : {name: record} the template's curves (point counts are copied)
    image : the template image dict; system : its cached ImageSystem (used when every
        correspondence curve was found; else a system for the curves found is built)
    length_ratio : a curve whose length (canonical, template size) is outside this range
        times the template curve's is omitted with a warning
    Returns ``(curves {name: record}, report {name: {...}}, warnings {name: reason},
    transfer {"moved_uv", "target_corr"} for the Fig. 8 preview)``.
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    conf = confidence or {}
    chains, warn = section_curves(V, F, L, width_ref=image.get("lower_face_width"))
    counts = {k: len(tpl_curves[k]["canonical"]) for k in chains if k in tpl_curves}
    curves = sample_curves(V, F, {k: c for k, c in chains.items() if k in counts}, counts)
    cam_x = float(image["camera"][0])
    names = list(image["correspondence_names"])
    tpl_corr = {k: np.asarray(v, np.float64) for k, v in image["correspondence"].items()}
    tgt_corr = correspondence_2d({k: np.asarray(v["canonical"]) for k, v in curves.items()}, L, names,
                                 image["counts"], cam_x)
    have = [k for k in names if k in tgt_corr]
    sysu = system if (system is not None and len(have) == len(names)) else None
    g = image["grid"]
    eyeP = np.array([L[k] for k in ("eye_inner_left", "eye_outer_left", "eye_inner_right", "eye_outer_right")])
    caster = RayCaster(V, F, keep=box_faces(V, F, eyeP, 0.03), cam_x=cam_x)
    hard = {k: np.asarray(v, np.float64) for k, v in image["hard"].items()}
    moved, w2 = transfer_hard_curves(sysu, {k: tpl_corr[k] for k in have}, tgt_corr, hard, caster,
                                     cam_x=cam_x, grid=(np.asarray(g["origin"]), g["spacing"], g["shape"]),
                                     min_hit=min_hit)
    warn.update(w2)
    frac = {}
    for nm, (P, fc, fr, _) in moved.items():
        curves[nm] = curve_record(V, F, P, fc, "image2d")
        frac[nm] = fr
    def _len(P):
        P = np.asarray(P)
        return float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())

    lo, hi = length_ratio
    for nm in sorted(curves):  # sanity: a curve far longer/shorter than the template's is wrong
        if nm in tpl_curves and nm not in warn:
            r = _len(curves[nm]["canonical"]) / max(_len(tpl_curves[nm]["canonical"]), 1e-12)
            if not lo <= r <= hi:
                warn[nm] = (f"its length is {r:.2f} x the template's (accepted: {lo}-{hi}); "
                            f"check the landmarks it is built from: {', '.join(CURVE_LANDMARKS.get(nm, ()))}")
    report = {}
    for nm in sorted(curves):
        if nm in warn:
            continue
        P = np.asarray(curves[nm]["canonical"])
        c = min([float(conf.get(k, 1.0)) for k in CURVE_LANDMARKS.get(nm, ())] or [1.0])
        report[nm] = {"points": len(P), "length_canonical_m": float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum()),
                      "source": curves[nm]["source"], "confidence": round(c * frac.get(nm, 1.0), 4)}
    for nm, why in sorted(warn.items()):
        curves.pop(nm, None)
    return curves, report, warn, {"moved_uv": {k: v[3].tolist() for k, v in moved.items()},
                                  "target_corr": {k: v.tolist() for k, v in tgt_corr.items()}}


def image_system_from_arrays(d: dict):
    """The template's ImageSystem from its stored NPZ arrays (scalars come back as (1,))."""
    from anatomorph.tasks.poisson.image2d import ImageSystem
    d = dict(d)
    for k in ("h", "n_crossings", "K_method"):
        a = np.asarray(d[k])
        if a.size == 1:
            d[k] = a.reshape(())
    return ImageSystem.from_arrays(d)
