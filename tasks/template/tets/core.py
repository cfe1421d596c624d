"""Flesh tetrahedral mesh of the template (paper §3, §9).

Pure core: arrays in, arrays out.

Region
------
The flesh is the region inside the closed skin and outside every bone (cranium, jaw).
The mouth bag and the eye pockets are part of the closed skin surface, so the mouth and
eye cavities are already *outside* the skin's enclosed volume and stay open.

Pipeline (:func:`flesh_tets`)
-----------------------------
1. One combined input surface: the skin as given (outward) plus every bone with its
   faces reversed, so that all normals point into the flesh; the generalized winding
   number of that surface is 1 in the flesh and 0 elsewhere (inside the bones, in the
   cavities, outside the head).
2. fTetWild (``pytetwild.tetrahedralize``) with an absolute ideal edge length and an
   envelope ``epsilon`` (relative to the input's bounding-box diagonal). Its own
   winding-number filter keeps the flesh; we filter again with the per-surface fast
   winding numbers at the tet centroids (inside the skin *and* outside each bone), which
   is robust to any disagreement on thin features.
3. Orientation: every tet ordered so that its signed volume is positive; tets whose
   volume is not positive (degenerate) are dropped.
4. Sliver repair (:func:`peel_slivers`): tets below the minimum dihedral angle that touch
   the boundary with a face are peeled off (a few passes, never creating non-manifold
   edges); interior slivers are left and reported (fTetWild's optimisation normally
   leaves none).
5. Boundary faces (faces used by one tet, oriented outward) labelled by the nearest input
   surface within a tolerance (:data:`LABEL_SKIN` = 1, bones 2, 3, ... in the order given,
   0 = none within tolerance); nearest-triangle barycentric bindings of the nodes of the
   skin faces to the skin, and of the bone faces to their bone.
6. Quality (all six dihedral angles per tet, vectorised) and the mirror asymmetry of the
   nodes about Z = 0.

Exactly mirror-symmetric tets (``symmetric=True``, :func:`symmetric_flesh_tets`)
------------------------------------------------------------------------------
fTetWild is not symmetric (nodes ~1.5e-2 of the head size off their mirror images at
7 mm), so a symmetric activation would give an asymmetric simulation. When the skin and
every bone are exactly mirror symmetric about Z = 0 (the template is: mirror tables),
only the Z >= 0 half is meshed and mirrored:

1. The flesh domain (skin minus bones) clipped by the half-space Z >= 0 and capped at
   Z = 0 (:func:`half_domain`: exact booleans with ``manifold3d``; the cap vertices have
   Z = 0 exactly).
2. fTetWild on that closed half surface (same absolute edge length and envelope as the
   full run); tets filtered by the half surface's winding number, oriented.
3. Boundary faces nearest to the cap (labelled against the cap triangles, the skin and the
   bones) are the cap; their nodes are snapped to Z = 0 exactly (fTetWild leaves them within
   its envelope). Slivers not touching the cap are peeled as in the full pipeline.
4. Mirror: nodes ``TV = [H; M(H without cap nodes)]`` with ``M = diag(1, 1, -1)``, tets
   ``[T; mirror(T)]`` re-oriented (two vertices swapped), cap nodes shared. The node map
   ``tmirror`` satisfies ``TV[tmirror] == TV * (1, 1, -1)`` exactly; the tet map
   ``tet_mirror`` pairs tet ``i`` and ``i + T``.
5. Checks (:func:`mesh_checks`, else MeshError): every face in one or two tets, the
   boundary closed and consistently oriented (no boundary edge in an odd number of
   boundary faces; fTetWild's own edges in four faces, where thin gaps touch, are
   counted); tets with all four nodes on the cap are dropped.
6. Labels and bindings computed on the half and mirrored (face and barycentric mirror maps
   of the exactly symmetric input surfaces), so they are exactly symmetric too.

``symmetric="auto"`` (what template_tets uses) falls back to the whole-domain run when the
input is not exactly symmetric or the construction fails, and says why in
``report["symmetry"]``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from anatomorph.tasks.geometry import TET_FACES as _FACES, closest_points as _closest

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import winding_number as winding

__all__ = [
    "LABEL_NONE", "LABEL_SKIN", "tet_volumes", "orient_tets", "dihedral_angles",
    "boundary_faces", "peel_slivers", "peel_flagged", "winding", "label_faces", "bind_points",
    "quality", "mirror_asymmetry", "TetInfo", "flesh_tets", "exact_mirror_map",
    "surface_mirror", "half_domain", "symmetric_flesh_tets", "mesh_checks",
]

LABEL_NONE = 0
LABEL_SKIN = 1  # bones are LABEL_SKIN + 1 + i in the order given


# ------------------------------------------------------------------ tet geometry
def tet_volumes(TV, TT):
    """Signed volumes ``det(b - a, c - a, d - a) / 6``.

    Parameters
    ----------
    TV : (n, 3) float64
    TT : (t, 4) int64

    Returns
    -------
    vol : (t,) float64
    """
    a, b, c, d = (TV[TT[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a)) / 6.0


def orient_tets(TV, TT):
    """Swap two vertices of every negatively oriented tet.

    Returns
    -------
    TT : (t, 4) int64 with non-negative signed volumes
    n_flipped : int
    """
    TT = np.array(TT, dtype=np.int64, copy=True)
    neg = tet_volumes(TV, TT) < 0
    TT[neg, 2], TT[neg, 3] = TT[neg, 3].copy(), TT[neg, 2].copy()
    return TT, int(neg.sum())


#: the six edges (i, j) of a tet and, for each, the two other vertices (k, l)
_EDGES = np.array([[0, 1, 2, 3], [0, 2, 1, 3], [0, 3, 1, 2],
                   [1, 2, 0, 3], [1, 3, 0, 2], [2, 3, 0, 1]])


def dihedral_angles(TV, TT):
    """All six interior dihedral angles of every tet, in degrees.

    The angle at edge (i, j) is the angle between the two faces (i, j, k) and
    (i, j, l), measured inside the tet. Degenerate tets give 0.

    Returns
    -------
    ang : (t, 6) float64, degrees
    """
    P = TV[TT]  # (t, 4, 3)
    out = np.empty((len(TT), 6))
    for e, (i, j, k, l) in enumerate(_EDGES):
        u = P[:, j] - P[:, i]
        u = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
        # components of (k - i) and (l - i) orthogonal to the edge
        a = P[:, k] - P[:, i]
        b = P[:, l] - P[:, i]
        a = a - np.einsum("ij,ij->i", a, u)[:, None] * u
        b = b - np.einsum("ij,ij->i", b, u)[:, None] * u
        na = np.linalg.norm(a, axis=1)
        nb = np.linalg.norm(b, axis=1)
        c = np.einsum("ij,ij->i", a, b) / np.maximum(na * nb, 1e-300)
        ang = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
        ang[(na * nb) <= 1e-300] = 0.0
        out[:, e] = ang
    return out


#: faces of a positively oriented tet (a, b, c, d), each oriented outward


def boundary_faces(TT):
    """Faces used by exactly one tet, oriented outward (for positive tets).

    Returns
    -------
    BF : (k, 3) int64
    btet : (k,) int64, the tet each face belongs to
    bloc : (k,) int64, which local face (0..3, opposite vertex ``bloc``)
    """
    TT = np.asarray(TT, dtype=np.int64)
    allf = TT[:, _FACES].reshape(-1, 3)
    key = np.sort(allf, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    once = cnt[inv] == 1
    idx = np.nonzero(once)[0]
    return allf[idx], idx // 4, idx % 4


def _edge_keys(E, n):
    E = np.sort(E, axis=1)
    return E[:, 0] * n + E[:, 1]


def peel_slivers(TV, TT, *, min_dihedral: float = 5.0, max_passes: int = 5):
    """Remove boundary tets whose minimum dihedral angle is below ``min_dihedral``.

    A tet is peeled only when it has at least one boundary face and removing it keeps the
    boundary a manifold: each of its vertices that is not on one of its boundary faces
    must be interior, and each of its edges that is not an edge of one of its boundary
    faces must not be a boundary edge. Tets peeled in one pass share no vertex; repeated
    up to ``max_passes`` times (peeling exposes new boundary tets). Interior slivers are
    left alone.

    Returns
    -------
    keep : (t,) bool, tets kept
    n_peeled : int
    """
    TT = np.asarray(TT, dtype=np.int64)
    keep = np.ones(len(TT), bool)
    if len(TT) == 0:
        return keep, 0
    mind = dihedral_angles(TV, TT).min(1)
    keep = peel_flagged(TV, TT, mind < min_dihedral, max_passes=max_passes, score=mind)
    return keep, int((~keep).sum())


def peel_flagged(TV, TT, bad, *, max_passes: int = 5, score=None) -> np.ndarray:
    """Remove the tets flagged ``bad`` that touch the boundary with a face, keeping the
    boundary a manifold (the rule of :func:`peel_slivers`); tets peeled in one pass share
    no vertex, the lowest ``score`` first (default: in index order); repeated up to
    ``max_passes`` times. Returns ``keep (t,) bool``."""
    TT = np.asarray(TT, dtype=np.int64)
    keep = np.ones(len(TT), bool)
    bad = np.asarray(bad, bool)
    n = len(TV)
    for _ in range(max_passes):
        if not bad[keep].any():
            break
        kid = np.nonzero(keep)[0]
        BF, bt, bl = boundary_faces(TT[kid])
        bt = kid[bt]
        isb = np.zeros((len(TT), 4), bool)  # local face f (opposite vertex f) on boundary
        isb[bt, bl] = True
        cand = np.nonzero(keep & bad & isb.any(1))[0]
        if len(cand) == 0:
            break
        bedge = set(_edge_keys(np.vstack([BF[:, [0, 1]], BF[:, [1, 2]], BF[:, [2, 0]]]), n).tolist())
        bvert = np.zeros(n, bool)
        bvert[BF.ravel()] = True
        taken = np.zeros(n, bool)
        removed = 0
        for t in (cand if score is None else cand[np.argsort(score[cand], kind="stable")]):
            vs = TT[t]
            if taken[vs].any():
                continue
            onf = np.zeros(4, bool)   # local vertex on one of its boundary faces
            inedge = set()            # local edges of its boundary faces
            for f in np.nonzero(isb[t])[0]:
                loc = [x for x in range(4) if x != f]
                onf[loc] = True
                inedge.update({(loc[0], loc[1]), (loc[0], loc[2]), (loc[1], loc[2])})
            if bvert[vs[~onf]].any():
                continue
            ok = True
            for i, j in _EDGES[:, :2]:
                if (i, j) not in inedge and int(_edge_keys(vs[[i, j]][None], n)[0]) in bedge:
                    ok = False
                    break
            if not ok:
                continue
            keep[t] = False
            taken[vs] = True
            removed += 1
        if removed == 0:
            break
    return keep


def label_faces(TV, BF, surfaces, *, tol: float):
    """Label each boundary face by the nearest surface within ``tol``.

    The distance of a face is the largest distance of its centroid and its three
    vertices to the surface (so a face must lie on the surface, not only touch it).

    Parameters
    ----------
    TV : (n, 3) float64
    BF : (k, 3) int64
    surfaces : list of (V, F), labelled 1, 2, ... in order
    tol : float

    Returns
    -------
    label : (k,) int64 (0 = no surface within ``tol``)
    dist : (k, len(surfaces)) float64
    """
    cen = TV[BF].mean(1)
    D = np.empty((len(BF), len(surfaces)))
    for s, (V, F) in enumerate(surfaces):
        dv, _, _ = _closest(V, F, TV)
        dc, _, _ = _closest(V, F, cen)
        D[:, s] = np.maximum(dc, dv[BF].max(1))
    best = np.argmin(D, axis=1)
    label = best + 1
    label[D[np.arange(len(BF)), best] > tol] = LABEL_NONE
    return label.astype(np.int64), D


def bind_points(V, F, P):
    """Nearest triangle of (V, F) and barycentric coordinates for every point of P.

    Returns
    -------
    face : (p,) int64
    bary : (p, 3) float64, rows sum to 1; ``bary @ V[F[face]]`` is the closest point
    dist : (p,) float64
    """
    import igl

    dist, fi, C = _closest(V, F, P)
    if len(P) == 0:
        return fi, np.zeros((0, 3)), dist
    A, B, Cc = (np.ascontiguousarray(V[F[fi, i]], np.float64) for i in range(3))
    bary = np.asarray(igl.barycentric_coordinates(np.ascontiguousarray(C, np.float64), A, B, Cc))
    bary = np.clip(bary, 0.0, 1.0)
    bary = bary / np.maximum(bary.sum(1, keepdims=True), 1e-300)
    return fi, bary, dist


# ------------------------------------------------------------------ measures
def quality(TV, TT):
    """Quality figures: volumes and the minimum dihedral angle per tet.

    Returns
    -------
    dict with ``n_tets``, ``n_inverted`` (signed volume <= 0), ``min_dihedral_deg``
    {min, p1, p5, median}, ``max_dihedral_deg`` {max, p99}, ``volume``.
    """
    vol = tet_volumes(TV, TT)
    A = dihedral_angles(TV, TT)
    mn, mx = A.min(1), A.max(1)
    q = lambda x, p: float(np.percentile(x, p)) if len(x) else float("nan")  # noqa: E731
    return {
        "n_tets": int(len(TT)), "n_nodes": int(len(TV)),
        "n_inverted": int((vol <= 0).sum()),
        "volume": float(vol.sum()),
        "min_dihedral_deg": {"min": q(mn, 0), "p1": q(mn, 1), "p5": q(mn, 5), "median": q(mn, 50)},
        "max_dihedral_deg": {"max": q(mx, 100), "p99": q(mx, 99), "median": q(mx, 50)},
        "n_below_5deg": int((mn < 5.0).sum()),
        "n_below_10deg": int((mn < 10.0).sum()),
    }


def mirror_asymmetry(TV, *, size: float, nodes=None):
    """How far the node set is from mirror symmetric about Z = 0.

    For each node, the distance from its mirror image (z -> -z) to the nearest node.

    Returns
    -------
    dict with ``max``, ``median``, ``p95`` (metres) and the same as fractions of
    ``size`` (``*_rel``).
    """
    from scipy.spatial import cKDTree

    P = TV if nodes is None else TV[nodes]
    if len(P) == 0:
        return {"max": 0.0, "median": 0.0, "p95": 0.0, "max_rel": 0.0, "median_rel": 0.0, "p95_rel": 0.0}
    M = P * np.array([1.0, 1.0, -1.0])
    d, _ = cKDTree(P).query(M)
    out = {"max": float(d.max()), "median": float(np.median(d)), "p95": float(np.percentile(d, 95))}
    out.update({k + "_rel": v / size for k, v in list(out.items())})
    return out


# ------------------------------------------------------------------ main
# ------------------------------------------------------------------ mirror symmetry
_MZ = np.array([1.0, 1.0, -1.0])


def exact_mirror_map(V):
    """The vertex map ``m`` with ``V[m] == V * (1, 1, -1)`` exactly, or None.

    Parameters
    ----------
    V : (n, 3) float64

    Returns
    -------
    m : (n,) int64 or None (some vertex has no exact mirror image)
    """
    V = np.asarray(V, np.float64)
    n = len(V)
    if n == 0:
        return np.zeros(0, np.int64)
    A = V + 0.0  # -0.0 -> +0.0, so equal coordinates are equal bytes
    Bm = V * _MZ + 0.0
    u, inv = np.unique(np.vstack([A, Bm]), axis=0, return_inverse=True)
    inv = np.asarray(inv).ravel()
    pos = -np.ones(len(u), np.int64)
    pos[inv[:n]] = np.arange(n)
    m = pos[inv[n:]]
    return None if (m < 0).any() else m


def _row_lookup(A, B):
    """For each row of B (k, c) int, the index of an equal row of A (m, c), or -1."""
    A = np.asarray(A, np.int64)
    B = np.asarray(B, np.int64)
    if len(A) == 0 or len(B) == 0:
        return -np.ones(len(B), np.int64)
    _, inv = np.unique(np.vstack([A, B]), axis=0, return_inverse=True)
    inv = np.asarray(inv).ravel()
    pos = -np.ones(inv.max() + 1, np.int64)
    pos[inv[:len(A)][::-1]] = np.arange(len(A))[::-1]  # first occurrence
    return pos[inv[len(A):]]


def surface_mirror(V, F):
    """Vertex and face mirror maps of an exactly mirror-symmetric surface, or None.

    Returns
    -------
    (vmap, fmap, perm) : ``V[vmap] == V * (1, 1, -1)``; face ``fmap[f]`` is the mirror
    image of face ``f``, with ``F[fmap[f], k] == vmap[F[f, perm[f, k]]]``; or None.
    """
    vmap = exact_mirror_map(V)
    if vmap is None:
        return None
    F = np.asarray(F, np.int64)
    G = vmap[F]
    fmap = _row_lookup(np.sort(F, axis=1), np.sort(G, axis=1))
    if (fmap < 0).any():
        return None
    eq = F[fmap][:, :, None] == G[:, None, :]
    if not eq.any(2).all():
        return None
    return vmap, fmap, np.argmax(eq, axis=2)


def half_domain(skin, bones):
    """The flesh (inside ``skin``, outside every bone) clipped to Z >= 0 and capped at Z = 0.

    Exact booleans with ``manifold3d`` (double precision). The cap vertices have Z = 0
    exactly.

    Returns
    -------
    HV : (n, 3) float64; HF : (m, 3) int64 (closed, outward); cap : (m,) bool (faces
    with all three vertices at Z = 0)
    """
    import manifold3d as mf

    def man(name, V, F):
        m = mf.Manifold(mf.Mesh64(vert_properties=np.ascontiguousarray(V, np.float64),
                                  tri_verts=np.ascontiguousarray(F, np.uint64)))
        if m.status() != mf.Error.NoError:
            raise MeshError(f"{name}: not a closed oriented 2-manifold, cannot clip it at "
                            f"Z = 0 ({m.status().name})")
        return m

    flesh = man("skin", *skin)
    for i, (BV, BF) in enumerate(bones):
        flesh = flesh - man(f"bone {i}", BV, BF)
    half = flesh.trim_by_plane((0.0, 0.0, 1.0), 0.0)
    if half.is_empty():
        raise MeshError("the flesh has no part at Z >= 0")
    mesh = half.to_mesh64()
    HV = np.array(mesh.vert_properties, np.float64)[:, :3]
    HF = np.array(mesh.tri_verts, np.int64)
    cap = (HV[HF, 2] == 0.0).all(1)
    return HV, HF, cap


def mesh_checks(TT):
    """Conformity of a tet mesh.

    * ``faces_in_more_than_2_tets``: must be 0 (a conforming mesh);
    * ``boundary_edges_odd``: boundary edges in an odd number of boundary faces (holes);
    * ``boundary_orientation_errors``: boundary edges not used as often in one direction
      as in the other by the outward boundary faces;
    * ``nonmanifold_boundary_edges``: boundary edges in 4, 6, ... boundary faces (two
      parts of the boundary touching along an edge, which fTetWild makes in thin gaps:
      closed, but not a 2-manifold there).

    Returns
    -------
    dict with those counts, ``manifold`` (no face in more than two tets) and ``closed``
    (the boundary is a closed, consistently oriented surface: no odd or misoriented edge)
    """
    TT = np.asarray(TT, np.int64)
    allf = np.sort(TT[:, _FACES].reshape(-1, 3), axis=1)
    _, cnt = np.unique(allf, axis=0, return_counts=True)
    BF, _, _ = boundary_faces(TT)
    E = np.vstack([BF[:, [0, 1]], BF[:, [1, 2]], BF[:, [2, 0]]])
    _, einv, ecnt = np.unique(np.sort(E, axis=1), axis=0, return_inverse=True, return_counts=True)
    fwd = np.bincount(np.asarray(einv).ravel(), weights=(E[:, 0] < E[:, 1]).astype(float),
                      minlength=len(ecnt))
    out = {"faces_in_more_than_2_tets": int((cnt > 2).sum()),
           "boundary_edges_odd": int((ecnt % 2 == 1).sum()),
           "boundary_orientation_errors": int((2 * fwd != ecnt).sum()),
           "nonmanifold_boundary_edges": int((ecnt > 2).sum())}
    out["manifold"] = out["faces_in_more_than_2_tets"] == 0
    out["closed"] = out["boundary_edges_odd"] == 0 and out["boundary_orientation_errors"] == 0
    return out


# ------------------------------------------------------------------ main
@dataclass
class TetInfo:
    """What :func:`flesh_tets` returns besides ``(TV, TT)``.

    Attributes
    ----------
    bface : (k, 3) int64, boundary faces (outward)
    bface_tet : (k,) int64, the tet of each boundary face
    bface_label : (k,) int64, 0 none, 1 skin, 2.. bones in the order given
    bface_dist : (k, s) float64, face-to-surface distance for each surface
    skin_nodes : (p,) int64, nodes of the skin-labelled faces
    skin_face : (p,) int64, nearest skin triangle
    skin_bary : (p, 3) float64, barycentric coordinates in it
    skin_dist : (p,) float64
    bone_nodes, bone_id, bone_face, bone_bary : the same for bone-labelled faces
        (``bone_id`` is the index into ``bones``)
    tet_min_dihedral : (t,) float64, degrees
    report : dict, counts, quality, asymmetry, timings, settings
    tmirror : (n,) int64 or None, node mirror map (``TV[tmirror] == TV * (1, 1, -1)``),
        symmetric meshes only
    tet_mirror : (t,) int64 or None, the mirror image of each tet (symmetric meshes only)
    """

    bface: np.ndarray
    bface_tet: np.ndarray
    bface_label: np.ndarray
    bface_dist: np.ndarray
    skin_nodes: np.ndarray
    skin_face: np.ndarray
    skin_bary: np.ndarray
    skin_dist: np.ndarray
    bone_nodes: np.ndarray
    bone_id: np.ndarray
    bone_face: np.ndarray
    bone_bary: np.ndarray
    tet_min_dihedral: np.ndarray
    report: dict = field(default_factory=dict)
    tmirror: np.ndarray | None = None
    tet_mirror: np.ndarray | None = None


def _check_surface(name, V, F):
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) < 4:
        raise MeshError(f"{name}: vertices must be (n >= 4, 3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) < 4:
        raise MeshError(f"{name}: faces must be (m >= 4, 3), got {F.shape}")
    if not np.isfinite(V).all():
        raise MeshError(f"{name}: non-finite vertex coordinates")
    if F.min() < 0 or F.max() >= len(V):
        raise MeshError(f"{name}: face index out of range")
    return V, F


def _tetwild(AV, AF, *, edge_abs, epsilon, stop_energy, num_opt_iter, simplify, coarsen,
             num_threads, loglevel):
    import pytetwild

    # fTetWild writes __tracked_surface.stl into the working directory: run it in a
    # temporary one (process-wide chdir, restored at once)
    import os
    import tempfile

    cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="anatomorph-tetwild-") as tmp:
        os.chdir(tmp)
        try:
            TV, TT = pytetwild.tetrahedralize(
                np.ascontiguousarray(AV, np.float64), np.ascontiguousarray(AF, np.int32),
                edge_length_abs=edge_abs, epsilon=epsilon, stop_energy=stop_energy,
                num_opt_iter=num_opt_iter, simplify=simplify, coarsen=coarsen,
                num_threads=num_threads, loglevel=loglevel, quiet=loglevel >= 6)
        finally:
            os.chdir(cwd)
    TV = np.asarray(TV, np.float64)
    TT = np.asarray(TT, np.int64)
    if len(TT) == 0:
        raise MeshError("fTetWild produced no tets (is the skin closed and the bones inside it?)")
    return TV, TT


def _compact(TV, TT):
    used = np.zeros(len(TV), bool)
    used[TT.ravel()] = True
    remap = np.cumsum(used) - 1
    return TV[used], remap[TT], used


def flesh_tets(skin, bones, *, edge_length_rel: float = 0.02, epsilon_rel: float = 1e-3,
               stop_energy: float = 10.0, num_opt_iter: int = 80, simplify: bool = True,
               coarsen: bool = False, num_threads: int = 0, min_dihedral_deg: float = 5.0,
               peel_passes: int = 5, label_tol_rel: float | None = None,
               mirror_size: float | None = None, loglevel: int = 6,
               symmetric: bool | str = False):
    """Conforming tet mesh of the region inside ``skin`` and outside every bone.

    Parameters
    ----------
    skin : (V : (n, 3) float64, F : (m, 3) int64), closed, outward
    bones : list of (V, F), closed, outward, inside the skin
    edge_length_rel : float
        fTetWild ideal edge length as a fraction of the combined bounding-box diagonal.
    epsilon_rel : float
        fTetWild envelope (max distance of the output boundary from the input), as a
        fraction of the bounding-box diagonal.
    stop_energy, num_opt_iter, simplify, coarsen, num_threads, loglevel
        passed to ``pytetwild.tetrahedralize``.
    min_dihedral_deg : float
        slivers below this angle touching the boundary are peeled (:func:`peel_slivers`).
    label_tol_rel : float, optional
        boundary-face labelling tolerance as a fraction of the diagonal; default
        ``2 * epsilon_rel + 0.05 * edge_length_rel``.
    mirror_size : float, optional
        head size for the asymmetry fractions; default the skin's bounding-box diagonal.
    symmetric : bool or "auto"
        True: mesh the Z >= 0 half and mirror it, so the tets are exactly mirror
        symmetric about Z = 0 (:func:`symmetric_flesh_tets`; the skin and bones must be
        exactly symmetric, else MeshError); "auto": do so when they are, and mesh the
        whole domain when they are not or the mirror construction fails (the reason in
        ``report["symmetry"]``); False: one fTetWild run on the whole domain.

    Returns
    -------
    TV : (N, 3) float64
    TT : (T, 4) int64, positively oriented
    info : :class:`TetInfo` (``tmirror`` / ``tet_mirror`` set when symmetric)
    """
    t0 = time.perf_counter()
    SV, SF = _check_surface("skin", *skin)
    B = [_check_surface(f"bone {i}", *b) for i, b in enumerate(bones)]
    if symmetric:
        mirrors = [surface_mirror(SV, SF)] + [surface_mirror(*b) for b in B]
        exact = all(m is not None for m in mirrors)
        fallback = None
        if exact:
            try:
                return symmetric_flesh_tets(
                    (SV, SF), B, edge_length_rel=edge_length_rel, epsilon_rel=epsilon_rel,
                    stop_energy=stop_energy, num_opt_iter=num_opt_iter, simplify=simplify,
                    coarsen=coarsen, num_threads=num_threads, min_dihedral_deg=min_dihedral_deg,
                    peel_passes=peel_passes, label_tol_rel=label_tol_rel, mirror_size=mirror_size,
                    loglevel=loglevel, _mirrors=mirrors, _t0=t0)
            except (MeshError, ImportError) as e:
                if symmetric != "auto":
                    raise
                fallback = f"half + mirror failed, whole domain meshed instead: {e}"
        if symmetric == "auto":
            TV, TT, info = flesh_tets(
                (SV, SF), B, edge_length_rel=edge_length_rel, epsilon_rel=epsilon_rel,
                stop_energy=stop_energy, num_opt_iter=num_opt_iter, simplify=simplify,
                coarsen=coarsen, num_threads=num_threads, min_dihedral_deg=min_dihedral_deg,
                peel_passes=peel_passes, label_tol_rel=label_tol_rel, mirror_size=mirror_size,
                loglevel=loglevel, symmetric=False)
            info.report["symmetry"] = {"method": "whole domain (not mirror symmetric)",
                                       "reason": fallback or "skin or bones not exactly "
                                                             "mirror symmetric"}
            return TV, TT, info
        if not exact:
            names = ["skin"] + [f"bone {i}" for i in range(len(B))]
            bad = [n for n, m in zip(names, mirrors) if m is None]
            raise MeshError(f"symmetric tets need exactly mirror-symmetric (Z -> -Z) surfaces; "
                            f"not symmetric: {', '.join(bad)}")
    AV = np.vstack([SV] + [b[0] for b in B])
    parts, off = [SF], len(SV)
    for BV, BF in B:
        parts.append(BF[:, ::-1] + off)
        off += len(BV)
    AF = np.vstack(parts)
    diag = float(np.linalg.norm(AV.max(0) - AV.min(0)))
    edge_abs = edge_length_rel * diag
    TV, TT = _tetwild(AV, AF, edge_abs=edge_abs, epsilon=epsilon_rel, stop_energy=stop_energy,
                      num_opt_iter=num_opt_iter, simplify=simplify, coarsen=coarsen,
                      num_threads=num_threads, loglevel=loglevel)
    t_tetwild = time.perf_counter() - t0
    n_raw = len(TT)

    # centroid filter: inside the skin and outside every bone
    cen = TV[TT].mean(1)
    keep = winding(SV, SF, cen) > 0.5
    for BV, BF in B:
        keep &= winding(BV, BF, cen) < 0.5
    n_filtered = int((~keep).sum())
    TT = TT[keep]
    TT, n_flipped = orient_tets(TV, TT)
    vol = tet_volumes(TV, TT)
    vtol = 1e-12 * edge_abs ** 3
    n_degenerate = int((vol <= vtol).sum())
    TT = TT[vol > vtol]

    # sliver repair on the boundary
    q_before = quality(TV, TT)
    kp, n_peeled = peel_slivers(TV, TT, min_dihedral=min_dihedral_deg, max_passes=peel_passes)
    TT = TT[kp]

    # drop unreferenced nodes (index map back is not needed: fTetWild nodes are new)
    TV, TT, _ = _compact(TV, TT)
    t_clean = time.perf_counter() - t0 - t_tetwild
    if len(TT) == 0:
        raise MeshError("no tets inside the skin and outside the bones")

    # boundary correspondence
    BFc, btet, _ = boundary_faces(TT)
    surfaces = [(SV, SF)] + B
    tol = (label_tol_rel if label_tol_rel is not None
           else 2.0 * epsilon_rel + 0.05 * edge_length_rel) * diag
    label, D = label_faces(TV, BFc, surfaces, tol=tol)
    skin_nodes = np.unique(BFc[label == LABEL_SKIN].ravel())
    s_face, s_bary, s_dist = bind_points(SV, SF, TV[skin_nodes])
    bn, bid, bfc, bbar = [], [], [], []
    for i, (BV, BF) in enumerate(B):
        nodes = np.unique(BFc[label == LABEL_SKIN + 1 + i].ravel())
        f_, b_, _ = bind_points(BV, BF, TV[nodes])
        bn.append(nodes)
        bid.append(np.full(len(nodes), i, np.int64))
        bfc.append(f_)
        bbar.append(b_)
    t_label = time.perf_counter() - t0 - t_tetwild - t_clean
    counts = {"tetwild_tets": n_raw, "filtered_out": n_filtered, "flipped": n_flipped,
              "degenerate_removed": n_degenerate, "slivers_peeled": n_peeled}
    seconds = {"tetwild": t_tetwild, "filter_orient_peel": t_clean, "label_bind": t_label}
    return _finish(TV, TT, SV, SF, B, BFc, btet, label, D, skin_nodes, s_face, s_bary, s_dist,
                   bn, bid, bfc, bbar, q_before=q_before, counts=counts, seconds=seconds,
                   settings=_settings(edge_length_rel, edge_abs, epsilon_rel, diag, stop_energy,
                                      num_opt_iter, simplify, coarsen, min_dihedral_deg, tol),
                   mirror_size=mirror_size, t0=t0)


def _settings(edge_length_rel, edge_abs, epsilon_rel, diag, stop_energy, num_opt_iter,
              simplify, coarsen, min_dihedral_deg, tol):
    return {"edge_length_rel": edge_length_rel, "edge_length_m": edge_abs,
            "epsilon_rel": epsilon_rel, "epsilon_m": epsilon_rel * diag,
            "stop_energy": stop_energy, "num_opt_iter": num_opt_iter,
            "simplify": simplify, "coarsen": coarsen,
            "min_dihedral_deg": min_dihedral_deg, "label_tol_m": tol,
            "bbox_diag_m": diag}


def _finish(TV, TT, SV, SF, B, BFc, btet, label, D, skin_nodes, s_face, s_bary, s_dist,
            bn, bid, bfc, bbar, *, q_before, counts, seconds, settings, mirror_size, t0,
            symmetry=None, tmirror=None, tet_mirror=None):
    """Quality, asymmetry, report and :class:`TetInfo` (shared by both pipelines)."""
    cat = lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape)  # noqa: E731
    q = quality(TV, TT)
    mind = dihedral_angles(TV, TT).min(1)
    size = mirror_size if mirror_size is not None else float(np.linalg.norm(SV.max(0) - SV.min(0)))
    bnodes = np.unique(BFc.ravel())
    surfaces = 1 + len(B)
    counts = dict(counts)
    counts.update({"tets": int(len(TT)), "nodes": int(len(TV)), "boundary_faces": int(len(BFc)),
                   "boundary_faces_by_label": {str(k): int((label == k).sum())
                                               for k in range(surfaces + 1)},
                   "skin_nodes": int(len(skin_nodes))})
    asym = {"all_nodes": mirror_asymmetry(TV, size=size),
            "boundary_nodes": mirror_asymmetry(TV, size=size, nodes=bnodes),
            "size_m": size,
            "unit": "distance from a node's mirror image (z -> -z) to the nearest node"}
    if tmirror is not None:
        err = np.abs(TV[tmirror] - TV * _MZ).max() if len(TV) else 0.0
        asym["exact_node_mirror_map"] = bool(np.array_equal(TV[tmirror], TV * _MZ))
        asym["node_mirror_map_max_error_m"] = float(err)
    seconds = dict(seconds)
    seconds["total"] = time.perf_counter() - t0
    report = {
        "settings": settings,
        "counts": counts,
        "quality_before_peel": q_before,
        "quality": q,
        "skin_binding_dist_m": {"max": float(s_dist.max()) if len(s_dist) else 0.0,
                                "median": float(np.median(s_dist)) if len(s_dist) else 0.0},
        "asymmetry": asym,
        "seconds": seconds,
    }
    if symmetry is not None:
        report["symmetry"] = symmetry
    info = TetInfo(bface=BFc, bface_tet=btet, bface_label=label, bface_dist=D,
                   skin_nodes=skin_nodes, skin_face=s_face, skin_bary=s_bary, skin_dist=s_dist,
                   bone_nodes=cat(bn, (0,)).astype(np.int64), bone_id=cat(bid, (0,)).astype(np.int64),
                   bone_face=cat(bfc, (0,)).astype(np.int64), bone_bary=cat(bbar, (0, 3)),
                   tet_min_dihedral=mind, report=report, tmirror=tmirror, tet_mirror=tet_mirror)
    return TV, TT, info


def _bind_mirrored(V, F, smir, TV, nodes, nh, tmirror):
    """:func:`bind_points` of ``TV[nodes]`` on (V, F): nodes ``< nh`` (the meshed half and
    the cap) directly, the others as the mirror images of their mirror nodes' bindings
    (exactly symmetric), when the surface has mirror maps ``smir``."""
    nodes = np.asarray(nodes, np.int64)
    if smir is None:
        return bind_points(V, F, TV[nodes])
    _, fmap, perm = smir
    direct = nodes[nodes < nh]
    f, b, d = bind_points(V, F, TV[direct])
    face = np.empty(len(nodes), np.int64)
    bary = np.empty((len(nodes), 3))
    dist = np.empty(len(nodes))
    isd = nodes < nh
    face[isd], bary[isd], dist[isd] = f, b, d
    tgt = tmirror[nodes[~isd]]
    src = np.searchsorted(direct, tgt)
    if len(tgt) and (len(direct) == 0 or (src >= len(direct)).any()
                     or not np.array_equal(direct[src], tgt)):
        return bind_points(V, F, TV[nodes])  # node set not symmetric: bind directly
    fs = f[src]
    face[~isd] = fmap[fs]
    bary[~isd] = np.take_along_axis(b[src], perm[fs], axis=1)
    dist[~isd] = d[src]
    return face, bary, dist


def symmetric_flesh_tets(skin, bones, *, edge_length_rel: float = 0.02,
                         epsilon_rel: float = 1e-3, stop_energy: float = 10.0,
                         num_opt_iter: int = 80, simplify: bool = True, coarsen: bool = False,
                         num_threads: int = 0, min_dihedral_deg: float = 5.0,
                         peel_passes: int = 5, label_tol_rel: float | None = None,
                         mirror_size: float | None = None, loglevel: int = 6,
                         _mirrors=None, _t0=None):
    """Exactly mirror-symmetric (about Z = 0) flesh tets: the Z >= 0 half meshed by fTetWild
    and mirrored (see the module docstring). Same parameters and returns as
    :func:`flesh_tets`; the edge length and envelope are relative to the *whole* input's
    bounding-box diagonal, as there. ``info.tmirror`` and ``info.tet_mirror`` are set."""
    t0 = time.perf_counter() if _t0 is None else _t0
    SV, SF = _check_surface("skin", *skin)
    B = [_check_surface(f"bone {i}", *b) for i, b in enumerate(bones)]
    mirrors = _mirrors if _mirrors is not None else [surface_mirror(SV, SF)] + [surface_mirror(*b) for b in B]
    AV = np.vstack([SV] + [b[0] for b in B])
    diag = float(np.linalg.norm(AV.max(0) - AV.min(0)))
    edge_abs = edge_length_rel * diag
    eps_abs = epsilon_rel * diag
    tol = (label_tol_rel if label_tol_rel is not None
           else 2.0 * epsilon_rel + 0.05 * edge_length_rel) * diag

    # 1. the half domain, 2. fTetWild on it
    HV, HF, hcap = half_domain((SV, SF), B)
    if not hcap.any():
        raise MeshError("the flesh does not cross the mirror plane Z = 0")
    t_half = time.perf_counter() - t0
    diag_h = float(np.linalg.norm(HV.max(0) - HV.min(0)))
    TV, TT = _tetwild(HV, HF, edge_abs=edge_abs, epsilon=eps_abs / diag_h,
                      stop_energy=stop_energy, num_opt_iter=num_opt_iter, simplify=simplify,
                      coarsen=coarsen, num_threads=num_threads, loglevel=loglevel)
    t_tetwild = time.perf_counter() - t0 - t_half
    t1 = time.perf_counter()
    n_raw = len(TT)
    keep = winding(HV, HF, TV[TT].mean(1)) > 0.5
    n_filtered = int((~keep).sum())
    TT, n_flipped = orient_tets(TV, TT[keep])
    vtol = 1e-12 * edge_abs ** 3
    vol = tet_volumes(TV, TT)
    n_degenerate = int((vol <= vtol).sum())
    TT = TT[vol > vtol]
    TV, TT, _ = _compact(TV, TT)
    if len(TT) == 0:
        raise MeshError("no tets inside the skin and outside the bones")

    # 3. the cap: boundary faces nearest to the cap triangles; snap their nodes to Z = 0
    BFh, _, _ = boundary_faces(TT)
    used_cap = np.unique(HF[hcap].ravel())
    cmap = -np.ones(len(HV), np.int64)
    cmap[used_cap] = np.arange(len(used_cap))
    capsurf = (HV[used_cap], cmap[HF[hcap]])
    _, Dh = label_faces(TV, BFh, [capsurf, (SV, SF)] + B, tol=tol)
    capf = (np.argmin(Dh, axis=1) == 0) & (Dh[:, 0] <= tol)
    capn = np.unique(BFh[capf].ravel())
    isS = np.zeros(len(TV), bool)
    isS[capn] = True
    snap = float(np.abs(TV[capn, 2]).max()) if len(capn) else 0.0
    n_below = int(((TV[:, 2] <= 0) & ~isS).sum())
    if n_below:
        raise MeshError(f"{n_below} tet nodes off the Z = 0 cap lie at Z <= 0 (fTetWild "
                        f"envelope too wide for the mirror construction: lower epsilon)")
    TV[capn, 2] = 0.0
    flat = isS[TT].all(1)
    n_flat = int(flat.sum())
    TT = TT[~flat]
    vol = tet_volumes(TV, TT)
    if (vol <= vtol).any():
        raise MeshError(f"{int((vol <= vtol).sum())} tets degenerate or inverted after snapping "
                        f"the cap nodes to Z = 0 (up to {snap:.2g} m; lower epsilon)")
    q_before = quality(TV, TT)
    mind = dihedral_angles(TV, TT).min(1)
    kp = peel_flagged(TV, TT, (mind < min_dihedral_deg) & ~isS[TT].any(1),
                      max_passes=peel_passes, score=mind)
    n_peeled = int((~kp).sum())
    TT = TT[kp]
    TV, TT, used = _compact(TV, TT)
    isS = isS[used]

    # 4. mirror
    nh, th = len(TV), len(TT)
    nonS = np.flatnonzero(~isS)
    mid = np.arange(nh)
    mid[nonS] = nh + np.arange(len(nonS))
    TVf = np.vstack([TV, TV[nonS] * _MZ])
    tmirror = np.concatenate([mid, nonS]).astype(np.int64)
    TTf = np.vstack([TT, mid[TT][:, [0, 1, 3, 2]]]).astype(np.int64)
    tet_mirror = np.concatenate([np.arange(th) + th, np.arange(th)]).astype(np.int64)
    checks = mesh_checks(TTf)
    checks_half = mesh_checks(TT)
    if not checks["manifold"] or not checks["closed"]:
        raise MeshError(f"the mirrored halves do not conform at Z = 0: {checks} (half: {checks_half})")
    t_clean = time.perf_counter() - t1

    # 6. labels (on the half, copied to the mirror faces) and bindings
    t2 = time.perf_counter()
    BFc, btet, _ = boundary_faces(TTf)
    first = btet < th
    label = np.zeros(len(BFc), np.int64)
    D = np.zeros((len(BFc), 1 + len(B)))
    label[first], D[first] = label_faces(TVf, BFc[first], [(SV, SF)] + B, tol=tol)
    src = _row_lookup(np.sort(BFc[first], axis=1), np.sort(tmirror[BFc[~first]], axis=1))
    if (src < 0).any():
        raise MeshError("boundary faces without a mirror image")
    label[~first] = label[first][src]
    D[~first] = D[first][src]
    skin_nodes = np.unique(BFc[label == LABEL_SKIN].ravel())
    s_face, s_bary, s_dist = _bind_mirrored(SV, SF, mirrors[0], TVf, skin_nodes, nh, tmirror)
    bn, bid, bfc, bbar = [], [], [], []
    for i, (BV, BF) in enumerate(B):
        nodes = np.unique(BFc[label == LABEL_SKIN + 1 + i].ravel())
        f_, b_, _ = _bind_mirrored(BV, BF, mirrors[1 + i], TVf, nodes, nh, tmirror)
        bn.append(nodes)
        bid.append(np.full(len(nodes), i, np.int64))
        bfc.append(f_)
        bbar.append(b_)
    t_label = time.perf_counter() - t2
    counts = {"tetwild_tets": n_raw, "filtered_out": n_filtered, "flipped": n_flipped,
              "degenerate_removed": n_degenerate + n_flat, "slivers_peeled": 2 * n_peeled}
    symmetry = {"method": "Z >= 0 half (manifold3d clip) meshed by fTetWild, mirrored",
                "half_surface_faces": int(len(HF)), "half_cap_faces": int(hcap.sum()),
                "half_tets": int(th), "half_nodes": int(nh), "cap_faces": int(capf.sum()),
                "cap_nodes": int(isS.sum()), "cap_snap_max_m": snap,
                "flat_cap_tets_removed": n_flat, "checks": checks}
    seconds = {"half_domain": t_half, "tetwild": t_tetwild, "filter_orient_peel": t_clean,
               "label_bind": t_label}
    return _finish(TVf, TTf, SV, SF, B, BFc, btet, label, D, skin_nodes, s_face, s_bary, s_dist,
                   bn, bid, bfc, bbar, q_before=q_before, counts=counts, seconds=seconds,
                   settings=_settings(edge_length_rel, edge_abs, epsilon_rel, diag, stop_energy,
                                      num_opt_iter, simplify, coarsen, min_dihedral_deg, tol),
                   mirror_size=mirror_size, t0=t0, symmetry=symmetry, tmirror=tmirror,
                   tet_mirror=tet_mirror)
