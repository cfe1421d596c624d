"""Chains: polylines on a triangle mesh (``P (k, 3)`` points and ``seg_face (k-1,)`` the
face holding each segment; every segment of a plane section lies inside one face, so
every point sampled on a chain lies exactly on the mesh): plane sections, walks,
sub-chains, midline crossings, uniform resampling, barycentric records."""

from __future__ import annotations

import dataclasses

import numpy as np

from anatomorph.tasks.errors import MeshError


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
