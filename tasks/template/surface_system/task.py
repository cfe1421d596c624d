"""Cached ``template_surface_system`` step (template, once; §8).

skin (PLY, fields ``is_cap``), template curves (JSON, ``{"curves": {name: {"face",
"bary", "closed"?...}}}``), parts (NPZ with ``eye_l_V`` ... for the outer-skin mask)
-> ``system`` NPZ: the factorised curve-Poisson system (``K_*`` matrix and LU factors,
``Bc``/``Bd``), the curve constraints (``cc_*``), masks ``outer`` (vertices) and
``check`` (faces testable for inversion). The per-target ``surface_morph`` step reads it
back; both use :mod:`tasks.surface_constraints`, so the template factorises once and a
target only changes the values.
"""

from __future__ import annotations

import time

import numpy as np

from anatomorph.tasks import surface_constraints as sc
from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.poisson import linsolve
from anatomorph.tasks.poisson import surface as poisson_surface
from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref

#: the Poisson solver modules are part of the step's code hash
_EXTRA = (poisson_surface, linsolve)


@step("template_surface_system", 1, extra_modules=_EXTRA)
def template_surface_system(ctx, skin: Ref, curves: Ref, parts: Ref | None = None, *,
                            method: str = "splu", outer_tol_mm: float = 2.0,
                            outer_resolution: int = 128) -> dict:
    """The template's factorised surface-Poisson system with its curve constraints."""
    t0 = time.perf_counter()
    V, F, fields = ctx.store.load_mesh(skin)
    cdict = sc.template_curve_dict(ctx.store.load_json(curves))
    eyes = []
    if parts is not None:
        pa = ctx.store.load_arrays(parts)
        eyes = [(pa[f"{e}_V"], pa[f"{e}_F"]) for e in ("eye_l", "eye_r") if f"{e}_V" in pa]
    try:
        outer, check = sc.outer_skin_mask(V, F, is_cap=fields.get("is_cap"), eyes=eyes,
                                          tol=outer_tol_mm / 1000.0, resolution=outer_resolution)
        cons = sc.curve_constraints(V, F, cdict)
        t1 = time.perf_counter()
        system = sc.template_system(V, F, cons, method=method)
    except MeshError as exc:
        raise InputError("template curves", str(exc)) from None
    dt = time.perf_counter() - t1
    ctx.log(f"{len(cons.names)} curves, {len(cons.crossings.edges)} crossings, "
            f"{len(cons.dvert)} curve vertices; prepared in {t1 - t0:.2f} s, "
            f"factorised in {dt:.2f} s")
    arrays = dict(system.to_arrays())
    arrays.update(cons.to_arrays())
    arrays["outer"] = outer.astype(np.int64)
    arrays["check"] = check.astype(np.int64)
    return {"system": ctx.store.put_arrays(**arrays)}
