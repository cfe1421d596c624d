"""Flesh tetrahedral mesh of the template (paper §3, §9).

Pure core: arrays in, arrays out.

Region
------
The flesh is the region inside the closed skin and outside every bone (cranium, jaw).
The mouth bag and the eye pockets are part of the closed skin surface, so the mouth and
eye cavities are already *outside* the skin's enclosed volume and stay open.

Pipeline (:func:`flesh_tets`)
-----------------------------
The whole-domain run is :func:`anatomorph.tasks.tetwild.whole_domain_tets` (remesh meshes
the morphed flesh with it too); the tet measures are in :mod:`anatomorph.tasks.tetmesh`.

1. One combined input surface: the skin as given (outward) plus every bone with its
   faces reversed, so that all normals point into the flesh; the generalized winding
   number of that surface is 1 in the flesh and 0 elsewhere (inside the bones, in the
   cavities, outside the head).
2. fTetWild (:func:`anatomorph.tasks.ftetwild.tetrahedralize`: seeded, one thread, so
   the same input gives the same tets) with an absolute ideal edge length and an
   envelope ``epsilon`` (relative to the input's bounding-box diagonal). Its own
   winding-number filter keeps the flesh; we filter again with the per-surface fast
   winding numbers at the tet centroids (inside the skin *and* outside each bone), which
   is robust to any disagreement on thin features.
3. Orientation: every tet ordered so that its signed volume is positive; tets whose
   volume is not positive (degenerate) are dropped.
4. Sliver repair (:func:`~anatomorph.tasks.tetmesh.peel_slivers`): tets below the minimum dihedral angle that touch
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
fTetWild is not symmetric (its nodes lie well off their mirror images), so a symmetric activation would give an asymmetric simulation. When the skin and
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
5. Checks (:func:`~anatomorph.tasks.tetmesh.mesh_checks`, else MeshError): every face in one or two tets, the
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

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.tetwild import FleshTetsOptions, checked_surfaces, whole_domain_tets
from anatomorph.tasks.template.tets.mirror import (half_domain, mirrored_flesh_tets,
                                                   surface_mirror, symmetric_flesh_tets)

__all__ = ["flesh_tets", "surface_mirror", "half_domain", "symmetric_flesh_tets"]


def flesh_tets(skin, bones, *, edge_length_rel: float = 0.02, epsilon_rel: float = 1e-3,
               stop_energy: float = 10.0, num_opt_iter: int = 80, simplify: bool = True,
               coarsen: bool = False, min_dihedral_deg: float = 5.0,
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
    stop_energy, num_opt_iter, simplify, coarsen, loglevel
        passed to fTetWild (:func:`anatomorph.tasks.ftetwild.tetrahedralize`, which fixes
        its seed and thread count).
    min_dihedral_deg : float
        slivers below this angle touching the boundary are peeled (:func:`~anatomorph.tasks.tetmesh.peel_slivers`).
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
    info : :class:`~anatomorph.tasks.tetmesh.TetInfo` (``tmirror`` / ``tet_mirror`` set when symmetric)
    """
    opt = FleshTetsOptions.pick(locals())   # the keyword arguments above
    t0 = time.perf_counter()
    SV, SF, B = checked_surfaces(skin, bones)
    if symmetric:
        return _flesh_tets_symmetric(SV, SF, B, opt, symmetric, t0)
    return whole_domain_tets(SV, SF, B, opt, t0)


def _flesh_tets_symmetric(SV, SF, B, opt: FleshTetsOptions, symmetric, t0):
    """``symmetric`` True or "auto": the half + mirror pipeline when every surface is
    exactly mirror symmetric; "auto" falls back to the whole domain (the reason in
    ``report["symmetry"]``), True raises."""
    mirrors = [surface_mirror(SV, SF)] + [surface_mirror(*b) for b in B]
    exact = all(m is not None for m in mirrors)
    fallback = None
    if exact:
        try:
            return mirrored_flesh_tets(SV, SF, B, opt, mirrors, t0)
        except (MeshError, ImportError) as e:
            if symmetric != "auto":
                raise
            fallback = f"half + mirror failed, whole domain meshed instead: {e}"
    if symmetric == "auto":
        TV, TT, info = whole_domain_tets(SV, SF, B, opt, time.perf_counter())
        info.report["symmetry"] = {"method": "whole domain (not mirror symmetric)",
                                   "reason": fallback or "skin or bones not exactly "
                                                         "mirror symmetric"}
        return TV, TT, info
    names = ["skin"] + [f"bone {i}" for i in range(len(B))]
    bad = [n for n, m in zip(names, mirrors) if m is None]
    raise MeshError(f"symmetric tets need exactly mirror-symmetric (Z -> -Z) surfaces; "
                    f"not symmetric: {', '.join(bad)}")
