"""One check on the coarse real template (skin and bones of the session's
``coarse_template``): the cached ``template_grid_system`` step at a coarse grid covers the
skin's cavities (eyes, teeth, tongue are outside the closed skin's volume) and an affine
skin displacement moves the parts, cranium and jaw exactly."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.steps import run_context
from anatomorph.tasks.poisson import grid3d
from anatomorph.tasks.target.volume_morph import core
from anatomorph.tasks.target.volume_morph.task import load_system
from anatomorph.tasks.template.grid_system.task import template_grid_system


@pytest.mark.sources
@pytest.mark.slow
def test_real_template_cavities_and_affine_exactness(coarse_template):
    store, tpl = coarse_template
    with run_context(store, "template-coarse", mode="direct"):
        out = template_grid_system(skin=tpl["skin"], spacing_mm=10.0, exterior_mm=20.0)
    S = load_system(store, out["system"])
    assert S.n_dropped == 0 and S.n_exterior > 0
    V, F, _ = store.load_mesh(tpl["skin"])
    P = store.load_arrays(tpl["parts"])
    A = np.array([[0.02, -0.01, 0.03], [0.05, 0.01, -0.02], [0.01, 0.03, -0.04]])
    b = np.array([0.003, -0.01, 0.02])
    U = V @ A.T + b
    fld = grid3d.solve(S, U)
    aff = core.affine_fit(V, U)
    scale = np.abs(U).max()
    pts = {k[:-2]: P[k] for k in P if k.endswith("_V")}
    for k in ("cranium", "jaw"):
        pts[k] = store.load_mesh(tpl[k])[0]
    for name, X in sorted(pts.items()):
        inside = np.ones(len(X), bool) if name in ("cranium", "jaw") else core.side_of(V, F, X)
        D, n_fb = core.displacement(S, fld, X, inside, affine=aff)
        assert n_fb == 0, (name, n_fb)           # every part point is in the solved region
        assert np.abs(D - (X @ A.T + b)).max() < 1e-9 * scale, name
