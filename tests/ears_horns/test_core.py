"""Flood fill of the ear region: a target = ellipsoid "head" + a sphere "ear" on its side;
the morphed skin = the ellipsoid alone; the ear box around the sphere."""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.target.ears_horns import core
from anatomorph.tasks import geometry
from tests.remesh.shapes import ellipsoid


def test_flood_fill_finds_the_ear():
    h = 0.006
    origin = np.array([-0.12, -0.14, -0.12])
    shape = (41, 48, 41)
    P = core.grid_points(origin, h, shape)
    c = np.array([0.0, 0.0, 0.085])
    ear = np.linalg.norm(P - c, axis=-1) < 0.02
    SV, SF = ellipsoid((0.1, 0.12, 0.08), 3)
    inside_skin = geometry.winding_number(SV, SF, P.reshape(-1, 3)).reshape(shape) > 0.5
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


def _rot(axis, deg):
    a = np.deg2rad(deg)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def test_ear_region_in_a_target_frame():
    """The target (head + ear sphere) in another frame and unit (x10, rotated, shifted):
    its level set there; the region comes back in the canonical frame, closed, where the
    ear is and nowhere else, its volume close to the ear's part outside the head."""
    SV, SF = ellipsoid((0.1, 0.12, 0.08), 3)
    c = np.array([0.0, 0.0, 0.085])
    R = _rot([1, 2, 3], 40.0)
    T_c2t = np.eye(4)
    T_c2t[:3, :3] = 10.0 * R
    T_c2t[:3, 3] = [5.0, -2.0, 1.0]
    T_t2c = np.linalg.inv(T_c2t)
    h = 0.04                            # target units (4 mm canonical)
    lo_t = (np.array([-0.16, -0.16, -0.16]) * 10.0 * np.sqrt(3)) + T_c2t[:3, 3]
    shape = tuple(int(v) for v in np.ceil((2 * np.abs(lo_t - T_c2t[:3, 3])) / h) + 1)
    P = core.grid_points(lo_t, h, shape)
    Pc = P.reshape(-1, 3) @ T_t2c[:3, :3].T + T_t2c[:3, 3]
    head = geometry.winding_number(SV, SF, Pc) > 0.5
    d_ear = np.linalg.norm(Pc - c, axis=1) - 0.02
    phi = np.where(head | (d_ear < 0), -1.0, 1.0).reshape(shape)   # sign is all it uses
    boxes = {"right": (np.array([-0.03, -0.03, 0.05]), np.array([0.03, 0.03, 0.12])),
             "left": (np.array([-0.03, -0.03, -0.12]), np.array([0.03, 0.03, -0.05]))}
    r = core.ear_region(phi, lo_t, h, T_t2c, SV, SF, boxes, grow=0)
    assert r.per_box["left"]["nodes"] == 0 and r.per_box["right"]["nodes"] > 0
    import trimesh
    s = trimesh.Trimesh(r.V, r.F, process=False)
    assert s.is_watertight and s.volume > 0
    assert np.linalg.norm(r.V.mean(0) - np.array([0, 0, 0.09])) < 0.01
    # the ear sphere outside the ellipsoid (Monte Carlo on a fine sample)
    rng = np.random.default_rng(0)
    Q = c + rng.uniform(-0.02, 0.02, (20000, 3))
    Q = Q[np.linalg.norm(Q - c, axis=1) < 0.02]
    out = geometry.winding_number(SV, SF, Q) < 0.5
    want = (4 / 3) * np.pi * 0.02 ** 3 * out.mean()
    assert 0.5 * want < s.volume < 1.6 * want
    # grown into the skin: overlaps it, still one closed surface per box
    g = core.ear_region(phi, lo_t, h, T_t2c, SV, SF, boxes, grow=1)
    assert trimesh.Trimesh(g.V, g.F, process=False).is_watertight
    assert (geometry.winding_number(SV, SF, g.V) > 0.5).any() and g.per_box["right"]["volume_m3"] > s.volume
