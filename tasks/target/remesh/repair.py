"""Local sliver repair of a tet mesh (goal: minimum dihedral angle >= 5 deg on every
remeshed flesh), for the tets the node-smoothing pass (:func:`tasks.target.remesh.core.improve_quality`)
and the closing peel cannot fix: tets whose four nodes are all on the boundary (measured on
HM08 head 0: a tet at the lips, four skin nodes, one boundary face, 23 deg opened and 4.6
deg after closing the mouth).

Pure core. :func:`repair_slivers` hill-climbs over the tets under the threshold with three
kinds of local operation, each accepted only when it raises the minimum score (minimum
dihedral angle; inverted counts as -1) of the tets it replaces or moves:

* **edge removal** (:func:`_edge_removal`): the tets around one edge of the sliver are
  replaced by the two fans ``a + T`` / ``b + T`` over a triangulation ``T`` of the edge's
  ring (every fan triangulation is tried; a ring of 3 is the 3-2 flip, of 4 the 4-4 flip).
  For an edge on the boundary (an open ring between two boundary faces of the same label)
  this also flips the surface edge ``ab`` into the ring's chord; the chord's midpoint must
  lie within ``surface_tol`` of that surface.
* **face flip** (2-3): two tets sharing an interior face of the sliver become three around
  the edge joining their apexes.
* **node move**: an interior node anywhere near (the candidates of ``improve_quality``), a
  boundary node whose faces all carry one label only along that surface -- tangential
  candidates projected back onto it (closest point), so the boundary stays on the input
  surface and the skin / bone bindings (recomputed by the caller) stay valid.

Connectivity changes keep the boundary a closed manifold (no edge or face is created
twice; boundary edge flips only between two faces of one surface). No node is added or
removed, so per-node arrays stay valid.
"""

from __future__ import annotations

from itertools import permutations

import numpy as np

from anatomorph.tasks import geometry
from anatomorph.tasks.template.tets import core as tets_core

__all__ = ["tet_score", "repair_slivers", "edge_removal_candidates"]

_PARITY = {p: (sum(1 for i in range(4) for j in range(i + 1, 4) if p[i] > p[j]) % 2)
           for p in permutations(range(4))}


def tet_score(X, T):
    """Minimum dihedral angle (degrees) per tet of ``T (k, 4)``, -1 when not positive."""
    T = np.asarray(T, np.int64).reshape(-1, 4)
    if not len(T):
        return np.zeros(0)
    s = tets_core.dihedral_angles(X, T).min(1)
    return np.where(tets_core.tet_volumes(X, T) > 0, s, -1.0)


class _Mesh:
    """Tets with an alive mask and node -> tets incidence (sets), for local edits."""

    def __init__(self, TV, TT):
        self.X = np.array(TV, np.float64)
        self.T = [tuple(int(v) for v in t) for t in np.asarray(TT, np.int64)]
        self.alive = [True] * len(self.T)
        self.inc = [set() for _ in range(len(self.X))]
        for i, t in enumerate(self.T):
            for v in t:
                self.inc[v].add(i)

    def tets_of(self, *vs):
        s = set(self.inc[vs[0]])
        for v in vs[1:]:
            s &= self.inc[v]
        return s

    def has_edge(self, u, v):
        return bool(self.inc[u] & self.inc[v])

    def is_boundary_face(self, a, b, c):
        return len(self.tets_of(a, b, c)) == 1

    def replace(self, old, new):
        for i in old:
            self.alive[i] = False
            for v in self.T[i]:
                self.inc[v].discard(i)
        ids = []
        for t in new:
            i = len(self.T)
            self.T.append(tuple(int(v) for v in t))
            self.alive.append(True)
            for v in t:
                self.inc[v].add(i)
            ids.append(i)
        return ids

    def array(self):
        return np.array([t for t, a in zip(self.T, self.alive) if a], np.int64).reshape(-1, 4)


def _oriented_pair(t, a, b):
    """The two other vertices ``(c, d)`` of tet ``t`` ordered so that ``(a, b, c, d)`` is
    an even permutation of ``t`` (same orientation)."""
    c, d = [v for v in t if v != a and v != b]
    p = tuple(t.index(v) for v in (a, b, c, d))
    return (c, d) if _PARITY[p] == 0 else (d, c)


def _ring(M, a, b):
    """Ring of edge ``ab``: ``(tets, ring, closed)`` with ``ring`` the vertices around it
    in the order of positive ``(a, b, r_i, r_i+1)``; None when not a simple ring."""
    tets = sorted(M.tets_of(a, b))
    if not tets:
        return None
    nxt = {}
    prv = {}
    for i in tets:
        c, d = _oriented_pair(M.T[i], a, b)
        if c in nxt or d in prv:
            return None
        nxt[c] = d
        prv[d] = c
    starts = [c for c in nxt if c not in prv]
    if len(starts) > 1:
        return None
    start = starts[0] if starts else min(nxt)
    ring = [start]
    while ring[-1] in nxt and len(ring) <= len(tets):
        nv = nxt[ring[-1]]
        if nv == start:
            break
        ring.append(nv)
    closed = not starts
    if (closed and len(ring) != len(tets)) or (not closed and len(ring) != len(tets) + 1):
        return None
    return tets, ring, closed


def edge_removal_candidates(a, b, ring):
    """Every fan triangulation of the polygon ``ring`` (in the order of positive
    ``(a, b, r_i, r_i+1)``) as the new tets ``(a, p, q, r)`` and ``(b, p, r, q)``; yields
    ``(tets (2m-4, 4), diagonals [(u, v)])``."""
    m = len(ring)
    for i in range(m):
        tris = [(ring[i], ring[(i + j) % m], ring[(i + j + 1) % m]) for j in range(1, m - 1)]
        diags = [(ring[i], ring[(i + j) % m]) for j in range(2, m - 1)]
        new = [(a, p, q, r) for p, q, r in tris] + [(b, p, r, q) for p, q, r in tris]
        yield np.array(new, np.int64), diags


def _face_normal(X, f):
    n = np.cross(X[f[1]] - X[f[0]], X[f[2]] - X[f[0]])
    return n / max(float(np.linalg.norm(n)), 1e-300)


def _outward(M, faces):
    """The boundary faces ``faces`` (vertex triples) as their one tet orients them outward
    (combinatorially, :data:`tasks.geometry.TET_FACES`: valid for flat tets too)."""
    out = []
    for f in faces:
        (t,) = M.tets_of(*f)
        tt = M.T[t]
        k = [i for i in range(4) if tt[i] not in f][0]
        out.append(tuple(tt[i] for i in geometry.TET_FACES[k]))
    return out


class _Surfaces:
    """Closest-point projection onto the labelled surfaces (label k -> surfaces[k - 1])."""

    def __init__(self, surfaces):
        self.S = [(np.asarray(V, np.float64), np.asarray(F, np.int64)) for V, F in surfaces]
        self.N = []
        for V, F in self.S:
            n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
            self.N.append(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300))

    def project(self, label, P):
        V, F = self.S[label - 1]
        d, fi, C = geometry.closest_points(V, F, np.asarray(P, np.float64).reshape(-1, 3))
        return C, self.N[label - 1][fi], d


def repair_slivers(TV, TT, *, surfaces=(), face_label=None, movable=None,
                   min_dihedral_deg: float = 5.0, rounds: int = 6, surface_tol: float = 0.0,
                   seed: int = 0):
    """Raise every tet of ``(TV, TT)`` to ``min_dihedral_deg`` by local operations (module
    docstring), as far as they can.

    Parameters
    ----------
    surfaces : list of closed ``(V, F)``; label ``k >= 1`` of a boundary face means it lies on
        ``surfaces[k - 1]``
    face_label : callable ``BF (k, 3) -> labels (k,)`` for the current boundary faces (0 =
        on no surface: its nodes stay fixed and its edges are not flipped); None: every
        boundary node fixed, no boundary edge flips
    movable : optional (n,) bool, nodes allowed to move at all (default: all)
    surface_tol : the largest distance of a flipped boundary edge's new chord (midpoint)
        from its surface

    Returns ``(TV_new, TT_new, report)``; ``report["after"]["n_below"] == 0`` when it
    succeeded.
    """
    rng = np.random.default_rng(seed)
    M = _Mesh(TV, TT)
    n = len(M.X)
    movable = np.ones(n, bool) if movable is None else np.asarray(movable, bool)
    S = _Surfaces(surfaces)
    score = {}

    def sc(i):
        if i not in score:
            score[i] = float(tet_score(M.X, np.array([M.T[i]]))[0])
        return score[i]

    s0 = tet_score(M.X, np.asarray(TT, np.int64))
    before = {"min_deg": float(s0.min()) if len(s0) else 0.0,
              "n_below": int((s0 < min_dihedral_deg).sum())}
    for i, s in enumerate(s0):
        score[i] = float(s)
    counts = {"edge_removals": 0, "boundary_edge_flips": 0, "face_flips": 0, "node_moves": 0,
              "boundary_node_moves": 0, "peeled": 0}

    def node_surface():
        """(n,) label a boundary node may slide on (0: fixed boundary node, -1 interior)."""
        TTa = M.array()
        BF, _, _ = tets_core.boundary_faces(TTa)
        lab = (np.asarray(face_label(BF), np.int64) if face_label is not None
               else np.zeros(len(BF), np.int64))
        ns = np.full(n, -1, np.int64)
        first = np.full(n, -2, np.int64)
        for f, l in zip(BF, lab):
            for v in f:
                if first[v] == -2:
                    first[v] = l
                elif first[v] != l:
                    first[v] = 0
        onb = first != -2
        ns[onb] = first[onb]
        bedge_label = {}
        flab.update({tuple(sorted(int(v) for v in f)): int(l) for f, l in zip(BF, lab)})
        for f, l in zip(BF, lab):
            for u, v in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
                k = (min(u, v), max(u, v))
                bedge_label.setdefault(k, []).append(int(l))
        return ns, bedge_label

    flab = {}
    ns, bedge = node_surface()

    def try_edge(a, b):
        r = _ring(M, a, b)
        if r is None:
            return False
        tets, ring, closed = r
        if len(ring) < 3:
            return False
        old = min(sc(i) for i in tets)
        chord_label = 0
        if not closed:
            labs = bedge.get((min(a, b), max(a, b)), [])
            if len(labs) != 2 or labs[0] != labs[1] or labs[0] <= 0:
                return False
            chord_label = labs[0]
            u, v = ring[0], ring[-1]
            if M.has_edge(u, v):
                return False
            mid = 0.5 * (M.X[u] + M.X[v])
            _, _, d = S.project(chord_label, mid)
            if d[0] > surface_tol:
                return False
            # only where the surface is smooth: the two old faces and the two new ones
            # within ~45 deg of their mean normal (no flip across a lip's or lid's margin)
            fo = [_face_normal(M.X, f) for f in _outward(M, [(a, b, u), (a, b, v)])]
            fnew = [_face_normal(M.X, f) for f in ((a, u, v), (b, u, v))]
            nm = fo[0] + fo[1]
            nm /= max(np.linalg.norm(nm), 1e-300)
            if fo[0] @ fo[1] < 0.7 or min(abs(nm @ x) for x in fnew) < 0.7:
                return False
        best, bnew = old, None
        for new, diags in edge_removal_candidates(a, b, ring):
            if any(M.has_edge(u, v) for u, v in diags):
                continue
            s = tet_score(M.X, new)
            if s.min() > best + 1e-9:
                best, bnew = float(s.min()), (new, s)
        if bnew is None:
            return False
        ids = M.replace(tets, bnew[0])
        for i, s in zip(ids, bnew[1]):
            score[i] = float(s)
        if closed:
            counts["edge_removals"] += 1
        else:
            counts["boundary_edge_flips"] += 1
            # the surface edge ab became the chord (same label)
            bedge.pop((min(a, b), max(a, b)), None)
            u, v = ring[0], ring[-1]
            bedge[(min(u, v), max(u, v))] = [chord_label, chord_label]
            for f in ((a, b, u), (a, b, v)):
                flab.pop(tuple(sorted(f)), None)
            for f in ((a, u, v), (b, u, v)):
                flab[tuple(sorted(f))] = chord_label
        return True

    def try_face(t, loc):
        tt = M.T[t]
        f = [tt[k] for k in range(4) if k != loc]
        d = tt[loc]
        others = M.tets_of(*f) - {t}
        if len(others) != 1:
            return False
        o = others.pop()
        e = [v for v in M.T[o] if v not in f][0]
        if M.has_edge(d, e):
            return False
        old = min(sc(t), sc(o))
        for ring in (f, [f[0], f[2], f[1]]):
            new = np.array([(d, e, ring[i], ring[(i + 1) % 3]) for i in range(3)], np.int64)
            s = tet_score(M.X, new)
            if (s > 0).all():
                if s.min() > old + 1e-9:
                    ids = M.replace([t, o], new)
                    for i, si in zip(ids, s):
                        score[i] = float(si)
                    counts["face_flips"] += 1
                    return True
                return False
        return False

    def try_node(v):
        if not movable[v]:
            return False
        lab = int(ns[v])
        if lab == 0:
            return False
        tets = sorted(M.inc[v])
        T4 = np.array([M.T[i] for i in tets], np.int64)
        cur = min(sc(i) for i in tets)
        x0 = M.X[v].copy()
        nb = np.unique(T4.ravel())
        nb = nb[nb != v]
        h = float(np.linalg.norm(M.X[nb] - x0, axis=1).mean())
        steps = np.repeat([0.3, 0.1, 0.03, 0.01], 8)[:, None]
        C = [x0 + a * (M.X[nb].mean(0) - x0) for a in (1.0, 0.5, 0.25)]
        C += list(x0 + rng.normal(size=(len(steps), 3)) * steps * h)
        C = np.array(C)
        if lab > 0:
            # tangential candidates projected back onto the node's surface
            _, n0, _ = S.project(lab, x0)
            n0 = n0[0]
            C = C - np.outer((C - x0) @ n0, n0)
            P, Nf, _ = S.project(lab, C)
            ok = (Nf @ n0 > 0.5) & (np.linalg.norm(P - x0, axis=1) < 0.5 * h)
            C = P[ok]
        best, bx = cur, None
        for x in C:
            M.X[v] = x
            s = tet_score(M.X, T4).min()
            if s > best + 1e-9:
                best, bx = float(s), x.copy()
        M.X[v] = x0 if bx is None else bx
        if bx is None:
            return False
        for i, s in zip(tets, tet_score(M.X, T4)):
            score[i] = float(s)
        counts["boundary_node_moves" if lab > 0 else "node_moves"] += 1
        return True

    def try_peel(t):
        """Remove the sliver when it has a boundary face, the boundary stays a manifold
        (the rule of :func:`tasks.template.tets.core.peel_flagged`) and the faces it
        exposes lie within ``surface_tol`` of the surface of its boundary faces."""
        tt = M.T[t]
        bl = []
        for loc in range(4):
            f = [tt[k] for k in range(4) if k != loc]
            if M.is_boundary_face(*f):
                bl.append(loc)
        if not bl:
            return False
        labs = {flab.get(tuple(sorted(tt[k] for k in range(4) if k != loc)), 0) for loc in bl}
        if len(labs) != 1 or min(labs) <= 0:
            return False
        lab = labs.pop()
        onf = set()
        bedges = set()
        for loc in bl:
            f = [tt[k] for k in range(4) if k != loc]
            onf.update(f)
            bedges.update({(min(u, v), max(u, v)) for u, v in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))})
        for v in tt:
            if v not in onf and ns[v] != -1:
                return False      # a vertex off its boundary faces already on the boundary
        for i in range(4):
            for j in range(i + 1, 4):
                k = (min(tt[i], tt[j]), max(tt[i], tt[j]))
                if k not in bedges and k in bedge:
                    return False  # an edge off its boundary faces already on the boundary
        new_faces = [[tt[k] for k in range(4) if k != loc] for loc in range(4) if loc not in bl]
        P = np.vstack([M.X[f] for f in new_faces] + [M.X[f].mean(0, keepdims=True) for f in new_faces])
        _, _, d = S.project(lab, P)
        if d.max() > surface_tol:
            return False
        M.replace([t], [])
        for f in new_faces:
            for u, v in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
                k = (min(u, v), max(u, v))
                bedge[k] = [lab, lab]
            for v in f:
                ns[v] = lab if ns[v] in (-1, lab) else 0
        for k in list(bedges):
            # a boundary edge of the removed faces stays on the boundary unless both of
            # its faces were the tet's (then it is interior now)
            c = sum(1 for loc in bl if set(k) <= {tt[x] for x in range(4) if x != loc})
            if c == 2:
                bedge.pop(k, None)
        for loc in bl:
            flab.pop(tuple(sorted(tt[k] for k in range(4) if k != loc)), None)
        for f in new_faces:
            flab[tuple(sorted(f))] = lab
        counts["peeled"] += 1
        return True

    n_round = 0
    for n_round in range(1, rounds + 1):
        bad = sorted((s, i) for i, s in score.items() if M.alive[i] and s < min_dihedral_deg)
        if not bad:
            n_round -= 1
            break
        progress = False
        for _, t in bad:
            if not M.alive[t] or sc(t) >= min_dihedral_deg:
                continue
            for _ in range(4):   # a few improvements on the same tet
                if not M.alive[t] or sc(t) >= min_dihedral_deg:
                    break
                tt = M.T[t]
                done = False
                # topological first (they keep every node where it is) ...
                for i, j in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)):
                    if try_edge(tt[i], tt[j]):
                        done = True
                        break
                if not done:
                    for loc in range(4):
                        if try_face(t, loc):
                            done = True
                            break
                # ... then node moves (interior anywhere, boundary along its surface)
                if not done:
                    order = sorted(tt, key=lambda v: ns[v] != -1)
                    for v in order:
                        if try_node(v):
                            done = True
                            break
                if not done and try_peel(t):
                    done = True
                progress |= done
                if not done:
                    break
        if not progress:
            break
    TTn = M.array()
    s1 = tet_score(M.X, TTn)
    report = {"before": before,
              "after": {"min_deg": float(s1.min()) if len(s1) else 0.0,
                        "n_below": int((s1 < min_dihedral_deg).sum())},
              "rounds": int(n_round), **counts}
    return M.X, TTn, report
