"""The template's mouth bag adapted around the teeth and tongue, and the teeth on the gums.

The mouth bag must enclose the teeth and tongue with clearance, moved only along columns
so its shape is kept; teeth are clipped where they would stick out through the gums.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import edges as _edges, segment_triangle_pairs as _seg_tri_pairs
from anatomorph.tasks.geometry import winding_number as _winding

from anatomorph.tasks.template.bones.meshtools import cap_boundaries, outer_faces
from anatomorph.tasks.template.bones.sdf import _drop_small_parts, measure_depths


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
    from anatomorph.tasks.geometry import boundary_loops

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
