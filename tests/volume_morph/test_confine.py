"""Muscles pulled back inside the morphed skin (goal: every muscle inside the flesh):
a B-spline sheet that sticks out of an ellipsoid "skin" ends up inside it by the margin,
a solid well inside is left exactly as it was."""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.template.muscles import bspline
from anatomorph.tasks.template.muscles import core as mcore
from anatomorph.tasks import geometry
from anatomorph.tasks.target.volume_morph import core
from tests.remesh.shapes import ellipsoid

RES = (12, 4, 3)


def sheet(z0, *, bend=0.0):
    """A 6x4x2 clamped sheet ~40 x 20 x 6 mm centred on the z axis at height ``z0``."""
    u, v, w = np.meshgrid(np.linspace(0, 1, 6), np.linspace(0, 1, 4), np.linspace(0, 1, 2),
                          indexing="ij")
    L = np.stack([-0.02 + 0.04 * u, -0.01 + 0.02 * v, z0 + 0.006 * w + bend * (u - 0.5) ** 2], -1)
    deg = (3, 2, 1)
    kn = [bspline.clamped_knots(n, p) for n, p in zip(L.shape[:3], deg)]
    return L, deg, False, kn


def surface(solid):
    L, deg, per, _ = solid
    m = mcore.Muscle(name="m", side="midline", shape="sheet", lattice=L, degree=deg, periodic_u=per,
                     table="m")
    return mcore.surface_mesh(m, RES)[0]


def test_sheet_sticking_out_is_pulled_inside_and_inner_one_kept():
    SV, SF = ellipsoid((0.1, 0.12, 0.08), 4)
    out = sheet(0.077, bend=-0.02)           # crosses the top of the skin (z = 0.08)
    inner = sheet(0.0)
    P0 = surface(out)
    assert (geometry.winding_number(SV, SF, P0) < 0.5).sum() > 10
    solids = [out, inner]
    prm = [core.confine_params(s[0].shape, s[2], RES) for s in solids]
    margin = 1e-3
    Ls, reps = core.confine_lattices(solids, prm, SV, SF, margin=margin)
    P1 = surface((Ls[0],) + out[1:])
    assert (geometry.winding_number(SV, SF, P1) < 0.5).sum() == 0
    d, _, _ = core._skin_sd(np.asarray(SV), np.asarray(SF), P1)
    assert d.max() < -0.5 * margin * 0.99
    assert reps[0]["before"]["outside"] > 0 and reps[0]["after"]["outside"] == 0
    # moved by about the depth it stuck out, not more
    assert reps[0]["max_move_m"] < 0.012
    assert np.array_equal(Ls[1], inner[0]) and reps[1]["passes"] == 0


def test_confine_params_contain_the_surface_grid():
    for per in (False, True):
        prm = core.confine_params((8, 4, 2), per, (24, 6, 3))
        for a, r in enumerate((24, 6, 3)):
            c = np.linspace(0, 1, r, endpoint=not (a == 0 and per))
            assert np.isin(np.round(c, 12), prm[a]).all()
