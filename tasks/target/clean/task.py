"""Cached ``clean`` step (§4): the outer shell of the scan, closed (the level set of the
cleaned head is the ``levelset`` step, tasks/target/levelset/)."""

from __future__ import annotations

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.target.clean import core


@step("clean", 1)
def clean(ctx, mesh: Ref, *, min_area_rel: float = 1e-8, merge_tol_rel: float = 1e-7,
          min_component_area_frac: float = 0.01, remove_inner: bool = True,
          close_holes: bool = True) -> dict:
    """Degenerate/tiny triangles, duplicates, floating parts and occluded inner triangles
    removed; holes closed. Keeps a map back to the input vertices and faces."""
    V, F, _ = ctx.store.load_mesh(mesh)
    r = core.clean_mesh(V, F, min_area_rel=min_area_rel, merge_tol_rel=merge_tol_rel,
                        min_component_area_frac=min_component_area_frac,
                        remove_inner=remove_inner, close_holes=close_holes)
    ctx.log(f"{len(V)} -> {len(r.V)} vertices, {len(F)} -> {len(r.F)} triangles")
    return {
        "mesh": ctx.store.put_mesh(r.V, r.F, orig_vid=r.orig_vid),
        "maps": ctx.store.put_arrays(orig_vid=r.orig_vid, orig_fid=r.orig_fid),
        "report": ctx.store.put_json(r.report),
    }
