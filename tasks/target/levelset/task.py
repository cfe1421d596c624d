"""Cached ``levelset`` step (§4): the shrink-wrapped signed distance grid of the cleaned
head, which later steps use for inversion tests and the ears. The algorithm and the grid
queries live in :mod:`anatomorph.tasks.levelset` (clean and the surface morph use them too)."""

from __future__ import annotations

from anatomorph.tasks.levelset import shrinkwrap_levelset
from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref


@step("levelset", 1)
def levelset(ctx, mesh: Ref, *, resolution: int = 96, band_cells: float = 1.5) -> dict:
    """Shrink-wrapped signed distance grid (negative inside) of the cleaned surface."""
    V, F, _ = ctx.store.load_mesh(mesh)
    ls = shrinkwrap_levelset(V, F, resolution=resolution, band_cells=band_cells)
    ctx.log(f"grid {'x'.join(map(str, ls.phi.shape))}, spacing {ls.spacing:.4g}")
    return {"levelset": ctx.store.put_arrays(origin=ls.origin, spacing=ls.spacing, phi=ls.phi)}
