"""Flood fill of the ear region: a target = ellipsoid "head" + a sphere "ear" on its side;
the morphed skin = the ellipsoid alone; the ear box around the sphere."""

from __future__ import annotations

import numpy as np

from tasks.ears_horns import core
from tasks.template_tets import core as tc
from tests.remesh.shapes import ellipsoid


def test_flood_fill_finds_the_ear():
    h = 0.006
    origin = np.array([-0.12, -0.14, -0.12])
    shape = (41, 48, 41)
    P = core.grid_points(origin, h, shape)
    c = np.array([0.0, 0.0, 0.085])
    ear = np.linalg.norm(P - c, axis=-1) < 0.02
    SV, SF = ellipsoid((0.1, 0.12, 0.08), 3)
    inside_skin = tc.winding(SV, SF, P.reshape(-1, 3)).reshape(shape) > 0.5
    boxes = {"right": [[-0.03, -0.03, 0.05], [0.03, 0.03, 0.12]],
             "left": [[-0.03, -0.03, -0.12], [0.03, 0.03, -0.05]]}
    head = inside_skin   # the target: the same head, plus the ear
    m = core.flood_fill(head | ear, inside_skin, core.box_mask(P, boxes))
    want = ear & ~inside_skin
    assert m.sum() > 0 and (m & ~want).sum() == 0 and (want & ~m).sum() <= 0.05 * want.sum()
    V, F = core.region_surface(m, origin, h)
    import trimesh
    s = trimesh.Trimesh(V, F, process=False)
    assert s.is_watertight and s.volume > 0
    assert V[:, 2].min() > 0.07 and V[:, 2].max() < 0.11
