"""Synthetic correspondence curves for development and tests (until tasks/target/curves lands).

Template curves run along template edges (shortest outer-skin edge paths between template
landmarks, and the outer/inner rims of the eyes and the mouth). On an HM08 generated head
the counterpart is exact: the target curve is the polyline through the target vertices
with the same HM08 ids (template refinement vertices, ``hm08_vid = -1``, are skipped).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra

from anatomorph.tasks.errors import MeshError

#: (name, landmark chain) — shortest outer-skin paths through these template landmarks
CHAINS = (
    ("profile", ("head_top", "nose_bridge", "nose_tip", "subnasale", "upper_lip")),
    ("chin", ("lower_lip", "chin")),
    ("top_left", ("head_top", "side_extreme_left")),
    ("top_right", ("head_top", "side_extreme_right")),
    ("cheek_left", ("mouth_corner_left", "side_extreme_left")),
    ("cheek_right", ("mouth_corner_right", "side_extreme_right")),
    ("jaw_left", ("chin", "side_extreme_left")),
    ("jaw_right", ("chin", "side_extreme_right")),
    ("brow_left", ("nose_bridge", "eye_outer_left", "side_extreme_left")),
    ("brow_right", ("nose_bridge", "eye_outer_right", "side_extreme_right")),
    ("nose_left", ("eye_inner_left", "alar_left", "mouth_corner_left")),
    ("nose_right", ("eye_inner_right", "alar_right", "mouth_corner_right")),
)
#: rims (outer/inner boundary loops) picked by the landmark nearest to them
RIMS = (("eye_left", "eye_inner_left"), ("eye_right", "eye_inner_right"), ("mouth", "upper_lip"))




def _graph(V, F, allowed, hm08_vid=None):
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), 1)
    e = np.unique(e, axis=0)
    e = e[allowed[e].all(1)]
    w = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    if hm08_vid is not None:   # prefer paths through HM08 vertices (exact counterparts)
        w = w * np.where((np.asarray(hm08_vid)[e] >= 0).any(1), 1.0, 4.0)
    n = len(V)
    return sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                         shape=(n, n)).tocsr()


def _path(G, a, b):
    _, pred = dijkstra(G, indices=a, return_predecessors=True)
    if pred[b] < 0 and a != b:
        raise MeshError(f"no outer-skin path between vertices {a} and {b}")
    p = [b]
    while p[-1] != a:
        p.append(int(pred[p[-1]]))
    return p[::-1]


def _rim_loops(F, outer_face):
    """Ordered vertex loops along edges between an outer and an inner face."""
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    fid = np.tile(np.arange(len(F)), 3)
    Es = np.sort(E, 1)
    u, inv, cnt = np.unique(Es, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    o = np.zeros(len(u)); i_ = np.zeros(len(u))
    np.add.at(o, inv, outer_face[fid])
    np.add.at(i_, inv, ~outer_face[fid])
    rim = u[(cnt == 2) & (o == 1) & (i_ == 1)]
    if len(rim) == 0:
        return []
    n = int(F.max()) + 1
    A = sp.coo_matrix((np.ones(2 * len(rim)), (np.r_[rim[:, 0], rim[:, 1]], np.r_[rim[:, 1], rim[:, 0]])),
                      shape=(n, n)).tocsr()
    deg = np.asarray(A.sum(1)).ravel()
    _, lab = connected_components(A, directed=False)
    loops = []
    for k in np.unique(lab[deg > 0]):
        vs = np.flatnonzero((lab == k) & (deg > 0))
        if len(vs) < 6 or (deg[vs] != 2).any():
            continue
        loop = [int(vs[0])]
        prev = -1
        while True:
            nb = [int(x) for x in A[loop[-1]].indices if x != prev]
            nxt = nb[0] if nb[0] != loop[-1] else nb[1]
            if nxt == loop[0]:
                break
            prev = loop[-1]
            loop.append(nxt)
            if len(loop) > len(vs):
                break
        if len(loop) == len(vs):
            loops.append(np.array(loop, np.int64))
    return loops


def _as_curve(F, vids, closed):
    """(face, bary) points of a vertex path (one incident face per vertex)."""
    inc = np.full(int(F.max()) + 1, -1, np.int64)
    inc[F[:, 0]] = np.arange(len(F))
    inc[F[:, 1]] = np.arange(len(F))
    inc[F[:, 2]] = np.arange(len(F))
    faces = inc[vids]
    bary = (F[faces] == np.asarray(vids)[:, None]).astype(np.float64)
    return {"face": faces.tolist(), "bary": bary.tolist(), "closed": bool(closed),
            "vids": [int(v) for v in vids]}


def template_curves(V, F, landmark_vid: dict, outer_v, hm08_vid=None) -> dict:
    """Synthetic template curves ``{name: {"face", "bary", "closed", "vids", "canonical"}}``
    (``outer_v``: the outer-skin vertex mask, :func:`core.outer_skin_mask`)."""
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    outer_face = np.asarray(outer_v, bool)[F].all(1)
    allowed = np.asarray(outer_v, bool).copy()
    for v in landmark_vid.values():
        if v >= 0:
            allowed[v] = True
    G = _graph(V, F, allowed, hm08_vid)
    out = {}
    for name, chain in CHAINS:
        if any(landmark_vid.get(k, -1) < 0 for k in chain):
            continue
        p = [landmark_vid[chain[0]]]
        try:
            for a, b in zip(chain[:-1], chain[1:]):
                p += _path(G, landmark_vid[a], landmark_vid[b])[1:]
        except MeshError:
            continue
        out[name] = _as_curve(F, p, False)
    loops = _rim_loops(F, outer_face)
    for name, lm in RIMS:
        v = landmark_vid.get(lm, -1)
        if v < 0 or not loops:
            continue
        d = [np.linalg.norm(V[L] - V[v], axis=1).min() for L in loops]
        L = loops[int(np.argmin(d))]
        if min(d) > 0.01:
            continue
        # start at the loop vertex nearest the landmark, fixed orientation (+ about X)
        dl = np.linalg.norm(V[L] - V[v], axis=1)
        if hm08_vid is not None:
            dl = np.where(np.asarray(hm08_vid)[L] >= 0, dl, np.inf)
        s = int(np.argmin(dl))
        L = np.roll(L, -s)
        c = V[L].mean(0)
        if np.cross(V[L[0]] - c, V[L[1]] - c)[0] < 0:
            L = np.r_[L[:1], L[1:][::-1]]
        out[name] = _as_curve(F, L, True)
    for c in out.values():
        c["canonical"] = V[c["vids"]].tolist()
    return out


def target_curves(curves: dict, hm08_tpl, hm08_head, Vc_head) -> dict:
    """Exact target curves on an HM08 head: ``{name: (q, 3)}`` canonical points through the
    head vertices carrying the HM08 ids of the template curve's HM08 vertices."""
    inv = np.full(int(max(np.max(hm08_head), np.max(hm08_tpl))) + 1, -1, np.int64)
    ok = np.asarray(hm08_head) >= 0
    inv[np.asarray(hm08_head)[ok]] = np.flatnonzero(ok)
    out = {}
    for name, c in curves.items():
        h = np.asarray(hm08_tpl)[c["vids"]]
        h = h[h >= 0]
        hv = inv[h]
        hv = hv[hv >= 0]
        if len(hv) >= 2:
            out[name] = np.asarray(Vc_head)[hv]
    return out


def interior_curves(F, curves: dict) -> dict:
    """The same curves as face-interior points (one per template edge of the path, at
    barycentric (0.45, 0.45, 0.1) in a face holding that edge): they cross template edges,
    so they exercise the Gibou crossings instead of vertex constraints."""
    F = np.asarray(F, np.int64)
    e2f: dict = {}
    for f, (a, b, c) in enumerate(F.tolist()):
        for x, y, z in ((a, b, c), (b, c, a), (c, a, b)):
            e2f.setdefault((min(x, y), max(x, y)), (f, z))
    out = {}
    for name, c in curves.items():
        v = c["vids"]
        pairs = list(zip(v[:-1], v[1:])) + ([(v[-1], v[0])] if c["closed"] else [])
        fs, bs = [], []
        for a, b in pairs:
            f, z = e2f[(min(a, b), max(a, b))]
            loc = {int(x): i for i, x in enumerate(F[f])}
            bb = np.zeros(3)
            bb[loc[a]], bb[loc[b]], bb[loc[z]] = 0.45, 0.45, 0.10
            fs.append(int(f)); bs.append(bb.tolist())
        out[name] = {"face": fs, "bary": bs, "closed": c["closed"], "vids": c["vids"]}
    return out
