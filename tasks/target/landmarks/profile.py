"""Landmark rules on the profile, the mesh's section with the symmetry plane Z = 0:
nose tip, sellion and nose bridge, subnasale, chin, neck start, the lips and the
stomion. A ray from a camera on Z = 0 to a point on Z = 0 stays in that plane, so these
visibility tests are exact 2-D tests on the profile polygon."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.landmark_defs import NECK_DROP_M
from anatomorph.tasks.target.landmarks.landmark import HAND_HINT


DS = 0.0005            #: profile resampling step (m)


#: *nose_bridge = Multi-PIE 27 (top of the nasal ridge line): this far (arc length, m)
#: down the dorsum from the sellion (the convention's point lies on the ridge below the
#: deepest point)
BRIDGE_BELOW_SELLION = 0.0055


MIN_RISE = 0.001       #: a profile minimum counts when X comes back by this much (m)


#: nose shape: the subnasale at least this far behind the tip (m; short noses over full lips
#: have 2-3 mm)
NOSE_BASE_DEPTH = 0.0015


#: nose tip choice: score = X - this * |y - reference tip height|
NOSE_PRIOR_WEIGHT = 0.25


#: subnasale fallback: least smoothed d2X/ds2 (m per sample^2) of a concave corner
CONCAVE_MIN = 2e-6


#: *subnasale: the most concave profile point above the first X minimum below the tip,
#: when that minimum is more than this (arc length, m) below it (a lip sloping back puts
#: the minimum far below the junction; 0 = always the concave point, negative = never)
SUBNASALE_CORNER = 0.0


NECK_DROP = NECK_DROP_M  #: neck_start below the chin (m, paper)
CHIN_FRONT = 0.30      #: chin: forward fraction of the head box (paper)


CHIN_NORMAL_Y = -0.5   #: chin: profile normal y below this counts as "downward"


CHIN_MAX_DROP = 0.12  #: *chin candidates at most this far below the nose tip (m)


#: chin: "farthest from the origin" measured along this front-down direction (-50 deg);
#: *a first estimate that the submental rule below refines
CHIN_DIR = np.array([np.cos(np.radians(-50.0)), np.sin(np.radians(-50.0))])


#: *chin: the point where the profile has turned this fraction of the way from the face
#: front (normal +X) to the submental tangent (0 = keep the -50 deg support point)
CHIN_TURN = 2.0 / 3.0


CHIN_SMOOTH = 0.002      #: *chin: profile smoothing (sigma, m) for that support point


CHIN_SUB_SMOOTH = 0.003  #: *submental tangent: profile smoothing (sigma, m)


CHIN_SUB_WALK = 0.06     #: *submental tangent: at most this far (arc length, m) below the chin


#: *submental tangent angle clip (deg below +X): at most straight down (an underside rising
#: toward the throat counts as horizontal, so the chin does not slide down the throat)
CHIN_SUB_MIN, CHIN_SUB_MAX = 55.0, 90.0


LIP_CAMERA = np.array([0.7, 0.0])


LIP_FALLBACK_OFFSET = 0.002


#: *stomion fallback: at least this fraction of the subnasale-to-chin height below the
#: subnasale (adults: the upper lip is about a third of it; a small dip of the profile
#: just below the nose is not the mouth)
STOMION_MIN_BELOW = 0.15


LIP_OPEN_MAX_GAP = 0.06  #: *open mouth: the lower lip at most this far below the upper (m)


# --------------------------------------------------------------------------- profile
def _section_segments(V, F, axis=2, value=0.0):
    """Segments of the section of the mesh with the plane ``V[:, axis] == value``.

    Returns ``(P, keys, seg)``: crossing points (k, 3), their edge keys (k,) and the
    segments as index pairs into ``P`` (s, 2)."""
    d = V[:, axis] - value
    pos = d >= 0.0  # vertices exactly on the plane count as positive
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    cross = pos[E[:, 0]] != pos[E[:, 1]]
    m = len(F)
    fid = np.tile(np.arange(m), 3)
    Ec, fc = np.sort(E[cross], axis=1), fid[cross]
    if len(Ec) == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 2), np.int64)
    keys, inv = np.unique(Ec[:, 0] * (len(V) + 1) + Ec[:, 1], return_inverse=True)
    a = keys // (len(V) + 1)
    b = keys % (len(V) + 1)
    da, db = d[a], d[b]
    t = np.where(da != db, da / np.where(da != db, da - db, 1.0), 0.0)[:, None]
    P = V[a] + t * (V[b] - V[a])
    P[:, axis] = value
    order = np.argsort(fc, kind="stable")
    fs, ps = fc[order], inv[order]
    ok = np.flatnonzero((fs[:-1] == fs[1:]))
    seg = np.stack([ps[ok], ps[ok + 1]], axis=1)
    seg = seg[seg[:, 0] != seg[:, 1]]
    return P, keys, seg


def _chain(n, seg):
    """Chain segments (index pairs) into polylines; returns a list of (index array, closed)."""
    adj = [[] for _ in range(n)]
    for i, (a, b) in enumerate(seg):
        adj[a].append(b)
        adj[b].append(a)
    seen = np.zeros(n, bool)
    out = []
    deg = np.array([len(x) for x in adj])
    starts = list(np.flatnonzero(deg == 1)) + list(np.flatnonzero(deg >= 2))
    for s in starts:
        if seen[s] or deg[s] == 0:
            continue
        path = [s]
        seen[s] = True
        prev, cur = -1, s
        while True:
            nxt = [x for x in adj[cur] if x != prev and not seen[x]]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
            seen[cur] = True
            path.append(cur)
        closed = len(path) > 2 and s in adj[path[-1]]
        out.append((np.array(path), closed))
    return out


def profile_loops(V, F):
    """Polylines of the section with Z = 0, longest first: list of ((k, 3), closed)."""
    P, _, seg = _section_segments(V, F, 2, 0.0)
    loops = [(P[idx], closed) for idx, closed in _chain(len(P), seg) if len(idx) >= 3]

    def length(item):
        Q, c = item
        d = np.diff(np.vstack([Q, Q[:1]]) if c else Q, axis=0)
        return np.linalg.norm(d, axis=1).sum()

    loops.sort(key=length, reverse=True)
    return loops


def _resample(Q, closed, ds):
    Qc = np.vstack([Q, Q[:1]]) if closed else Q
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(Qc, axis=0), axis=1))])
    n = max(int(s[-1] / ds), 8)
    t = np.linspace(0, s[-1], n, endpoint=not closed)
    return np.stack([np.interp(t, s, Qc[:, k]) for k in range(Qc.shape[1])], axis=1)


class _Profile:
    """The resampled profile (x, y) with helpers to walk along it."""

    def __init__(self, Q, closed):
        self.P = _resample(Q[:, :2], closed, DS)
        self.closed = closed
        self.n = len(self.P)
        mode = "wrap" if closed else "nearest"
        self.Ps = np.stack([gaussian_filter1d(self.P[:, k], 2.0, mode=mode) for k in (0, 1)], 1)
        T = np.gradient(self.Ps, axis=0)
        if closed:
            T[0] = self.Ps[1] - self.Ps[-1]
            T[-1] = self.Ps[0] - self.Ps[-2]
        T /= np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-15)
        # outward normal: the loop's orientation from its signed area
        x, y = self.P[:, 0], self.P[:, 1]
        area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) if closed else 1.0
        Nn = np.stack([T[:, 1], -T[:, 0]], 1)  # right normal: outward for a CCW loop
        if area < 0:
            Nn = -Nn
        if not closed:  # orient by "forward at the front-most point"
            if Nn[np.argmax(x), 0] < 0:
                Nn = -Nn
        self.N = Nn

    def idx(self, i):
        return i % self.n if self.closed else int(np.clip(i, 0, self.n - 1))

    def walk(self, i0, step, max_len):
        k = int(max_len / DS)
        ids = [i0 + step * j for j in range(k)]
        if self.closed:
            return np.array([i % self.n for i in ids])
        return np.array([i for i in ids if 0 <= i < self.n])

    def pt3(self, i):
        return np.array([self.P[i, 0], self.P[i, 1], 0.0])


def _first_min(x, rise=MIN_RISE, skip=0):
    """Index of the first local minimum of ``x`` (after ``skip``) that x rises from by ``rise``."""
    best, bi = np.inf, -1
    for j in range(skip, len(x)):
        if x[j] < best:
            best, bi = x[j], j
        elif x[j] > best + rise:
            return bi, float(rise)
    return -1, 0.0


CORNER_CHORD = 0.002   #: *concave corner: turning between chords of this length (m)


CORNER_MIN_TURN = 0.15  #: *... at least this sin(turning angle)


#: *... the first local maximum turning this fraction of the largest (1.0: the largest;
#: smaller values can pick a kink on the columella)
CORNER_REL_TURN = 1.0


def _concave_corner(prof, ids, y_max):
    """*Position in ``ids`` (a walk along the profile) of the concave corner below
    height ``y_max``: the largest turning between the chords ``CORNER_CHORD`` before and
    after (cross product, positive = concave for the outward-facing profile), the first
    local maximum at least ``CORNER_REL_TURN`` x the largest; -1 when no point turns by
    ``CORNER_MIN_TURN``."""
    k = max(int(round(CORNER_CHORD / DS)), 1)
    if len(ids) < 2 * k + 3:
        return -1
    P = prof.P[ids]
    a = P[k:-k] - P[:-2 * k]
    b = P[2 * k:] - P[k:-k]
    t = (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) / np.maximum(
        np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-18)
    t = np.where(P[k:-k, 1] < y_max, t, -np.inf)
    if not t.max() >= CORNER_MIN_TURN:
        return -1
    # the first (nearest the start of the walk) strong corner: a local maximum turning at
    # least CORNER_REL_TURN x the strongest one (the lower end of a lip sloping back can
    # turn more sharply than the junction above it)
    lim = max(CORNER_MIN_TURN, CORNER_REL_TURN * float(t.max()))
    tp = np.r_[-np.inf, t, -np.inf]
    pk = np.flatnonzero((t >= lim) & (t >= tp[:-2]) & (t >= tp[2:]))
    return int(pk[0]) + k


def _reference_tip_y():
    """Height of the nose tip of orient's reference profile (canonical m), or None."""
    try:
        from anatomorph.tasks.target.orient.core import REFERENCE_PROFILE
        return float(REFERENCE_PROFILE["nose_tip"][1])
    except Exception:  # noqa: BLE001 - orient's reference missing or broken: no prior
        return None


def _nose_on_profile(prof, head_height):
    """(tip, bridge, base) indices and rise strengths, best candidate; or raise."""
    x = prof.Ps[:, 0]
    n = prof.n
    w = max(int(0.01 / DS), 3)
    tip_y_ref = _reference_tip_y()
    # local maxima of X with a neighbourhood of +-1 cm
    cand = []
    for i in np.argsort(-x, kind="stable")[: max(n // 4, 1)]:
        nb = prof.walk(i - w, 1, 2 * w * DS) if prof.closed else np.arange(max(i - w, 0), min(i + w, n))
        if x[i] >= x[nb].max() - 1e-12 and all(abs(i - c) > w for c in cand):
            cand.append(int(i))
        if len(cand) >= 6:
            break
    out = []
    for i in cand:
        res = {}
        for step in (1, -1):
            ids = prof.walk(i, step, 0.12)
            dy = prof.Ps[ids[min(len(ids) - 1, 20)], 1] - prof.Ps[i, 1]
            res[step] = (ids, dy)
        up = 1 if res[1][1] > res[-1][1] else -1
        ids_up, ids_dn = res[up][0], res[-up][0]
        yt = prof.Ps[i, 1]
        # bridge: first min of X walking up, at least 1.5 cm above the tip
        skip_up = int(np.argmax(prof.Ps[ids_up, 1] > yt + 0.012)) if np.any(prof.Ps[ids_up, 1] > yt + 0.012) else len(ids_up)
        jb, _ = _first_min(x[ids_up], rise=0.0003, skip=skip_up)
        if jb < 0 and skip_up < len(ids_up):  # no dip: the most concave point of the dorsum
            seg_x = x[ids_up[skip_up: skip_up + int(0.05 / DS)]]
            if len(seg_x) > 10:
                jb = skip_up + int(np.argmin(gaussian_filter1d(np.gradient(np.gradient(-seg_x)), 3)))
        jd, _ = _first_min(x[ids_dn[: int(0.05 / DS)]], rise=0.0005)
        if jd < 0:  # *no forward rise below (a retruded upper lip): the most concave point
            seg_x = x[ids_dn[: int(0.03 / DS)]]
            low = prof.Ps[ids_dn[: len(seg_x)], 1] < yt - 0.003
            if len(seg_x) > 10 and low.any():
                cv = gaussian_filter1d(np.gradient(np.gradient(seg_x)), 3)
                j = int(np.argmax(np.where(low, cv, -np.inf)))
                jd = j if cv[j] > CONCAVE_MIN else -1  # a real corner, not a round cap
        if jd > 0 and SUBNASALE_CORNER >= 0:
            # *the columella-lip junction: the most concave point of the profile between
            # 3 mm below the tip and that X minimum (a lip sloping back has its X minimum
            # far below the junction)
            j = _concave_corner(prof, ids_dn[: jd + int(0.002 / DS) + 1], yt - 0.003)
            if j >= 0 and (jd - j) * DS > SUBNASALE_CORNER:
                jd = j
        if 0 <= jb <= skip_up + 1 and skip_up < len(ids_up):
            # *X only grows from where the bridge search starts: that is a lip (the nose
            # is above it), not a nose tip
            jb = -1
        if jb < 0 or jd < 0:
            out.append((-1e9, i, -1, -1, up))
            continue
        b, d = ids_up[jb], ids_dn[jd]
        hb = prof.Ps[b, 1] - yt
        hd = yt - prof.Ps[d, 1]
        depth_b = x[i] - x[b]
        depth_d = x[i] - x[d]
        ok = (0.015 < hb < 0.09) and (0.003 < hd < 0.04) and depth_b > 0.005 and depth_d > NOSE_BASE_DEPTH
        # *soft prior: the canonical frame puts the tip near the reference profile's tip
        # height (full lips or a chin can be as far forward as a short nose)
        prior = 0.0 if tip_y_ref is None else NOSE_PRIOR_WEIGHT * abs(prof.Ps[i, 1] - tip_y_ref)
        score = x[i] - prior + (0.0 if ok else -1.0)
        out.append((score, i, b, d, up))
    out.sort(key=lambda t: -t[0])
    if not out or out[0][0] < -0.5:
        raise MeshError("no nose found on the profile curve (symmetry plane section); "
                        + HAND_HINT)
    return out[0][1:]


# --------------------------------------------------------------------------- helpers
def _nose_from_seeds(prof, seeds):
    """(tip, sellion, base, up) indices on the profile nearest to a detector's nose points
    (canonical, projected on the plane Z = 0), or None without usable seeds. The order
    along the profile must be a nose's: the tip between the sellion and the base."""
    if not seeds:
        return None
    try:
        S = np.array([np.asarray(seeds[k], np.float64)[:2] for k in ("nose_tip", "nose_bridge", "subnasale")])
    except (KeyError, ValueError, TypeError):
        return None
    if S.shape != (3, 2) or not np.isfinite(S).all():
        return None
    d = np.linalg.norm(prof.P[None, :, :] - S[:, None, :], axis=2)
    it, ib, isub = (int(i) for i in d.argmin(axis=1))
    if d[0, it] > SEED_MAX_OFF or len({it, ib, isub}) < 3:
        return None
    if not prof.P[ib, 1] > prof.P[it, 1] > prof.P[isub, 1]:
        return None  # the sellion above the tip above the base, or not a nose
    if prof.closed:  # up: the walking direction from the tip that meets the sellion first
        n = prof.n
        up = 1 if (ib - it) % n < (isub - it) % n else -1
    else:
        up = 1 if ib > it else -1
        if (isub - it) * up > 0:
            return None
    return it, ib, isub, up


#: a detector nose seed farther than this from the profile (canonical m) is not used
SEED_MAX_OFF = 0.01


def _front_at_height(V, F, y):
    """Front-most point of the Z = 0 section at height ``y`` (or None)."""
    P, _, seg = _section_segments(V, F, 2, 0.0)
    if len(seg) == 0:
        return None
    a, b = P[seg[:, 0]], P[seg[:, 1]]
    ya, yb = a[:, 1] - y, b[:, 1] - y
    m = (ya * yb <= 0) & (ya != yb)
    if not m.any():
        return None
    t = (ya[m] / (ya[m] - yb[m]))[:, None]
    Q = a[m] + t * (b[m] - a[m])
    return Q[np.argmax(Q[:, 0])]


def _visible_2d(prof, ids, cam, direction=None):
    """Visibility of profile points ``ids`` from ``cam`` (2,) inside the profile's plane
    (or from infinitely far along ``direction``)."""
    P = prof.P
    A = P
    B = np.roll(P, -1, axis=0) if prof.closed else np.vstack([P[1:], P[-1:]])
    vis = np.zeros(len(ids), bool)
    for k, i in enumerate(ids):
        p = P[i]
        d = cam - p if direction is None else 10.0 * np.asarray(direction)
        if np.dot(prof.N[i], d) <= 0:
            continue
        # segment p->cam against all profile segments (skip the neighbours of p)
        e = B - A
        den = d[0] * e[:, 1] - d[1] * e[:, 0]
        ap = A - p
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ap[:, 0] * e[:, 1] - ap[:, 1] * e[:, 0]) / den
            u = (ap[:, 0] * d[1] - ap[:, 1] * d[0]) / den
        hit = (np.abs(den) > 1e-18) & (t > 1e-9) & (t < 1) & (u >= 0) & (u <= 1)
        near = np.abs(((np.arange(len(A)) - i + prof.n // 2) % prof.n) - prof.n // 2) <= 2
        vis[k] = not np.any(hit & ~near & (t * np.linalg.norm(d) > 2e-4))
    return vis


def _smoothed(prof, sigma):
    """The profile points (n, 2) smoothed with a Gaussian of ``sigma`` (arc length, m)."""
    mode = "wrap" if prof.closed else "nearest"
    return np.stack([gaussian_filter1d(prof.P[:, k], sigma / DS, mode=mode) for k in (0, 1)], 1)


def _submental_angle(prof, ic, down):
    """*Angle (rad, of the 2-D outward normal from +X, negative = downward) of the submental
    tangent: the most downward-facing normal of the profile smoothed with
    :data:`CHIN_SUB_SMOOTH`, walking ``down`` from the chin estimate ``ic`` over the
    chin's underside until :data:`NECK_DROP` below it (at most :data:`CHIN_SUB_WALK` of arc
    length); clipped to [-CHIN_SUB_MAX, -CHIN_SUB_MIN] deg; None when the walk is too
    short (the profile ends at the chin)."""
    ids = prof.walk(ic, down, CHIN_SUB_WALK)
    y0 = prof.P[ic, 1]
    if len(ids) < 8:
        return None
    stop = np.flatnonzero(prof.P[ids, 1] < y0 - NECK_DROP)
    ids = ids[: stop[0]] if len(stop) else ids
    if len(ids) < 8:
        return None
    Ps = _smoothed(prof, CHIN_SUB_SMOOTH)
    T = np.gradient(Ps[ids], axis=0)
    N = np.stack([T[:, 1], -T[:, 0]], 1)
    if np.sum(N * prof.N[ids]) < 0:  # outward, as the profile's own normals
        N = -N
    a = np.arctan2(N[:, 1], N[:, 0])
    a = np.where(a > 0.5 * np.pi, a - 2 * np.pi, a)  # facing back-down: below -90 deg
    th = float(a.min())
    return float(np.clip(th, -np.radians(CHIN_SUB_MAX), -np.radians(CHIN_SUB_MIN)))


def _chin_refine(prof, ids, ic, down):
    """*The chin among the candidate profile indices ``ids`` from the first estimate ``ic``:
    the support point (on the profile smoothed with :data:`CHIN_SMOOTH`) along the
    direction at :data:`CHIN_TURN` x the submental tangent's angle (:func:`_submental_angle`,
    walking ``down`` = the index step toward the neck). Returns ``(index, angle)``, or
    ``(ic, None)`` when there is no submental tangent or ``CHIN_TURN`` is 0."""
    th = _submental_angle(prof, ic, down) if CHIN_TURN > 0 else None
    if th is None:
        return ic, None
    a = CHIN_TURN * th
    Pw = _smoothed(prof, CHIN_SMOOTH)
    ids = np.asarray(ids)
    return int(ids[np.argmax(Pw[ids] @ np.array([np.cos(a), np.sin(a)]))]), th


def _stomion(prof, isub, up, chin, rise=0.0003, min_below=STOMION_MIN_BELOW):
    """*Walking down the profile from the subnasale: the first X maximum (the upper lip)
    and the first X minimum after it (where the lips meet), above the chin, at least
    ``min_below`` x the subnasale-to-chin height below the subnasale (a minimum closer to
    it is the nose-lip concavity the subnasale sits on, and the walk goes on past it);
    index or -1."""
    ids = prof.walk(isub, -up, 0.06)
    ids = ids[prof.P[ids, 1] > chin[1] + 0.01]
    if len(ids) < 10:
        return -1
    x = prof.Ps[ids, 0]
    y_min = prof.P[isub, 1] - min_below * (prof.P[isub, 1] - chin[1])
    skip = 0
    while True:
        jm, _ = _first_min(-x, rise=rise, skip=skip)  # the next maximum of x
        if jm < 0:
            return -1
        js, _ = _first_min(x, rise=rise, skip=jm)
        if js <= jm:
            return -1
        if prof.P[ids[js], 1] <= y_min:
            return int(ids[js])
        skip = js
