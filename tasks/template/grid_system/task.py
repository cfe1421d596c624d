"""Cached ``template_grid_system`` step: the 3D grid
Poisson system over the closed template skin with its factorization, so that a target's
volume morph only substitutes Dirichlet values (:mod:`tasks.poisson.grid3d`).

Its own folder (not ``tasks/target/volume_morph/``) so that editing the per-target morph does not
invalidate the factorization in the cache.

Outputs
-------
``system``
    NPZ: :meth:`tasks.poisson.grid3d.GridSystem.to_arrays` (grid, crossings folded into
    the right-hand-side matrices, exterior ring, the matrix and its LU factors for
    ``splu``), restored by ``GridSystem.from_arrays`` without refactorizing.
``report``
    JSON: grid shape, unknowns, crossings, factor size (the build time is logged, not
    stored: the same inputs give the same bytes).
"""

from __future__ import annotations

import time

import numpy as np

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.poisson import grid3d

#: default grid spacing (mm), exterior band (mm) and solver; chosen in bench/volume_morph.py
DEFAULT_SPACING_MM = 6.0
DEFAULT_EXTERIOR_MM = 24.0
DEFAULT_METHOD = "splu"


@step("template_grid_system", 1)
def template_grid_system(ctx, skin: Ref, *, spacing_mm: float = DEFAULT_SPACING_MM,
                         exterior_mm: float = DEFAULT_EXTERIOR_MM,
                         method: str = DEFAULT_METHOD) -> dict:
    """Grid Poisson system over ``skin`` (closed template skin, canonical metres)."""
    V, F, _ = ctx.store.load_mesh(skin)
    h = float(spacing_mm) * 1e-3
    ext = int(np.ceil(float(exterior_mm) / float(spacing_mm)))
    ctx.progress(0.0, f"grid {spacing_mm} mm, exterior {ext} cells, {method}")
    t0 = time.perf_counter()
    try:
        S = grid3d.build_grid_system(V, F, spacing=h, exterior_cells=ext, method=method)
    except MeshError as e:
        raise InputError(f"template skin {skin}", str(e)) from e
    if S.n_dropped:
        raise InputError(f"template skin {skin}", f"not watertight for the grid: {S.n_dropped} "
                         "stencil arms change side without a crossing")
    t_build = time.perf_counter() - t0
    report = {"spacing_mm": float(spacing_mm), "exterior_cells": ext, "method": S.solver.method,
              "shape": [int(x) for x in S.shape], "unknowns": int(S.n_inside),
              "unknowns_outside_skin": int(S.n_exterior), "ring_nodes": int(S.n_ring),
              "values": int(S.n_values), "crossings": int(S.n_crossings),
              "factor_nnz": int(S.solver.factor_nnz), "factor_mb": S.solver.factor_bytes / 1e6}
    ctx.log(f"grid {tuple(report['shape'])}, {S.n_inside} unknowns ({S.n_exterior} outside the "
            f"skin), factor {report['factor_mb']:.0f} MB, {t_build:.1f} s")
    return {"system": ctx.store.put_arrays(**S.to_arrays()), "report": ctx.store.put_json(report)}
