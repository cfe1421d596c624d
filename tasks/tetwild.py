"""Flesh tets by fTetWild: the region inside a closed skin and outside closed bones,
meshed on the whole domain (:func:`whole_domain_tets`; template_tets, and remesh for the
morphed flesh), and what the template's half + mirror pipeline shares with it: the input
checks, the fTetWild run, node compaction, the settings and the final report with
:class:`~anatomorph.tasks.tetmesh.TetInfo`.

Whole domain (:func:`whole_domain_tets`)
----------------------------------------
1. One combined input surface: the skin as given (outward) plus every bone with its
   faces reversed, so that all normals point into the flesh (winding number 1 in the
   flesh, 0 elsewhere).
2. fTetWild (:func:`anatomorph.tasks.ftetwild.tetrahedralize`: seeded, one thread, so the
   same input gives the same tets) with an absolute ideal edge length and an envelope;
   the tets are filtered
   again by the per-surface fast winding numbers at their centroids (inside the skin and
   outside each bone).
3. Every tet oriented positively; degenerate tets dropped; boundary slivers peeled.
4. Boundary faces labelled by the nearest surface within a tolerance; nodes of skin and
   bone faces bound to their surface.
5. Quality, mirror asymmetry and the report.

Pure core: arrays in, arrays out.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields

import numpy as np

from anatomorph.tasks import ftetwild
from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import validate_mesh, winding_number as winding
from anatomorph.tasks.tetmesh import (LABEL_SKIN, MIRROR_Z, TetInfo, bind_points, boundary_faces,
                                      dihedral_angles, label_faces, mirror_asymmetry, orient_tets,
                                      peel_slivers, quality, tet_volumes)


def checked_surfaces(skin, bones):
    """``(SV, SF, B)``: the skin ``(V, F)`` and each bone of ``bones`` as float64 / int64
    arrays, each at least a tetrahedron's worth (4 vertices, 4 faces) with finite
    vertices and faces in range; :class:`MeshError` naming the surface ("skin",
    "bone <i>") otherwise."""
    SV, SF = validate_mesh(*skin, name="skin", min_vertices=4, min_faces=4)
    return SV, SF, [validate_mesh(*b, name=f"bone {i}", min_vertices=4, min_faces=4)
                    for i, b in enumerate(bones)]


def compact_nodes(TV, TT):
    """``(TV, TT, used)``: the nodes no tet uses dropped (``used`` (n,) bool), the tets
    renumbered; node order kept."""
    used = np.zeros(len(TV), bool)
    used[TT.ravel()] = True
    remap = np.cumsum(used) - 1
    return TV[used], remap[TT], used


def _settings(edge_length_rel, edge_abs, epsilon_rel, diag, stop_energy, num_opt_iter,
              simplify, coarsen, min_dihedral_deg, tol, run=None):
    out = {"edge_length_rel": edge_length_rel, "edge_length_m": edge_abs,
           "epsilon_rel": epsilon_rel, "epsilon_m": epsilon_rel * diag,
           "stop_energy": stop_energy, "num_opt_iter": num_opt_iter,
           "simplify": simplify, "coarsen": coarsen,
           "min_dihedral_deg": min_dihedral_deg, "label_tol_m": tol,
           "bbox_diag_m": diag}
    if run is not None:
        # whether fTetWild's insertion order was seeded (else its tets vary run to run)
        out["tetwild"] = {"seeded": run.seeded, "num_threads": run.num_threads,
                          "reason": run.reason}
    return out


def finish_tets(TV, TT, SV, SF, B, BFc, btet, label, D, skin_nodes, s_face, s_bary, s_dist,
            bn, bid, bfc, bbar, *, q_before, counts, seconds, settings, mirror_size, t0,
            symmetry=None, tmirror=None, tet_mirror=None):
    """Quality, asymmetry, report and :class:`TetInfo` (shared by both pipelines). The
    timings go to ``TetInfo.seconds``, not into the report: the same input gives the same
    report."""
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
        err = np.abs(TV[tmirror] - TV * MIRROR_Z).max() if len(TV) else 0.0
        asym["exact_node_mirror_map"] = bool(np.array_equal(TV[tmirror], TV * MIRROR_Z))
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
    }
    if symmetry is not None:
        report["symmetry"] = symmetry
    info = TetInfo(bface=BFc, bface_tet=btet, bface_label=label, bface_dist=D,
                   skin_nodes=skin_nodes, skin_face=s_face, skin_bary=s_bary, skin_dist=s_dist,
                   bone_nodes=cat(bn, (0,)).astype(np.int64), bone_id=cat(bid, (0,)).astype(np.int64),
                   bone_face=cat(bfc, (0,)).astype(np.int64), bone_bary=cat(bbar, (0, 3)),
                   tet_min_dihedral=mind, report=report, tmirror=tmirror, tet_mirror=tet_mirror,
                   seconds=seconds)
    return TV, TT, info


@dataclass(frozen=True)
class FleshTetsOptions:
    """The settings of :func:`anatomorph.tasks.template.tets.core.flesh_tets` (meanings
    there), shared by the whole-domain and the half + mirror pipelines."""

    edge_length_rel: float = 0.02
    epsilon_rel: float = 1e-3
    stop_energy: float = 10.0
    num_opt_iter: int = 80
    simplify: bool = True
    coarsen: bool = False
    min_dihedral_deg: float = 5.0
    peel_passes: int = 5
    label_tol_rel: float | None = None
    mirror_size: float | None = None
    loglevel: int = 6

    @classmethod
    def pick(cls, values: dict) -> "FleshTetsOptions":
        """The options out of a mapping that holds every field by name (a pipeline's
        keyword arguments: its ``locals()``)."""
        return cls(**{f.name: values[f.name] for f in fields(cls)})

    def label_tol(self, diag: float) -> float:
        """The boundary-labelling tolerance (metres) for an input of diagonal ``diag``."""
        return (self.label_tol_rel if self.label_tol_rel is not None
                else 2.0 * self.epsilon_rel + 0.05 * self.edge_length_rel) * diag

    def tetwild(self, AV, AF, *, edge_abs, epsilon):
        """:func:`anatomorph.tasks.ftetwild.tetrahedralize` with these settings:
        ``(TV, TT, run)``."""
        return ftetwild.tetrahedralize(AV, AF, edge_abs=edge_abs, epsilon=epsilon,
                                       stop_energy=self.stop_energy,
                                       num_opt_iter=self.num_opt_iter, simplify=self.simplify,
                                       coarsen=self.coarsen, loglevel=self.loglevel)

    def settings(self, edge_abs, diag, tol, run=None) -> dict:
        """The report's settings (:func:`_settings`); ``run`` the fTetWild run's
        :class:`anatomorph.tasks.ftetwild.TetwildRun`."""
        return _settings(self.edge_length_rel, edge_abs, self.epsilon_rel, diag,
                         self.stop_energy, self.num_opt_iter, self.simplify, self.coarsen,
                         self.min_dihedral_deg, tol, run)


def _combined_surface(SV, SF, B):
    """Stage 1: the skin as given plus every bone with its faces reversed, so that all
    normals point into the flesh (winding number 1 there, 0 elsewhere)."""
    AV = np.vstack([SV] + [b[0] for b in B])
    parts, off = [SF], len(SV)
    for BV, BF in B:
        parts.append(BF[:, ::-1] + off)
        off += len(BV)
    return AV, np.vstack(parts)


def _filter_orient_peel(TV, TT, SV, SF, B, *, edge_abs, opt: FleshTetsOptions):
    """Stages 2-4 after fTetWild: the tets whose centroid is inside the skin and outside
    every bone, oriented, degenerate ones dropped, boundary slivers peeled, unreferenced
    nodes dropped (no index map: fTetWild's nodes are new). Returns
    ``(TV, TT, counts, quality_before_peel)``."""
    n_raw = len(TT)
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
    q_before = quality(TV, TT)
    kp, n_peeled = peel_slivers(TV, TT, min_dihedral=opt.min_dihedral_deg,
                                max_passes=opt.peel_passes)
    TT = TT[kp]
    TV, TT, _ = compact_nodes(TV, TT)
    counts = {"tetwild_tets": n_raw, "filtered_out": n_filtered, "flipped": n_flipped,
              "degenerate_removed": n_degenerate, "slivers_peeled": n_peeled}
    return TV, TT, counts, q_before


def _label_and_bind(TV, TT, SV, SF, B, tol):
    """Stage 5: boundary faces labelled by the nearest surface within ``tol``; the nodes of
    the skin faces bound to the skin, those of each bone's faces to that bone. Returns
    ``(BFc, btet, label, D, skin_nodes, s_face, s_bary, s_dist, bn, bid, bfc, bbar)``."""
    BFc, btet, _ = boundary_faces(TT)
    label, D = label_faces(TV, BFc, [(SV, SF)] + B, tol=tol)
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
    return BFc, btet, label, D, skin_nodes, s_face, s_bary, s_dist, bn, bid, bfc, bbar


def whole_domain_tets(SV, SF, B, opt: FleshTetsOptions, t0: float):
    """One fTetWild run on the whole flesh domain inside the skin ``(SV, SF)`` and outside
    the bones ``B`` (checked by :func:`checked_surfaces`; module docstring); ``t0`` the
    :func:`time.perf_counter` the report's total time counts from. Returns
    ``(TV, TT, info)`` as :func:`anatomorph.tasks.template.tets.core.flesh_tets`."""
    AV, AF = _combined_surface(SV, SF, B)
    diag = float(np.linalg.norm(AV.max(0) - AV.min(0)))
    edge_abs = opt.edge_length_rel * diag
    TV, TT, run = opt.tetwild(AV, AF, edge_abs=edge_abs, epsilon=opt.epsilon_rel)
    t_tetwild = time.perf_counter() - t0
    TV, TT, counts, q_before = _filter_orient_peel(TV, TT, SV, SF, B, edge_abs=edge_abs, opt=opt)
    t_clean = time.perf_counter() - t0 - t_tetwild
    if len(TT) == 0:
        raise MeshError("no tets inside the skin and outside the bones")
    tol = opt.label_tol(diag)
    bound = _label_and_bind(TV, TT, SV, SF, B, tol)
    t_label = time.perf_counter() - t0 - t_tetwild - t_clean
    seconds = {"tetwild": t_tetwild, "filter_orient_peel": t_clean, "label_bind": t_label}
    return finish_tets(TV, TT, SV, SF, B, *bound, q_before=q_before, counts=counts, seconds=seconds,
                   settings=opt.settings(edge_abs, diag, tol, run), mirror_size=opt.mirror_size,
                   t0=t0)
