"""The 18 landmarks of §6, each with a confidence: pure core, arrays in, arrays out.

Input is a cleaned target (outer shell, holes closed) already in the **canonical frame**:
metres at template size, +X forward through the nose, +Y up, +Z the subject's right ear,
symmetry plane Z = 0 ("left" = the subject's left = -Z).

Rules (paper §6; our reading and our additions marked *)
-------------------------------------------------------
profile
    The section of the mesh with Z = 0 (or the ``profile`` polyline given by orient), the
    longest closed loop, resampled every 0.5 mm.
nose_tip
    The X-axis intersection, i.e. the most forward point of the profile. *Our canonical
    origin is not on the tip's height (template: the bounding-box centre), so we take the
    forward-most local maximum of X of the profile that has a nose shape around it (a
    bridge minimum above that is a real dip, not just where the search starts; a base at
    least :data:`NOSE_BASE_DEPTH` behind the tip below), scored by X minus
    :data:`NOSE_PRIOR_WEIGHT` times the height difference to the tip of orient's reference
    profile (full lips or a chin can be as far forward as a short nose).
nose_bridge, subnasale
    *Convention: the Multi-PIE-68 / iBUG 300-W markup (Gross et al., "Multi-PIE", 2010;
    Sagonas et al., "300 Faces in-the-Wild", 2013; 0-based indices), the one of the ICT
    heads' ground truth and of most face-landmark data: nose_bridge = point 27, the top
    of the nasal ridge line; subnasale = point 33, the junction of the columella and the
    upper lip. templates/hm08_landmarks.json gives the template vertices of the same
    points. Sellion: the first local minimum of X of the profile above the tip (*a
    minimum counts when the profile comes forward again after it; no dip: the most
    concave point of the dorsum); it places the eye box. *nose_bridge: the profile point
    :data:`BRIDGE_BELOW_SELLION` (5.5 mm arc length) down the dorsum from the sellion (the
    ICT ground truth lies 4.2-6.5 mm, median 5.4 mm, below it; at the sellion: ICT median
    5.55 mm -> 0.40 mm). Subnasale: the first X minimum below the tip (rising by
    0.5 mm after it; a retruded upper lip that never comes forward: the most concave
    point within 3 cm below the tip), *then the concave corner above it
    (:func:`_concave_corner`: the largest turning between 2 mm chords, from 3 mm below
    the tip down to 2 mm past the minimum): on a
    lip sloping back the X minimum lies up to 9 mm below the junction (ICT median 2.18 /
    p95 7.16 -> 1.85 / 2.51 mm).
head_top
    First visible point along the centre, top to bottom, looking along -X: *with an
    orthographic view this is the highest point of the profile (a perspective camera at
    (1, 0, 0) would see a point about 1 cm further forward on a round skull).
chin
    Profile points below the nose, in the forward 30 % of the bounding box, whose normal
    points downward (*the 2-D profile normal, n_y < -0.5, seen from far in front-below so
    not inside the mouth, at most 12 cm below the tip); the one farthest from the origin,
    *measured along the front-down direction at -50 deg (independent of where orient puts
    the origin; a shoulder/chest cut is excluded). *That first estimate is then refined
    by the chin's own shape: the submental tangent (:func:`_submental_angle`: the most
    downward-facing normal of the profile, smoothed with sigma 3 mm, on the chin's
    underside from the estimate to 2 cm below it, at most -90) has the angle th (-60 ..
    -90 deg on our heads); the chin is the support point of the profile (smoothed with sigma
    2 mm) along the direction at :data:`CHIN_TURN` x th, i.e. the point where the outline
    has turned 2/3 of the way from the face front (vertical, normal +X) to the underside.
    Reason: neither ground truth sits at a fixed profile normal -- the template's gnathion
    (HM08 vertex 5225) lies at -50 .. -67 deg on the 30 bench heads and ICT's Multi-PIE-68
    point 8 at -40 .. -60 deg on the 4 ICT heads -- but both follow the underside: the
    normal at the ground truth over the submental angle is 0.56 .. 0.85 (HM08) and
    0.59 .. 0.75 (ICT); a flat chin underside (ICT dev_2, -60 deg) puts the chin higher,
    a steep one (dev_3, -90 deg) lower, which no fixed direction can follow (fixed -40 /
    -60 / -70 deg: ICT medians 4.2 / 6.2 / 16.2 mm). The soft-tissue gnathion of
    cephalometry is the bisector (1/2) of the facial and the submental lines; both
    ground truths sit lower, between it and the menton. Result (bench/landmarks.py):
    HM08 1.61 / 8.39 -> 1.15 / 5.68 mm (median / p95), ICT 3.78 -> 2.01 mm; flat for
    CHIN_TURN 0.64 .. 0.70 (ICT 1.90 .. 2.18, HM08 1.15 .. 1.49). The template's chin
    vertex stays 5225 (the rule finds it better than the -50 deg point did). On
    ict_dev_0 the ground truth sits 3.2 mm off the symmetry plane (its error stays
    3.3 mm: no profile point can reach it). On 30 other varied HM08 heads (the tuning
    seeds 100-129, not used to choose the rule): 3.32 / 8.17 -> 1.17 / 5.45 mm; the one
    head where it is worse is the neutral HM08 head (0.3 -> 3.3 mm: its chin front is
    vertical down to a tight corner, ground truth at 0.5 of the turn).
neck_start
    The front-most profile point 0.02 below the chin.
side_extreme_left/right
    The vertices with the least / greatest Z above the chin.
eye corners
    Vertices in the top 10 % of |k1| + |k2| among the front vertices (X > 0) inside a box
    at the nose bridge (fractions :data:`EYE_BOX` of the head box), each eye in its half
    box. *The eye opening is a loop of such vertices around the eyeball: we keep the
    forward-facing ones (normal X > 0, not the inner lid sheets of a socket), take their
    mesh-connected component widest along Z (the loop, not a brow or nose-side patch), and
    within the band of ``band`` x its half height around its mid height take inner = the
    end nearest the midline (``|z| + rear_weight * (x - x_min)``: the paper's "closest to
    the rear corner", which keeps it off the side of the nose) and outer = the farthest.
    *Open eyes (a scan without eyeballs, the opening closed by ``clean``'s hole filler,
    ``filled`` triangles): the curvature loop around the flat patch is a broad band, but
    the patch's rim is the eye opening itself; the corners are the ends of the rim along
    its principal direction (a patch at least 18 mm wide and 80 mm^2 seen from the front,
    mostly filling its box; ICT heads: outer corner 3.5/4.8 -> 1.5/1.2 mm, inner 5.3/5.7
    -> 3.3/3.0 mm; the ICT opening stops ~3 mm short of the inner canthus). *The inner
    end is then extended to where lines fitted to the upper and the lower rim (within
    6 mm of the end) meet, when that is at most 5 mm beyond it
    (:func:`_lid_lines_meet`; the hole excludes the caruncle, the lid lines converge on
    the canthus): ICT inner corners 3.3/3.0 -> 1.4/1.3 mm (the outer end reaches its
    corner: extending it there made it worse, 1.5/1.2 -> 2.6/2.5 mm).
mouth corners
    Box from below the nose to the chin in Y, from the inner eye a fraction of the way to
    the outer eye in Z (expanded in Z until a candidate exists), X from the chin to the
    nose expanded by 1/6 of the head-box depth; curvature above the 95th percentile of the
    front; the outermost candidate (ties within 1 mm: the lowest). *That vertex is then moved
    forward (along +X, at its height and depth) onto the first surface a camera in front
    sees: the high-curvature vertices reach into the mouth slit, 3-5 mm behind the lips'
    corner (ICT heads: median 3.6/5.1 -> 2.2/2.5 mm; HM08 1.7/1.5 -> 1.4/1.2 mm).
upper_lip, lower_lip
    The mouth occlusion curve (camera at (0.7, 0, 0)) intersected with the symmetry plane.
    *Lower lip: walking up from the chin, the visible->hidden change just below the upper
    lip (the labiomental fold gives an earlier one): within 2 cm below and 12 mm behind
    the upper lip, else (an open mouth) the highest one within 6 cm below and 3 cm behind.
    *A ray from a camera on Z = 0 to a point on Z = 0 stays in that plane, so it meets the
    surface only on the profile: the visibility of profile points is exactly a 2-D test on
    the profile polygon (front facing and not occluded). The occlusion curve crosses the
    plane where the visibility changes; upper lip = the last visible point before the
    first hidden run below the subnasale, lower lip = the first visible point after it.
    Fallback (paper): halfway between the mouth corners, 2 mm up / down. *Before that: the
    stomion on the profile (walking down from the subnasale, the first X minimum after the
    upper lip's X maximum), 2 mm up / down on the front of the profile; its height also
    narrows the mouth-corner box (a statue's closed lips: the box otherwise reaches the
    chin's creases).
alar_left/right
    *Multi-PIE-68 points 31 / 35 (right / left): the outer ends of the lower nose contour,
    where the nose wings meet the upper lip (subalare), at the subnasale's height
    (ICT ground truth: 0.5 mm above the subnasale, 8 mm behind it, |z| = 0.27-0.29 x the
    outer eye corners' |z|). Rule: at the detected subnasale's height +
    :data:`ALAR_ABOVE_SUBNASALE`, |z| = :data:`ALAR_Z_EYE_OUTER` x the detected outer eye
    corners' mean |z|, on the first surface seen from the front (:func:`_front_hit`).
    This is a proportional rule anchored on two detected features: a crease or curvature
    feature at the alar base (checked: |k1|, |k2| maps, the front-view occlusion of the
    lip by the wings) is not distinct on the ICT heads nor on HM08. ICT median 13.4/13.8
    -> 1.9/1.6 mm, HM08 (template vertices 7121/360) 4.2/4.9 -> 2.2/2.2 mm.
    ``ALAR_RULE = "combo"`` keeps the former rule (the paper's alar curvature point at
    the nose-tip height from the nose occlusion curve, :func:`nose_occlusion_curve`,
    seeding the front-contour valley at the tip height), which measured 10-17 mm off on
    the ICT heads because it is a different point (the crease 11 mm higher, 4-8 mm further
    out and 2-10 mm further back), not a detection error.

*The curvature |k1|+|k2| is symmetrised across Z = 0 (mean with the mirror-nearest vertex)
before thresholding, so a symmetric head gives mirror-image left/right points.

A rule without a candidate falls back to a proportional guess with a low confidence and
says so in ``rule``. When the profile or the nose cannot be found at all we raise
:class:`~tasks.errors.MeshError` (the user can then give the landmarks by hand).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import vertex_normals as _vertex_normals

__all__ = ["Landmark", "LANDMARK_NAMES", "detect_landmarks", "profile_loops", "HAND_HINT"]

LANDMARK_NAMES = (
    "head_top", "nose_bridge", "nose_tip", "subnasale", "upper_lip", "lower_lip", "chin",
    "neck_start", "side_extreme_left", "side_extreme_right", "eye_inner_left",
    "eye_inner_right", "eye_outer_left", "eye_outer_right", "mouth_corner_left",
    "mouth_corner_right", "alar_left", "alar_right",
)
HAND_HINT = ("give the landmarks by hand: edit OUT/<name>/landmarks.json (\"landmarks\": "
             "{name: [x, y, z]} in the scan's own frame and units) and run "
             "`anatomorph rerun OUT/<name>`")

DS = 0.0005            #: profile resampling step (m)
#: *nose_bridge = Multi-PIE 27 (top of the nasal ridge line): this far (arc length, m)
#: down the dorsum from the sellion (ICT heads: 4.2-6.5 mm, median 5.4 mm)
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
#: when that minimum is more than this (arc length, m) below it (a lip sloping back; ICT
#: heads 3.6 / 7.4 mm; 0 = always the concave point, a negative value = never)
SUBNASALE_CORNER = 0.0
NECK_DROP = 0.02       #: neck_start below the chin (m, paper)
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
#: toward the throat counts as horizontal: HM08 neutral head -95 deg, chin 4.3 -> 3.3 mm)
CHIN_SUB_MIN, CHIN_SUB_MAX = 55.0, 90.0
EYE_TOP_FRACTION = 0.10  #: eye corners: top 10 % of |k1|+|k2| on the front (paper)
#: eye box at the nose bridge, fractions of the head box (dx, dy, dz) = (depth, height,
#: width): rear extent, bottom extent, half width; top / front extents below.
EYE_BOX = dict(rear=0.10, front=0.04, bottom=0.08, top=0.05, half_width=0.30, inner=0.04,
               band=0.35, rear_weight=3.0)
MOUTH_Z_FRACTION = 0.5   #: mouth box: from the inner eye this far toward the outer eye
MOUTH_PERCENTILE = 95.0  #: mouth corners: curvature above this percentile of the front
#: *mouth corners: move the corner vertex forward onto the visible lip surface (the
#: high-curvature vertices reach into the mouth slit, 3-5 mm behind the lips' corner)
MOUTH_TO_FRONT = True
LIP_CAMERA = np.array([0.7, 0.0])
LIP_FALLBACK_OFFSET = 0.002
#: *stomion fallback: at least this fraction of the subnasale-to-chin height below the
#: subnasale (adults: the upper lip is about a third of it; the full-resolution statue's
#: profile dips 0.4 mm just below its subnasale, which made the nose base the "stomion"
#: 1.9 mm below it, and its mouth corners beside the nostrils)
STOMION_MIN_BELOW = 0.15
LIP_OPEN_MAX_GAP = 0.06  #: *open mouth: the lower lip at most this far below the upper (m)


@dataclass(frozen=True)
class Landmark:
    """One detected landmark.

    Attributes
    ----------
    position : (3,) float64
        Canonical frame.
    vertex : int
        Index of the mesh vertex it sits on, or -1 (a point on an edge / a guess).
    confidence : float
        In [0, 1]; below 0.3 means a fallback was used.
    rule : str
        Which rule (or fallback) produced it.
    """

    position: np.ndarray
    vertex: int
    confidence: float
    rule: str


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
#: 0.5 picks a kink on the columella of one ICT head, 6.2 mm off, HM08 0.64 -> 0.55 mm)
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


def _lm(p, v=-1, c=1.0, rule=""):
    return Landmark(np.asarray(p, dtype=np.float64).copy(), int(v), float(np.clip(c, 0, 1)), rule)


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


# --------------------------------------------------------------------------- main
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
        triangles from the geometry (:func:`_fill_faces`; less reliable). None: no rule.
    seeds : dict, optional
        Name -> (3,) canonical points of a face detector (``nose_tip``, ``nose_bridge``,
        ``subnasale``): where the profile rule finds no nose, the profile points nearest
        to them stand in for its tip, sellion and base (:func:`_nose_from_seeds`).

    Returns
    -------
    dict str -> Landmark
        The 18 :data:`LANDMARK_NAMES`, positions in the canonical frame.

    Raises
    ------
    MeshError
        Malformed arrays, no profile curve, or no nose on it.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise MeshError("landmarks: V must be (n, 3) and F (m, 3) with m > 0")
    if not np.isfinite(V).all() or F.min() < 0 or F.max() >= len(V):
        raise MeshError("landmarks: non-finite vertices or face indices out of range")

    # ---- profile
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
    prof = _Profile(Q, closed)
    used = np.unique(F)
    Vu = V[used]
    head_h = np.ptp(Vu[:, 1])
    try:
        it, ib, isub, up = _nose_on_profile(prof, head_h)
        seeded = False
    except MeshError:
        got = _nose_from_seeds(prof, seeds)
        if got is None:
            raise
        it, ib, isub, up = got
        seeded = True
    x, y = prof.Ps[:, 0], prof.Ps[:, 1]
    out: dict[str, Landmark] = {}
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

    # ---- head top (orthographic front view: highest profile point)
    iht = int(np.argmax(prof.P[:, 1]))
    out["head_top"] = _lm(prof.pt3(iht), c=0.9,
                          rule="profile: first visible point from the front, top down")

    # ---- chin on the profile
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
        ic2, th = _chin_refine(prof, ids, ic, -up)
        if th is not None:
            ic = ic2
            rule = (f"{CHIN_TURN:.2f} of the turn from the face front to the submental "
                    f"tangent ({np.degrees(th):.0f} deg)")
        chin = prof.pt3(ic)
        out["chin"] = _lm(chin, c=0.8, rule="profile: downward normal in the forward 30 %, "
                          + rule)
    else:
        ic = isub
        chin = tip + np.array([-0.025, -0.075, 0.0])
        out["chin"] = _lm(chin, c=0.1, rule="fallback: no downward-facing front profile point; "
                          "typical offset from the nose tip")
    # ---- neck start
    p = _front_at_height(V, F, chin[1] - NECK_DROP)
    if p is None:
        out["neck_start"] = _lm(chin - [0.0, NECK_DROP, 0.0], c=0.1,
                                rule="fallback: profile ends above; 0.02 straight below the chin")
    else:
        out["neck_start"] = _lm(p, c=0.9, rule="profile: front-most point 0.02 below the chin")
    # head box: above the neck start
    head = used[V[used, 1] > chin[1] - NECK_DROP]
    Hlo, Hhi = V[head].min(axis=0), V[head].max(axis=0)
    D = Hhi - Hlo

    # ---- side extremes
    above = used[V[used, 1] > chin[1]]
    il, ir = above[np.argmin(V[above, 2])], above[np.argmax(V[above, 2])]
    out["side_extreme_left"] = _lm(V[il], il, 0.9, "least Z above the chin")
    out["side_extreme_right"] = _lm(V[ir], ir, 0.9, "greatest Z above the chin")

    # ---- curvature
    if curvature is None:
        from anatomorph.tasks.target.curvature.core import stencil_curvature
        curvature = stencil_curvature(V, F)
    ks = np.nan_to_num(np.asarray(curvature.abs_sum, dtype=np.float64), nan=0.0)
    # *symmetrise the feature measure across Z = 0 (mirror nearest vertex): the stencil walk
    # is not exactly mirror-symmetric, and §6 assumes a left/right symmetric face anyway
    from scipy.spatial import cKDTree
    _, mj = cKDTree(V[used]).query(V[used] * np.array([1.0, 1.0, -1.0]))
    ku = ks[used]
    ks = ks.copy()
    ks[used] = 0.5 * (ku + ku[mj])
    front = used[V[used, 0] > 0.0]
    if len(front) < 10:
        front = used

    # ---- eye corners
    _eye_corners(V, F, ks, front, getattr(curvature, "normal", None), bridge, D, out)
    # *open eyes / mouth closed by clean's hole filler: the filled patch's rim is the opening
    if isinstance(filled, str) and filled == "guess":
        fill = _fill_faces(V, F)
    else:
        fill = np.zeros(len(F), bool) if filled is None else np.asarray(filled, bool)
    if fill.shape != (len(F),):
        raise MeshError("landmarks: filled must be one bool per triangle")
    _eye_corners_from_fill(V, F, fill, bridge, D, out)
    # ---- lips: visibility change on the profile between the subnasale and the chin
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
            if not tr:  # *an open mouth: the lower lip is far below and behind the upper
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
    if not got:  # *closed lips the camera sees entirely: the stomion on the profile
        ist = _stomion(prof, isub, up, chin)
        if ist >= 0:
            ylip = float(prof.P[ist, 1])
    # ---- mouth corners
    corners = _mouth_corners(V, ks, front, tip, subn, chin, D, out, ylip=ylip, F=F,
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

    # ---- alar points
    if ALAR_RULE == "multipie":
        _alar_multipie(V, F, out, subn)
    else:
        _alar(V, F, out, tip, prof, chin)
    return {k: out[k] for k in LANDMARK_NAMES}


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


def _front_hit(V, F, p):
    """*The first surface point hit by the ray from far in front (+X) toward ``p`` along
    -X (the visible surface at p's height and depth), or None."""
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    y, z = p[1], p[2]
    # barycentric coordinates in the (y, z) projection
    d = (B[:, 1] - A[:, 1]) * (C[:, 2] - A[:, 2]) - (C[:, 1] - A[:, 1]) * (B[:, 2] - A[:, 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        u = ((y - A[:, 1]) * (C[:, 2] - A[:, 2]) - (C[:, 1] - A[:, 1]) * (z - A[:, 2])) / d
        v = ((B[:, 1] - A[:, 1]) * (z - A[:, 2]) - (y - A[:, 1]) * (B[:, 2] - A[:, 2])) / d
        ok = (np.abs(d) > 1e-18) & (u >= 0) & (v >= 0) & (u + v <= 1)
    if not ok.any():
        return None
    x = A[ok, 0] + u[ok] * (B[ok, 0] - A[ok, 0]) + v[ok] * (C[ok, 0] - A[ok, 0])
    return np.array([x.max(), y, z])


def _mouth_corners(V, ks, front, tip, subn, chin, D, out, pct=None, frac0=None, ylip=None,
                   band=(0.012, 0.008), F=None):
    pct = MOUTH_PERCENTILE if pct is None else pct
    frac0 = MOUTH_Z_FRACTION if frac0 is None else frac0
    zi = 0.5 * (abs(out["eye_inner_left"].position[2]) + abs(out["eye_inner_right"].position[2]))
    zo = 0.5 * (abs(out["eye_outer_left"].position[2]) + abs(out["eye_outer_right"].position[2]))
    thr_m = np.percentile(ks[front], pct)
    ytop = subn[1] - 0.25 * (subn[1] - chin[1])
    ybot = chin[1] + 0.2 * (subn[1] - chin[1])
    if ylip is not None:  # *the lip line from the profile sets the box in Y
        ytop, ybot = ylip + band[1], ylip - band[0]
    mx0 = min(chin[0], tip[0]) - D[0] / 6.0
    mx1 = max(chin[0], tip[0]) + D[0] / 6.0
    mc = front[(ks[front] >= thr_m) & (V[front, 1] < ytop) & (V[front, 1] > ybot)
               & (V[front, 0] > mx0) & (V[front, 0] < mx1)]
    corners = {}
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        name = f"mouth_corner_{side}"
        zz = sgn * V[mc, 2]
        frac = frac0
        found = None
        while frac <= 1.5 and found is None:
            zmax = zi + frac * (zo - zi)
            c = mc[(zz > 0.5 * zi) & (zz < zmax)]
            if len(c):
                zc = sgn * V[c, 2]
                close = c[zc > zc.max() - 0.001]
                found = close[np.argmin(V[close, 1])]
            frac += 0.1
        if found is not None:
            p = V[found]
            hit = _front_hit(V, F, p) if (MOUTH_TO_FRONT and F is not None) else None
            rule = "mouth box: outermost vertex above the curvature threshold"
            if hit is not None and 0.0 < hit[0] - p[0] < 0.01:
                p, found = hit, -1
                rule += ", moved forward onto the visible lip surface"
            out[name] = _lm(p, found, 0.7 if frac <= frac0 + 0.11 else 0.4, rule)
        else:
            g = np.array([0.5 * (subn[0] + chin[0]), subn[1] - 0.3 * (subn[1] - chin[1]),
                          sgn * 0.9 * zi])
            out[name] = _lm(g, -1, 0.1, "fallback: no high-curvature vertex in the mouth box")
        corners[side] = out[name].position
    return corners


FILL_EDGE_RATIO = 5.0   #: *fill face: longest edge > this x the shortest edge at its corners
FILL_MIN_EDGE = 0.004   #: *... and longer than this (canonical m)
FILL_EYE_MIN_WIDTH = 0.018    #: *a filled eye opening is at least this wide (m) ...
FILL_EYE_MIN_AREA = 8e-5      #: *... has at least this area seen from the front (m^2) ...
FILL_MIN_BOX_FRAC = 0.45     #: *... and its filled area covers this much of its box


def _fill_faces(V, F, ratio=FILL_EDGE_RATIO, min_edge=FILL_MIN_EDGE):
    """*Triangles that look like hole filling (no new vertices: long edges spanning an
    opening between vertices whose own edges are short). (m,) bool."""
    E = np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2)
    m_v = np.full(len(V), np.inf)
    for j in range(3):
        np.minimum.at(m_v, F[:, j], E[:, j])
        np.minimum.at(m_v, F[:, (j + 1) % 3], E[:, j])
    lmax = E.max(1)
    return (lmax > ratio * m_v[F].max(1)) & (lmax > min_edge)


def _fill_patches(V, F, mask):
    """Vertex sets of the vertex-connected components of the faces ``mask``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    Fm = F[mask]
    if len(Fm) == 0:
        return []
    u, inv = np.unique(Fm, return_inverse=True)
    inv = inv.reshape(-1, 3)
    e = np.concatenate([inv[:, [0, 1]], inv[:, [1, 2]]])
    G = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(u), len(u)))
    _, lab = connected_components(G, directed=False)
    return [u[lab == c] for c in np.unique(lab)]


def _covers_centre(V, Fm, p):
    """*Whether the faces ``Fm`` touching vertex set ``p`` cover (seen from the front,
    (z, y)) the centre of the bounding box of ``p`` and most of the box: an opening
    closed by a filled disk (an open eye), not a sliver filled along a lid (small gaps
    between a lid and the eyeball: 12-13 mm wide, ~30 mm^2 on remeshed HM08 heads; the
    ICT eye openings: 23-25 mm, 190-270 mm^2)."""
    c = 0.5 * (V[p][:, [2, 1]].min(0) + V[p][:, [2, 1]].max(0))
    f = Fm[np.isin(Fm, p).all(1)]
    A, B, C = (V[f[:, k]][:, [2, 1]] for k in range(3))

    def cr(P, Q, R):
        return (Q[:, 0] - P[:, 0]) * (R[:, 1] - P[:, 1]) - (Q[:, 1] - P[:, 1]) * (R[:, 0] - P[:, 0])
    c1 = cr(A, B, np.broadcast_to(c, A.shape))
    c2 = cr(B, C, np.broadcast_to(c, A.shape))
    c3 = cr(C, A, np.broadcast_to(c, A.shape))
    inside = ((c1 >= 0) & (c2 >= 0) & (c3 >= 0)) | ((c1 <= 0) & (c2 <= 0) & (c3 <= 0))
    # ... and fill most of it (a lens-shaped opening fills ~2/3 of its box, a sliver along
    # a lid much less)
    area = 0.5 * np.abs(cr(A, B, C)).sum()
    box = np.prod(V[p][:, [2, 1]].max(0) - V[p][:, [2, 1]].min(0))
    return bool(inside.any()) and area >= max(FILL_MIN_BOX_FRAC * box, FILL_EYE_MIN_AREA)


def _eye_corners_from_fill(V, F, fill, bridge, D, out, box=None):
    """*An open eye closed by hole filling: the corners are the ends of the filled
    patch's rim along its principal direction (the curvature loop around such a patch is
    a broad band, the rim is exact)."""
    if not fill.any():
        return
    eb = EYE_BOX if box is None else box
    C = V[F].mean(1)
    x0, x1 = bridge[0] - 1.5 * eb["rear"] * D[0], bridge[0] + eb["front"] * D[0]
    y0, y1 = bridge[1] - 1.2 * eb["bottom"] * D[1], bridge[1] + eb["top"] * D[1]
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        m = fill & (C[:, 0] > x0) & (C[:, 0] < x1) & (C[:, 1] > y0) & (C[:, 1] < y1) \
            & (sgn * C[:, 2] > 0.0) & (sgn * C[:, 2] < eb["half_width"] * D[2])
        pats = [p for p in _fill_patches(V, F, m) if np.ptp(V[p, 2]) > FILL_EYE_MIN_WIDTH
                and _covers_centre(V, F[m], p)]
        if not pats:
            continue
        R = max(pats, key=lambda p: np.ptp(V[p, 2]))
        Q = V[R][:, [2, 1]] * np.array([sgn, 1.0])
        Qc = Q - Q.mean(0)
        a = np.linalg.svd(Qc, full_matrices=False)[2][0]
        if a[0] < 0:
            a = -a
        t = Qc @ a
        for kind, j in (("inner", R[np.argmin(t)]), ("outer", R[np.argmax(t)])):
            p, rule = V[j], f"{side} eye opening (hole-filled patch): {kind} end of its rim"
            if kind in EYE_FILL_EXTEND:
                q = _lid_lines_meet(Qc, a, t, kind)
                if q is not None:
                    zy = (q + Q.mean(0)) * np.array([sgn, 1.0])
                    hit = _front_hit(V, F, np.array([V[j, 0], zy[1], zy[0]]))
                    if hit is not None and abs(hit[0] - V[j, 0]) < 0.01:
                        p, j = hit, -1
                        rule += ", extended to where its upper and lower lid lines meet"
            out[f"eye_{kind}_{side}"] = _lm(p, j, 0.8, rule)


#: *hole-filled eye openings: extend these ends of the rim to where the lid lines meet (a
#: scan's eye hole can stop short of the canthus: ICT heads ~3 mm at the inner end)
EYE_FILL_EXTEND = ("inner",)
EYE_LID_FIT = 0.006     #: *... fitting the lid lines on the rim this far (m) from the end
EYE_LID_MAX_EXT = 0.005  #: *... and extending by at most this (m)


def _lid_lines_meet(Qc, a, t, kind):
    """*Where the lines fitted to the upper and the lower rim points near one end of an
    eye opening meet, (2,) in the centred (z, y) coordinates ``Qc``; None when that is not
    beyond the end (by at most ``EYE_LID_MAX_EXT``)."""
    sg = -1.0 if kind == "inner" else 1.0
    tt = sg * t                      # grows toward the end
    te = tt.max()
    b = np.array([-a[1], a[0]])
    u = Qc @ b
    near = tt > te - EYE_LID_FIT
    ue = u[np.argmax(tt)]
    lines = []
    for m in (near & (u > ue + 1e-4), near & (u < ue - 1e-4)):
        if m.sum() < 2 or np.ptp(tt[m]) < 1e-3:
            return None
        lines.append(np.polyfit(tt[m], u[m], 1))
    (k1, c1), (k2, c2) = lines
    if abs(k1 - k2) < 1e-6:
        return None
    ts = (c2 - c1) / (k1 - k2)
    if not (te < ts <= te + EYE_LID_MAX_EXT):
        return None
    return sg * ts * a + (k1 * ts + c1) * b


def _eye_corners(V, F, ks, front, normal, bridge, D, out, box=None):
    """*Eye corners from the eye-opening loop (see the module docstring)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    eb = EYE_BOX if box is None else box
    thr = np.quantile(ks[front], 1.0 - EYE_TOP_FRACTION)
    hot = np.zeros(len(V), bool)
    hot[front[ks[front] >= thr]] = True
    if normal is not None:
        hot &= np.nan_to_num(np.asarray(normal)[:, 0]) > 0.0
    x0, x1 = bridge[0] - eb["rear"] * D[0], bridge[0] + eb["front"] * D[0]
    y0, y1 = bridge[1] - eb["bottom"] * D[1], bridge[1] + eb["top"] * D[1]
    box_m = hot & (V[:, 0] > x0) & (V[:, 0] < x1) & (V[:, 1] > y0) & (V[:, 1] < y1)
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        inb = box_m & (sgn * V[:, 2] > eb["inner"] * D[2]) & (sgn * V[:, 2] < eb["half_width"] * D[2])
        ids = np.flatnonzero(inb)
        m = None
        if len(ids):
            e = E[inb[E[:, 0]] & inb[E[:, 1]]]
            G = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(V), len(V)))
            _, lab = connected_components(G, directed=False)
            best = -1.0
            for lb in np.unique(lab[ids]):  # the loop: the component widest along Z
                mm = ids[lab[ids] == lb]
                if np.ptp(V[mm, 2]) > best:
                    best, m = float(np.ptp(V[mm, 2])), mm
        for kind in ("inner", "outer"):
            name = f"eye_{kind}_{side}"
            if m is not None and len(m) >= 2:
                yc = 0.5 * (V[m, 1].min() + V[m, 1].max())
                dy = np.abs(V[m, 1] - yc)
                band = m[dy <= max(eb["band"] * 0.5 * np.ptp(V[m, 1]), dy.min()) + 1e-9]
                zz = sgn * V[band, 2]
                if kind == "inner":
                    j = band[np.argmin(zz + eb["rear_weight"] * (V[band, 0] - V[band, 0].min()))]
                else:
                    j = band[np.argmax(zz)]
                out[name] = _lm(V[j], j, 0.7, f"{side} eye-opening loop (top 10 % curvature, "
                                f"half box at the bridge): {kind} end at the loop's mid height")
            else:
                guess = [-0.015, -0.005, 0.020] if kind == "inner" else [-0.017, -0.005, 0.045]
                g = bridge + np.array([guess[0], guess[1], sgn * guess[2]])
                out[name] = _lm(g, -1, 0.1, "fallback: no high-curvature vertex in the eye "
                                "box; typical offset from the bridge")


def _alar(V, F, out, tip, prof, chin=None):
    occ = {}
    if ALAR_RULE in ("occlusion", "combo") and chin is not None:
        r = _alar_from_occlusion(V, F, out, tip, chin)
        occ = r
        if ALAR_RULE == "occlusion" and all(v is not None for v in r.values()):
            for side, p in r.items():
                out[f"alar_{side}"] = _lm(p, -1, 0.6, "nose occlusion curve (camera below "
                                          "the chin): local minimum of p.(0.2,0,+-1) "
                                          "closest to the proportional guess")
            return
    ya = tip[1] - 0.002
    P, _, seg = _section_segments(V, F, 1, ya)
    ein = {s: out[f"eye_inner_{s}"].position for s in ("left", "right")}
    eout = {s: out[f"eye_outer_{s}"].position for s in ("left", "right")}
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        name = f"alar_{side}"
        zi, zo = abs(ein[side][2]), abs(eout[side][2])
        guess = np.array([ein[side][0], tip[1], sgn * (zi + 0.2 * (zo - zi))])
        if occ.get(side) is not None:
            guess = occ[side].copy()
            guess[1] = ya
        zmid = 0.5 * (zi + zo)
        found = None
        if len(seg):
            # front-visible contour of the section: max X per Z bin
            a, b = P[seg[:, 0]], P[seg[:, 1]]
            zs = np.arange(0.0, zmid, 0.0005)
            best = np.full(len(zs), -np.inf)
            za, zb = sgn * a[:, 2], sgn * b[:, 2]
            for k, z in enumerate(zs):
                m = ((za - z) * (zb - z) <= 0) & (za != zb)
                if m.any():
                    t = (z - za[m]) / (zb[m] - za[m])
                    xs = a[m, 0] + t * (b[m, 0] - a[m, 0])
                    best[k] = xs.max()
            ok = np.isfinite(best)
            if ok.sum() > 10:
                zs, xs = zs[ok], gaussian_filter1d(best[ok], 1.0)
                f = 0.2 * xs + zs
                cand = [k for k in range(1, len(f) - 1) if f[k] <= f[k - 1] and f[k] < f[k + 1]]
                cand = [k for k in cand if zs[k] > 0.003]
                if cand:
                    pts = np.array([[xs[k], ya, sgn * zs[k]] for k in cand])
                    found = pts[np.argmin(np.linalg.norm(pts - guess, axis=1))]
        if found is not None:
            out[name] = _lm(found, -1, 0.6, "front contour at the tip height: local minimum of "
                            "p.(0.2,0,+-1) closest to the proportional guess")
        else:
            out[name] = _lm(guess, -1, 0.1, "fallback: proportional guess (tip height, "
                            "inner-eye depth, 0.2 from inner to outer eye)")


# --------------------------------------------------------------------------- nose occlusion
#: nose occlusion curve: camera on the symmetry plane, this offset from the chin (m)
NOSE_CAMERA_OFFSET = (0.10, -0.20)
#: alar rule: "multipie" (default) = Multi-PIE 31/35, the alar base at the subnasale's
#: height (:func:`_alar_multipie`; HM08 median 2.2/2.2 mm against template vertices
#: 7121/360, ICT 1.9/1.6 mm). The former rules find a different point, the alar crease at
#: the nose-tip height (measured against the former template vertices 11753/5139):
#: "combo" = the occlusion-curve candidate seeds the section-contour valley search (HM08
#: median 4.2/4.9 mm); "occlusion" = the occlusion-curve candidate itself (7.9/6.7 mm);
#: "section" = the section contour with the proportional guess (8.4/8.0 mm)
ALAR_RULE = "multipie"
#: *Multi-PIE alar points: at the subnasale's height plus this (m) ...
ALAR_ABOVE_SUBNASALE = 0.0005
#: *... this fraction of the outer eye corners' mean |z| out from the midline
ALAR_Z_EYE_OUTER = 0.28


def _alar_multipie(V, F, out, subn):
    """*Multi-PIE 31/35 (the outer ends of the lower nose contour, where the alar base
    meets the upper lip): at the subnasale's height, ``ALAR_Z_EYE_OUTER`` x the outer eye
    corners' mean |z| from the midline, on the first surface seen from the front."""
    zo = 0.5 * (abs(out["eye_outer_left"].position[2]) + abs(out["eye_outer_right"].position[2]))
    y = subn[1] + ALAR_ABOVE_SUBNASALE
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        p = np.array([subn[0], y, sgn * ALAR_Z_EYE_OUTER * zo])
        hit = _front_hit(V, F, p)
        conf = min(out["eye_outer_left"].confidence, out["eye_outer_right"].confidence,
                   out["subnasale"].confidence)
        if hit is not None and abs(hit[0] - subn[0]) < 0.03:
            out[f"alar_{side}"] = _lm(hit, -1, 0.8 * conf, "subnasale height, "
                                      f"{ALAR_Z_EYE_OUTER:g} x the outer eye corners' |z|, "
                                      "on the surface seen from the front (Multi-PIE 31/35)")
        else:
            out[f"alar_{side}"] = _lm(p + [-0.008, 0, 0], -1, 0.1, "fallback: no surface in "
                                      "front at the subnasale height; typical offset")
ALAR_BAND_UP = 0.005  #: occlusion-curve candidates at most this far above the tip (m)
NOSE_PLANE_BELOW_TIP = 0.005  #: only geometry above the nose tip height minus this (m)


def _ray_hits(O, D, A, B, C, eps=1e-9, *, cells=64):
    """Whether the segments O -> O + D (k, 3) from one origin O (3,) hit any triangle
    (A, B, C) (t, 3) strictly inside: (k,) bool.

    All segments share their origin, so triangles and segment ends are projected
    (gnomonic, about the mean direction) onto a plane in front of ``O`` and binned in a
    ``cells`` x ``cells`` grid; each segment is tested (Moeller-Trumbore) only against the
    triangles whose projected box covers its cell: the same answer as testing every pair
    (:func:`_ray_hits_all`), in about O(k + t) instead of O(k t). Triangles reaching
    behind the projection plane are tested against every segment."""
    O = np.asarray(O, np.float64)
    D = np.asarray(D, np.float64)
    out = np.zeros(len(D), bool)
    if len(D) == 0 or len(A) == 0:
        return out
    w = D.sum(0)
    if not np.linalg.norm(w) > 0:
        return _ray_hits_all(O, D, A, B, C, eps)
    w /= np.linalg.norm(w)
    e1 = np.cross(w, [1.0, 0, 0] if abs(w[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(w, e1)
    dq = D @ w
    if not (dq > 1e-12).all():
        return _ray_hits_all(O, D, A, B, C, eps)
    uq = np.stack([D @ e1, D @ e2], 1) / dq[:, None]
    T3 = np.stack([A, B, C], 1) - O                       # (t, 3, 3)
    dt = T3 @ w
    front = (dt > 1e-12 * max(1.0, float(np.abs(T3).max()))).all(1)
    ut = np.stack([T3 @ e1, T3 @ e2], 2) / np.where(front[:, None], dt, 1.0)[:, :, None]
    lo_q, hi_q = uq.min(0), uq.max(0)
    span = np.maximum(hi_q - lo_q, 1e-12)
    g = lambda x, k: np.clip(np.floor((x - lo_q[k]) / span[k] * cells).astype(np.int64), 0, cells - 1)  # noqa: E731
    tri = np.flatnonzero(front)
    bl, bh = ut[tri].min(1), ut[tri].max(1)
    inside = (bh[:, 0] >= lo_q[0]) & (bl[:, 0] <= hi_q[0]) & (bh[:, 1] >= lo_q[1]) & (bl[:, 1] <= hi_q[1])
    tri, bl, bh = tri[inside], bl[inside], bh[inside]
    x0, x1, y0, y1 = g(bl[:, 0], 0), g(bh[:, 0], 0), g(bl[:, 1], 1), g(bh[:, 1], 1)
    nx, ny = x1 - x0 + 1, y1 - y0 + 1
    cnt = nx * ny
    rep = np.repeat(np.arange(len(tri)), cnt)
    off = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    cx = x0[rep] + off % nx[rep]
    cy = y0[rep] + off // nx[rep]
    cell_t = cx * cells + cy
    order = np.argsort(cell_t, kind="stable")
    cell_t, tri_c = cell_t[order], tri[rep[order]]
    start = np.searchsorted(cell_t, np.arange(cells * cells))
    stop = np.searchsorted(cell_t, np.arange(cells * cells), side="right")
    cq = g(uq[:, 0], 0) * cells + g(uq[:, 1], 1)
    back = np.flatnonzero(~front)                        # always tested
    for c in np.unique(cq):
        qi = np.flatnonzero(cq == c)
        ti = np.concatenate([tri_c[start[c]:stop[c]], back])
        if len(ti):
            out[qi] = _ray_hits_all(O, D[qi], A[ti], B[ti], C[ti], eps)
    return out


def _ray_hits_all(O, D, A, B, C, eps=1e-9):
    """:func:`_ray_hits` by testing every segment against every triangle (in chunks)."""
    out = np.zeros(len(D), bool)
    e1, e2 = B - A, C - A
    for s in range(0, len(D), 256):
        d = D[s:s + 256][:, None, :]
        p = np.cross(d, e2[None])
        det = np.einsum("kti,ti->kt", p, e1)
        ok = np.abs(det) > 1e-20
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tv = (O[None, :] - A)[None]  # (1, t, 3): one origin for all rays
        u = (tv * p).sum(-1) * inv
        q = np.cross(tv, e1[None])
        v = (d * q).sum(-1) * inv
        t = (q * e2[None]).sum(-1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6) & (t < 1 - 1e-4)
        out[s:s + 256] = hit.any(1)
    return out


def nose_occlusion_curve(V, F, tip, chin, *, half_width=None, camera=None,
                         plane_below_tip=NOSE_PLANE_BELOW_TIP):
    """The nose occlusion curve of §6/§7 (canonical frame).

    A camera on the symmetry plane offset from the chin looks up at the face; only the
    surface above a horizontal plane slightly below the nose tip counts (the mouth would
    hide the nose). The curve is the boundary of the completely visible triangles: it
    wraps across the front of the nose and runs along the creases where the nose wings
    hide the cheek.

    Parameters
    ----------
    V : (n, 3) float64
        Canonical frame (+X forward, +Y up, +Z right).
    F : (m, 3) int64
    tip, chin : (3,) float64
        Nose tip and chin landmarks.
    half_width : float, optional
        Keep |z| below this (default 4 cm).
    camera : (3,) float64, optional
        Camera position (default ``chin + (0.10, -0.20, 0)``).
    plane_below_tip : float

    Returns
    -------
    list of (k, 3) float64
        Polylines (edges between visible and not visible triangles, chained), longest
        first; each runs through mesh vertices.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    tip = np.asarray(tip, dtype=np.float64)
    chin = np.asarray(chin, dtype=np.float64)
    hw = 0.04 if half_width is None else float(half_width)
    cam = (np.array([chin[0] + NOSE_CAMERA_OFFSET[0], chin[1] + NOSE_CAMERA_OFFSET[1], 0.0])
           if camera is None else np.asarray(camera, dtype=np.float64))
    y0 = tip[1] - plane_below_tip
    Cf = V[F].mean(1)
    above = (V[F, 1] > y0).all(1)
    near = above & (np.abs(Cf[:, 2]) < hw) & (Cf[:, 1] < tip[1] + 0.03) \
        & (Cf[:, 0] > tip[0] - 0.05)
    occ = above & (Cf[:, 0] > tip[0] - 0.07) & (np.abs(Cf[:, 2]) < hw + 0.02) \
        & (Cf[:, 1] < tip[1] + 0.05)
    fi = np.flatnonzero(near)
    if len(fi) == 0:
        return []
    vid = np.unique(F[fi])
    A, B, C = V[F[occ, 0]], V[F[occ, 1]], V[F[occ, 2]]
    hidden = np.zeros(len(V), bool)
    hidden[vid] = _ray_hits(cam, V[vid] - cam, A, B, C)
    n = np.cross(V[F[fi, 1]] - V[F[fi, 0]], V[F[fi, 2]] - V[F[fi, 0]])
    facing = np.einsum("ij,ij->i", n, cam - Cf[fi]) > 0
    vis = np.zeros(len(F), bool)
    vis[fi] = facing & ~hidden[F[fi]].any(1)
    # boundary edges: between a visible triangle and a non-visible one of the region
    E = np.concatenate([F[fi][:, [0, 1]], F[fi][:, [1, 2]], F[fi][:, [2, 0]]])
    fe = np.tile(fi, 3)
    Es = np.sort(E, axis=1)
    key = Es[:, 0] * len(V) + Es[:, 1]
    order = np.argsort(key, kind="stable")
    key, fe, Es = key[order], fe[order], Es[order]
    same = np.flatnonzero(key[:-1] == key[1:])
    bnd = Es[same][vis[fe[same]] != vis[fe[same + 1]]]
    if len(bnd) == 0:
        return []
    u, inv = np.unique(bnd, return_inverse=True)
    chains = _chain(len(u), inv.reshape(-1, 2))
    lines = [V[u[idx]] for idx, _ in chains if len(idx) >= 2]
    lines.sort(key=lambda L: -np.linalg.norm(np.diff(L, axis=0), axis=1).sum())
    return lines


def _alar_from_occlusion(V, F, out, tip, chin):
    """*Alar points from the nose occlusion curve (paper §6): local minima of
    p . (0.2, 0, +-1) along the curve between the eyes' midpoints, the one closest to the
    proportional guess. Returns {side: (3,) or None}."""
    ein = {s: out[f"eye_inner_{s}"].position for s in ("left", "right")}
    eout = {s: out[f"eye_outer_{s}"].position for s in ("left", "right")}
    zmid = max(0.5 * (abs(ein[s][2]) + abs(eout[s][2])) for s in ein)
    lines = nose_occlusion_curve(V, F, tip, chin, half_width=zmid)
    res = {}
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        zi, zo = abs(ein[side][2]), abs(eout[side][2])
        guess = np.array([ein[side][0], tip[1], sgn * (zi + 0.2 * (zo - zi))])
        zm = 0.5 * (zi + zo)
        cand = []
        for L in lines:
            f = 0.2 * L[:, 0] + sgn * L[:, 2]
            for k in range(len(L)):
                if not (0.003 < sgn * L[k, 2] < zm and L[k, 1] < tip[1] + ALAR_BAND_UP):
                    continue
                lo, hi = max(k - 3, 0), min(k + 4, len(L))
                if f[k] <= f[lo:hi].min() + 1e-12:
                    cand.append(L[k])
        res[side] = (min(cand, key=lambda p: np.linalg.norm(p - guess)) if cand else None)
    return res
