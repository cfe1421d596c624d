"""Local sliver repair of a tet mesh (goal: minimum dihedral angle >= 5 deg on every
remeshed flesh), for the tets the node-smoothing pass (:func:`tasks.target.remesh.core.improve_quality`)
and the closing peel cannot fix: tets whose four nodes are all on the boundary (a tet at the
lips with four skin nodes, well shaped opened, a sliver after closing the mouth): no node is
free for the smoothing, and the peel cannot take a tet the boundary would pinch at.

Pure core. :func:`repair_slivers` hill-climbs over the tets under the threshold with three
kinds of local operation (and a last-resort peel), each accepted only when it raises the
minimum score (minimum dihedral angle; inverted counts as -1) of the tets it replaces or
moves:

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

from anatomorph.tasks import geometry, tetmesh

__all__ = ["tet_score", "repair_slivers", "edge_removal_candidates"]

_PARITY = {p: (sum(1 for i in range(4) for j in range(i + 1, 4) if p[i] > p[j]) % 2)
           for p in permutations(range(4))}


def tet_score(X, T):
    """Minimum dihedral angle (degrees) per tet of ``T (k, 4)``, -1 when not positive."""
    T = np.asarray(T, np.int64).reshape(-1, 4)
    if not len(T):
        return np.zeros(0)
    s = tetmesh.dihedral_angles(X, T).min(1)
    return np.where(tetmesh.tet_volumes(X, T) > 0, s, -1.0)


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
    R = _Repair(TV, TT, surfaces=surfaces, face_label=face_label, movable=movable,
                min_dihedral_deg=min_dihedral_deg, surface_tol=surface_tol, seed=seed)
    n_round = R.run(rounds)
    TTn = R.M.array()
    s1 = tet_score(R.M.X, TTn)
    report = {"before": R.before,
              "after": {"min_deg": float(s1.min()) if len(s1) else 0.0,
                        "n_below": int((s1 < min_dihedral_deg).sum())},
              "rounds": int(n_round), **R.counts}
    return R.M.X, TTn, report


def _face_edges(f):
    """The three edges of triangle ``f`` as sorted pairs."""
    return [(min(u, v), max(u, v)) for u, v in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))]


def _opposite_face(tt, loc):
    """The face of tet ``tt`` opposite its vertex ``loc``."""
    return [tt[k] for k in range(4) if k != loc]


class _Repair:
    """The state of one :func:`repair_slivers` run: the mesh being edited, the tet scores,
    the boundary labels (per node ``ns``: -1 interior, 0 fixed, k >= 1 slides on surface
    k; per boundary edge ``bedge`` and face ``flab``) and the operation counts. Each
    ``try_*`` applies one local operation when it raises the minimum score of the tets it
    touches and keeps the boundary a closed manifold on its surfaces."""

    def __init__(self, TV, TT, *, surfaces, face_label, movable, min_dihedral_deg,
                 surface_tol, seed):
        self.rng = np.random.default_rng(seed)
        self.M = _Mesh(TV, TT)
        n = len(self.M.X)
        self.movable = np.ones(n, bool) if movable is None else np.asarray(movable, bool)
        self.S = _Surfaces(surfaces)
        self.min_deg = min_dihedral_deg
        self.surface_tol = surface_tol
        self.score = {}
        s0 = tet_score(self.M.X, np.asarray(TT, np.int64))
        self.before = {"min_deg": float(s0.min()) if len(s0) else 0.0,
                       "n_below": int((s0 < min_dihedral_deg).sum())}
        for i, s in enumerate(s0):
            self.score[i] = float(s)
        self.counts = {"edge_removals": 0, "boundary_edge_flips": 0, "face_flips": 0,
                       "node_moves": 0, "boundary_node_moves": 0, "peeled": 0}
        self.flab = {}
        self.ns, self.bedge = self._node_surface(face_label)

    def sc(self, i):
        """The score of tet ``i`` (cached)."""
        if i not in self.score:
            self.score[i] = float(tet_score(self.M.X, np.array([self.M.T[i]]))[0])
        return self.score[i]

    def _node_surface(self, face_label):
        """``(ns, bedge_label)``: per node the label it may slide on (0: fixed boundary node
        (faces of several labels), -1 interior), per boundary edge its faces' labels; fills
        ``flab`` (boundary face -> label)."""
        n = len(self.M.X)
        BF, _, _ = tetmesh.boundary_faces(self.M.array())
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
        self.flab.update({tuple(sorted(int(v) for v in f)): int(l) for f, l in zip(BF, lab)})
        for f, l in zip(BF, lab):
            for u, v in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
                k = (min(u, v), max(u, v))
                bedge_label.setdefault(k, []).append(int(l))
        return ns, bedge_label

    def _chord_label(self, a, b, ring):
        """For a boundary edge ``ab`` (open ring): the label of its two faces when the flip
        into the ring's chord is allowed -- both faces on one surface, the chord not an edge
        yet, its midpoint within ``surface_tol`` of the surface, and the surface smooth
        there (the two old faces and the two new ones within ~45 deg of their mean normal:
        no flip across a lip's or lid's margin); else None."""
        M = self.M
        labs = self.bedge.get((min(a, b), max(a, b)), [])
        if len(labs) != 2 or labs[0] != labs[1] or labs[0] <= 0:
            return None
        u, v = ring[0], ring[-1]
        if M.has_edge(u, v):
            return None
        mid = 0.5 * (M.X[u] + M.X[v])
        _, _, d = self.S.project(labs[0], mid)
        if d[0] > self.surface_tol:
            return None
        fo = [_face_normal(M.X, f) for f in _outward(M, [(a, b, u), (a, b, v)])]
        fnew = [_face_normal(M.X, f) for f in ((a, u, v), (b, u, v))]
        nm = fo[0] + fo[1]
        nm /= max(np.linalg.norm(nm), 1e-300)
        if fo[0] @ fo[1] < 0.7 or min(abs(nm @ x) for x in fnew) < 0.7:
            return None
        return labs[0]

    def try_edge(self, a, b):
        """Edge removal around ``ab`` (a boundary edge: flipped into the ring's chord)."""
        M = self.M
        r = _ring(M, a, b)
        if r is None:
            return False
        tets, ring, closed = r
        if len(ring) < 3:
            return False
        old = min(self.sc(i) for i in tets)
        chord_label = 0
        if not closed:
            chord_label = self._chord_label(a, b, ring)
            if chord_label is None:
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
            self.score[i] = float(s)
        if closed:
            self.counts["edge_removals"] += 1
        else:
            self.counts["boundary_edge_flips"] += 1
            # the surface edge ab became the chord (same label)
            self.bedge.pop((min(a, b), max(a, b)), None)
            u, v = ring[0], ring[-1]
            self.bedge[(min(u, v), max(u, v))] = [chord_label, chord_label]
            for f in ((a, b, u), (a, b, v)):
                self.flab.pop(tuple(sorted(f)), None)
            for f in ((a, u, v), (b, u, v)):
                self.flab[tuple(sorted(f))] = chord_label
        return True

    def try_face(self, t, loc):
        """2-3 flip of the interior face of tet ``t`` opposite its vertex ``loc``."""
        M = self.M
        tt = M.T[t]
        f = _opposite_face(tt, loc)
        d = tt[loc]
        others = M.tets_of(*f) - {t}
        if len(others) != 1:
            return False
        o = others.pop()
        e = [v for v in M.T[o] if v not in f][0]
        if M.has_edge(d, e):
            return False
        old = min(self.sc(t), self.sc(o))
        for ring in (f, [f[0], f[2], f[1]]):
            new = np.array([(d, e, ring[i], ring[(i + 1) % 3]) for i in range(3)], np.int64)
            s = tet_score(M.X, new)
            if (s > 0).all():
                if s.min() > old + 1e-9:
                    ids = M.replace([t, o], new)
                    for i, si in zip(ids, s):
                        self.score[i] = float(si)
                    self.counts["face_flips"] += 1
                    return True
                return False
        return False

    def _node_candidates(self, v, lab, x0, nb):
        """Candidate positions of node ``v``: towards its neighbours' centroid and
        fixed-seed random probes at shrinking steps of the local edge length; on a surface
        (``lab > 0``) tangential ones projected back onto it (closest point), kept when
        the surface there faces the same way and they stay within half an edge."""
        M = self.M
        h = float(np.linalg.norm(M.X[nb] - x0, axis=1).mean())
        steps = np.repeat([0.3, 0.1, 0.03, 0.01], 8)[:, None]
        C = [x0 + a * (M.X[nb].mean(0) - x0) for a in (1.0, 0.5, 0.25)]
        C += list(x0 + self.rng.normal(size=(len(steps), 3)) * steps * h)
        C = np.array(C)
        if lab > 0:
            _, n0, _ = self.S.project(lab, x0)
            n0 = n0[0]
            C = C - np.outer((C - x0) @ n0, n0)
            P, Nf, _ = self.S.project(lab, C)
            ok = (Nf @ n0 > 0.5) & (np.linalg.norm(P - x0, axis=1) < 0.5 * h)
            C = P[ok]
        return C

    def try_node(self, v):
        """Move node ``v`` (interior anywhere, boundary along its surface)."""
        M = self.M
        if not self.movable[v]:
            return False
        lab = int(self.ns[v])
        if lab == 0:
            return False
        tets = sorted(M.inc[v])
        T4 = np.array([M.T[i] for i in tets], np.int64)
        cur = min(self.sc(i) for i in tets)
        x0 = M.X[v].copy()
        nb = np.unique(T4.ravel())
        nb = nb[nb != v]
        C = self._node_candidates(v, lab, x0, nb)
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
            self.score[i] = float(s)
        self.counts["boundary_node_moves" if lab > 0 else "node_moves"] += 1
        return True

    def _peelable(self, t):
        """Whether the sliver ``t`` may be peeled: it has boundary faces, all of one surface
        label; no vertex or edge off those faces is on the boundary already (the rule of
        :func:`anatomorph.tasks.tetmesh.peel_flagged`: the boundary stays a manifold); the
        faces it exposes lie within ``surface_tol`` of that surface. Returns
        ``(label, boundary_locs, boundary_edges, new_faces)`` or None."""
        M = self.M
        tt = M.T[t]
        bl = [loc for loc in range(4) if M.is_boundary_face(*_opposite_face(tt, loc))]
        if not bl:
            return None
        labs = {self.flab.get(tuple(sorted(_opposite_face(tt, loc))), 0) for loc in bl}
        if len(labs) != 1 or min(labs) <= 0:
            return None
        lab = labs.pop()
        onf = set()
        bedges = set()
        for loc in bl:
            f = _opposite_face(tt, loc)
            onf.update(f)
            bedges.update(_face_edges(f))
        for v in tt:
            if v not in onf and self.ns[v] != -1:
                return None      # a vertex off its boundary faces already on the boundary
        for i in range(4):
            for j in range(i + 1, 4):
                k = (min(tt[i], tt[j]), max(tt[i], tt[j]))
                if k not in bedges and k in self.bedge:
                    return None  # an edge off its boundary faces already on the boundary
        new_faces = [_opposite_face(tt, loc) for loc in range(4) if loc not in bl]
        P = np.vstack([M.X[f] for f in new_faces] + [M.X[f].mean(0, keepdims=True) for f in new_faces])
        _, _, d = self.S.project(lab, P)
        if d.max() > self.surface_tol:
            return None
        return lab, bl, bedges, new_faces

    def try_peel(self, t):
        """Remove the sliver ``t`` when :meth:`_peelable`; the faces it exposes take its
        boundary faces' label."""
        p = self._peelable(t)
        if p is None:
            return False
        lab, bl, bedges, new_faces = p
        tt = self.M.T[t]
        self.M.replace([t], [])
        for f in new_faces:
            for k in _face_edges(f):
                self.bedge[k] = [lab, lab]
            for v in f:
                self.ns[v] = lab if self.ns[v] in (-1, lab) else 0
        for k in list(bedges):
            # a boundary edge of the removed faces stays on the boundary unless both of
            # its faces were the tet's (then it is interior now)
            c = sum(1 for loc in bl if set(k) <= set(_opposite_face(tt, loc)))
            if c == 2:
                self.bedge.pop(k, None)
        for loc in bl:
            self.flab.pop(tuple(sorted(_opposite_face(tt, loc))), None)
        for f in new_faces:
            self.flab[tuple(sorted(f))] = lab
        self.counts["peeled"] += 1
        return True

    def improve(self, t):
        """One local improvement of tet ``t``: topological first (they keep every node
        where it is), then node moves, then the peel. Returns whether one was applied."""
        tt = self.M.T[t]
        for i, j in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)):
            if self.try_edge(tt[i], tt[j]):
                return True
        for loc in range(4):
            if self.try_face(t, loc):
                return True
        for v in sorted(tt, key=lambda v: self.ns[v] != -1):
            if self.try_node(v):
                return True
        return self.try_peel(t)

    def run(self, rounds):
        """Up to ``rounds`` sweeps over the tets under the threshold, worst first, a few
        improvements each, until a sweep changes nothing. Returns the rounds run."""
        M = self.M
        n_round = 0
        for n_round in range(1, rounds + 1):
            bad = sorted((s, i) for i, s in self.score.items()
                         if M.alive[i] and s < self.min_deg)
            if not bad:
                n_round -= 1
                break
            progress = False
            for _, t in bad:
                if not M.alive[t] or self.sc(t) >= self.min_deg:
                    continue
                for _ in range(4):   # a few improvements on the same tet
                    if not M.alive[t] or self.sc(t) >= self.min_deg:
                        break
                    done = self.improve(t)
                    progress |= done
                    if not done:
                        break
            if not progress:
                break
        return n_round
