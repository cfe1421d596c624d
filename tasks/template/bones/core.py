"""Cranium and jaw fitted inside the template skin (paper §3).

Pure core: arrays in, arrays out.

Source frame
------------
myo-sim ``hat_skull.stl`` / ``hat_jaw.stl`` are in **metres**, OpenSim/MuJoCo body axes:
**+X forward (anterior), +Y up, +Z lateral**, mid-sagittal plane Z = 0 (Z extent
-0.0697..+0.0697 m), skull top at Y = 0.651 m (the head sits on a standing body). So the
axes already agree with the canonical frame; the rough map is a similarity
``canonical = s * R @ p + t`` with ``R`` close to the identity, fitted (Umeyama, least
squares) from the bone landmark vertices to their tissue-depth targets. On the HM08 base
head it comes out as s ≈ 1.12, t ≈ (-0.01, -0.61, 0) m, R within a few degrees of I
(see the step's report, ``rough``). The STLs are triangle soups (every triangle has its
own three vertices): :func:`prepare_bone` welds identical positions (index map kept)
and keeps the largest connected part (the skull file also holds 9 tiny slivers on the
mid-plane). The welded skull is not watertight (84 open edges, 13 non-manifold edges),
so inside/outside always comes from generalized winding numbers, never from parity.

Pipeline (:func:`fit_bones`)
----------------------------
1. Similarity from the bone landmarks to ``skin point - depth * outward skin normal``.
2. Thin-plate spline (scipy ``RBFInterpolator``, ``thin_plate_spline``, degree-1
   polynomial) of the displacement from the bone landmarks to those targets, applied to
   every skull and jaw vertex; the same warp carries "dental" pairs (skull incisors and
   molars to the HM08 teeth) so the teeth sit in the mouth.
3. Refinement: measure the achieved depth (distance from the skin point to the nearest
   point of the bone surface), move each target along the normal by the error, re-warp
   (``n_refine`` times). Then ``n_outer`` full rounds of steps 4-5, each correcting the
   targets by the error measured on the clipped, extracted bone: the clip removes warped
   bone that lies in the mouth bag or too near the skin, so the warp's own measure can
   sit on bone that is gone (the mid-philtrum, table 11.5 mm: 13.7 mm achieved with no
   round, 12.3 mm with 2; the zygomatic arch, 8.0 mm: 9.6 -> 7.6 mm).
4. Symmetric signed distance: a grid with a node plane exactly at Z = 0 and Z nodes
   symmetric about it; bone SDF (sign by winding number, exact distance in a band)
   clipped by the constraints (inside the skin by ``margin``, outside the eyeballs by
   ``eye_margin``, jaw at least ``gap`` from the cranium), averaged with its mirror.
5. Marching cubes on the Z >= 0 half; quadric decimation of the half with its Z = 0
   boundary locked; mirror and weld the seam: exactly symmetric, watertight, outward;
   crumbs under 1 % of the faces dropped.
6. Jaw joint: condyle tops (highest points of the back third of each ramus), axis
   through them (parallel to Z by construction), opening range.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from anatomorph.tasks.geometry import edges as _edges, segment_triangle_pairs as _seg_tri_pairs
from scipy import ndimage
from scipy.interpolate import RBFInterpolator
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import signed_volume, vertex_normals, winding_number as _winding

__all__ = [
    "prepare_bone", "similarity_fit", "tps_warp", "vertex_normals", "cap_boundaries",
    "SymGrid", "symmetric_grid", "mesh_sdf", "symmetric_extract", "edge_counts",
    "is_watertight", "mirror_error", "condyle_axis", "BonesResult", "fit_bones",
    "measure_depths", "outer_faces", "mouth_bag_faces", "adapt_mouth_bag", "BagResult",
    "surface_crossings", "clip_teeth",
]


# ------------------------------------------------------------------ mesh helpers

def prepare_bone(V, F, *, decimals: int = 7):
    """Weld identical vertices of a triangle soup and keep its largest connected part.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    decimals : int
        Positions equal after rounding to this many decimals are welded.

    Returns
    -------
    V2 : (k, 3) float64
    F2 : (l, 3) int64
    vmap : (n,) int64
        Output vertex of every input vertex (-1: dropped with a small part).
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0 or not np.isfinite(V).all():
        raise MeshError("bone mesh: vertices must be a non-empty finite (n, 3) array")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0 or F.min() < 0 or F.max() >= len(V):
        raise MeshError("bone mesh: faces must be a non-empty (m, 3) array of valid indices")
    U, first, inv = np.unique(np.round(V, decimals), axis=0, return_index=True,
                              return_inverse=True)
    inv = inv.reshape(-1)
    # keep the input position of the first vertex of each weld group (stable)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    P = V[first[order]]
    m1 = rank[inv]
    G = m1[F]
    G = G[(G[:, 0] != G[:, 1]) & (G[:, 1] != G[:, 2]) & (G[:, 2] != G[:, 0])]
    n = len(P)
    A = coo_matrix((np.ones(3 * len(G)), (G.ravel(), np.roll(G, 1, axis=1).ravel())), shape=(n, n))
    _, lab = connected_components(A, directed=False)
    cnt = np.bincount(lab[G[:, 0]], minlength=lab.max() + 1)
    big = int(np.argmax(cnt))
    Fk = G[lab[G[:, 0]] == big]
    used = np.unique(Fk)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return P[used].copy(), remap[Fk], remap[m1]


def edge_counts(F):
    """(e,) int64: how many faces use each undirected edge."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, c = np.unique(E, axis=0, return_counts=True)
    return c


def is_watertight(F) -> bool:
    """Every undirected edge is shared by exactly two faces, and directed edges are
    unique (consistent orientation)."""
    F = np.asarray(F, dtype=np.int64)
    if len(F) == 0:
        return False
    if not (edge_counts(F) == 2).all():
        return False
    D = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    return len(np.unique(D, axis=0)) == len(D)


def cap_boundaries(V, F):
    """Close every boundary loop with a fan around its centroid (for winding numbers).

    Returns
    -------
    V2 : (n + k, 3) float64
    F2 : (m + ..., 3) int64
        The input faces first, then the caps (oriented to match).
    """
    from anatomorph.tasks.heads.core import boundary_loops  # loops follow the boundary edges' direction

    V2, F2 = [np.asarray(V, np.float64)], [np.asarray(F, np.int64)]
    n = len(V)
    # directed boundary edges (a -> b as they appear in a face)
    D = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = {(int(a), int(b)) for a, b in D}
    for loop in boundary_loops(F):
        loop = np.asarray(loop, dtype=np.int64)
        c = V[loop].mean(axis=0)
        nxt = np.roll(loop, -1)
        fwd = (int(loop[0]), int(nxt[0])) in key
        # a face edge a->b is on the boundary; the cap must use b->a
        tri = np.stack([nxt, loop, np.full(len(loop), n)], 1) if fwd else \
            np.stack([loop, nxt, np.full(len(loop), n)], 1)
        V2.append(c[None])
        F2.append(tri)
        n += 1
    return np.concatenate(V2), np.concatenate(F2)


def _canon_faces(F):
    """Faces rotated so the smallest index comes first (orientation kept), sorted."""
    r = np.argmin(F, axis=1)
    G = np.stack([F[np.arange(len(F)), (r + i) % 3] for i in range(3)], 1)
    return G[np.lexsort(G.T[::-1])]


def outer_faces(V, F, *, eps: float = 1e-5):
    """(m,) bool: faces that see the outside (a ray from the face centre along its
    outward normal leaves without hitting the mesh again). False for inner pockets:
    the HM08 mouth bag, eye pockets, nostrils.

    Rays are cast with libigl's Embree intersector (float32 BVH, ~0.5 s for 34k faces;
    trimesh's pure-Python ray casting took ~145 s for the same mesh)."""
    import igl.embree

    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    T = V[F]
    n = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    o = (T.mean(1) + eps * n).astype(np.float32)
    n = n.astype(np.float32)
    ei = igl.embree.EmbreeIntersector()
    ei.init(np.asfortranarray(V, np.float32), np.asfortranarray(F, np.int32))
    hit = np.fromiter((ei.intersectRay_first(o[i], n[i], 0.0)[0] >= 0 for i in range(len(F))),
                      dtype=bool, count=len(F))
    return ~hit


def mirror_error(V, F) -> float:
    """Largest distance between a mirrored vertex (about Z = 0) and the vertex it maps
    to; ``inf`` if the mirrored triangles are not the mesh's own triangles.

    Returns 0.0 for an exactly symmetric mesh."""
    from scipy.spatial import cKDTree

    d, j = cKDTree(V).query(V * np.array([1.0, 1.0, -1.0]))
    if not np.array_equal(_canon_faces(j[F][:, ::-1]), _canon_faces(F)):
        return float("inf")
    return float(d.max())


# ------------------------------------------------------------------ warps

def similarity_fit(P, Q):
    """Least-squares similarity ``Q ≈ s R P + t`` (Umeyama 1991).

    Returns
    -------
    s : float
    R : (3, 3) float64, det +1
    t : (3,) float64
    """
    P, Q = np.asarray(P, np.float64), np.asarray(Q, np.float64)
    mp, mq = P.mean(0), Q.mean(0)
    X, Y = P - mp, Q - mq
    U, S, Wt = np.linalg.svd(Y.T @ X / len(P))
    d = np.sign(np.linalg.det(U @ Wt))
    Dm = np.diag([1.0, 1.0, d])
    R = U @ Dm @ Wt
    s = float(np.trace(np.diag(S) @ Dm) / (X ** 2).sum(1).mean())
    return s, R, mq - s * R @ mp


def tps_warp(src, dst, X, *, smoothing: float = 0.0):
    """Thin-plate-spline warp taking ``src`` to ``dst``, applied to ``X``.

    The displacement ``dst - src`` is interpolated (kernel ``thin_plate_spline``, degree-1
    polynomial), so ``src == dst`` gives exactly the identity.

    Parameters
    ----------
    src, dst : (k, 3) float64, k >= 4 points not all coplanar
    X : (n, 3) float64

    Returns
    -------
    (n, 3) float64
    """
    src, dst, X = (np.asarray(a, np.float64) for a in (src, dst, X))
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 4:
        raise MeshError("tps_warp: src and dst must be matching (k >= 4, 3) arrays")
    U = dst - src
    if not U.any():
        return X.copy()
    rbf = RBFInterpolator(src, U, kernel="thin_plate_spline", degree=1, smoothing=smoothing)
    return X + rbf(X)


# ------------------------------------------------------------------ grids and SDFs

@dataclass
class SymGrid:
    """Regular grid, node ``(i, j, k)`` at ``origin + h * (i, j, k)``; the Z nodes are
    symmetric about 0 with node ``k0 = (nz - 1) / 2`` exactly at Z = 0."""

    origin: np.ndarray
    h: float
    shape: tuple

    @property
    def k0(self) -> int:
        return (self.shape[2] - 1) // 2

    def axes(self):
        return [self.origin[a] + self.h * np.arange(self.shape[a]) for a in range(2)] + \
               [self.h * (np.arange(self.shape[2]) - self.k0)]

    def points(self, mask=None):
        x, y, z = self.axes()
        if mask is None:
            G = np.stack(np.meshgrid(x, y, z, indexing="ij"), -1).reshape(-1, 3)
            return G
        i, j, k = np.nonzero(mask)
        return np.stack([x[i], y[j], z[k]], 1)


def symmetric_grid(lo, hi, h, *, pad: float = 0.0) -> SymGrid:
    """Grid covering the box ``[lo - pad, hi + pad]``, symmetric in Z (see SymGrid)."""
    lo, hi = np.asarray(lo, np.float64) - pad, np.asarray(hi, np.float64) + pad
    h = float(h)
    if not h > 0:
        raise MeshError("grid spacing must be > 0")
    nxy = np.ceil((hi[:2] - lo[:2]) / h).astype(int) + 1
    zm = max(abs(lo[2]), abs(hi[2]))
    kz = int(np.ceil(zm / h))
    return SymGrid(origin=np.array([lo[0], lo[1], -kz * h]), h=h,
                   shape=(int(nxy[0]), int(nxy[1]), 2 * kz + 1))


def _dist(V, F, P):
    import igl

    if len(P) == 0:
        return np.zeros(0)
    d2, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(P, np.float64),
                                               np.ascontiguousarray(V, np.float64),
                                               np.ascontiguousarray(F, np.int64))
    return np.sqrt(np.asarray(d2))


def mesh_sdf(V, F, grid: SymGrid, *, band_cells: float = 3.0, exact_mask=None):
    """Signed distance (negative inside) of a closed-ish surface on ``grid``.

    The sign is from generalized winding numbers (robust to small holes); the magnitude
    is exact within ``band_cells`` cells of the inside/outside boundary (and wherever
    ``exact_mask`` is true) and clamped to ``band_cells * h`` elsewhere.

    Returns
    -------
    (nx, ny, nz) float64
    """
    P = grid.points()
    inside = (_winding(V, F, P) > 0.5).reshape(grid.shape)
    r = int(np.ceil(band_cells))
    band = ndimage.binary_dilation(inside, iterations=r) & ~ndimage.binary_erosion(inside, iterations=r)
    if exact_mask is not None:
        band |= exact_mask
    cap = band_cells * grid.h
    phi = np.where(inside, -cap, cap)
    d = _dist(V, F, grid.points(band))
    s = np.where(inside[band], -1.0, 1.0)
    phi[band] = s * np.minimum(d, cap) if exact_mask is None else s * d
    return phi


def _half_mc(phi, grid: SymGrid):
    """Marching cubes on the Z >= 0 half: vertices (grid coords -> world), faces, and
    the mask of vertices on the Z = 0 plane."""
    from skimage.measure import marching_cubes

    half = np.ascontiguousarray(phi[:, :, grid.k0:])
    if half.min() >= 0 or half.max() <= 0:
        raise MeshError("bone field has no zero crossing on the grid")
    Vi, Fi, _, _ = marching_cubes(half, level=0.0, allow_degenerate=False)
    Vi = Vi.astype(np.float64)
    seam = Vi[:, 2] == 0.0
    V = np.empty_like(Vi)
    V[:, 0] = grid.origin[0] + grid.h * Vi[:, 0]
    V[:, 1] = grid.origin[1] + grid.h * Vi[:, 1]
    V[:, 2] = grid.h * Vi[:, 2]
    V[seam, 2] = 0.0
    F = Fi.astype(np.int64)
    # skimage orients faces towards increasing values for level crossing; we want
    # outward (towards phi > 0): check with the signed volume after mirroring.
    return V, F, seam


def _decimate_half(V, F, target_faces: int):
    import pymeshlab

    if len(F) <= target_faces:
        return V, F
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=F.astype(np.int32)))
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target_faces), preserveboundary=True, boundaryweight=1000.0,
        preservenormal=True, preservetopology=True, optimalplacement=True,
        planarquadric=True, qualitythr=0.3, autoclean=True)
    m = ms.current_mesh()
    V2 = np.asarray(m.vertex_matrix(), dtype=np.float64)
    F2 = np.asarray(m.face_matrix(), dtype=np.int64)
    used = np.unique(F2)
    remap = np.full(len(V2), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return V2[used], remap[F2]


def _boundary_vertices(F):
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    u, c = np.unique(E, axis=0, return_counts=True)
    return np.unique(u[c == 1])


def symmetric_extract(phi, grid: SymGrid, *, target_faces: int | None = None,
                      min_part: float = 0.01):
    """Exactly mirror-symmetric, watertight, outward surface of ``{phi < 0}``.

    ``phi`` must be symmetric (``phi == phi[:, :, ::-1]``). The Z >= 0 half is
    extracted (and decimated to ``target_faces / 2`` with its boundary locked), its
    boundary is put exactly on Z = 0, mirrored and welded; parts with fewer than
    ``min_part`` of the faces are dropped (:func:`_drop_small_parts`).

    Returns
    -------
    V : (n, 3) float64
    F : (m, 3) int64
    """
    V, F, _ = _half_mc(phi, grid)
    if target_faces:
        V, F = _decimate_half(V, F, max(int(target_faces) // 2, 100))
    b = _boundary_vertices(F)
    if len(b) and np.abs(V[b, 2]).max() > 1e-9 * grid.h + 1e-12:
        raise MeshError("half surface has an open boundary off the symmetry plane")
    V[b, 2] = 0.0
    # parts entirely on Z > 0 are kept and mirrored as they are
    n = len(V)
    idx = np.arange(n, 2 * n)
    idx[b] = b  # seam vertices are shared
    keep = np.ones(n, bool)
    keep[b] = False
    Vm = V * np.array([1.0, 1.0, -1.0])
    Fm = idx[F][:, ::-1]
    Vall = np.concatenate([V, Vm])
    Fall = np.concatenate([F, Fm])
    used = np.unique(Fall)
    remap = np.full(len(Vall), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    Vout, Fout = Vall[used], remap[Fall]
    Vout, Fout = _drop_small_parts(Vout, Fout, min_part)
    if signed_volume(Vout, Fout) < 0:
        Fout = Fout[:, ::-1].copy()
    return Vout, Fout


def _drop_small_parts(V, F, min_part: float):
    """Drop the connected parts (faces sharing a vertex) with fewer than ``min_part`` of
    the faces, and the unused vertices: the bone clip can leave crumbs in thin flesh wedges
    (4-44 faces of 40,000 on the default cranium), which are not anatomy and would count as
    the nearest bone; :func:`clip_teeth` drops cut-off teeth pieces. A mirror pair of
    parts has equal sizes, so symmetry is kept."""
    n = len(V)
    if min_part > 0 and len(F):
        A = coo_matrix((np.ones(3 * len(F)), (np.repeat(np.arange(len(F)), 3), F.ravel())),
                       shape=(len(F), n)).tocsr()
        ncomp, lab = connected_components(A @ A.T, directed=False)
        size = np.bincount(lab, minlength=ncomp)
        F = F[size[lab] >= min_part * len(F)]
    used = np.unique(F)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return V[used], remap[F]


# ------------------------------------------------------------------ joint

def condyle_axis(V, *, back_frac: float = 0.3):
    """Condyle tops of a symmetric jaw and the hinge axis through them.

    The condyle top on each side is the highest vertex among those in the back
    ``back_frac`` of the jaw's X extent on that side (the coronoid process is further
    forward). The left one is the exact mirror of the right one.

    Returns
    -------
    right, left : (3,) float64
    """
    x0, x1 = V[:, 0].min(), V[:, 0].max()
    sel = np.flatnonzero((V[:, 2] > 0) & (V[:, 0] <= x0 + back_frac * (x1 - x0)))
    if len(sel) == 0:
        raise MeshError("jaw has no vertices in the back of its right half")
    r = V[sel[np.argmax(V[sel, 1])]].copy()
    return r, r * np.array([1.0, 1.0, -1.0])


# ------------------------------------------------------------------ fit

@dataclass
class BonesResult:
    """Output of :func:`fit_bones`.

    Attributes
    ----------
    V_cranium, V_jaw : (n, 3) float64
    F_cranium, F_jaw : (m, 3) int64
    condyle_right, condyle_left : (3,) float64
    depth_target_mm, depth_achieved_mm : (k,) float64  (per tissue-depth landmark)
    report : dict
    """

    V_cranium: np.ndarray
    F_cranium: np.ndarray
    V_jaw: np.ndarray
    F_jaw: np.ndarray
    condyle_right: np.ndarray
    condyle_left: np.ndarray
    depth_target_mm: np.ndarray
    depth_achieved_mm: np.ndarray
    report: dict = field(default_factory=dict)


def measure_depths(skin_pts, meshes):
    """(k,) float64: distance (m) from every skin point to the nearest bone surface point
    of any of ``meshes`` (a list of ``(V, F)``)."""
    return np.min([_dist(V, F, skin_pts) for V, F in meshes], axis=0)


def _mirror_pairs(P, tol):
    """Index of the mirror (about Z = 0) of every point of P, or -1."""
    from scipy.spatial import cKDTree

    d, j = cKDTree(P).query(P * np.array([1.0, 1.0, -1.0]))
    return np.where(d <= tol, j, -1)


def fit_bones(skin_V, skin_F, skull_V, skull_F, jaw_V, jaw_F, *,
              skin_pts, skin_nrm, depth_m, bone_part, bone_vid,
              dental_src_part=None, dental_src_vid=None, dental_dst=None,
              warp_target=None, to_teeth=None, teeth=(),
              eye_centres=None, eye_radius: float = 0.0,
              grid_h: float = 0.001, margin: float = 0.002, eye_margin: float = 0.001,
              gap: float = 0.002, inner_margin: float = 0.001, n_refine: int = 6, n_outer: int = 2,
              cranium_faces: int = 40000, jaw_faces: int = 16000,
              is_outer=None, progress=None) -> BonesResult:
    """Warp, refine, constrain and symmetrize the skull and jaw into a skin.

    Parameters
    ----------
    skin_V : (n, 3) float64, skin_F : (m, 3) int64
        The template skin, canonical frame (metres), exactly symmetric about Z = 0,
        outward; may have open boundaries (the neck cut), which are capped here.
    skull_V, skull_F, jaw_V, jaw_F
        Bone meshes from :func:`prepare_bone` (source frame).
    skin_pts : (k, 3) float64
        Skin point of each tissue-depth landmark (mirror pairs exactly mirrored).
    skin_nrm : (k, 3) float64
        Outward unit skin normal there.
    depth_m : (k,) float64
        Target soft-tissue depth (metres).
    bone_part : (k,) int64
        0 = landmark on the skull, 1 = on the jaw.
    bone_vid : (k,) int64
        Bone vertex of each landmark (index into skull_V or jaw_V).
    dental_src_part, dental_src_vid : (d,) int64, dental_dst : (d, 3) float64, optional
        Extra warp pairs (bone vertex -> canonical point), e.g. incisors to HM08 teeth.
    warp_target : (k,) bool, optional
        Landmarks whose bone vertex is a warp pair (default all). A landmark that is not
        is only measured: e.g. the lip margins, whose bone vertex (the alveolar crest) is
        placed by the dental pairs; as a warp pair too it would squeeze the incisors
        between two targets and fold the maxilla.
    to_teeth : (k,) bool, optional
        Landmarks whose achieved depth is measured to the nearest hard tissue, bone or
        ``teeth`` (a list of ``(V, F)``), not to bone alone: the lip margins, where the
        published depth ends on the incisors' labial surface (default none). The warp's
        own corrections always aim the bone at the table depth.
    eye_centres : (2, 3) float64, optional
        Eyeball centres; bone is kept ``eye_radius + eye_margin`` away from them.
    grid_h : float
        Grid spacing (m) of the signed-distance symmetrization.
    margin : float
        Minimum bone-to-outer-skin clearance (m).
    inner_margin : float
        Minimum clearance (m) from the skin's inner pockets (mouth bag, eye pockets,
        nostrils; faces that do not see the outside, :func:`outer_faces`): HM08's mouth
        bag fills the whole oral cavity, so the maxilla and mandible have to hug it. The clip uses ``margin + 0.5 * grid_h``
        so marching-cubes and decimation error stay on the safe side.
    gap : float
        Minimum jaw-to-cranium clearance (m).
    n_refine, n_outer : int
        Target-correction iterations before symmetrization, and full re-runs after.
    cranium_faces, jaw_faces : int
        Face budgets after decimation (0: no decimation).
    progress : callable(frac, msg), optional
    """
    say = progress or (lambda f, m: None)
    skin_V = np.asarray(skin_V, np.float64)
    skin_F = np.asarray(skin_F, np.int64)
    skin_pts = np.asarray(skin_pts, np.float64)
    skin_nrm = np.asarray(skin_nrm, np.float64)
    depth_m = np.asarray(depth_m, np.float64)
    bone_part = np.asarray(bone_part, np.int64)
    bone_vid = np.asarray(bone_vid, np.int64)
    k = len(skin_pts)
    if not (skin_nrm.shape == skin_pts.shape == (k, 3) and depth_m.shape == bone_part.shape
            == bone_vid.shape == (k,)):
        raise MeshError("tissue-depth arrays must all have one row per landmark")
    if k < 4:
        raise MeshError("need at least 4 tissue-depth landmarks")
    parts = [np.asarray(skull_V, np.float64), np.asarray(jaw_V, np.float64)]
    facesP = [np.asarray(skull_F, np.int64), np.asarray(jaw_F, np.int64)]
    for p in (0, 1):
        sel = bone_vid[bone_part == p]
        if len(sel) and (sel.min() < 0 or sel.max() >= len(parts[p])):
            raise MeshError("a tissue-depth bone vertex id is out of range")
    src0 = np.stack([parts[p][v] for p, v in zip(bone_part, bone_vid)])
    if dental_dst is not None and len(dental_dst):
        dsrc = np.stack([parts[p][v] for p, v in zip(dental_src_part, dental_src_vid)])
        ddst = np.asarray(dental_dst, np.float64)
    else:
        dsrc, ddst = np.zeros((0, 3)), np.zeros((0, 3))
    wt = np.ones(k, bool) if warp_target is None else np.asarray(warp_target, bool)
    tt = np.zeros(k, bool) if to_teeth is None else np.asarray(to_teeth, bool)
    if wt.shape != (k,) or tt.shape != (k,):
        raise MeshError("warp_target / to_teeth must have one entry per landmark")
    teeth = [(np.asarray(V, np.float64), np.asarray(F, np.int64)) for V, F in teeth]
    src_all = np.concatenate([src0[wt], dsrc])

    # 1. rough similarity
    tgt = skin_pts - depth_m[:, None] * skin_nrm
    s, R, t = similarity_fit(src_all, np.concatenate([tgt[wt], ddst]))
    sim = lambda X: s * X @ R.T + t  # noqa: E731
    P0 = [sim(parts[0]), sim(parts[1])]
    src = sim(src_all)

    def warp(d_eff):
        dst = np.concatenate([(skin_pts - d_eff[:, None] * skin_nrm)[wt], ddst])
        return [tps_warp(src, dst, X) for X in P0]

    def measure(meshes):
        d = measure_depths(skin_pts, meshes)
        if tt.any() and teeth:
            d[tt] = np.minimum(d[tt], measure_depths(skin_pts[tt], teeth))
        return d

    # 2-3. TPS + target correction on the raw warped meshes
    d_eff = depth_m.copy()
    hist = []
    for it in range(max(n_refine, 0) + 1):
        W = warp(d_eff)
        # the warp moves bone only: aim the bone at the table depth (the teeth do not move)
        ach = measure_depths(skin_pts, [(W[0], facesP[0]), (W[1], facesP[1])])
        hist.append(float(np.abs(ach - depth_m)[wt].max()))
        if it < n_refine:
            d_eff = d_eff + (depth_m - ach)
    ach_warp = ach
    say(0.2, f"warp: max depth error {hist[-1] * 1e3:.2f} mm after {n_refine} corrections")

    # constraints on a symmetric grid
    cap_V, cap_F = cap_boundaries(skin_V, skin_F)
    is_outer = outer_faces(skin_V, skin_F) if is_outer is None else np.asarray(is_outer, bool)
    margin_clip = margin + 0.5 * grid_h
    ec = None
    if eye_centres is not None:
        ec = np.asarray(eye_centres, np.float64).copy()
        # exact mirror pair
        r = ec[np.argmax(ec[:, 2])].copy()
        ec = np.stack([r * np.array([1.0, 1.0, -1.0]), r])

    out = None
    for outer in range(max(n_outer, 0) + 1):
        W = warp(d_eff)
        lo = np.minimum(W[0].min(0), W[1].min(0))
        hi = np.maximum(W[0].max(0), W[1].max(0))
        grid = symmetric_grid(lo, hi, grid_h, pad=3 * grid_h + 0.001)
        phiC = mesh_sdf(W[0], facesP[0], grid)
        phiJ = mesh_sdf(W[1], facesP[1], grid)
        near = (np.minimum(phiC, phiJ) < 3 * grid_h)
        # skin: positive outside; exact where bone is near
        phiS = mesh_sdf(cap_V, cap_F, grid, exact_mask=near)
        cons = inner_margin + 0.5 * grid_h + phiS  # must be <= 0: inside, clear of pockets
        d_out = np.full(grid.shape, np.inf)
        Pn = grid.points(near)
        d_out[near] = _dist(skin_V, skin_F[is_outer], Pn)
        cons = np.maximum(cons, margin_clip - d_out)  # clear of the outer skin by margin
        if ec is not None:
            G = grid.points().reshape(grid.shape + (3,))
            for c in ec:
                cons = np.maximum(cons, eye_radius + eye_margin + 0.5 * grid_h
                                  - np.linalg.norm(G - c, axis=-1))
        cons = np.maximum(cons, cons[:, :, ::-1])  # exactly symmetric and conservative
        phiC = np.maximum(phiC, cons)
        phiC = 0.5 * (phiC + phiC[:, :, ::-1])
        phiJ = np.maximum(phiJ, cons)
        phiJ = np.maximum(phiJ, gap + 0.5 * grid_h - phiC)
        phiJ = 0.5 * (phiJ + phiJ[:, :, ::-1])
        say(0.5 + 0.4 * outer / (n_outer + 1), f"grid {grid.shape}, extracting")
        Vc, Fc = symmetric_extract(phiC, grid, target_faces=cranium_faces)
        Vj, Fj = symmetric_extract(phiJ, grid, target_faces=jaw_faces)
        ach = measure([(Vc, Fc), (Vj, Fj)])
        err = ach - depth_m
        out = (Vc, Fc, Vj, Fj, ach, grid)
        if outer < n_outer:
            d_eff = d_eff - err
    Vc, Fc, Vj, Fj, ach, grid = out
    cr, cl = condyle_axis(Vj)
    report = {
        "rough": {"scale": s, "R": R.tolist(), "t": t.tolist()},
        "warp_max_depth_error_mm": [h * 1e3 for h in hist],
        "warp_depths_mm": (ach_warp * 1e3).tolist(),
        "grid": {"h": grid.h, "shape": list(grid.shape)},
        "margin_clip_m": margin_clip,
    }
    return BonesResult(Vc, Fc, Vj, Fj, cr, cl, depth_m * 1e3, ach * 1e3, report)


# ------------------------------------------------------------------ mouth bag

@dataclass
class BagResult:
    """Output of :func:`adapt_mouth_bag`.

    Attributes
    ----------
    V : (n, 3) float64
        Skin vertices with the mouth bag's gums raised/lowered to the teeth (same order,
        same faces; exactly mirror symmetric if the input was).
    tongue_V : (t, 3) float64
        Tongue vertices moved by the same map (so tongue and bag keep their relation).
    bag_faces : (m,) bool
        Faces of the skin that belong to the mouth bag.
    moved : (n,) bool
    report : dict
    """

    V: np.ndarray
    tongue_V: np.ndarray
    bag_faces: np.ndarray
    moved: np.ndarray
    report: dict = field(default_factory=dict)


def _sample_tris(V, F, k: int = 4):
    """Points on every triangle: the barycentric grid with ``k`` steps per edge."""
    ij = [(i, j) for i in range(k + 1) for j in range(k + 1 - i)]
    B = np.array([(i / k, j / k, 1 - (i + j) / k) for i, j in ij])
    T = V[F]
    return np.einsum("bk,tkd->tbd", B, T).reshape(-1, 3)


def mouth_bag_faces(V, F, is_outer, tongue_V):
    """(m,) bool: the connected set of inner (not outward-seeing) skin faces nearest the
    tongue (the HM08 mouth bag; the eye pockets and nostrils are other components)."""
    inner = np.flatnonzero(~np.asarray(is_outer, bool))
    if len(inner) == 0:
        raise MeshError("skin has no inner faces: no mouth bag")
    Fi = F[inner]
    n = len(V)
    A = coo_matrix((np.ones(3 * len(Fi)), (Fi.ravel(), np.roll(Fi, 1, axis=1).ravel())),
                   shape=(n, n))
    _, lab = connected_components(A, directed=False)
    c = np.asarray(tongue_V, np.float64).mean(0)
    fl = lab[Fi[:, 0]]
    d = np.linalg.norm(V[Fi].mean(1) - c, axis=1)
    want = fl[int(np.argmin(d))]
    out = np.zeros(len(F), bool)
    out[inner[fl == want]] = True
    return out


def _column_map(Pb, Pt, Pall, h, lo, shape, clearance, max_frac, grow):
    """Height maps for one arch, as functions of (x, |z|): ``G`` (gum level: just below
    the lowest point of *any* tooth in the column and its neighbours), ``Fl`` (bag floor
    below it) and ``L`` (lift, non-zero only around this arch's footprint ``Pt``).
    ``Pb`` bag samples, ``Pt`` this arch's teeth samples, ``Pall`` all teeth samples,
    columns (x, |z|, height)."""
    def colmin(P):
        ij = np.floor((P[:, :2] - lo) / h + 0.5).astype(int)
        ok = (ij >= 0).all(1) & (ij[:, 0] < shape[0]) & (ij[:, 1] < shape[1])
        M = np.full(shape, np.inf)
        np.minimum.at(M, (ij[ok, 0], ij[ok, 1]), P[ok, 2])
        return M

    # extend to every column (nearest filled column), then take the 3x3 minimum so that
    # bilinear interpolation never puts G above a tooth or Fl above the bag
    def extend(M):
        ok = np.isfinite(M)
        if not ok.any():
            return np.zeros_like(M)
        _, (a, b) = ndimage.distance_transform_edt(~ok, return_indices=True)
        return ndimage.minimum_filter(M[a, b], size=3, mode="nearest")

    foot = np.isfinite(colmin(Pt))
    Ga = colmin(Pall)
    G = np.where(np.isfinite(Ga), Ga, np.inf)
    G = extend(G) - clearance
    Fl = extend(colmin(Pb))
    R = np.where(foot, np.maximum(G - Fl, 0.0), 0.0)
    L = ndimage.grey_dilation(R, size=(2 * grow + 1, 2 * grow + 1), mode="nearest")
    L = ndimage.gaussian_filter(L, sigma=max(grow / 2.0, 0.5), mode="nearest")
    L = np.clip(np.minimum(L, max_frac * (G - Fl)), 0.0, None)
    return G, Fl, L


def _interp(M, h, lo, X):
    c = (X - lo) / h
    return ndimage.map_coordinates(M, c.T, order=1, mode="nearest")


def _apply_column_map(P, maps, h, lo, sign):
    """Monotone per-column map of the height ``sign * y``: [Fl, G] -> [Fl + L, G], below Fl
    shifted by L, above G identity. ``(x, z)`` unchanged and the map depends on |z| only,
    so it is a homeomorphism of space and keeps exact mirror symmetry."""
    G, Fl, L = maps
    X = np.stack([P[:, 0], np.abs(P[:, 2])], 1)
    g, f, l = (_interp(M, h, lo, X) for M in (G, Fl, L))
    y = sign * P[:, 1]
    span = np.maximum(g - f, 1e-12)
    dy = np.where(y <= f, l, np.where(y < g, l * (g - y) / span, 0.0))
    dy = np.where(l > 0, dy, 0.0)
    Q = P.copy()
    Q[:, 1] = sign * (y + dy)
    return Q, dy


def adapt_mouth_bag(V, F, teeth_upper, teeth_lower, tongue_V, *, is_outer=None,
                    clearance: float = 0.0005, cell: float = 0.001, grow: int = 3,
                    max_frac: float = 0.9) -> BagResult:
    """Bring the HM08 mouth bag's gums to the teeth so the alveolar bone can reach them.

    HM08's mouth bag (the oral lining, part of the closed skin) is a wide sac: laterally
    the teeth hang ~1 cm above its floor and below its roof, so bone kept outside the bag
    cannot carry them. Under the lower teeth (and above the upper teeth) the bag's floor
    (roof) is raised (lowered) to ``clearance`` from the teeth roots, with a smooth
    falloff ``grow`` cells around the teeth footprint: in every vertical column, heights
    between the floor and the gum level are compressed monotonically towards the gum
    level. The map moves only heights (per column of (x, |z|)), is monotone in the height
    and continuous, hence a homeomorphism of space: the bag cannot fold onto itself and
    the tongue (moved by the same map) keeps its place in the bag. Teeth lie where the map
    is the identity and are not moved. Vertices shared with the outer skin stay put.

    Parameters
    ----------
    V : (n, 3) float64, F : (m, 3) int64
        Closed template skin (canonical frame), exactly mirror symmetric about Z = 0.
    teeth_upper, teeth_lower : ((a, 3) float64, (b, 3) int64)
    tongue_V : (t, 3) float64
    is_outer : (m,) bool, optional
        :func:`outer_faces` of the skin (computed if omitted).
    clearance : float
        Gum-to-root clearance (m).
    cell : float
        Column grid spacing (m).
    grow : int
        Falloff of the lift around the teeth footprint, in cells.
    max_frac : float
        At most this fraction of the floor-to-gum height is removed (keeps the map
        strictly monotone).
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if is_outer is None:
        is_outer = outer_faces(V, F)
    bag = mouth_bag_faces(V, F, is_outer, tongue_V)
    vb = np.zeros(len(V), bool)
    vb[F[bag].ravel()] = True
    vb[F[~bag].ravel()] = False  # the lip rim (shared with the outer skin) stays
    teeth = [(np.asarray(a, np.float64), np.asarray(b, np.int64)) for a, b in (teeth_upper, teeth_lower)]
    Pt = np.concatenate([_sample_tris(a, b) for a, b in teeth] + [a for a, _ in teeth])
    Pb = np.concatenate([_sample_tris(V, F[bag]), V[vb]])
    col = lambda P, sgn: np.stack([P[:, 0], np.abs(P[:, 2]), sgn * P[:, 1]], 1)  # noqa: E731
    lo = np.array([min(Pt[:, 0].min(), Pb[:, 0].min()) - 4 * cell, 0.0])
    hi = np.array([max(Pt[:, 0].max(), Pb[:, 0].max()) + 4 * cell,
                   max(np.abs(Pt[:, 2]).max(), np.abs(Pb[:, 2]).max()) + 4 * cell])
    shape = tuple(int(s) for s in np.ceil((hi - lo) / cell).astype(int) + 1)
    Vn = V.copy()
    Tn = np.asarray(tongue_V, np.float64).copy()
    rep = {}
    arch = {"upper": np.concatenate([_sample_tris(*teeth[0]), teeth[0][0]]),
            "lower": np.concatenate([_sample_tris(*teeth[1]), teeth[1][0]])}
    for name, sign in (("lower", 1.0), ("upper", -1.0)):
        maps = _column_map(col(Pb, sign), col(arch[name], sign), col(Pt, sign), cell, lo,
                           shape, clearance, max_frac, grow)
        Q, dy = _apply_column_map(Vn[vb], maps, cell, lo, sign)
        Vn[vb] = Q
        Tn, _ = _apply_column_map(Tn, maps, cell, lo, sign)
        Pb = np.concatenate([_sample_tris(Vn, F[bag]), Vn[vb]])
        rep[name] = {"max_shift_mm": float(dy.max() * 1e3),
                     "vertices_moved": int((dy > 1e-9).sum())}
    moved = np.any(Vn != V, axis=1)
    rep["bag_faces"] = int(bag.sum())
    return BagResult(Vn, Tn, bag, moved, rep)


def teeth_root_gap(TV, TF, bones):
    """(r,) float64: distance (m) from every root (open-rim) vertex of a teeth shell to the
    nearest bone surface of ``bones`` (list of ``(V, F)``). HM08's teeth are open
    horseshoe shells whose boundary loop is the gum line / root end."""
    from anatomorph.tasks.heads.core import boundary_loops

    TF = np.asarray(TF, np.int64)
    rim = np.unique(np.concatenate([np.asarray(l, np.int64) for l in boundary_loops(TF)]))
    return measure_depths(np.asarray(TV, np.float64)[rim], bones)


# ------------------------------------------------------------------ teeth on the gums
def _segment_hits(V, F, A, B):
    """(len(A),) bool: segment A[i]-B[i] crosses a triangle of (V, F) strictly inside."""
    hit = np.zeros(len(A), bool)
    s, _ = _seg_tri_pairs(np.asarray(V, np.float64), np.asarray(F, np.int64), A, B)
    hit[s] = True
    return hit


def surface_crossings(V1, F1, V2, F2) -> int:
    """Number of edges of either mesh that cross a triangle of the other (0: the surfaces
    do not intersect, apart from touching)."""
    n = 0
    for (Va, Fa, Vb, Fb) in ((V1, F1, V2, F2), (V2, F2, V1, F1)):
        E = _edges(np.asarray(Fa, np.int64))
        Va = np.asarray(Va, np.float64)
        n += int(_segment_hits(Vb, Fb, Va[E[:, 0]], Va[E[:, 1]]).sum())
    return n


def _crossed_faces(V, F, A, B):
    """Indices of the triangles of (V, F) that a segment A[i]-B[i] crosses strictly inside."""
    _, t = _seg_tri_pairs(np.asarray(V, np.float64), np.asarray(F, np.int64), A, B)
    return np.unique(t)


def clip_teeth(skin_V, skin_F, TV, TF, *, levels: int = 2, min_part: float = 0.02,
               max_rounds: int = 4):
    """A teeth shell cut back to the part that lies in the mouth.

    HM08's open teeth shells reach with their rims (the root ends) into the gums, and at
    the front the upper rim runs up through the upper lip and out of its outer surface.
    The shell is midpoint-subdivided ``levels`` times (``trimesh.remesh.subdivide``) and
    every triangle is dropped that has a vertex inside the flesh (generalized winding
    number of the capped skin), an edge crossing the skin, or is crossed by a skin edge
    (a gum bulge through a crown), until nothing crosses; then small islands (below
    ``min_part`` of the faces) go. The kept crowns end at the gum line. A triangle goes
    with its mirror image, so a mirror-symmetric input stays exactly symmetric.

    Returns
    -------
    TV, TF : the clipped shell (vertices renumbered)
    report : dict with the crossings before and after, faces kept, rounds
    """
    import trimesh
    from scipy.spatial import cKDTree

    V = np.asarray(skin_V, np.float64)
    F = np.asarray(skin_F, np.int64)
    T = np.asarray(TV, np.float64)
    G = np.asarray(TF, np.int64)
    before = surface_crossings(V, F, T, G)
    for _ in range(levels):
        T, G = trimesh.remesh.subdivide(T, G)
    d, M = cKDTree(T).query(T * np.array([1.0, 1.0, -1.0]))
    mirror_face = None
    if d.max() <= 1e-12:
        key = {tuple(sorted(f)): i for i, f in enumerate(G.tolist())}
        mirror_face = np.array([key.get(tuple(sorted(f)), i) for i, f in enumerate(M[G].tolist())])
    capV, capF = cap_boundaries(V, F)
    bad = (_winding(capV, capF, T) > 0.5)[G].any(1)
    SE = _edges(F)  # (segments far from the teeth are pruned by _seg_tri_pairs)
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        if mirror_face is not None:
            bad = bad | bad[mirror_face]
        keep = np.flatnonzero(~bad)
        A = np.concatenate([T[G[keep, i]] for i in range(3)])
        B = np.concatenate([T[G[keep, (i + 1) % 3]] for i in range(3)])
        hit = _segment_hits(V, F, A, B).reshape(3, -1).any(0)
        new = np.zeros(len(G), bool)
        new[keep[hit]] = True
        sub = G[keep]
        new[keep[_crossed_faces(T, sub, V[SE[:, 0]], V[SE[:, 1]])]] = True
        if not new.any():
            break
        bad |= new
    if mirror_face is not None:
        bad = bad | bad[mirror_face]
    T, G = _drop_small_parts(T, G[~bad], min_part)
    T[np.abs(T[:, 2]) < 1e-12, 2] = 0.0
    return T, G, {"crossings_before": before, "crossings_after": surface_crossings(V, F, T, G),
                  "faces": int(len(G)), "rounds": rounds, "levels": levels}
