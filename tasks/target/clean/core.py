"""Clean a target surface mesh (§4) and build its shrink-wrapped level set.

Pure core: arrays in, arrays out.  Units are unknown here (clean runs before
orientation and scaling), so every tolerance is relative to the bounding-box
diagonal ``D`` of the input.

§4: "removed triangles with areas less than 1e-9 m² ..., removed occluded
triangles using MeshLab to get the outer shell, closed the surface and generated
shrink-wrapped level set surfaces ... [Zhao et al. 2001]".  With a head of
diagonal ~0.4 m, ``min_area_rel = 1e-8`` is 1.6e-9 m².

Outer shell
    A triangle is kept when it is reachable from outside: it lies within a band
    of the shrink-wrap outside region of :mod:`tasks.levelset` (flood fill
    from the grid boundary through grid nodes farther than ``shell_band_cells``
    from every triangle).  We chose this over ray visibility because (a) it is the
    same shrink-wrap that defines the level set, so the shell and the level set
    agree, (b) it is O(grid + triangles) with scipy's C flood fill / distance
    transform (about a second for 330k triangles) whereas casting enough rays per
    triangle without Embree is far slower, and (c) it is robust to holes, flipped
    and non-manifold triangles, which break ray parity.  Wide pockets open to the
    outside (a mouth opening, the concha) are flooded and kept; enclosed parts
    (inner shells, mouth bags, eyeballs) and the bottoms of pockets narrower than
    about ``2 * shell_band_cells`` cells are removed.  Inner triangles closer than
    about ``shell_band_cells + 2`` cells to the outside region are kept.

Holes
    MeshLab's ear-cutting hole filler (pymeshlab ``meshing_close_holes``, no new
    vertices, refuses self-intersecting patches); any boundary loop it leaves
    open (non-manifold rims, refused patches) is closed by a fan around a new
    centroid vertex (``orig_vid = -1``).  Faces are then oriented consistently
    (igl BFS) and each component is flipped to positive volume.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from anatomorph.tasks.levelset import orient_outward, outer_face_mask
from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import triangle_areas as _face_areas

__all__ = ["CleanResult", "clean_mesh", "boundary_edges", "is_watertight"]


@dataclass
class CleanResult:
    """Output of :func:`clean_mesh`.

    Attributes
    ----------
    V : (n, 3) float64
        Cleaned vertices; positions of kept input vertices are unchanged.
    F : (m, 3) int64
        Cleaned triangles, consistently oriented, positive volume.
    orig_vid : (n,) int64
        Input vertex of each output vertex, -1 for vertices added by hole filling.
    orig_fid : (m,) int64
        Input face of each output face, -1 for faces added by hole filling.
    report : dict
        Counts of what each step did (see :func:`clean_mesh`).
    """

    V: np.ndarray
    F: np.ndarray
    orig_vid: np.ndarray
    orig_fid: np.ndarray
    report: dict = field(default_factory=dict)


# ------------------------------------------------------------------ helpers

def _row_keys(A: np.ndarray) -> np.ndarray:
    """Injective int64 key per row of a non-negative int array with 2 or 3 columns."""
    A = np.asarray(A, dtype=np.int64)
    n = int(A.max()) + 1 if A.size else 1
    if A.shape[1] == 2:
        return A[:, 0] * n + A[:, 1]
    if n <= 2_000_000:
        return (A[:, 0] * n + A[:, 1]) * n + A[:, 2]
    # very large meshes: rank the rows lexicographically instead
    order = np.lexsort(A.T[::-1])
    S = A[order]
    new = np.r_[True, (S[1:] != S[:-1]).any(axis=1)]
    key = np.empty(len(A), np.int64)
    key[order] = np.cumsum(new) - 1
    return key


def _edges(F):
    return np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])


def boundary_edges(F: np.ndarray) -> np.ndarray:
    """Directed edges ``(k, 2) int64`` used by exactly one face (in face winding)."""
    F = np.asarray(F, dtype=np.int64)
    if len(F) == 0:
        return np.zeros((0, 2), np.int64)
    E = _edges(F)
    _, inv, cnt = np.unique(_row_keys(np.sort(E, axis=1)), return_inverse=True,
                            return_counts=True)
    return E[cnt[inv] == 1]


def is_watertight(F: np.ndarray) -> bool:
    """Every edge is shared by exactly two faces with opposite winding."""
    F = np.asarray(F, dtype=np.int64)
    if len(F) == 0:
        return False
    E = _edges(F)
    _, cnt = np.unique(_row_keys(np.sort(E, axis=1)), return_counts=True)
    if not (cnt == 2).all():
        return False
    # opposite winding: each directed edge appears exactly once
    return bool(len(np.unique(_row_keys(E))) == len(E))


def _merge_vertices(V, tol):
    """Map each vertex to the first vertex within ``tol`` (transitively), stable."""
    n = len(V)
    if tol <= 0 or n < 2:
        pairs = np.zeros((0, 2), np.int64)
    else:
        pairs = cKDTree(V).query_pairs(tol, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(n, dtype=np.int64), 0
    G = sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, lab = connected_components(G, directed=False)
    first = np.full(lab.max() + 1, n, dtype=np.int64)
    np.minimum.at(first, lab, np.arange(n, dtype=np.int64))
    rep = first[lab]
    return rep, int((rep != np.arange(n)).sum())


def _compact(V, F, vid):
    """Drop unreferenced vertices; return V, F, vid and the number dropped."""
    used = np.zeros(len(V), dtype=bool)
    used[F.ravel()] = True
    new = np.cumsum(used) - 1
    return V[used], new[F], vid[used], int((~used).sum())


def _vertex_components(F, n):
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]]])
    G = sparse.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n))
    return connected_components(G, directed=False)


def _fan_fill(V, F, limit=None):
    """Close simple boundary loops (at most ``limit`` edges) with a fan around a new
    centroid vertex.  Loops through a vertex with several outgoing boundary edges
    (non-manifold rims) are left open."""
    B = boundary_edges(F)
    if len(B) == 0:
        return V, F
    nxt = {}
    bad = set()
    for a, b in B.tolist():
        if a in nxt:
            bad.add(a)
        nxt[a] = b
    seen = set()
    newV, newF = [], []
    n = len(V)
    for start in sorted(nxt):
        if start in seen:
            continue
        loop = []
        v = start
        ok = True
        while v not in seen:
            if v in bad or v not in nxt:
                ok = False
                break
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        if (not ok or v != start or len(loop) < 3
                or (limit is not None and len(loop) > limit)):
            seen.update(loop)
            continue
        c = n + len(newV)
        newV.append(V[loop].mean(axis=0))
        # boundary half-edge a->b belongs to a face; the new face uses b->a
        newF.extend([[loop[(i + 1) % len(loop)], loop[i], c] for i in range(len(loop))])
    if not newV:
        return V, F
    return np.vstack([V, np.asarray(newV)]), np.vstack([F, np.asarray(newF, np.int64)])


def _close_holes(V, F, max_hole_edges):
    """pymeshlab ear-cutting hole filling, then fan filling of what it left open.

    Returns V, F (input faces first, new faces appended), n_new_vertices, holes
    closed, faces added.
    """
    B = boundary_edges(F)
    if len(B) == 0:
        return V, F, 0, 0, 0
    holes0 = _count_loops(B)
    m0, n0 = len(F), len(V)
    limit = int(max_hole_edges) if max_hole_edges is not None else max(len(B) + 1, 3)
    try:
        import pymeshlab

        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=F.astype(np.int32)))
        ms.meshing_close_holes(maxholesize=limit, selfintersection=True, refinehole=False)
        mm = ms.current_mesh()
        V2 = np.asarray(mm.vertex_matrix(), dtype=np.float64)
        F2 = np.asarray(mm.face_matrix(), dtype=np.int64)
        if (len(V2) == n0 and np.array_equal(V2, V) and len(F2) >= m0
                and np.array_equal(F2[:m0], F)):
            F = F2
    except Exception:  # noqa: BLE001 - fall back to fan filling below
        pass
    if len(boundary_edges(F)):
        V, F = _fan_fill(V, F, None if max_hole_edges is None else limit)
    holes_left = _count_loops(boundary_edges(F))
    return V, F, len(V) - n0, max(holes0 - holes_left, 0), len(F) - m0


def _loops(B):
    """Vertex loops of boundary edges, via connected components of the edge graph."""
    if len(B) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    verts, inv = np.unique(B.ravel(), return_inverse=True)
    inv = inv.reshape(-1, 2)
    k = len(verts)
    G = sparse.coo_matrix((np.ones(len(inv)), (inv[:, 0], inv[:, 1])), shape=(k, k))
    _, lab = connected_components(G, directed=False)
    return lab[inv[:, 0]], verts


def _count_loops(B):
    lab, _ = _loops(B)
    return int(lab.max() + 1) if len(lab) else 0


def _max_loop(B):
    lab, _ = _loops(B)
    return int(np.bincount(lab).max()) if len(lab) else 0


# ------------------------------------------------------------------ main entry

def _drop_bad_faces(V, F, fid, D, min_area_rel, rep):
    """Step 2: degenerate triangles (a repeated vertex), tiny ones (area under
    ``min_area_rel * D**2``) and duplicates (the same vertex set, either winding; the
    first kept). Returns ``(F, fid)``."""
    degen = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0])
    tiny = ~degen & (_face_areas(V, F) < min_area_rel * D * D)
    rep["degenerate_faces"] = int(degen.sum())
    rep["tiny_faces"] = int(tiny.sum())
    keep = ~(degen | tiny)
    F, fid = F[keep], fid[keep]
    if len(F):
        _, first = np.unique(_row_keys(np.sort(F, axis=1)), return_index=True)
        dup_keep = np.zeros(len(F), dtype=bool)
        dup_keep[first] = True
        rep["duplicate_faces"] = int((~dup_keep).sum())
        F, fid = F[dup_keep], fid[dup_keep]
    else:
        rep["duplicate_faces"] = 0
    if len(F) == 0:
        raise MeshError("every triangle is degenerate or smaller than the area threshold")
    return F, fid


def _drop_small_components(V, F, fid, min_component_area_frac, rep):
    """Step 4: the components (connected through shared vertices) with less than
    ``min_component_area_frac`` of the total area. Returns ``(F, fid)``."""
    ncomp, lab = _vertex_components(F, len(V))
    area = _face_areas(V, F)
    comp_area = np.bincount(lab[F[:, 0]], weights=area, minlength=ncomp)
    small = comp_area < min_component_area_frac * comp_area.sum()
    drop = small[lab[F[:, 0]]]
    rep["small_components"] = int(small.sum())
    rep["small_component_faces"] = int(drop.sum())
    return F[~drop], fid[~drop]


def _drop_inner(V, F, fid, remove_inner, shell_resolution, shell_band_cells, rep):
    """Step 5: the occluded inner triangles (module docstring). Returns ``(F, fid)``."""
    if remove_inner and len(F):
        shell = outer_face_mask(V, F, resolution=shell_resolution,
                                band_cells=shell_band_cells)
        rep["inner_faces"] = int((~shell).sum())
        F, fid = F[shell], fid[shell]
    else:
        rep["inner_faces"] = 0
    if len(F) == 0:
        raise MeshError("no triangles left after removing small parts and inner faces")
    return F, fid


def _close_and_orient(V, F, vid, fid, close_holes, max_hole_edges, rep):
    """Step 6: holes closed on consistently oriented faces, then every component
    oriented outward; new vertices and faces map to -1. Returns ``(V, F, vid, fid)``."""
    F = orient_outward(V, F)
    if close_holes:
        m0 = len(F)
        V, F, nv, holes, nf = _close_holes(V, F, max_hole_edges)
        vid = np.r_[vid, np.full(nv, -1, np.int64)]
        fid = np.r_[fid, np.full(len(F) - m0, -1, np.int64)]
        rep["holes_closed"], rep["hole_faces_added"], rep["hole_vertices_added"] = (
            int(holes), int(nf), int(nv))
        if nf:
            F = orient_outward(V, F)
    else:
        rep["holes_closed"] = rep["hole_faces_added"] = rep["hole_vertices_added"] = 0
    return V, F, vid, fid


def _final_report(V, F, rep):
    """The cleaned mesh's figures: open edges, counts, components, watertightness, area,
    volume (positive when outward)."""
    rep["open_boundary_edges"] = int(len(boundary_edges(F)))
    rep["vertices"], rep["faces"] = int(len(V)), int(len(F))
    rep["components"] = int(_vertex_components(F, len(V))[0])
    rep["watertight"] = bool(is_watertight(F))
    rep["area"] = float(_face_areas(V, F).sum())
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    ctr = V.mean(axis=0)
    rep["volume"] = float(np.einsum("ij,ij->i", a - ctr, np.cross(b - ctr, c - ctr)).sum()
                          / 6.0)


def clean_mesh(V: np.ndarray, F: np.ndarray, *, min_area_rel: float = 1e-8,
               merge_tol_rel: float = 1e-7, min_component_area_frac: float = 0.01,
               remove_inner: bool = True, close_holes: bool = True,
               max_hole_edges: int | None = None, shell_resolution: int = 160,
               shell_band_cells: float = 1.5) -> CleanResult:
    """Clean a raw target surface: the outer shell, closed and outward-oriented.

    Steps, in order: merge duplicate vertices (within ``merge_tol_rel * D``,
    keeping the first occurrence and its exact position); drop degenerate
    triangles (repeated vertex) and tiny ones (area < ``min_area_rel * D**2``)
    and duplicate faces (same vertex set, either winding; first kept); drop
    unreferenced vertices; drop floating components (connected through shared
    vertices) whose area is below ``min_component_area_frac`` of the total;
    remove occluded inner triangles (see module docstring); close holes; orient
    consistently and outward (positive volume per component).

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    min_area_rel : float
        Area threshold relative to ``D**2``.
    merge_tol_rel : float
        Vertex merge distance relative to ``D``.
    min_component_area_frac : float
        Components with a smaller fraction of the total area are removed.
    remove_inner : bool
        Remove occluded triangles (keep the outer shell).
    close_holes : bool
        Close boundary loops.
    max_hole_edges : int or None
        Largest hole (boundary edges) to close; None closes every hole, including
        a neck opening or the open back of a face-only scan.
    shell_resolution : int
        Grid cells along the longest side for the outer-shell test.
    shell_band_cells : float
        Flood-fill band of the outer-shell test, in cells.

    Returns
    -------
    CleanResult
        ``report`` keys: ``input_vertices, input_faces, merged_vertices,
        degenerate_faces, tiny_faces, duplicate_faces, unreferenced_vertices,
        small_components, small_component_faces, inner_faces, holes_closed,
        hole_faces_added, hole_vertices_added, open_boundary_edges, vertices,
        faces, components, watertight, area, volume``.

    Raises
    ------
    MeshError
        If nothing usable is left.
    """
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise MeshError("clean needs V (n, 3) and F (m, 3)")
    if len(F) == 0 or len(V) == 0:
        raise MeshError("mesh has no triangles to clean")
    rep: dict = {"input_vertices": int(len(V)), "input_faces": int(len(F))}
    D = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    if not D > 0:
        raise MeshError("mesh has zero extent (all vertices coincide)")
    vid = np.arange(len(V), dtype=np.int64)
    fid = np.arange(len(F), dtype=np.int64)
    # 1. merge duplicate vertices (first occurrence wins, exact position kept)
    rmap, rep["merged_vertices"] = _merge_vertices(V, merge_tol_rel * D)
    F = rmap[F]
    # 2. degenerate / tiny / duplicate faces
    F, fid = _drop_bad_faces(V, F, fid, D, min_area_rel, rep)
    # 3. unreferenced vertices
    V, F, vid, n_unref = _compact(V, F, vid)
    unref_input = n_unref - rep["merged_vertices"]  # merged ones are counted above
    # 4. small floating components, 5. occluded inner triangles
    F, fid = _drop_small_components(V, F, fid, min_component_area_frac, rep)
    F, fid = _drop_inner(V, F, fid, remove_inner, shell_resolution, shell_band_cells, rep)
    V, F, vid, n_unref2 = _compact(V, F, vid)
    rep["unreferenced_vertices"] = int(unref_input + n_unref2)
    # 6. close holes (on consistently oriented faces), then orient outward
    V, F, vid, fid = _close_and_orient(V, F, vid, fid, close_holes, max_hole_edges, rep)
    _final_report(V, F, rep)
    return CleanResult(V=np.ascontiguousarray(V), F=np.ascontiguousarray(F, dtype=np.int64),
                       orig_vid=np.ascontiguousarray(vid, dtype=np.int64),
                       orig_fid=np.ascontiguousarray(fid, dtype=np.int64), report=rep)
