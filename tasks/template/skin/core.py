"""Template skin (§3): the HM08 head, refined, exactly symmetric.

Pure core: parsed HM08 arrays in, a :class:`TemplateSkin` of arrays out.

What is built
-------------
Skin
    The HM08 ``body`` group above the fixed neck cut of :mod:`tasks.heads.core`
    (polygons whose corners all lie at ``y_hm >= y_hm(chin) - NECK_CUT_BELOW_CHIN_DM``,
    largest part = the one holding the nose tip): the same 4278 HM08 vertices, in the same
    (ascending HM08 id) order, as the skin of every generated test head. HM08's head is one
    closed 2-manifold quad surface except for the neck cut: the lips roll inwards into a
    *mouth bag* (a closed sac behind the lips, the oral cavity lining, holding the teeth and
    tongue) and the eyelids fold back into two *eye pockets* (cup-shaped sockets behind the
    eyelid slits holding the eyeballs). Both are indentations of the outer surface, open to
    the outside only through the mouth slit / the eyelid slits, so the eyeballs, teeth and
    tongue lie *outside* the volume the skin encloses (in cavities), not inside the flesh.
Parts
    ``helper-l-eye`` / ``helper-r-eye`` (closed quad spheres, 72 vertices each),
    ``helper-upper-teeth`` / ``helper-lower-teeth`` (open horseshoe shells: one boundary
    loop of 38 vertices each, left open as in HM08), ``helper-tongue`` (closed). Each has
    its own vertex numbering and mirror table; ``eye_l`` and ``eye_r`` mirror each other.
Frame
    Canonical (DESIGN.md): metres, +X forward, +Y up, +Z = subject's right::

        canonical = hm08.hm_to_canonical(V_hm) - C

    with exactly the origin convention of :func:`tasks.heads.core.make_head` for the
    *unrefined* HM08 base head (``NEUTRAL_SPEC``): ``C = (cx, cy, 0)``, the X/Y centre of the
    bounding box of the 4278 unrefined skin vertices. So a point of the template and the
    same point of the neutral test head have the same coordinates, and HM08's symmetry plane
    is Z = 0. (Catmull-Clark then moves the vertices a little; the report gives how far.)
Refinement
    ``refine`` Catmull-Clark steps (own numpy code: keeps the vertex order, has the usual
    boundary rules for the neck rim and the teeth rims). Vertex order after one step:
    ``[original vertices | edge points (in order of self.edges) | face points]``; so the
    first block keeps every input vertex's index. Each sub-quad ``(v, e, f, e')`` is split
    along the ``v - f`` diagonal, which maps to itself under the mirror, so the triangle
    mesh is topologically symmetric too (``face_mirror``).
Symmetry
    Mirror tables carry over (edges and faces map to mirrored edges and faces), then
    :func:`symmetrize` makes ``V[mirror] == V * (1, 1, -1)`` hold exactly (bitwise).
Contact
    HM08's eyeballs poke up to ~1.3 mm through their pockets/eyelids and the teeth's open
    rims are sunk 3-4 mm into the gums; :func:`separate_parts` pushes the pocket/eyelid
    skin out of the eyeballs and the teeth vertices out of the flesh (0.3 mm clearance).
    Afterwards eyes, tongue and lower teeth do not intersect the skin; the upper teeth still
    have long rim edges crossing the gum bulge (``contact["teeth_upper"]["crossings"]``).
Neck cap
    The neck rim (the only boundary loop of the skin) is closed by a fan around one new
    vertex on the symmetry plane (the rim centroid), appended after the skin vertices; the
    capped skin is closed, consistently oriented, with positive volume.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks import geometry
from anatomorph.tasks.heads import core as heads_core
from anatomorph.tasks.heads import hm08
from anatomorph.tasks.geometry import signed_volume

__all__ = [
    "TemplateSkin",
    "build_skin",
    "head_skin_polygons",
    "catmull_clark",
    "CCResult",
    "split_quads",
    "symmetrize",
    "symmetry_error",
    "mirror_faces",
    "cap_boundary",
    "template_landmarks",
    "edge_use_counts",
    "signed_volume",
    "meshes_intersect",
    "separate_parts",
    "PART_GROUPS",
]

#: part name -> HM08 group
PART_GROUPS = {
    "eye_l": "helper-l-eye",
    "eye_r": "helper-r-eye",
    "teeth_upper": "helper-upper-teeth",
    "teeth_lower": "helper-lower-teeth",
    "tongue": "helper-tongue",
}
_REFLECT = np.array([1.0, 1.0, -1.0])


# ------------------------------------------------------------------ result
@dataclasses.dataclass
class TemplateSkin:
    """The template skin and its parts, canonical frame, metres.

    Attributes
    ----------
    V : (n, 3) float64
        Skin vertices: ``[0, n_open)`` the refined open skin, then the neck-cap vertex.
    F : (m, 3) int64
        Closed skin triangles: ``[0, m_open)`` the open skin, then the neck cap.
    n_open, m_open : int
    mirror : (n,) int64
        ``V[mirror] == V * (1, 1, -1)`` exactly.
    face_mirror : (m,) int64
        Triangle ``face_mirror[j]`` is the mirror image of triangle ``j`` (as a vertex set).
    hm08_vid : (n,) int64
        HM08 vertex id of each original vertex (first block), -1 for new vertices.
    level : (n,) int64
        Refinement step that created the vertex (0 = HM08 vertex, -1 = neck cap).
    Q : (q, 4) int64
        The refined open skin as quads (before splitting into ``F[:m_open]``).
    cc_edges : list of (k, 2) int64
        Per refinement step, the (previous-level) edge endpoints of its edge points.
    cc_faces : list of (k, 4) int64
        Per refinement step, the (previous-level) polygon of each face point (-1 padded).
    parts : dict str -> dict
        ``{"V", "F", "mirror", "hm08_vid"}`` per part (own vertex numbering; for ``eye_l``
        / ``eye_r`` the mirror maps into the other eye's numbering).
    landmarks : dict str -> dict
        ``{"position": (3,), "vid": int, "kind": str}`` (vid -1: not a vertex).
    C : (3,) float64
        Origin shift: ``canonical = hm_to_canonical(V_hm) - C``.
    base_V : (n0, 3) float64
        The unrefined skin (canonical), same first-block order.
    boundary_loops_open, boundary_loops_closed : list of int
        Lengths of the skin's boundary loops before and after the cap.
    contact : dict
        Per part: what :func:`separate_parts` moved, and ``crossings`` (edge/triangle
        crossings with the closed skin left afterwards, :func:`meshes_intersect`).
    """

    V: np.ndarray
    F: np.ndarray
    n_open: int
    m_open: int
    mirror: np.ndarray
    face_mirror: np.ndarray
    hm08_vid: np.ndarray
    level: np.ndarray
    Q: np.ndarray
    cc_edges: list
    cc_faces: list
    parts: dict
    landmarks: dict
    C: np.ndarray
    base_V: np.ndarray
    boundary_loops_open: list
    boundary_loops_closed: list
    contact: dict = dataclasses.field(default_factory=dict)


# ------------------------------------------------------------------ symmetry
def symmetrize(V: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """Exactly mirror-symmetric copy of ``V`` about Z = 0.

    ``W = (V + V[mirror] * (1, 1, -1)) / 2``; vertices with ``mirror[i] == i`` get Z = 0.
    Afterwards ``W[mirror] == W * (1, 1, -1)`` holds bitwise (float addition commutes and
    the factors 1/2, -1 are exact).

    Parameters
    ----------
    V : (n, 3) float64
    mirror : (n,) int64
        An involution (``mirror[mirror] == arange(n)``).

    Returns
    -------
    (n, 3) float64
    """
    V = np.asarray(V, dtype=np.float64)
    mirror = np.asarray(mirror, dtype=np.int64)
    if mirror.shape != (len(V),):
        raise MeshError(f"mirror table has shape {mirror.shape}, expected ({len(V)},)")
    if len(V) and ((mirror < 0).any() or (mirror >= len(V)).any()
                   or (mirror[mirror] != np.arange(len(V))).any()):
        raise MeshError("mirror table is not an involution on the vertices")
    W = 0.5 * (V + V[mirror] * _REFLECT)
    W[mirror == np.arange(len(V)), 2] = 0.0
    return W


def symmetry_error(V: np.ndarray, mirror: np.ndarray) -> float:
    """``max |V[mirror] - V * (1, 1, -1)|`` (0 for an exactly symmetric mesh)."""
    if len(V) == 0:
        return 0.0
    return float(np.abs(V[mirror] - V * _REFLECT).max())


def mirror_faces(F: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """Index of the mirror image of each face, matched as vertex sets.

    Parameters
    ----------
    F : (m, k) int64
        Polygons (``-1`` padding allowed).
    mirror : (n,) int64

    Returns
    -------
    (m,) int64
        Raises :class:`MeshError` when a face has no mirror image.
    """
    F = np.asarray(F, dtype=np.int64)
    M = np.where(F >= 0, mirror[np.maximum(F, 0)], -1)
    a = np.sort(F, axis=1)
    b = np.sort(M, axis=1)
    keys, inv = np.unique(np.concatenate([a, b]), axis=0, return_inverse=True)
    inv = inv.ravel()
    ka, kb = inv[: len(F)], inv[len(F):]
    pos = np.full(len(keys), -1, dtype=np.int64)
    pos[ka] = np.arange(len(F))
    fm = pos[kb]
    if (fm < 0).any() or len(np.unique(ka)) != len(F):
        raise MeshError("mesh is not topologically mirror symmetric (a face has no mirror image)")
    return fm


# ------------------------------------------------------------------ topology helpers
def _polys_to_halfedges(P: np.ndarray):
    """Half-edges (a, b) of polygons P (m, 4) with -1 padding; also face id and corner."""
    k = (P >= 0).sum(axis=1)
    rows, cols = [], []
    for c in range(P.shape[1]):
        m = c < k
        rows.append(np.flatnonzero(m))
        cols.append(np.full(int(m.sum()), c))
    f = np.concatenate(rows)
    c = np.concatenate(cols)
    order = np.lexsort((c, f))
    f, c = f[order], c[order]
    nxt = np.where(c + 1 < k[f], c + 1, 0)
    return P[f, c], P[f, nxt], f, c, k


def edge_use_counts(F: np.ndarray) -> np.ndarray:
    """Number of faces using each undirected edge of a triangle mesh. (e,) int64."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    return np.unique(E, axis=0, return_counts=True)[1]


# ------------------------------------------------------------------ Catmull-Clark
@dataclasses.dataclass
class CCResult:
    """One Catmull-Clark step.

    Attributes
    ----------
    V : (n + e + f, 3) float64
        ``[vertex points | edge points | face points]``.
    Q : (sum of corners, 4) int64
        Sub-quads ``(v, e_next, f, e_prev)``, same orientation as the input polygons, in
        order of input polygon then corner.
    edges : (e, 2) int64
        Input vertex pair of each edge point (sorted pair, lexicographic order).
    mirror : (n + e + f,) int64 or None
        Mirror table of the output when an input one was given.
    """

    V: np.ndarray
    Q: np.ndarray
    edges: np.ndarray
    mirror: np.ndarray | None


def catmull_clark(V: np.ndarray, P: np.ndarray, mirror: np.ndarray | None = None) -> CCResult:
    """One Catmull-Clark subdivision step of a triangle/quad mesh, keeping vertex ids.

    Interior rules: face point = corner mean; edge point = mean of the two ends and the two
    face points; vertex point = ``(Q + 2 R + (n - 3) P) / n`` (Q: mean adjacent face point,
    R: mean incident edge midpoint, n: valence). Boundary rules (crease): edge point = edge
    midpoint; vertex point = ``(a + 6 P + b) / 8`` with ``a, b`` its boundary neighbours.

    Parameters
    ----------
    V : (n, 3) float64
    P : (m, 4) int64
        Polygons; triangles padded with -1 in the last column.
    mirror : (n,) int64, optional
        Mirror table; the output's is derived (edges and faces map to their mirror images).

    Returns
    -------
    CCResult
        Vertices ``[0, n)`` are the input vertices (moved), in the same order.
    """
    V = np.asarray(V, dtype=np.float64)
    P = np.asarray(P, dtype=np.int64)
    if P.ndim != 2 or P.shape[1] not in (3, 4):
        raise MeshError("catmull_clark needs (m, 3) or (m, 4) polygons")
    if P.shape[1] == 3:
        P = np.concatenate([P, np.full((len(P), 1), -1, dtype=np.int64)], axis=1)
    if len(P) == 0 or (P[:, :3] < 0).any() or P.max() >= len(V):
        raise MeshError("catmull_clark: polygon vertex index out of range")
    n, m = len(V), len(P)
    a, b, f, c, k = _polys_to_halfedges(P)
    # face points
    fp = np.zeros((m, 3))
    for j in range(P.shape[1]):
        msk = P[:, j] >= 0
        fp[msk] += V[P[msk, j]]
    fp /= k[:, None]
    # edges
    key = np.sort(np.stack([a, b], 1), axis=1)
    edges, he_edge, ecount = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    he_edge = he_edge.ravel()
    if (ecount > 2).any():
        raise MeshError(f"catmull_clark: {int((ecount > 2).sum())} non-manifold edges")
    ne = len(edges)
    bnd = ecount == 1
    fsum = np.zeros((ne, 3))
    np.add.at(fsum, he_edge, fp[f])
    mid = 0.5 * (V[edges[:, 0]] + V[edges[:, 1]])
    ep = np.where(bnd[:, None], mid, 0.25 * (V[edges[:, 0]] + V[edges[:, 1]] + fsum))
    # vertex points (interior)
    val = np.bincount(edges.ravel(), minlength=n).astype(np.float64)
    R = np.zeros((n, 3))
    np.add.at(R, edges[:, 0], mid)
    np.add.at(R, edges[:, 1], mid)
    nf = np.bincount(a, minlength=n).astype(np.float64)  # faces around a vertex
    Qs = np.zeros((n, 3))
    np.add.at(Qs, a, fp[f])
    used = val > 0
    vp = V.copy()
    nn = val[used][:, None]
    vp[used] = (Qs[used] / nf[used][:, None] + 2.0 * R[used] / nn + (nn - 3.0) * V[used]) / nn
    # boundary vertices
    be = edges[bnd]
    if len(be):
        nb = np.bincount(be.ravel(), minlength=n)
        if (nb[nb > 0] != 2).any():
            raise MeshError("catmull_clark: a boundary vertex does not have exactly two "
                            "boundary edges")
        S = np.zeros((n, 3))
        np.add.at(S, be[:, 0], V[be[:, 1]])
        np.add.at(S, be[:, 1], V[be[:, 0]])
        bv = nb > 0
        vp[bv] = 0.75 * V[bv] + 0.125 * S[bv]
    Vout = np.concatenate([vp, ep, fp])
    # sub-quads: corner c of face f -> (v_c, e(v_c, v_c+1), face point, e(v_c-1, v_c))
    hid = np.arange(len(a))
    # half-edges are sorted by (face, corner): previous half-edge of the same face
    start = np.concatenate([[0], np.cumsum(k)[:-1]])
    prev = np.where(c == 0, start[f] + k[f] - 1, hid - 1)
    Q = np.stack([a, n + he_edge, n + ne + f, n + he_edge[prev]], axis=1)
    mir = None
    if mirror is not None:
        mirror = np.asarray(mirror, dtype=np.int64)
        if mirror.shape != (n,):
            raise MeshError(f"mirror table has shape {mirror.shape}, expected ({n},)")
        me = np.sort(mirror[edges], axis=1)
        eid = _lookup_rows(edges, me)
        if (eid < 0).any():
            raise MeshError("mesh is not topologically mirror symmetric (edge without mirror)")
        fm = mirror_faces(P, mirror)
        mir = np.concatenate([mirror, n + eid, n + ne + fm])
    return CCResult(V=Vout, Q=Q, edges=edges, mirror=mir)


def _lookup_rows(table: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Index of each of ``rows`` in the lexicographically sorted unique ``table`` (-1 if absent)."""
    keys = table[:, 0] * (int(table.max()) + 1) + table[:, 1]
    q = rows[:, 0] * (int(table.max()) + 1) + rows[:, 1]
    i = np.searchsorted(keys, q)
    i = np.clip(i, 0, len(keys) - 1)
    return np.where(keys[i] == q, i, -1)


def split_quads(Q: np.ndarray) -> np.ndarray:
    """Split quads ``(a, b, c, d)`` along ``a - c`` into ``(a, b, c), (a, c, d)``.

    For Catmull-Clark sub-quads ``(v, e, f, e')`` this is the ``v - f`` diagonal, which the
    mirror maps to itself. Triangles (``d == -1``) stay.

    Returns
    -------
    (t, 3) int64, the two triangles of quad ``i`` at rows ``2 i, 2 i + 1`` when all are quads.
    """
    Q = np.asarray(Q, dtype=np.int64)
    quad = Q[:, 3] >= 0
    t1 = Q[:, [0, 1, 2]]
    t2 = Q[:, [0, 2, 3]]
    F = np.empty((len(Q) + int(quad.sum()), 3), dtype=np.int64)
    n_per = 1 + quad.astype(np.int64)
    start = np.concatenate([[0], np.cumsum(n_per)[:-1]])
    F[start] = t1
    F[start[quad] + 1] = t2[quad]
    return F


# ------------------------------------------------------------------ neck cap
def cap_boundary(V: np.ndarray, F: np.ndarray, mirror: np.ndarray):
    """Close every boundary loop by a fan around its centroid (one new vertex per loop).

    Each loop must be mapped onto itself by the mirror (a loop crossing the symmetry
    plane), so the centroid lies on Z = 0 and the fan is mirror symmetric.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
        Consistently oriented; the fan takes the orientation of the rim faces.
    mirror : (n,) int64

    Returns
    -------
    V2 : (n + loops, 3) float64
    F2 : (m + rim edges, 3) int64
    mirror2 : (n + loops,) int64
    loops : list of (k,) int64
        The boundary loops that were closed (in the direction of the faces' half-edges).
    """
    loops = heads_core.boundary_loops(F)
    newV, newF = [], []
    for L in loops:
        if not np.isin(mirror[L], L).all():
            raise MeshError(f"boundary loop of {len(L)} vertices is not mirror symmetric")
        cidx = len(V) + len(newV)
        cen = V[L].mean(axis=0)
        cen[2] = 0.0
        newV.append(cen)
        nxt = np.roll(L, -1)
        # boundary half-edge a->b belongs to a face; the cap face uses b->a
        newF.append(np.stack([nxt, L, np.full(len(L), cidx)], axis=1))
    if not loops:
        return V.copy(), F.copy(), mirror.copy(), loops
    V2 = np.concatenate([V, np.asarray(newV)])
    F2 = np.concatenate([F] + newF)
    mirror2 = np.concatenate([mirror, np.arange(len(V), len(V2))])
    return V2, F2, mirror2, loops


# ------------------------------------------------------------------ head selection
head_skin_polygons = heads_core.head_skin_polygons


# ------------------------------------------------------------------ landmarks
def template_landmarks(V: np.ndarray, F: np.ndarray, mirror: np.ndarray,
                       fixed: dict) -> dict:
    """The 18 DESIGN.md landmarks on the open template skin.

    Parameters
    ----------
    V : (n, 3) float64
        Open skin, exactly symmetric.
    F : (m, 3) int64
        Open skin triangles.
    mirror : (n,) int64
    fixed : dict str -> int
        Skin vertex ids of the anatomical landmarks (from ``hm08_landmarks.json``).

    Returns
    -------
    dict name -> {"position": (3,) float64, "vid": int, "kind": "fixed" | "geometric"}
        The geometric ones follow the rules of :mod:`tasks.heads.core` (head_top: highest
        point of the Z = 0 section; side extremes: skin vertex of min / max Z above the chin,
        the right one the mirror of the left one; neck_start: front-most Z = 0 profile point
        ``NECK_DROP_M`` below the chin).
    """
    out: dict[str, dict] = {}
    for name, i in fixed.items():
        out[name] = {"position": V[i].copy(), "vid": int(i), "kind": "fixed"}
    S = geometry.plane_section_z0(V, F)
    top = S[np.argmax(S[:, 1])]
    on = np.flatnonzero((V == top).all(axis=1))
    out["head_top"] = {"position": top.copy(), "vid": int(on[0]) if len(on) else -1,
                       "kind": "geometric"}
    chin_y = V[fixed["chin"], 1]
    above = np.flatnonzero(V[:, 1] > chin_y)
    il = int(above[np.argmin(V[above, 2])])
    ir = int(mirror[il])
    out["side_extreme_left"] = {"position": V[il].copy(), "vid": il, "kind": "geometric"}
    out["side_extreme_right"] = {"position": V[ir].copy(), "vid": ir, "kind": "geometric"}
    ns = geometry.profile_front_at(V, F, chin_y - heads_core.NECK_DROP_M)
    out["neck_start"] = {"position": ns, "vid": -1, "kind": "geometric"}
    missing = [k for k in heads_core.LANDMARK_NAMES if k not in out]
    if missing:
        raise MeshError(f"landmark table lacks {', '.join(missing)}")
    return {k: out[k] for k in heads_core.LANDMARK_NAMES}


# ------------------------------------------------------------------ intersections
def _seg_tri_hits(P0, P1, A, B, C, eps=1e-12):
    """Segment (P0, P1) x triangle (A, B, C), rows paired; strict interior crossings."""
    e1, e2 = B - A, C - A
    d = P1 - P0
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > eps * (np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
                              * np.linalg.norm(d, axis=1) + 1e-300)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = P0 - A
    u = inv * np.einsum("ij,ij->i", s, h)
    q = np.cross(s, e1)
    v = inv * np.einsum("ij,ij->i", d, q)
    t = inv * np.einsum("ij,ij->i", e2, q)
    return ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1)


def meshes_intersect(V1: np.ndarray, F1: np.ndarray, V2: np.ndarray, F2: np.ndarray, *,
                     chunk: int = 2_000_000) -> int:
    """Number of (edge, triangle) crossings between two triangle meshes.

    Two triangles of different meshes intersect (non-coplanar case) iff an edge of one
    crosses the other, so 0 means the surfaces do not intersect. Candidate pairs are
    pruned by bounding boxes.

    Parameters
    ----------
    V1, V2 : (n, 3) float64
    F1, F2 : (m, 3) int64

    Returns
    -------
    int
    """
    hits = 0
    for (Va, Fa, Vb, Fb) in ((V1, F1, V2, F2), (V2, F2, V1, F1)):
        E = np.unique(np.sort(np.concatenate([Fa[:, [0, 1]], Fa[:, [1, 2]], Fa[:, [2, 0]]]),
                              axis=1), axis=0)
        lo = np.minimum(Va[E[:, 0]], Va[E[:, 1]])
        hi = np.maximum(Va[E[:, 0]], Va[E[:, 1]])
        T = Vb[Fb]
        tlo, thi = T.min(axis=1), T.max(axis=1)
        # keep only elements inside the other mesh's box
        blo, bhi = tlo.min(axis=0), thi.max(axis=0)
        E = E[((hi >= blo) & (lo <= bhi)).all(axis=1)]
        lo = np.minimum(Va[E[:, 0]], Va[E[:, 1]])
        hi = np.maximum(Va[E[:, 0]], Va[E[:, 1]])
        if len(E) == 0:
            continue
        keepT = ((thi >= lo.min(axis=0)) & (tlo <= hi.max(axis=0))).all(axis=1)
        T, tlo, thi = T[keepT], tlo[keepT], thi[keepT]
        if len(T) == 0:
            continue
        step = max(1, chunk // len(T))
        for s in range(0, len(E), step):
            el, eh = lo[s:s + step], hi[s:s + step]
            ov = ((eh[:, None, :] >= tlo[None]) & (el[:, None, :] <= thi[None])).all(axis=2)
            ie, it = np.nonzero(ov)
            if len(ie) == 0:
                continue
            ee = E[s:s + step][ie]
            hits += int(_seg_tri_hits(Va[ee[:, 0]], Va[ee[:, 1]],
                                      T[it, 0], T[it, 1], T[it, 2]).sum())
    return hits


# ------------------------------------------------------------------ build
def _refine(V, P, mirror, refine):
    """``refine`` CC steps of polygons P; returns V, Q, mirror, level, cc_edges, cc_faces."""
    level = np.zeros(len(V), dtype=np.int64)
    cc_edges, cc_faces = [], []
    Q = P
    for r in range(refine):
        res = catmull_clark(V, Q, mirror)
        cc_edges.append(res.edges)
        Qp = Q if Q.shape[1] == 4 else np.concatenate(
            [Q, np.full((len(Q), 1), -1, dtype=np.int64)], axis=1)
        cc_faces.append(Qp)
        level = np.concatenate([level, np.full(len(res.edges) + len(Q), r + 1, dtype=np.int64)])
        V, Q, mirror = symmetrize(res.V, res.mirror), res.Q, res.mirror
    return V, Q, mirror, level, cc_edges, cc_faces


def _triangulate(base: hm08.BaseMesh, Q: np.ndarray, refined: bool) -> np.ndarray:
    if refined:
        return split_quads(Q)
    Qp = Q.copy()
    fake = hm08.BaseMesh(V=base.V, faces=Qp, face_group=np.zeros(len(Qp), dtype=np.int64),
                         groups=("x",))
    return fake.triangulate(np.arange(len(Qp)))[0]


def build_skin(base: hm08.BaseMesh, mirror: np.ndarray, side: np.ndarray,
               landmarks_json: dict, *, refine: int = 1, separate: bool = True,
               margin: float = 3e-4) -> TemplateSkin:
    """Build the template skin and parts from the HM08 base mesh.

    Parameters
    ----------
    base : hm08.BaseMesh
    mirror : (N,) int64
        HM08 mirror table (``hm08.parse_mirror``).
    side : (N,) <U1
        ``"l"`` / ``"r"`` / ``"m"`` per HM08 vertex (checked against the geometry).
    landmarks_json : dict
        The parsed ``templates/hm08_landmarks.json``.
    refine : int
        Catmull-Clark steps (0: the HM08 polygons, fan-split; 1: ~17k skin vertices).
    separate : bool
        Remove HM08's skin/part penetrations (:func:`separate_parts`).
    margin : float
        Clearance (metres) :func:`separate_parts` leaves between skin and parts.

    Returns
    -------
    TemplateSkin
    """
    refine = int(refine)
    if refine < 0 or refine > 3:
        raise MeshError(f"refine must be 0..3, got {refine}")
    mirror = np.asarray(mirror, dtype=np.int64)
    N = len(base.V)
    if mirror.shape != (N,) or (mirror[mirror] != np.arange(N)).any():
        raise MeshError("HM08 mirror table is not an involution on the base mesh")
    on_plane = mirror == np.arange(N)
    if (np.asarray(side)[on_plane] != "m").any() or (np.asarray(side)[~on_plane] == "m").any():
        raise MeshError("HM08 mirror sides disagree with the mirror table")
    lm = {k: int(v["hm08_vid"]) for k, v in landmarks_json["landmarks"].items()
          if "hm08_vid" in v}
    for need in ("chin", "nose_tip"):
        if need not in lm:
            raise MeshError(f"landmark table has no fixed {need!r} vertex")

    # --- skin polygons, local numbering = ascending HM08 id (same as the test heads)
    polys = head_skin_polygons(base, lm["chin"], lm["nose_tip"])
    P_hm = base.faces[polys]
    skin_vid = np.unique(P_hm[P_hm >= 0])
    local = np.full(N, -1, dtype=np.int64)
    local[skin_vid] = np.arange(len(skin_vid))
    if (local[mirror[skin_vid]] < 0).any():
        raise MeshError("the head selection is not closed under the HM08 mirror table")
    P = np.where(P_hm >= 0, local[np.maximum(P_hm, 0)], -1)
    mir0 = local[mirror[skin_vid]]
    Vc_all = hm08.hm_to_canonical(base.V)
    S = Vc_all[skin_vid]
    C = 0.5 * (S.min(axis=0) + S.max(axis=0))
    C[2] = 0.0
    Vc_all = Vc_all - C
    V0 = symmetrize(Vc_all[skin_vid], mir0)
    for name, hv in lm.items():
        if local[hv] < 0:
            raise MeshError(f"landmark {name} (HM08 vertex {hv}) is not on the head skin")
        if "mirror" in landmarks_json["landmarks"][name]:
            twin = landmarks_json["landmarks"][name]["mirror"]
            if lm.get(twin) != int(mirror[hv]):
                raise MeshError(f"landmarks {name} and {twin} are not HM08 mirror vertices")

    # --- refine and symmetrize
    V, Q, mir, level, cc_edges, cc_faces = _refine(V0, P, mir0, refine)
    Fo = _triangulate(base, Q, refine > 0)
    n_open, m_open = len(V), len(Fo)
    loops_open = heads_core.boundary_loops(Fo)

    # --- close the neck
    Vcap, Fcap, mcap, _ = cap_boundary(V, Fo, mir)
    Vcap = symmetrize(Vcap, mcap)
    if signed_volume(Vcap, Fcap) < 0:
        raise MeshError("capped skin has negative volume (HM08 faces not outward)")
    loops_closed = heads_core.boundary_loops(Fcap)
    try:
        fmir = mirror_faces(Fcap, mcap)
    except MeshError:
        fmir = np.full(len(Fcap), -1, dtype=np.int64)  # refine=0: quads straddling Z = 0
    hv = np.full(len(Vcap), -1, dtype=np.int64)
    hv[: len(skin_vid)] = skin_vid
    lev = np.concatenate([level, np.full(len(Vcap) - n_open, -1, dtype=np.int64)])

    # --- parts
    parts = {}
    grp_v = {}
    for name, g in PART_GROUPS.items():
        Pg = base.faces[base.group_faces(g)]
        grp_v[name] = np.unique(Pg[Pg >= 0])
    for names in (("eye_l", "eye_r"), ("teeth_upper",), ("teeth_lower",), ("tongue",)):
        vids = np.concatenate([grp_v[n] for n in names])
        loc = np.full(N, -1, dtype=np.int64)
        loc[vids] = np.arange(len(vids))
        if (loc[mirror[vids]] < 0).any():
            raise MeshError(f"HM08 parts {names} are not closed under the mirror table")
        Pp = []
        for n in names:
            Pg = base.faces[base.group_faces(PART_GROUPS[n])]
            Pp.append(np.where(Pg >= 0, loc[np.maximum(Pg, 0)], -1))
        Pp = np.concatenate(Pp)
        mp = loc[mirror[vids]]
        Vp = symmetrize(Vc_all[vids], mp)
        Vp, Qp, mp, lvl, _, _ = _refine(Vp, Pp, mp, refine)
        Fp = _triangulate(base, Qp, refine > 0)
        hvp = np.full(len(Vp), -1, dtype=np.int64)
        hvp[: len(vids)] = vids
        if len(names) == 1:
            parts[names[0]] = {"V": Vp, "F": Fp, "mirror": mp, "hm08_vid": hvp}
            continue
        # split the eye pair into two meshes with their own numbering
        comp = geometry.components(Fp, len(Vp))
        cl = comp[0]  # vertex 0 is an original left-eye vertex
        inl = comp == cl
        newid = np.where(inl, np.cumsum(inl) - 1, np.cumsum(~inl) - 1)
        for nm, msk in (("eye_l", inl), ("eye_r", ~inl)):
            fm = msk[Fp[:, 0]]
            parts[nm] = {"V": Vp[msk], "F": newid[Fp[fm]], "mirror": newid[mp[msk]],
                         "hm08_vid": hvp[msk]}

    # --- remove HM08's part/skin penetrations, then landmarks (on the open skin)
    contact = {}
    if separate:
        Vcap, parts, contact = separate_parts(Vcap, Fcap, mcap, parts, margin=margin)
    for k, p in parts.items():
        contact.setdefault(k, {})["crossings"] = meshes_intersect(Vcap, Fcap, p["V"], p["F"])
    V = Vcap[:n_open]
    fixed = {k: int(local[v]) for k, v in lm.items()}
    L = template_landmarks(V, Fo, mir, fixed)
    return TemplateSkin(
        V=Vcap, F=Fcap, n_open=n_open, m_open=m_open, mirror=mcap, face_mirror=fmir,
        hm08_vid=hv, level=lev, Q=Q, cc_edges=cc_edges, cc_faces=cc_faces, parts=parts,
        landmarks=L, C=C, base_V=V0, contact=contact,
        boundary_loops_open=[len(x) for x in loops_open],
        boundary_loops_closed=[len(x) for x in loops_closed],
    )


# ------------------------------------------------------------------ part/skin contact
def _PSEUDO():
    import igl

    return igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_PSEUDONORMAL


def separate_parts(V: np.ndarray, F: np.ndarray, mirror: np.ndarray, parts: dict, *,
                   margin: float = 3e-4, iters: int = 6) -> tuple[np.ndarray, dict, dict]:
    """Remove the skin/part penetrations HM08 has, keeping everything exactly symmetric.

    In HM08 the eyeballs poke through the eye pockets / eyelids (up to ~1.3 mm) and the
    teeth's open rims are sunk ~3-4 mm into the gums of the mouth bag. Each round:

    1. skin vertices inside a *closed* part (eyes, tongue; winding number > 1/2) or closer
       than ``margin`` to it are moved to the part's closest point plus ``margin`` along
       the part's outward normal (the eyelids and pocket then rest on a round eyeball);
    2. part vertices inside the flesh (winding number of the closed skin > 1/2) or closer
       than ``margin`` to the skin are moved to the skin's closest point plus ``margin``
       into the cavity (teeth rims flattened against the gums);
    3. skin and parts are symmetrized (:func:`symmetrize`).

    Parameters
    ----------
    V : (n, 3) float64
        Closed skin (outward faces); F : (m, 3) int64; mirror : (n,) int64.
    parts : dict name -> {"V", "F", "mirror", ...}
        ``eye_l`` / ``eye_r`` mirror into each other.
    margin : float
        Clearance in metres.
    iters : int
        Maximum rounds; stops early when no vertex moves.

    Returns
    -------
    V2 : (n, 3) float64
    parts2 : dict
        Same structure, new ``"V"``.
    info : dict
        Per part: vertices moved, skin vertices moved, rounds.
    """
    import igl

    V = np.array(V, dtype=np.float64)
    P = {k: dict(p, V=np.array(p["V"], dtype=np.float64)) for k, p in parts.items()}
    closed = {k: len(heads_core.boundary_loops(p["F"])) == 0 for k, p in P.items()}
    info = {k: {"part_vertices_moved": 0, "skin_vertices_moved": 0} for k in P}
    rounds = 0
    for rounds in range(1, iters + 1):
        moved = False
        for k, p in P.items():
            Vp, Fp = p["V"], p["F"]
            if closed[k]:
                lo, hi = Vp.min(0) - 4 * margin, Vp.max(0) + 4 * margin
                near = np.flatnonzero(((V >= lo) & (V <= hi)).all(axis=1))
                if len(near):
                    w = igl.fast_winding_number(Vp, Fp, V[near])
                    sd, _, Cp, Np = igl.signed_distance(V[near], Vp, Fp, _PSEUDO())
                    bad = (w > 0.5) | (np.abs(sd) < margin * (1 - 1e-6))
                    if bad.any():
                        Np = Np / np.linalg.norm(Np, axis=1, keepdims=True)
                        V[near[bad]] = Cp[bad] + margin * Np[bad]
                        info[k]["skin_vertices_moved"] += int(bad.sum())
                        moved = True
            w = igl.fast_winding_number(V, F, Vp)
            sd, _, Cs, Ns = igl.signed_distance(Vp, V, F, _PSEUDO())
            bad = (w > 0.5) | (np.abs(sd) < margin * (1 - 1e-6))
            if bad.any():
                Ns = Ns / np.linalg.norm(Ns, axis=1, keepdims=True)
                Vp = Vp.copy()
                Vp[bad] = Cs[bad] + margin * Ns[bad]
                p["V"] = Vp
                info[k]["part_vertices_moved"] += int(bad.sum())
                moved = True
        V = symmetrize(V, mirror)
        for k in ("teeth_upper", "teeth_lower", "tongue"):
            if k in P:
                P[k]["V"] = symmetrize(P[k]["V"], P[k]["mirror"])
        if "eye_l" in P and "eye_r" in P:
            nl = len(P["eye_l"]["V"])
            both = np.concatenate([P["eye_l"]["V"], P["eye_r"]["V"]])
            mb = np.concatenate([nl + P["eye_l"]["mirror"], P["eye_r"]["mirror"]])
            both = symmetrize(both, mb)
            P["eye_l"]["V"], P["eye_r"]["V"] = both[:nl], both[nl:]
        if not moved:
            break
    for k in info:
        info[k]["rounds"] = rounds
    return V, P, info
