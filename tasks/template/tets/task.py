"""Cached ``template_tets`` step: the flesh tet mesh between the template skin and the
cranium and jaw. See :mod:`tasks.template.tets.core`.

Outputs
-------
``tets``
    VTU (meshio): the tets, with point data ``surface_label`` (0 interior, 1 skin,
    2 cranium, 3 jaw; the largest label of the node's boundary faces), ``skin_bound``
    (1 where the node is bound to the skin) and cell data ``volume_m3``,
    ``min_dihedral_deg``, ``n_boundary_faces``.
``tets_npz``
    NPZ: ``TV`` (n, 3), ``TT`` (t, 4) positively oriented; ``bface`` (k, 3) outward,
    ``bface_tet``, ``bface_label`` (same codes); skin binding ``skin_nodes``,
    ``skin_face``, ``skin_bary`` (3 columns, on the skin's faces), ``skin_on_cap`` (the
    nearest skin triangle is on the neck cap: a face touching an ``is_cap`` vertex);
    bone binding ``bone_nodes``, ``bone_id`` (0 cranium, 1 jaw), ``bone_face``,
    ``bone_bary``; ``tet_min_dihedral``; when the tets are mirror symmetric (the default
    for the exactly symmetric template: the Z >= 0 half meshed and mirrored), the node
    mirror map ``tmirror`` (n,) with ``TV[tmirror] == TV * (1, 1, -1)`` exactly and the
    tet mirror map ``tet_mirror`` (t,) (``tmirror[TT[tet_mirror[i]]]`` is ``TT[i]`` up to
    vertex order); both absent for non-symmetric input.
``report``
    JSON: counts, quality (before and after sliver peeling), asymmetry (0 when
    symmetric; ``asymmetry.exact_node_mirror_map``), ``symmetry`` (half/cap figures and
    the conformity checks of the mirrored mesh), ``settings.tetwild.seeded`` (fTetWild ran
    with its fixed seed). No timings (logged instead): the same inputs give the same bytes.
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.steps import DEFAULT_LIBS, step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.template.tets import core
from anatomorph.tasks.tetmesh import output_fields, vtu_bytes

#: default ideal edge length (mm), fTetWild envelope (fraction of the bounding-box
#: diagonal, ~0.37 m for the template: 2e-3 is 0.75 mm) and optimisation passes. Chosen
#: from bench/template_tets.py (table in its docstring): ~2 CPU-minutes, ~69k tets, min
#: dihedral ~11 deg; with the mirror-symmetric construction (half meshed, then mirrored)
#: ~1 CPU-minute, ~67k tets, min dihedral ~12 deg. fTetWild's time is set mostly by the
#: envelope, not the edge length.
DEFAULT_EDGE_MM = 7.0
DEFAULT_EPSILON_REL = 2e-3
DEFAULT_OPT_ITER = 40

LABEL_NAMES = {0: "none", 1: "skin", 2: "cranium", 3: "jaw"}


def _symmetric_flag(v):
    """``symmetric`` parameter -> :func:`core.flesh_tets` argument."""
    if isinstance(v, bool):
        return v
    s = str(v).strip().lower()
    if s in ("auto",):
        return "auto"
    if s in ("true", "1", "yes", "on"):
        return True
    if s in ("false", "0", "no", "off"):
        return False
    raise InputError("template_tets.symmetric", f"must be auto, true or false, got {v!r}")


@step("template_tets", 2, libs=DEFAULT_LIBS + ("manifold3d",))
def template_tets(ctx, skin: Ref, cranium: Ref, jaw: Ref, *,
                  edge_length_mm: float = DEFAULT_EDGE_MM,
                  epsilon_rel: float = DEFAULT_EPSILON_REL, stop_energy: float = 10.0,
                  num_opt_iter: int = DEFAULT_OPT_ITER, min_dihedral_deg: float = 5.0,
                  symmetric: str = "auto") -> dict:
    """Flesh tets inside ``skin`` and outside ``cranium`` and ``jaw`` (canonical metres).

    ``skin`` is the closed template skin (the mouth bag adapted by template_bones), with
    the vertex field ``is_cap`` (neck cap) when present. ``symmetric``: "auto" meshes the
    Z >= 0 half and mirrors it when skin and bones are exactly mirror symmetric (they are
    for the template), "true" requires it, "false" meshes the whole domain at once.
    """
    V, F, fields = ctx.store.load_mesh(skin)
    CV, CF, _ = ctx.store.load_mesh(cranium)
    JV, JF, _ = ctx.store.load_mesh(jaw)
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    ctx.progress(0.0, f"fTetWild, edge {edge_length_mm} mm, epsilon {epsilon_rel}")
    try:
        TV, TT, info = core.flesh_tets((V, F), [(CV, CF), (JV, JF)],
                                       edge_length_rel=edge_length_mm * 1e-3 / diag,
                                       epsilon_rel=epsilon_rel, stop_energy=stop_energy,
                                       num_opt_iter=num_opt_iter,
                                       min_dihedral_deg=min_dihedral_deg,
                                       symmetric=_symmetric_flag(symmetric))
    except MeshError as e:
        raise InputError(f"template skin {skin}", str(e)) from e
    cap_face = None
    if "is_cap" in fields and len(np.asarray(fields["is_cap"])) == len(V):
        cap_face = np.asarray(fields["is_cap"]).astype(bool)[F].any(1)  # fan around the cap vertex
    pd, cd, arrays = output_fields(TV, TT, info, cap_face)
    report = dict(info.report)
    report["labels"] = LABEL_NAMES
    report["edge_length_mm"] = edge_length_mm
    q = report["quality"]
    ctx.log(f"{q['n_tets']} tets, {q['n_nodes']} nodes, min dihedral "
            f"{q['min_dihedral_deg']['min']:.1f} deg, {q['n_inverted']} inverted, "
            f"{'mirror symmetric' if info.tmirror is not None else 'asymmetry max ' + format(report['asymmetry']['all_nodes']['max_rel'], '.1e')}, "
            f"{info.seconds['total']:.0f} s")
    ctx.log("seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in info.seconds.items()))
    return {"tets": ctx.store.put_bytes(vtu_bytes(TV, TT, pd, cd), "file", ".vtu"),
            "tets_npz": ctx.store.put_arrays(**arrays),
            "report": ctx.store.put_json(report)}
