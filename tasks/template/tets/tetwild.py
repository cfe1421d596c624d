"""The fTetWild run and what both flesh pipelines (whole domain, half + mirror) share:
the input checks, the run itself, node compaction, the settings and the final report with
:class:`TetInfo`. Pure core: arrays in, arrays out.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.template.tets.tetmesh import _MZ, dihedral_angles, mirror_asymmetry, quality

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
    num_threads: int = 0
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
        """:func:`_tetwild` with these settings."""
        return _tetwild(AV, AF, edge_abs=edge_abs, epsilon=epsilon,
                        stop_energy=self.stop_energy, num_opt_iter=self.num_opt_iter,
                        simplify=self.simplify, coarsen=self.coarsen,
                        num_threads=self.num_threads, loglevel=self.loglevel)

    def settings(self, edge_abs, diag, tol) -> dict:
        """The report's settings (:func:`_settings`)."""
        return _settings(self.edge_length_rel, edge_abs, self.epsilon_rel, diag,
                         self.stop_energy, self.num_opt_iter, self.simplify, self.coarsen,
                         self.min_dihedral_deg, tol)
