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

#: the template's hard curves (moved by the 2D image method)
EYE_CURVES = ("eye_upper_left", "eye_lower_left", "eye_upper_right", "eye_lower_right")
CAMERA_X = 1.0
#: top-of-head plane: this far (canonical m) behind the mean X of the outer eye corners.
#: 0.0851 = head_top.x - eye_outer.x of the default template (anny 0.6.2 HM08, refined), so
#: on the template the plane is the paper's X = head_top.x; on 12 HM08 heads the vertices of
#: the template's curve lie 84.8 +- 3.0 mm behind the eye corners but 11.7 mm (mean) behind
#: the detected head_top (bench/curves.py; the highest point slides on a flat crown).
TOP_HEAD_BEHIND_EYES = 0.0851
#: *the plane's place between the back of the head and the eye corners: 0.5127 on the
#: default template (where it gives the same plane as TOP_HEAD_BEHIND_EYES); on 16 HM08
#: heads the template curve's mean X is predicted with a residual of 2.7 mm this way
#: against 3.2 mm by the eye corners alone
TOP_HEAD_FRACTION = 0.5127
TOP_HEAD_MAX_SHIFT = 0.015
#: lower-jaw plane: how far (canonical m) below the mouth corners' height the jaw origin
#: sits besides the width rule below; 0 = the paper's rule. (A fixed drop, or tying its X
#: to the chin, changed the median distance to the HM08 ground truth by less than the
#: spread between heads: 6.5 -> 5.1 mm on seeds 2000-2011.)
JAW_ORIGIN_DROP = 0.0
#: *lower-jaw plane: the jaw origin also drops by this times the excess of the target's
#: lower-face width (:func:`lower_face_width`) over the template's (measured on the
#: template skin by :func:`build_template_curves`, stored in the template image as
#: ``lower_face_width``, so the drop is exactly 0 on the template itself). Reason (bench/curves.py, 30 HM08 heads, seeds 1000-1029):
#: the template's jaw curve carried to a head by vertex correspondence is planar to ~1 mm
#: in a plane containing Z through the chin (best such plane: 1.05 mm median residual), but
#: that plane rises more gently than the paper's (slope 0.27 +- 0.13 against 0.48 from the
#: mouth corners; the template's own 0.52); the error sits in the back two thirds of the
#: curve (our curve 5-10 mm above), not at the chin. The slope follows the jaw's shape, not
#: the landmark heights: correlation with gender -0.70, head fat -0.49, the lower-face
#: width -0.47, every landmark height or depth |r| <= 0.6 and no pair of them predicting it
#: (leave-one-out sd 0.10-0.12 against 0.126); a wide, square lower face has a flatter,
#: lower jaw border. Same rule on the template (drop 0 there, so the template's curve and
#: the ground truth are unchanged) and on a target: jaw median 5.3 -> 2.7 mm on seeds
#: 1000-1029 and 5.7 -> 2.5 mm on the independent seeds 2000-2029 (0.6 / 0.9: 3.1 / 2.5
#: and 2.4 / 2.7 mm).
JAW_WIDTH_DROP = 0.75
#: *the width drop is clipped to [-0.25, 0.5] x the mouth corners' height above the chin
JAW_DROP_CLIP = (-0.25, 0.5)


# ----------------------------------------------------------------------------- chains
@dataclasses.dataclass
class Chain:
    P: np.ndarray          # (k, 3)
    seg_face: np.ndarray   # (k-1,)
    closed: bool = False

    @property
    def cum(self) -> np.ndarray:
        return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(self.P, axis=0), axis=1))]

    @property
    def length(self) -> float:
        return float(self.cum[-1])


def plane_section(V, F, p0, n) -> list[Chain]:
    """Chains of the section of the mesh ``(V, F)`` with the plane through ``p0`` with normal ``n``.

    A vertex with signed distance exactly 0 counts as positive (a consistent rule: the
    section stays a set of manifold chains on a manifold mesh). Closed loops repeat their
    first point at the end.
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    n = np.asarray(n, np.float64)
    d = (V - np.asarray(p0, np.float64)) @ n
    pos = d >= 0
    E = np.stack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]], 1)      # (m, 3, 2)
    cross = pos[E[:, :, 0]] != pos[E[:, :, 1]]                        # (m, 3)
    fm = np.nonzero(cross.sum(1) == 2)[0]
    if len(fm) == 0:
        return []
    Ek = np.sort(E[fm], axis=2)                                      # (q, 3, 2)
    cr = cross[fm]
    eds = Ek[cr].reshape(-1, 2, 2)                                   # two crossing edges/face
    flat = eds.reshape(-1, 2)
    uniq, inv = np.unique(flat, axis=0, return_inverse=True)
    inv = inv.reshape(-1, 2)
    a, b = uniq[:, 0], uniq[:, 1]
    t = d[a] / (d[a] - d[b])
    X = V[a] + t[:, None] * (V[b] - V[a])
    nn = len(uniq)
    # adjacency: node -> up to two (neighbour, face)
    nb = [[] for _ in range(nn)]
    for (i, j), f in zip(inv.tolist(), fm.tolist()):
        nb[i].append((j, f))
        nb[j].append((i, f))
    used = np.zeros(len(fm), bool)
    face_slot = {f: k for k, f in enumerate(fm.tolist())}
    chains = []
    deg = np.array([len(x) for x in nb])
    starts = list(np.nonzero(deg == 1)[0]) + list(range(nn))
    for s in starts:
        if all(used[face_slot[f]] for _, f in nb[s]):
            continue
        pts, fcs = [s], []
        cur = s
        while True:
            nxt = None
            for j, f in nb[cur]:
                if not used[face_slot[f]]:
                    nxt = (j, f)
                    break
            if nxt is None:
                break
            used[face_slot[nxt[1]]] = True
            pts.append(nxt[0])
            fcs.append(nxt[1])
            cur = nxt[0]
            if cur == s:
                break
        if len(pts) >= 2:
            chains.append(Chain(X[pts], np.asarray(fcs, np.int64), closed=(pts[-1] == pts[0])))
    return chains


def nearest_chain(chains, q) -> Chain | None:
    """The chain passing closest to the point ``q``."""
    if not chains:
        return None
    q = np.asarray(q, np.float64)
    return min(chains, key=lambda c: float(np.linalg.norm(c.P - q, axis=1).min()))


def locate(ch: Chain, q) -> float:
    """Arc length of the point of the chain nearest to ``q``."""
    q = np.asarray(q, np.float64)
    A, B = ch.P[:-1], ch.P[1:]
    D = B - A
    L2 = (D * D).sum(1)
    t = np.clip(((q - A) * D).sum(1) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    dist = np.linalg.norm(A + t[:, None] * D - q, axis=1)
    i = int(np.argmin(dist))
    return float(ch.cum[i] + t[i] * np.sqrt(L2[i]))


def _point_at(ch: Chain, s: float):
    cum = ch.cum
    i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(ch.P) - 2))
    L = cum[i + 1] - cum[i]
    t = 0.0 if L <= 0 else float(np.clip((s - cum[i]) / L, 0.0, 1.0))
    return ch.P[i] + t * (ch.P[i + 1] - ch.P[i]), i


def sub_chain(ch: Chain, s0: float, s1: float, forward: bool) -> Chain:
    """The piece of ``ch`` from arc length ``s0`` to ``s1`` walking forward (increasing arc
    length; wrapping round a closed chain, where ``s1`` may also exceed the length) or
    backward."""
    L = ch.length
    if not forward:
        return sub_chain(_reverse(ch), L - s0, L - s1, True)
    if s1 < s0:
        if not ch.closed:
            raise MeshError("cannot walk backwards on an open chain")
        s1 = s1 + L
    P, Fs = ch.P, ch.seg_face
    if ch.closed:  # unrolled twice
        P = np.vstack([ch.P, ch.P[1:]])
        Fs = np.r_[ch.seg_face, ch.seg_face]
    tmp = Chain(P, Fs)
    p0, i0 = _point_at(tmp, s0)
    p1, i1 = _point_at(tmp, s1)
    pts = [p0] + [P[k] for k in range(i0 + 1, i1 + 1)] + [p1]
    fcs = [Fs[k] for k in range(i0, i1 + 1)]
    return Chain(np.asarray(pts), np.asarray(fcs, np.int64))


def _reverse(ch: Chain) -> Chain:
    return Chain(ch.P[::-1].copy(), ch.seg_face[::-1].copy(), ch.closed)


def walk_until(ch: Chain, s0: float, forward: bool, g, max_len: float,
               turn_tol: float | None = None) -> Chain | None:
    """From arc length ``s0`` walk along ``ch`` until the scalar function ``g`` of the point
    becomes negative (the end point is interpolated to ``g = 0``); ``None`` when the chain
    ends (open), comes back round (closed), or ``max_len`` is walked first.

    With ``turn_tol``: ``g`` measures the distance still to go (decreasing along the way);
    when it rises again by more than ``turn_tol`` above its running minimum before
    reaching 0 (the section turns back, e.g. into the mouth slit before the corner), the
    walk ends at that minimum."""
    L = ch.length
    if not forward:
        ch, s0 = _reverse(ch), L - s0
    span = (L * (1 - 1e-9)) if ch.closed else (L - s0)
    span = min(span, max_len)
    if span <= 0:
        return None
    piece = sub_chain(ch, s0, s0 + span, True)
    gv = np.array([g(p) for p in piece.P])
    bad = np.nonzero(gv < 0)[0]
    bad = bad[bad > 0]
    if turn_tol is not None:
        run = np.minimum.accumulate(gv)
        back = np.nonzero(gv > run + turn_tol)[0]
        if len(back) and (len(bad) == 0 or back[0] < bad[0]):
            k = int(np.argmin(gv[: back[0]]))
            if k == 0:
                return None
            return Chain(piece.P[: k + 1].copy(), piece.seg_face[:k].copy())
    if len(bad) == 0:
        return None
    k = int(bad[0])
    a, b = gv[k - 1], gv[k]
    t = a / (a - b) if a != b else 0.0
    pe = piece.P[k - 1] + t * (piece.P[k] - piece.P[k - 1])
    return Chain(np.vstack([piece.P[:k], pe[None]]), piece.seg_face[:k].copy())


def midline_crossing(ch: Chain, anchor, front_within: float | None = None) -> float | None:
    """Arc length of the crossing of Z = 0 by ``ch`` nearest to ``anchor`` (with
    ``front_within``: the front-most (largest X) crossing within that distance of the
    anchor, so a lip curve starts on the outer lip, not inside the mouth slit)."""
    z = ch.P[:, 2]
    cum = ch.cum
    best, bs = np.inf, None
    if front_within is not None:
        cands = []
        for i in range(len(z) - 1):
            if (z[i] >= 0) != (z[i + 1] >= 0) or z[i] == 0:
                t = 0.0 if z[i] == z[i + 1] else z[i] / (z[i] - z[i + 1])
                p = ch.P[i] + t * (ch.P[i + 1] - ch.P[i])
                if np.linalg.norm(p - anchor) <= front_within:
                    cands.append((-p[0], float(cum[i] + t * (cum[i + 1] - cum[i]))))
        if cands:
            return min(cands)[1]
    for i in range(len(z) - 1):
        if (z[i] >= 0) != (z[i + 1] >= 0) or z[i] == 0:
            t = 0.0 if z[i] == z[i + 1] else z[i] / (z[i] - z[i + 1])
            p = ch.P[i] + t * (ch.P[i + 1] - ch.P[i])
            dd = np.linalg.norm(p - anchor)
            if dd < best:
                best, bs = dd, float(cum[i] + t * (cum[i + 1] - cum[i]))
    return bs


def split_midline(ch: Chain, anchor, g_left, g_right, *, max_len=0.4, turn_tol=None, front_within=None):
    """Two chains from the midline crossing nearest ``anchor``: towards -Z (left) until
    ``g_left < 0`` and towards +Z (right) until ``g_right < 0``; each may be ``None``."""
    s = midline_crossing(ch, anchor, front_within)
    if s is None:
        return None, None
    L = ch.length
    h = min(1e-4, 0.01 * L)
    ahead, _ = _point_at(ch, min(s + h, L) if not ch.closed else (s + h) % L)
    fwd_is_left = ahead[2] < 0
    left = walk_until(ch, s, fwd_is_left, g_left, max_len, turn_tol)
    right = walk_until(ch, s, not fwd_is_left, g_right, max_len, turn_tol)
    return left, right


def resample(ch: Chain, n: int):
    """``n`` points uniform in arc length: ``P (n, 3)`` and their faces ``(n,)``."""
    cum = ch.cum
    L = cum[-1]
    s = np.linspace(0.0, L, n)
    P, Fc = [], []
    for si in s:
        p, i = _point_at(ch, si)
        P.append(p)
        Fc.append(ch.seg_face[i])
    return np.asarray(P), np.asarray(Fc, np.int64)


def barycentric(V, F, face, P):
    """Barycentric coordinates of ``P (k, 3)`` in faces ``face (k,)`` (clipped, normalised)."""
    A, B, C = (V[F[face, j]] for j in range(3))
    v0, v1, v2 = B - A, C - A, P - A
    d00 = (v0 * v0).sum(1); d01 = (v0 * v1).sum(1); d11 = (v1 * v1).sum(1)
    d20 = (v2 * v0).sum(1); d21 = (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 0, den, 1.0)
    b1 = (d11 * d20 - d01 * d21) / den
    b2 = (d00 * d21 - d01 * d20) / den
    W = np.clip(np.stack([1 - b1 - b2, b1, b2], 1), 0.0, None)
    return W / np.maximum(W.sum(1, keepdims=True), 1e-300)


def curve_record(V, F, P, face, source):
    W = barycentric(V, F, face, P)
    return {"canonical": np.asarray(P, np.float64).tolist(), "face": [int(f) for f in face],
            "bary": W.tolist(), "source": source}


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


# ----------------------------------------------------------------------------- camera / rays
def project(P, cam_x: float = CAMERA_X):
    """Perspective image coordinates from the camera at (cam_x, 0, 0) looking along -X:
    ``(u, v) = (z, y) / (cam_x - x)``."""
    P = np.atleast_2d(np.asarray(P, np.float64))
    w = cam_x - P[:, 0]
    return np.stack([P[:, 2] / w, P[:, 1] / w], 1)


def ray_dirs(uv, cam_x: float = CAMERA_X):
    uv = np.atleast_2d(uv)
    D = np.stack([-np.ones(len(uv)), uv[:, 1], uv[:, 0]], 1)
    return D / np.linalg.norm(D, axis=1, keepdims=True)


class RayCaster:
    """First hits of the rays from the camera at ``(cam_x, 0, 0)`` on a triangle mesh.

    Every ray starts at the camera, so a ray through image point ``uv`` can only hit a
    triangle whose projection contains ``uv``: triangles are bucketed by their projected
    bounding boxes on a uniform image grid, and only the (ray, triangle) pairs of the
    ray's bucket are tested (Möller-Trumbore), the nearest hit kept.
    """

    def __init__(self, V, F, keep=None, *, cam_x: float = CAMERA_X, cells: int = 256):
        self.V = np.asarray(V, np.float64)
        self.F = np.asarray(F, np.int64)
        self.cam = np.array([cam_x, 0.0, 0.0])
        sel = np.ones(len(self.F), bool) if keep is None else np.asarray(keep, bool).copy()
        sel &= (self.V[self.F][:, :, 0] < cam_x - 1e-9).all(1)
        self.fid = np.nonzero(sel)[0]
        if len(self.fid) == 0:
            raise MeshError("no triangles in front of the camera to cast rays on")
        T = self.V[self.F[self.fid]]
        self.A, self.E1, self.E2 = T[:, 0], T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]
        UV = project(T.reshape(-1, 3), cam_x).reshape(-1, 3, 2)
        lo, hi = UV.min(1), UV.max(1)
        self.lo = lo.min(0)
        ext = np.maximum(hi.max(0) - self.lo, 1e-12)
        self.h = float(ext.max() / cells)
        self.n = np.ceil(ext / self.h).astype(np.int64) + 1
        c0 = np.floor((lo - self.lo) / self.h).astype(np.int64)
        c1 = np.floor((hi - self.lo) / self.h).astype(np.int64)
        cnt = (c1 - c0 + 1).prod(1)
        tri = np.repeat(np.arange(len(T)), cnt)
        loc = np.arange(len(tri)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        w = (c1 - c0 + 1)[tri, 1]
        ci = c0[tri, 0] + loc // w
        cj = c0[tri, 1] + loc % w
        cell = ci * self.n[1] + cj
        order = np.argsort(cell, kind="stable")
        self.cell_tri = tri[order]
        self.start = np.searchsorted(cell[order], np.arange(self.n[0] * self.n[1] + 1))

    def cast(self, uv):
        """``face (k,)`` (-1 = miss) and ``point (k, 3)`` (NaN = miss) for image points ``uv (k, 2)``."""
        uv = np.atleast_2d(np.asarray(uv, np.float64))
        k = len(uv)
        face = np.full(k, -1, np.int64)
        pt = np.full((k, 3), np.nan)
        c = np.floor((uv - self.lo) / self.h).astype(np.int64)
        inside = np.isfinite(uv).all(1) & (c >= 0).all(1) & (c < self.n).all(1)
        rid = np.nonzero(inside)[0]
        if len(rid) == 0:
            return face, pt
        cell = c[rid, 0] * self.n[1] + c[rid, 1]
        cnt = self.start[cell + 1] - self.start[cell]
        ray = np.repeat(rid, cnt)
        loc = np.arange(len(ray)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        tri = self.cell_tri[np.repeat(self.start[cell], cnt) + loc]
        d = ray_dirs(uv[ray], self.cam[0])
        P = np.cross(d, self.E2[tri])
        det = (self.E1[tri] * P).sum(1)
        ok = np.abs(det) > 1e-18
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        Tv = self.cam[None] - self.A[tri]
        u = (Tv * P).sum(1) * inv
        Q = np.cross(Tv, self.E1[tri])
        v = (d * Q).sum(1) * inv
        t = (self.E2[tri] * Q).sum(1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        ray, tri, t, d = ray[hit], tri[hit], t[hit], d[hit]
        order = np.lexsort((tri, t, ray))
        ray, tri, t, d = ray[order], tri[order], t[order], d[order]
        first = np.r_[True, ray[1:] != ray[:-1]] if len(ray) else np.zeros(0, bool)
        face[ray[first]] = self.fid[tri[first]]
        pt[ray[first]] = self.cam[None] + t[first, None] * d[first]
        return face, pt


def cast_uv(caster: RayCaster, uv, cam_x: float = CAMERA_X):
    return caster.cast(uv)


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
    """``face (k,)`` and closest points ``(k, 3)`` on the mesh (libigl AABB)."""
    import igl
    P = np.atleast_2d(np.asarray(P, np.float64))
    _, fi, C = igl.point_mesh_squared_distance(P, np.asarray(V, np.float64), np.asarray(F, np.int64))
    return np.asarray(fi, np.int64), np.asarray(C, np.float64)


# ----------------------------------------------------------------------------- 2D image transfer
def arc_resample_points(P, n):
    """``n`` points uniform in arc length along the polyline ``P (k, d)``."""
    P = np.asarray(P, np.float64)
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))]
    s = np.linspace(0.0, cum[-1], n)
    out = np.empty((n, P.shape[1]))
    for d in range(P.shape[1]):
        out[:, d] = np.interp(s, cum, P[:, d])
    return out


def eye_line(L, side, n=9):
    a = np.asarray(L[f"eye_inner_{side}"], np.float64)
    b = np.asarray(L[f"eye_outer_{side}"], np.float64)
    return a[None] + np.linspace(0, 1, n)[:, None] * (b - a)[None]


def correspondence_2d(curves3d: dict, L, names, counts, cam_x: float = CAMERA_X):
    """2D correspondence polylines ``{name: (counts[name], 2)}``: curves (3D points,
    uniform arc-length resampled) and the eye lines, projected."""
    out = {}
    for nm in names:
        if nm.startswith("eye_line_"):
            side = nm.rsplit("_", 1)[1]
            P = eye_line(L, side, int(counts[nm]))
        elif nm in curves3d:
            P = arc_resample_points(curves3d[nm], int(counts[nm]))
        else:
            continue
        out[nm] = project(P, cam_x)
    return out


def transfer_hard_curves(system, tpl_corr: dict, tgt_corr: dict, tpl_hard: dict, caster: RayCaster,
                         *, cam_x: float = CAMERA_X, grid=None, min_hit=0.6):
    """§7: displacements on the correspondence curves, two 2D Poisson solves, move the
    template's hard 2D curves, trace rays back onto the target.

    Parameters
    ----------
    system : ImageSystem built on ``[tpl_corr[k] for k in sorted order]`` (or ``None``:
        built here on the curves present in both, with ``grid = (origin, spacing, shape)``)
    tpl_corr, tgt_corr : {name: (p, 2)} template / target correspondence polylines
    tpl_hard : {name: (q, 2)} template hard curves in the image
    Returns ``({name: (P (k,3), face (k,), hit_frac, uv_target (q,2))}, warnings)``.
    """
    from anatomorph.tasks.poisson import image2d
    names = [k for k in tpl_corr if k in tgt_corr]
    if system is None:
        origin, h, shape = grid
        system = image2d.build_image_system([tpl_corr[k] for k in names], origin=origin, spacing=h,
                                            shape=shape)
    D = np.vstack([tgt_corr[k] - tpl_corr[k] for k in names])
    U = image2d.solve(system, D)
    res, warn = {}, {}
    for nm, uv in tpl_hard.items():
        d = image2d.interpolate(system, U, uv)
        uv2 = uv + d
        ok = np.isfinite(uv2).all(1)
        fc, pt = cast_uv(caster, uv2[ok], cam_x)
        hit = fc >= 0
        frac = float(hit.sum()) / len(uv)
        if frac < min_hit or hit.sum() < 2:
            warn[nm] = f"only {100 * frac:.0f}% of its rays hit the target"
            continue
        res[nm] = (pt[hit], fc[hit], frac, uv2)
    return res, warn


def image_grid(polylines, *, spacing: float, margin: float):
    Q = np.vstack(list(polylines))
    lo = Q.min(0) - margin
    hi = Q.max(0) + margin
    shape = np.ceil((hi - lo) / spacing).astype(np.int64) + 1
    return lo, float(spacing), shape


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
