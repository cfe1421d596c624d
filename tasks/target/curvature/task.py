"""Cached ``curvature`` step (§6): the fixed-size stencil curvature of the target, computed
in the canonical frame (the stencil radius is in canonical metres)."""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.target.curvature import core
from anatomorph.tasks.geometry import apply_transform


def to_canonical(V: np.ndarray, T_target_to_canonical) -> np.ndarray:
    """Apply a 4x4 similarity to points."""
    return apply_transform(T_target_to_canonical, V)


@step("curvature", 1)
def curvature(ctx, mesh: Ref, orientation: Ref, *, radius: float = 0.005, n_dirs: int = 8) -> dict:
    """Per-vertex principal curvatures and |k1|+|k2| (canonical units, 1/m)."""
    V, F, _ = ctx.store.load_mesh(mesh)
    o = ctx.store.load_json(orientation)
    c = core.stencil_curvature(to_canonical(V, o["T_target_to_canonical"]), F, radius=radius, n_dirs=n_dirs)
    ctx.log(f"{len(V)} vertices, median |k1|+|k2| {np.nanmedian(c.abs_sum):.1f} 1/m")
    return {"curvature": ctx.store.put_arrays(k1=c.k1, k2=c.k2, d1=c.d1, normal=c.normal,
                                              abs_sum=c.abs_sum, n_arms=c.n_arms)}
