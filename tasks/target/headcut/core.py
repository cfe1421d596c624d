"""Head extraction: find the head on a full body or a bust and cut below the neck.

Pure core: arrays in, arrays out. Runs after ``clean`` (closed outer shell, any frame and
units) and before ``orient``. The paper removed torsos and shoulders by hand (§4); we do it
automatically.

Rule
----
1. Long axis = the thin-shell inertia axis with the smallest moment (a body's height, a
   bust's head-to-shoulders axis).
2. Girth profile along it: surface area per unit length in ``n_bins`` slabs (area-weighted
   surface samples), smoothed; proportional to the perimeter of the cross-section.
3. From each end, the *head blob* is the part up to the first girth maximum; the *neck* is
   the least girth between that maximum and the first slab, farther in, whose girth exceeds
   ``shoulder_ratio`` times the blob's maximum (shoulders, a torso). An end qualifies when
   there is such a rise, the neck is at most ``neck_ratio`` times the blob's maximum girth,
   and the blob is head-sized: at least ``min_head_frac`` of the length and at most
   ``max_head_frac`` of it.
   The shoulders must come within 1.5 blob lengths of the neck, and the neck slab must be
   one piece (two ankles are two pieces: feet do not qualify).
3b. *Shoulder stub* (a bust cut just below the shoulders has less area beyond the neck
   than the head has): if rule 3 fails, a local girth minimum at most ``stub_neck_ratio``
   of the blob's largest girth, at least ``stub_min_head_frac`` of the length from the end,
   beyond which (the closing cap excepted) some slab is ``stub_width_ratio`` times wider
   than the blob's widest slab, is the neck, if it is narrower than 0.85 times the blob's
   widest slab. A head with a plain neck stub has nothing
   wider than the head below its neck.
4. If both ends qualify, the rounder blob (width/length nearer 1) is the head.
   If none qualifies, nothing is cut: the input already is a head (a neck stub without
   shoulders beyond it is kept).
4b. A cut that would remove more than 70 % of the area needs something clearly wider than
   the head beyond the neck (1.3 times its widest slab: a torso); otherwise nothing is
   cut (a head with a wide neck is not cut through the face).
5. Cut with the plane through the neck section perpendicular to the long axis; keep the
   connected part on the head side that holds the head end (raised arms are dropped);
   close each cut loop with a fan around its centroid.
6. *Face check* (:mod:`tasks.target.headcut.face`, when the face models are given): a cut whose
   head shows no face is moved below the face the face prior finds at one end.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.ndimage import gaussian_filter1d
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import sample_surface, surface_moments, triangle_areas as _areas

__all__ = ["HeadCut", "extract_head", "girth_profile", "keep_all", "cut_plane"]


@dataclass
class HeadCut:
    """Output of :func:`extract_head`.

    Attributes
    ----------
    V : (n, 3) float64
        Kept vertices (input positions unchanged) then the fan centres.
    F : (m, 3) int64
    orig_vid : (n,) int64
        Input vertex of each output vertex; -1 for fan centres.
    orig_fid : (m,) int64
        Input face of each output face; -1 for fan faces.
    kept_faces : (m_in,) bool
        Mask of the input faces that were kept.
    cut : bool
        Whether anything was cut.
    plane_point, plane_normal : (3,) float64
        The cut plane; the normal points toward the head (NaN when nothing was cut).
    area_removed_frac : float
        Fraction of the input surface area removed.
    description : str
        One line for the report.
    details : dict
    """

    V: np.ndarray
    F: np.ndarray
    orig_vid: np.ndarray
    orig_fid: np.ndarray
    kept_faces: np.ndarray
    cut: bool
    plane_point: np.ndarray
    plane_normal: np.ndarray
    area_removed_frac: float
    description: str
    details: dict = field(default_factory=dict)


def _samples(V, F, n, seed):
    return sample_surface(V, F, n, seed)[0]


def _long_axis(V, F):
    cen, C, _ = surface_moments(V, F, what="headcut: the mesh")
    w, e = np.linalg.eigh(C)
    return cen, e[:, -1]  # largest second moment = smallest moment of inertia


def girth_profile(S: np.ndarray, axis: np.ndarray, n_bins: int = 100, smooth_bins: float = 1.0):
    """Surface samples per slab along ``axis``: (t_centres (n_bins,), girth (n_bins,), t)."""
    t = S @ axis
    lo, hi = t.min(), t.max()
    edges = np.linspace(lo, hi, n_bins + 1)
    h, _ = np.histogram(t, bins=edges)
    g = gaussian_filter1d(h.astype(np.float64), smooth_bins, mode="nearest")
    return 0.5 * (edges[1:] + edges[:-1]), g, t


def _pieces(P2, r):
    """Number of clusters of 2-D points linked within ``r``."""
    if len(P2) < 2:
        return len(P2)
    pairs = cKDTree(P2).query_pairs(r, output_type="ndarray")
    G = sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                          shape=(len(P2), len(P2)))
    k, lab = connected_components(G, directed=False)
    big = np.bincount(lab) >= max(5, 0.05 * len(P2))
    return int(big.sum())


def _slab_widths(S, t, axis, n_bins):
    """Largest 2-D extent of the samples of each slab across ``axis``: (n_bins,)."""
    u = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    P2 = np.stack([S @ u, S @ w], 1)
    b = np.clip(((t - t.min()) / (np.ptp(t) + 1e-300) * n_bins).astype(int), 0, n_bins - 1)
    out = np.zeros(n_bins)
    for i in range(n_bins):
        Q = P2[b == i]
        if len(Q) >= 3:
            out[i] = max(np.ptp(Q[:, 0]), np.ptp(Q[:, 1]),
                         np.ptp(Q @ [0.7071, 0.7071]), np.ptp(Q @ [0.7071, -0.7071]))
    return out


def _stub_candidate(g, wd, *, stub_neck_ratio, stub_width_ratio, min_head_frac,
                    max_head_frac, end_bins=2):
    """The shoulder-stub rule: a bust cut just below the shoulders has less area beyond
    the neck than the head, but its cross-sections there are *wider* than the head's widest.
    Scan local girth minima beyond the head blob's first maximum, narrowest first; the
    neck qualifies when it is at most ``stub_neck_ratio`` of the blob's largest girth and
    some slab beyond it (the last ``end_bins`` excepted: a closing cap) is at least
    ``stub_width_ratio`` times wider than any slab of the blob, and the neck is narrower
    than 0.85 times the blob's widest slab (a head narrows to its neck; a neck stub on a
    cap does not). Returns the neck index or None."""
    n = len(g)
    imax = next((i for i in range(1, n - 1) if g[i] >= g[i - 1] and g[i] >= g[i + 1]
                 and g[i] > 0), None)
    if imax is None:
        return None
    mins = [i for i in range(imax + 1, n - end_bins - 1) if g[i] <= g[i - 1] and g[i] <= g[i + 1]]
    for i in sorted(mins, key=lambda i: g[i]):
        frac = (i + 0.5) / n
        if not (min_head_frac <= frac <= max_head_frac):
            continue
        if g[i] > stub_neck_ratio * g[: i + 1].max():
            continue
        if wd[i] > 0.85 * wd[end_bins: i + 1].max():  # a head narrows to its neck
            continue
        beyond = wd[i + 1: min(n - end_bins, i + 1 + int(1.5 * (i + 1)))]
        if len(beyond) and beyond.max() >= stub_width_ratio * wd[: i + 1].max():
            return i
    return None


def _end_candidate(tc, g, *, shoulder_ratio, neck_ratio, min_head_frac, max_head_frac):
    """Scan the girth profile from index 0 inward. Returns (neck index, blob max index) or None."""
    n = len(g)
    imax = None
    for i in range(1, n - 1):
        if g[i] >= g[i - 1] and g[i] >= g[i + 1] and g[i] > 0:
            imax = i
            break
    if imax is None:
        return None
    gm = g[: imax + 1].max()
    rise = np.flatnonzero(g[imax:] > shoulder_ratio * gm)
    if not len(rise):
        return None
    j = imax + rise[0]
    # a head may have two local maxima (cranium, jaw): take the blob max up to the neck
    ineck = imax + int(np.argmin(g[imax:j + 1]))
    gm = g[: ineck + 1].max()
    if g[ineck] > neck_ratio * gm:
        return None
    if j - ineck > 1.5 * (ineck + 1):  # shoulders come within ~1.5 head lengths of the neck
        return None
    frac = (ineck + 0.5) / n
    if not (min_head_frac <= frac <= max_head_frac):
        return None
    return ineck, int(np.argmax(g[: ineck + 1]))


@dataclass(frozen=True)
class HeadcutOptions:
    """The keyword parameters of :func:`extract_head` (documented there)."""

    n_bins: int = 100
    n_samples: int = 60000
    shoulder_ratio: float = 1.25
    neck_ratio: float = 0.9
    min_head_frac: float = 0.06
    max_head_frac: float = 0.8
    stub_neck_ratio: float = 0.75
    stub_width_ratio: float = 1.05
    stub_min_head_frac: float = 0.35
    max_removed_frac: float = 0.7
    body_width_ratio: float = 1.3
    face_only_fill_frac: float = 0.12
    seed: int = 0


def _head_end(sign, S, t, tc, g, wd, ax, ar, opt: HeadcutOptions):
    """The neck of the head at the ``sign`` end of the long axis (+1: the +axis end), or
    None: the shoulder rule, else the shoulder-stub rule, on the girth profile; the neck
    slab must be one piece (a neck is one piece, two ankles are two), trying the nearest
    one-piece slab when a clear neck is tilted. Returns the end's figures (position of
    the neck, rule, width beyond it, roundness of the head, neck girth)."""
    n_bins, n_samples = opt.n_bins, opt.n_samples
    L = tc[-1] - tc[0]
    gg = g[::-1] if sign > 0 else g  # +1: the head at the +axis end
    tt = tc[::-1] if sign > 0 else tc
    r = _end_candidate(tt, gg, shoulder_ratio=opt.shoulder_ratio, neck_ratio=opt.neck_ratio,
                       min_head_frac=opt.min_head_frac, max_head_frac=opt.max_head_frac)
    rule = "shoulders"
    if r is None:
        i = _stub_candidate(gg, wd[::-1] if sign > 0 else wd,
                            stub_neck_ratio=opt.stub_neck_ratio,
                            stub_width_ratio=opt.stub_width_ratio,
                            min_head_frac=opt.stub_min_head_frac, max_head_frac=opt.max_head_frac)
        r = None if i is None else (i, int(np.argmax(gg[: i + 1])))
        rule = "shoulder stub"
    if r is None:
        return None
    ineck, imax = r
    # pieces of the neck slab: a neck is one piece (two ankles are two)
    half = 0.5 * L / n_bins
    u = np.cross(ax, [1.0, 0, 0] if abs(ax[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(ax, u)
    spacing = np.sqrt(ar.sum() / n_samples)

    def n_pieces(i):
        sl = np.abs(t - tt[i]) <= half
        return _pieces(np.stack([S[sl] @ u, S[sl] @ w], 1), 3.0 * spacing)

    pieces = n_pieces(ineck)
    neck_lim = opt.stub_neck_ratio if rule == "shoulder stub" else opt.neck_ratio
    if pieces != 1 and (rule == "shoulder stub" or gg[ineck] <= 0.6 * gg[: ineck + 1].max()):
        # a clear neck, tilted: the slab may graze the chin, and thin slabs sample a ring
        # sparsely; take the nearest one-piece slab, toward the shoulders first
        for off in (1, 2, 3, -1, -2):
            i = ineck + off
            if 0 < i < n_bins - 2 and gg[i] <= neck_lim * gg[: ineck + 1].max() \
                    and n_pieces(i) == 1:
                ineck, pieces = i, 1
                break
    sl = np.abs(t - tt[ineck]) <= half
    P2 = np.stack([S[sl] @ u, S[sl] @ w], 1)
    width = np.ptp(P2, axis=0).max() if len(P2) else 0.0
    length = abs(tt[ineck] - tt[0])
    if pieces != 1:
        return None
    wdd = wd[::-1] if sign > 0 else wd
    beyond = float(wdd[ineck + 1:].max() / max(float(wdd[: ineck + 1].max()), 1e-300)) \
        if ineck + 1 < len(wdd) else 0.0
    return {"sign": sign, "t_neck": float(tt[ineck]), "pieces": pieces, "rule": rule,
            "beyond_width_ratio": beyond,
            "roundness": float(min(width, length) / max(width, length, 1e-300)),
            "neck_girth_rel": float(gg[ineck] / gg[: ineck + 1].max())}


def extract_head(V: np.ndarray, F: np.ndarray, *, n_bins: int = 100, n_samples: int = 60000,
                 shoulder_ratio: float = 1.25, neck_ratio: float = 0.9,
                 min_head_frac: float = 0.06, max_head_frac: float = 0.8,
                 stub_neck_ratio: float = 0.75, stub_width_ratio: float = 1.05,
                 stub_min_head_frac: float = 0.35, max_removed_frac: float = 0.7,
                 body_width_ratio: float = 1.3, filled: np.ndarray | None = None,
                 face_only_fill_frac: float = 0.12, seed: int = 0) -> HeadCut:
    """Find the head and cut below the neck (see the module docstring for the rule).

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
        Closed outer shell (``clean`` output), any frame and units.
    n_bins : int
        Slabs of the girth profile along the long axis.
    n_samples : int
        Area-weighted surface samples for the profile.
    shoulder_ratio : float
        Girth beyond the neck, relative to the head's widest girth, that counts as
        shoulders or a torso.
    neck_ratio : float
        Largest neck girth relative to the head's widest girth.
    min_head_frac, max_head_frac : float
        Head blob length (end to neck) as a fraction of the long-axis length.
    stub_neck_ratio, stub_width_ratio, stub_min_head_frac : float
        The shoulder-stub rule (rule 3b of the module docstring): largest neck girth
        relative to the head's, least width of a slab beyond the neck relative to the
        head's widest slab, least head length as a fraction of the long axis.
    max_removed_frac, body_width_ratio : float
        A cut that would remove more than ``max_removed_frac`` of the area needs a body
        beyond the neck: its widest slab at least ``body_width_ratio`` times the head's
        widest (rule 4b); otherwise nothing is cut.
    filled : (m,) bool or None
        Faces that ``clean`` added to close holes. A filled opening of at least
        ``face_only_fill_frac`` of the area that faces sideways of the long axis (the open
        back of a face-only scan; a bust's open bottom faces along it) makes the input a
        face-only scan: nothing is cut (rule 0).
    seed : int

    Returns
    -------
    HeadCut
    """
    opt = HeadcutOptions(n_bins=n_bins, n_samples=n_samples, shoulder_ratio=shoulder_ratio,
                         neck_ratio=neck_ratio, min_head_frac=min_head_frac,
                         max_head_frac=max_head_frac, stub_neck_ratio=stub_neck_ratio,
                         stub_width_ratio=stub_width_ratio,
                         stub_min_head_frac=stub_min_head_frac,
                         max_removed_frac=max_removed_frac, body_width_ratio=body_width_ratio,
                         face_only_fill_frac=face_only_fill_frac, seed=seed)
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    if len(F) < 4:
        raise MeshError("headcut: the mesh has fewer than 4 triangles")
    ar = _areas(V, F)
    cen, ax = _long_axis(V, F)
    # rule 0: a face-only scan is not cut
    if filled is not None:
        fo = face_only_opening(V, F, np.asarray(filled, bool), ax, min_frac=opt.face_only_fill_frac)
        if fo is not None:
            return keep_all(V, F, f"nothing cut: a face-only scan (its open back, "
                                  f"{100 * fo['area_frac']:.0f} % of the area, was filled)",
                            {"long_axis": ax.tolist(), "face_only": fo})
    # the girth and width profiles along the long axis
    S = _samples(V, F, opt.n_samples, opt.seed)
    tc, g, t = girth_profile(S, ax, opt.n_bins)
    wd = _slab_widths(S, t, ax, opt.n_bins)
    # each end that qualifies as a head above a neck
    ends = [e for e in (_head_end(sign, S, t, tc, g, wd, ax, ar, opt) for sign in (+1, -1))
            if e is not None]
    details = {"long_axis": ax.tolist(), "ends_qualifying": len(ends)}
    if not ends:
        return keep_all(V, F, "nothing cut: already a head (no shoulders or torso beyond a "
                              "neck)", details)
    ends.sort(key=lambda e: -e["roundness"])
    e = ends[0]
    normal = e["sign"] * ax
    p0 = cen + (e["t_neck"] - cen @ ax) * ax
    V3, F3, orig_vid, orig_fid, kept = cut_plane(V, F, p0, normal)
    frac = 1.0 - float(ar[kept].sum() / ar.sum())
    if frac > opt.max_removed_frac and e["beyond_width_ratio"] < opt.body_width_ratio:
        # most of the surface would go, yet what lies beyond the "neck" is no wider than
        # the head: a head with a wide neck cut through the face, not a head on a body
        return keep_all(V, F, f"nothing cut: the part below the narrowest section "
                              f"({100 * frac:.0f} % of the area) is no wider than the head "
                              f"({e['beyond_width_ratio']:.2f}x), so it is not a body",
                        {**details, "rejected_end": e})
    details.update({"end": e, "ends": ends, "cut_loops_closed": int((orig_vid < 0).sum())})
    return HeadCut(V=V3, F=F3, orig_vid=orig_vid, orig_fid=orig_fid, kept_faces=kept, cut=True,
                   plane_point=p0, plane_normal=normal, area_removed_frac=frac,
                   description=f"cut {100 * frac:.0f} % of the area below a plane at the neck "
                               f"(neck girth {100 * e['neck_girth_rel']:.0f} % of the head's)",
                   details=details)


def cut_plane(V: np.ndarray, F: np.ndarray, p0: np.ndarray, normal: np.ndarray):
    """Cut with the plane (p0, normal) and keep the connected part on the normal's side
    that holds the surface farthest along it; close each cut loop with a fan.

    Returns ``(V, F, orig_vid, orig_fid, kept_faces)`` (see :class:`HeadCut`)."""
    d = (V - p0) @ normal
    side = d[F].mean(1) > 0
    Fi = np.flatnonzero(side)
    if len(Fi) < 4:
        raise MeshError("headcut: the neck plane leaves no head")
    Fk = F[Fi]
    E = np.concatenate([Fk[:, [0, 1]], Fk[:, [1, 2]], Fk[:, [2, 0]]])
    G = sparse.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(len(V), len(V)))
    _, lab = connected_components(G, directed=False)
    top = Fk[np.argmax(d[Fk].mean(1)), 0]
    keep_f = Fi[lab[Fk[:, 0]] == lab[top]]
    kept = np.zeros(len(F), bool)
    kept[keep_f] = True
    used = np.unique(F[keep_f])
    remap = np.full(len(V), -1, np.int64)
    remap[used] = np.arange(len(used))
    V2, F2 = V[used], remap[F[keep_f]]
    V3, F3 = _fan_fill(V2, F2)
    orig_vid = np.concatenate([used, np.full(len(V3) - len(V2), -1, np.int64)])
    orig_fid = np.concatenate([keep_f, np.full(len(F3) - len(F2), -1, np.int64)])
    return V3, F3, orig_vid, orig_fid, kept


def face_only_opening(V: np.ndarray, F: np.ndarray, filled: np.ndarray, axis: np.ndarray, *,
                      min_frac: float = 0.12, max_cos: float = 0.5) -> dict | None:
    """The biggest filled opening if it marks a face-only scan (rule 0), else None: a
    connected set of filled faces with at least ``min_frac`` of the total area whose mean
    normal makes an angle of more than ``acos(max_cos)`` with the long axis."""
    idx = np.flatnonzero(filled)
    if len(idx) == 0:
        return None
    ar = _areas(V, F)
    Fk = F[idx]
    E = np.concatenate([Fk[:, [0, 1]], Fk[:, [1, 2]], Fk[:, [2, 0]]])
    G = sparse.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(len(V), len(V)))
    _, lab = connected_components(G, directed=False)
    comp = lab[Fk[:, 0]]
    total = ar.sum()
    best = None
    for c in np.unique(comp):
        sel = idx[comp == c]
        a = ar[sel].sum() / total
        if a < min_frac:
            continue
        n = np.cross(V[F[sel, 1]] - V[F[sel, 0]], V[F[sel, 2]] - V[F[sel, 0]]).sum(0)
        cos = abs(float(n @ axis)) / max(float(np.linalg.norm(n)), 1e-300)
        if cos < max_cos and (best is None or a > best["area_frac"]):
            best = {"area_frac": float(a), "cos_to_long_axis": cos, "faces": int(len(sel))}
    return best


def keep_all(V: np.ndarray, F: np.ndarray, description: str, details: dict | None = None) -> HeadCut:
    """The input unchanged, as a :class:`HeadCut` that cut nothing."""
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    return HeadCut(V=V, F=F, orig_vid=np.arange(len(V)), orig_fid=np.arange(len(F)),
                   kept_faces=np.ones(len(F), bool), cut=False,
                   plane_point=np.full(3, np.nan), plane_normal=np.full(3, np.nan),
                   area_removed_frac=0.0, description=description, details=details or {})


def _boundary_loops(F):
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = np.sort(E, 1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    B = E[cnt[inv.ravel()] == 1]
    nxt = {}
    for a, b in B.tolist():
        nxt.setdefault(a, b)
    loops, seen = [], set()
    for s in sorted(nxt):
        if s in seen:
            continue
        loop, v = [], s
        while v not in seen and v in nxt:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        if v == s and len(loop) >= 3:
            loops.append(loop)
    return loops


def _fan_fill(V, F):
    """Close every boundary loop with a fan around its centroid (outward winding kept)."""
    loops = _boundary_loops(F)
    newV, newF = [], []
    for loop in loops:
        c = len(V) + len(newV)
        newV.append(V[loop].mean(0))
        newF.extend([[loop[(i + 1) % len(loop)], loop[i], c] for i in range(len(loop))])
    if not newV:
        return V, F
    return np.vstack([V, newV]), np.vstack([F, np.asarray(newF, np.int64)])
