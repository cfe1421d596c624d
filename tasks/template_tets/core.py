"""Flesh tetrahedral mesh of the template (issue 3, item 4; paper §3, §9).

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
   nodes about Z = 0 (TetWild is not symmetric; this is only measured).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from tasks.errors import MeshError

__all__ = [
    "LABEL_NONE", "LABEL_SKIN", "tet_volumes", "orient_tets", "dihedral_angles",
    "boundary_faces", "peel_slivers", "peel_flagged", "winding", "label_faces", "bind_points",
    "quality", "mirror_asymmetry", "TetInfo", "flesh_tets",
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
_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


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


def winding(V, F, P):
    """Generalized winding number of (V, F) at the points P (fast, libigl)."""
    import igl

    return np.asarray(igl.fast_winding_number(np.ascontiguousarray(V, np.float64),
                                              np.ascontiguousarray(F, np.int64),
                                              np.ascontiguousarray(P, np.float64)))


def _closest(V, F, P):
    import igl

    d2, fi, C = igl.point_mesh_squared_distance(np.ascontiguousarray(P, np.float64),
                                                np.ascontiguousarray(V, np.float64),
                                                np.ascontiguousarray(F, np.int64))
    return np.sqrt(np.maximum(d2, 0.0)), np.asarray(fi, np.int64), np.asarray(C)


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


def flesh_tets(skin, bones, *, edge_length_rel: float = 0.02, epsilon_rel: float = 1e-3,
               stop_energy: float = 10.0, num_opt_iter: int = 80, simplify: bool = True,
               coarsen: bool = False, num_threads: int = 0, min_dihedral_deg: float = 5.0,
               peel_passes: int = 5, label_tol_rel: float | None = None,
               mirror_size: float | None = None, loglevel: int = 6):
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

    Returns
    -------
    TV : (N, 3) float64
    TT : (T, 4) int64, positively oriented
    info : :class:`TetInfo`
    """
    import pytetwild

    t0 = time.perf_counter()
    SV, SF = _check_surface("skin", *skin)
    B = [_check_surface(f"bone {i}", *b) for i, b in enumerate(bones)]
    AV = np.vstack([SV] + [b[0] for b in B])
    parts, off = [SF], len(SV)
    for BV, BF in B:
        parts.append(BF[:, ::-1] + off)
        off += len(BV)
    AF = np.vstack(parts)
    diag = float(np.linalg.norm(AV.max(0) - AV.min(0)))
    edge_abs = edge_length_rel * diag
    # fTetWild writes __tracked_surface.stl into the working directory: run it in a
    # temporary one (process-wide chdir, restored at once)
    import os
    import tempfile

    cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="anatomorph-tetwild-") as tmp:
        os.chdir(tmp)
        try:
            TV, TT = pytetwild.tetrahedralize(
                AV, np.ascontiguousarray(AF, np.int32), edge_length_abs=edge_abs,
                epsilon=epsilon_rel, stop_energy=stop_energy, num_opt_iter=num_opt_iter,
                simplify=simplify, coarsen=coarsen, num_threads=num_threads,
                loglevel=loglevel, quiet=loglevel >= 6)
        finally:
            os.chdir(cwd)
    t_tetwild = time.perf_counter() - t0
    TV = np.asarray(TV, np.float64)
    TT = np.asarray(TT, np.int64)
    n_raw = len(TT)
    if n_raw == 0:
        raise MeshError("fTetWild produced no tets (is the skin closed and the bones inside it?)")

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
    used = np.zeros(len(TV), bool)
    used[TT.ravel()] = True
    remap = np.cumsum(used) - 1
    TV = TV[used]
    TT = remap[TT]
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
    cat = lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape)  # noqa: E731
    t_label = time.perf_counter() - t0 - t_tetwild - t_clean

    q = quality(TV, TT)
    mind = dihedral_angles(TV, TT).min(1)
    size = mirror_size if mirror_size is not None else float(np.linalg.norm(SV.max(0) - SV.min(0)))
    bnodes = np.unique(BFc.ravel())
    report = {
        "settings": {"edge_length_rel": edge_length_rel, "edge_length_m": edge_abs,
                     "epsilon_rel": epsilon_rel, "epsilon_m": epsilon_rel * diag,
                     "stop_energy": stop_energy, "num_opt_iter": num_opt_iter,
                     "simplify": simplify, "coarsen": coarsen,
                     "min_dihedral_deg": min_dihedral_deg, "label_tol_m": tol,
                     "bbox_diag_m": diag},
        "counts": {"tetwild_tets": n_raw, "filtered_out": n_filtered, "flipped": n_flipped,
                   "degenerate_removed": n_degenerate, "slivers_peeled": n_peeled,
                   "tets": int(len(TT)), "nodes": int(len(TV)),
                   "boundary_faces": int(len(BFc)),
                   "boundary_faces_by_label": {str(k): int((label == k).sum())
                                               for k in range(len(surfaces) + 1)},
                   "skin_nodes": int(len(skin_nodes))},
        "quality_before_peel": q_before,
        "quality": q,
        "skin_binding_dist_m": {"max": float(s_dist.max()) if len(s_dist) else 0.0,
                                "median": float(np.median(s_dist)) if len(s_dist) else 0.0},
        "asymmetry": {"all_nodes": mirror_asymmetry(TV, size=size),
                      "boundary_nodes": mirror_asymmetry(TV, size=size, nodes=bnodes),
                      "size_m": size,
                      "unit": "distance from a node's mirror image (z -> -z) to the nearest node"},
        "seconds": {"tetwild": t_tetwild, "filter_orient_peel": t_clean, "label_bind": t_label,
                    "total": time.perf_counter() - t0},
    }
    info = TetInfo(bface=BFc, bface_tet=btet, bface_label=label, bface_dist=D,
                   skin_nodes=skin_nodes, skin_face=s_face, skin_bary=s_bary, skin_dist=s_dist,
                   bone_nodes=cat(bn, (0,)).astype(np.int64), bone_id=cat(bid, (0,)).astype(np.int64),
                   bone_face=cat(bfc, (0,)).astype(np.int64), bone_bary=cat(bbar, (0, 3)),
                   tet_min_dihedral=mind, report=report)
    return TV, TT, info
