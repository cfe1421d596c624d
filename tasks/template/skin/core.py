"""Template skin (§3): the HM08 head, refined, exactly symmetric.

Pure core: parsed HM08 arrays in, a :class:`TemplateSkin` of arrays out.

What is built
-------------
Skin
    The HM08 ``body`` group above the fixed neck cut of :mod:`tasks.heads.core`
    (polygons whose corners all lie at ``y_hm >= y_hm(chin) - NECK_CUT_BELOW_CHIN_DM``,
    largest part = the one holding the nose tip): the same HM08 vertices, in the same
    (ascending HM08 id) order, as the skin of every generated test head. HM08's head is one
    closed 2-manifold quad surface except for the neck cut: the lips roll inwards into a
    *mouth bag* (a closed sac behind the lips, the oral cavity lining, holding the teeth and
    tongue) and the eyelids fold back into two *eye pockets* (cup-shaped sockets behind the
    eyelid slits holding the eyeballs). Both are indentations of the outer surface, open to
    the outside only through the mouth slit / the eyelid slits, so the eyeballs, teeth and
    tongue lie *outside* the volume the skin encloses (in cavities), not inside the flesh.
Parts
    ``helper-l-eye`` / ``helper-r-eye`` (closed quad spheres),
    ``helper-upper-teeth`` / ``helper-lower-teeth`` (open horseshoe shells: one boundary
    loop each, left open as in HM08), ``helper-tongue`` (closed). Each has
    its own vertex numbering and mirror table; ``eye_l`` and ``eye_r`` mirror each other.
Frame
    Canonical (DESIGN.md): metres, +X forward, +Y up, +Z = subject's right::

        canonical = hm08.hm_to_canonical(V_hm) - C

    with exactly the origin convention of :func:`tasks.heads.core.make_head` for the
    *unrefined* HM08 base head (``NEUTRAL_SPEC``): ``C = (cx, cy, 0)``, the X/Y centre of the
    bounding box of the unrefined skin vertices. So a point of the template and the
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
    HM08's eyeballs poke through their pockets/eyelids and the teeth's open rims are sunk
    into the gums; :func:`separate_parts` pushes the pocket/eyelid
    skin out of the eyeballs and the teeth vertices out of the flesh (``margin`` clearance).
    Afterwards eyes, tongue and lower teeth do not intersect the skin; the upper teeth still
    have long rim edges crossing the gum bulge (``contact["teeth_upper"]["crossings"]``).
Neck cap
    The neck rim (the only boundary loop of the skin) is closed by a fan around one new
    vertex on the symmetry plane (the rim centroid), appended after the skin vertices; the
    capped skin is closed, consistently oriented, with positive volume.

Modules: :mod:`.mirror` (exact symmetry), :mod:`.subdivision` (Catmull-Clark, quad split), :mod:`.contact` (skin/part
intersections and their separation); :func:`build_skin` here runs the build as named
stages.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks import geometry
from anatomorph.tasks.geometry import boundary_loops
from anatomorph.tasks.landmark_defs import LANDMARK_NAMES, NECK_DROP_M
from anatomorph.tasks.heads import hm08
from anatomorph.tasks.geometry import signed_volume
from anatomorph.tasks.template.skin.contact import (  # noqa: F401  (re-exported)
    _seg_tri_hits, meshes_intersect, separate_parts)
from anatomorph.tasks.template.skin.mirror import (  # noqa: F401  (re-exported)
    _REFLECT, _polys_to_halfedges, edge_use_counts, mirror_faces, symmetrize, symmetry_error)
from anatomorph.tasks.template.skin.subdivision import (  # noqa: F401  (re-exported)
    CCResult, _lookup_rows, catmull_clark, split_quads)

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
    loops = boundary_loops(F)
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
head_skin_polygons = hm08.head_skin_polygons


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
    ns = geometry.profile_front_at(V, F, chin_y - NECK_DROP_M)
    out["neck_start"] = {"position": ns, "vid": -1, "kind": "geometric"}
    missing = [k for k in LANDMARK_NAMES if k not in out]
    if missing:
        raise MeshError(f"landmark table lacks {', '.join(missing)}")
    return {k: out[k] for k in LANDMARK_NAMES}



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
        Catmull-Clark steps (0: the HM08 polygons, fan-split; each step about quadruples the
        faces).
    separate : bool
        Remove HM08's skin/part penetrations (:func:`separate_parts`).
    margin : float
        Clearance (metres) :func:`separate_parts` leaves between skin and parts.

    Returns
    -------
    TemplateSkin
    """
    refine, mirror, lm = _checked_tables(base, mirror, side, landmarks_json, refine)
    N = len(base.V)
    # --- skin polygons, local numbering = ascending HM08 id (same as the test heads)
    skin_vid, local, P, mir0, Vc_all, C, V0 = _head_skin(base, mirror, lm, landmarks_json)
    # --- refine and symmetrize
    V, Q, mir, level, cc_edges, cc_faces = _refine(V0, P, mir0, refine)
    Fo = _triangulate(base, Q, refine > 0)
    n_open, m_open = len(V), len(Fo)
    loops_open = boundary_loops(Fo)
    # --- close the neck
    Vcap, Fcap, mcap, fmir, loops_closed = _closed_skin(V, Fo, mir)
    hv = np.full(len(Vcap), -1, dtype=np.int64)
    hv[: len(skin_vid)] = skin_vid
    lev = np.concatenate([level, np.full(len(Vcap) - n_open, -1, dtype=np.int64)])
    # --- parts
    parts = _build_parts(base, mirror, N, Vc_all, refine)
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


# ------------------------------------------------------------------ stages of build_skin
def _checked_tables(base, mirror, side, landmarks_json, refine):
    """``(refine, mirror, {landmark: HM08 vertex})``; MeshError when ``refine`` is out of
    0..3, the mirror table is not an involution, the sides disagree with it or the fixed
    chin / nose-tip vertices are missing."""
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
    return refine, mirror, lm


def _head_skin(base, mirror, lm, landmarks_json):
    """The head's skin polygons in local numbering (ascending HM08 id, the same as the
    test heads), its mirror table, every HM08 vertex in the canonical frame (origin ``C``
    at the X/Y centre of the unrefined skin's box) and the symmetrized skin vertices.
    MeshError when the selection or a landmark pair breaks the mirror."""
    N = len(base.V)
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
    return skin_vid, local, P, mir0, Vc_all, C, V0


def _closed_skin(V, Fo, mir):
    """The neck closed by a fan (symmetrized, checked outward), its mirror tables and its
    boundary loops (none when closed)."""
    Vcap, Fcap, mcap, _ = cap_boundary(V, Fo, mir)
    Vcap = symmetrize(Vcap, mcap)
    if signed_volume(Vcap, Fcap) < 0:
        raise MeshError("capped skin has negative volume (HM08 faces not outward)")
    loops_closed = boundary_loops(Fcap)
    try:
        fmir = mirror_faces(Fcap, mcap)
    except MeshError:
        fmir = np.full(len(Fcap), -1, dtype=np.int64)  # refine=0: quads straddling Z = 0
    return Vcap, Fcap, mcap, fmir, loops_closed


def _build_parts(base, mirror, N, Vc_all, refine):
    """The eyes, teeth and tongue, each refined like the skin with its own numbering and
    mirror table; the eye pair is refined together (they mirror each other) and split."""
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
    return parts


