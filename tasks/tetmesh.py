"""Tet mesh measures, repairs and layout shared by every step that handles the flesh tets
(template_tets, volume_morph, remesh, export_model, simulate): volumes, orientation,
dihedral angles, boundary faces, sliver peeling with the boundary kept a manifold,
boundary labels and bindings, quality figures, mirror asymmetry, conformity checks,
:class:`TetInfo`, fibres carried by the tets' deformation, and the VTU / NPZ layout of a
tet mesh. One home, so each step's cache key covers this code and no other step's folder.

Pure functions: arrays in, arrays (or bytes) out.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field

import numpy as np

from anatomorph.tasks.geometry import TET_FACES as _FACES, closest_points as _closest
from anatomorph.tasks import geometry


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
    dist, fi, C = _closest(V, F, P)
    if len(P) == 0:
        return fi, np.zeros((0, 3)), dist
    A, B, Cc = (np.ascontiguousarray(V[F[fi, i]], np.float64) for i in range(3))
    bary = geometry.barycentric_coordinates(C, A, B, Cc)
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


# ------------------------------------------------------------------ mirror symmetry
#: the mirror about Z = 0, as a per-coordinate factor
MIRROR_Z = np.array([1.0, 1.0, -1.0])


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
    Bm = V * MIRROR_Z + 0.0
    u, inv = np.unique(np.vstack([A, Bm]), axis=0, return_inverse=True)
    inv = np.asarray(inv).ravel()
    pos = -np.ones(len(u), np.int64)
    pos[inv[:n]] = np.arange(n)
    m = pos[inv[n:]]
    return None if (m < 0).any() else m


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


@dataclass
class TetInfo:
    """What a flesh tet pipeline (:func:`anatomorph.tasks.tetwild.whole_domain_tets`, the
    template's mirrored one) returns besides ``(TV, TT)``.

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
    report : dict, counts, quality, asymmetry, settings (no timings: the same inputs
        give the same report)
    tmirror : (n,) int64 or None, node mirror map (``TV[tmirror] == TV * (1, 1, -1)``),
        symmetric meshes only
    tet_mirror : (t,) int64 or None, the mirror image of each tet (symmetric meshes only)
    seconds : dict, wall-clock seconds per stage and ``total`` (for logs, not the report)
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
    seconds: dict = field(default_factory=dict)


def deformed_fibres(TV0, TV1, TT, fibre) -> np.ndarray:
    """Rest fibre directions ``fibre (t, K, 3)`` (or ``(t, 3)``) of the tets ``TT`` at
    the nodes ``TV0``, carried to the deformed nodes ``TV1`` by each tet's deformation
    gradient and normalised (zero rows stay zero)."""
    TT = np.asarray(TT, np.int64)
    fib = np.asarray(fibre, np.float64)
    squeeze = fib.ndim == 2
    if squeeze:
        fib = fib[:, None]
    D0 = (TV0[TT[:, 1:]] - TV0[TT[:, :1]]).transpose(0, 2, 1)  # t 3 3 (columns = edges)
    D1 = (TV1[TT[:, 1:]] - TV1[TT[:, :1]]).transpose(0, 2, 1)
    Fg = D1 @ np.linalg.inv(D0)
    out = np.einsum("tij,tkj->tki", Fg, fib)
    n = np.linalg.norm(out, axis=-1, keepdims=True)
    out = np.where(n > 1e-300, out / np.maximum(n, 1e-300), 0.0)
    return out[:, 0] if squeeze else out


# ------------------------------------------------------------------ files
def vtu_bytes(TV, TT, point_data: dict, cell_data: dict) -> bytes:
    """The tets as VTU bytes (meshio, binary, no compression for determinism)."""
    import meshio  # imported here: only the steps that write a VTU need it

    m = meshio.Mesh(np.asarray(TV, np.float64), [("tetra", np.asarray(TT, np.int64))],
                    point_data=point_data, cell_data={k: [v] for k, v in cell_data.items()})
    fd, path = tempfile.mkstemp(suffix=".vtu")
    os.close(fd)
    try:
        meshio.write(path, m, file_format="vtu", binary=True, compression=None)
        with open(path, "rb") as f:
            return f.read()
    finally:
        os.unlink(path)


def output_fields(TV, TT, info: TetInfo, skin_cap_face=None) -> tuple[dict, dict, dict]:
    """(point_data, cell_data, npz arrays) of the tets for the VTU (:func:`vtu_bytes`) and
    NPZ outputs: the layout template_tets writes and the steps that remake tets keep."""
    lab = np.zeros(len(TV), np.int64)
    for k in sorted(set(info.bface_label.tolist())):
        nodes = info.bface[info.bface_label == k].ravel()
        lab[nodes] = np.maximum(lab[nodes], k)
    skin_bound = np.zeros(len(TV), np.int64)
    skin_bound[info.skin_nodes] = 1
    nbf = np.bincount(info.bface_tet, minlength=len(TT)).astype(np.int64)
    point_data = {"surface_label": lab, "skin_bound": skin_bound}
    cell_data = {"volume_m3": tet_volumes(TV, TT), "min_dihedral_deg": info.tet_min_dihedral,
                 "n_boundary_faces": nbf}
    on_cap = (np.asarray(skin_cap_face, bool)[info.skin_face] if skin_cap_face is not None
              else np.zeros(len(info.skin_nodes), bool))
    arrays = {"TV": TV, "TT": TT, "bface": info.bface, "bface_tet": info.bface_tet,
              "bface_label": info.bface_label, "skin_nodes": info.skin_nodes,
              "skin_face": info.skin_face, "skin_bary": info.skin_bary,
              "skin_on_cap": on_cap.astype(np.int8), "bone_nodes": info.bone_nodes,
              "bone_id": info.bone_id, "bone_face": info.bone_face, "bone_bary": info.bone_bary,
              "tet_min_dihedral": info.tet_min_dihedral}
    if info.tmirror is not None:
        arrays["tmirror"] = np.asarray(info.tmirror, np.int64)
        arrays["tet_mirror"] = np.asarray(info.tet_mirror, np.int64)
        point_data["tmirror"] = arrays["tmirror"]
    return point_data, cell_data, arrays
