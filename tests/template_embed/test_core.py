"""Muscle embedding in tets and the skin binding: analytic oracles on
a tet block and box-shaped B-spline solids."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.template.embed import core
from anatomorph.tasks.template.muscles.core import Muscle
from tests.simulate._block import block


def _box_muscle(lo, hi, axis=0, name="box", n=(3, 2, 2)):
    """A trilinear-in-u,v,w box solid from lo to hi whose u axis is ``axis``."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    axes = [axis] + [a for a in range(3) if a != axis]
    g = [np.linspace(0, 1, k) for k in n]
    U, V, W = np.meshgrid(*g, indexing="ij")
    P = np.zeros(U.shape + (3,))
    for t, a in zip((U, V, W), axes):
        P[..., a] = lo[a] + t * (hi[a] - lo[a])
    return Muscle(name=name, side="midline", shape="linear", lattice=P, degree=(1, 1, 1),
                  periodic_u=False, table=name)


@pytest.fixture(scope="module")
def cube():
    return block(4, 4, 4, size=(0.04, 0.04, 0.04))  # 10 mm cells


def test_json_roundtrip():
    m = _box_muscle([0, 0, 0], [0.01, 0.02, 0.03], axis=1, name="x_left")
    m2 = core.muscles_from_json({"muscles": [m.to_json()]})[0]
    assert m2.name == m.name and m2.degree == m.degree and not m2.periodic_u
    np.testing.assert_array_equal(m2.lattice, m.lattice)
    with pytest.raises(MeshError):
        core.muscles_from_json({"muscles": [dict(m.to_json(), control_points=[[1, 2, 3]])]})


def test_sample_volume_and_fibre_of_a_box():
    m = _box_muscle([0, 0, 0], [0.03, 0.01, 0.004], axis=0)
    P, vol, fib = core.sample_muscle(m, spacing=1e-3)
    assert vol.sum() == pytest.approx(0.03 * 0.01 * 0.004, rel=1e-12)
    np.testing.assert_allclose(fib, np.tile([1.0, 0, 0], (len(fib), 1)), atol=1e-12)
    assert P.min(0) == pytest.approx([0.0005, 0.0005, 0.0005]) and len(P) == 30 * 10 * 4


def test_box_aligned_with_cells_fills_them(cube):
    TV, TT = cube
    # exactly the cells [10, 30] x [10, 30] x [10, 20] mm, fibre along y
    m = _box_muscle([0.01, 0.01, 0.01], [0.03, 0.03, 0.02], axis=1)
    arr, st = core.embed_muscles(TV, TT, [m], spacing=1e-3)
    c = TV[TT].mean(1)
    inside = ((c > [0.01, 0.01, 0.01]) & (c < [0.03, 0.03, 0.02])).all(1)
    assert st["box"]["tets"] == inside.sum() == 4 * 6
    assert st["box"]["inside_frac"] == pytest.approx(1.0)
    np.testing.assert_allclose(arr["weight"][inside, 0], 1.0, atol=0.2)  # point sampling of each tet
    assert arr["weight"][inside, 0].mean() == pytest.approx(1.0, abs=0.05)
    assert (arr["muscle_id"][~inside, 0] == -1).all() and (arr["muscle_id"][inside, 0] == 0).all()
    np.testing.assert_allclose(arr["fibre"][inside, 0], np.tile([0, 1.0, 0], (inside.sum(), 1)), atol=1e-12)
    # embedded volume = box volume (the per-tet weights are clipped at 1, their sum is
    # within the point-sampling error)
    assert st["box"]["embedded_volume_m3"] == pytest.approx(0.02 * 0.02 * 0.01, rel=1e-9)
    tv = np.abs(np.einsum("ij,ij->i", TV[TT[:, 1]] - TV[TT[:, 0]],
                          np.cross(TV[TT[:, 2]] - TV[TT[:, 0]], TV[TT[:, 3]] - TV[TT[:, 0]]))) / 6
    assert (arr["weight"][:, 0] * tv).sum() == pytest.approx(0.02 * 0.02 * 0.01, rel=0.08)


def test_partly_outside_and_two_muscles_per_tet(cube):
    TV, TT = cube
    a = _box_muscle([0.03, 0.0, 0.0], [0.05, 0.01, 0.01], axis=0, name="a")   # half outside
    b = _box_muscle([0.03, 0.0, 0.0], [0.04, 0.01, 0.005], axis=2, name="b")  # overlaps a
    arr, st = core.embed_muscles(TV, TT, [a, b], spacing=1e-3, max_per_tet=2)
    assert st["a"]["inside_frac"] == pytest.approx(0.5, abs=0.03)
    assert st["b"]["inside_frac"] == pytest.approx(1.0)
    both = (arr["muscle_id"] >= 0).all(1)
    assert both.any()
    # the heavier muscle first; the slots of one tet never exceed the tet
    assert (arr["weight"][:, 0] >= arr["weight"][:, 1]).all()
    assert (arr["weight"].sum(1) <= 1.0 + 1e-12).all()
    fb = arr["fibre"][arr["muscle_id"] == 1]
    np.testing.assert_allclose(np.abs(fb), np.tile([0, 0, 1.0], (len(fb), 1)), atol=1e-12)


def test_no_muscle_in_the_mesh(cube):
    TV, TT = cube
    m = _box_muscle([0.1, 0.1, 0.1], [0.11, 0.11, 0.11], name="away")
    arr, st = core.embed_muscles(TV, TT, [m])
    assert st["away"]["tets"] == 0 and (arr["muscle_id"] == -1).all()


def test_bind_surface_reproduces_surface_points(cube):
    from anatomorph.tasks.tetmesh import boundary_faces

    TV, TT = cube
    BF, _, _ = boundary_faces(TT)
    rng = np.random.default_rng(3)
    # points on the top face (z = 0.04) and on the x = 0 face, with outward normals
    P = np.c_[rng.random((20, 2)) * 0.04, np.full(20, 0.04)]
    Q = np.c_[np.zeros(20), rng.random((20, 2)) * 0.04]
    pts = np.r_[P, Q]
    N = np.r_[np.tile([0, 0, 1.0], (20, 1)), np.tile([-1.0, 0, 0], (20, 1))]
    tri, bary, dist, n_re = core.bind_surface(TV, BF, pts, VN=N)
    np.testing.assert_allclose(np.einsum("pk,pkj->pj", bary, TV[tri]), pts, atol=1e-12)
    assert dist.max() < 1e-12 and np.allclose(bary.sum(1), 1)
    # a displacement field that is affine is carried exactly to the bound points
    A = np.array([[1.0, 0.1, 0], [0, 1.1, 0], [0.05, 0, 0.9]])
    U = TV @ A.T - TV
    np.testing.assert_allclose(np.einsum("pk,pkj->pj", bary, U[tri]), pts @ A.T - pts, atol=1e-12)


def test_bind_surface_prefers_faces_facing_the_point():
    """Two parallel sheets 1 mm apart (lips): a point on the lower side of the upper sheet
    with a downward normal binds to the upper sheet's lower face, not the lower sheet."""
    TV, TT = block(2, 2, 1, size=(0.02, 0.02, 0.004))
    TV2 = TV + [0, 0, 0.005]
    from anatomorph.tasks.tetmesh import boundary_faces

    TVa = np.r_[TV, TV2]
    TTa = np.r_[TT, TT + len(TV)]
    BF, _, _ = boundary_faces(TTa)
    # nearer the lower sheet's top (z = 4 mm) than the upper sheet's bottom (5 mm), but
    # with the upper sheet's bottom normal
    p = np.array([[0.01, 0.01, 0.0042]])
    tri, bary, dist, n_re = core.bind_surface(TVa, BF, p, VN=np.array([[0, 0, -1.0]]))
    assert n_re == 1
    assert np.allclose(TVa[tri][0, :, 2], 0.005)


# ------------------------------------------------------------------ mirror symmetry
def _mirrored_block():
    """A block z in [0, 20] mm and its mirror image z in [-20, 0] mm sharing the z = 0
    nodes: exactly mirror symmetric tets (``tmirror``, ``tet_mirror``), as template_tets
    makes them."""
    TV, TT = block(4, 4, 2, size=(0.04, 0.04, 0.02))
    nh, th = len(TV), len(TT)
    on = TV[:, 2] == 0.0
    off = np.flatnonzero(~on)
    mid = np.arange(nh)
    mid[off] = nh + np.arange(len(off))
    TVf = np.r_[TV, TV[off] * [1, 1, -1]]
    TTf = np.r_[TT, mid[TT][:, [0, 1, 3, 2]]]
    tmirror = np.r_[mid, off]
    tet_mirror = np.r_[np.arange(th) + th, np.arange(th)]
    assert np.array_equal(TVf[tmirror], TVf * [1, 1, -1])
    return TVf, TTf, tmirror, tet_mirror


def _mirror_muscle(m, name):
    return Muscle(name=name, side="right", shape=m.shape, lattice=m.lattice * [1, 1, -1],
                  degree=m.degree, periodic_u=m.periodic_u, table=m.table)


def test_muscle_mirror_names():
    mm = core.muscle_mirror(["a_left", "procerus", "a_right", "b_left"])
    assert mm.tolist() == [2, 1, 0, 3]


def test_embedding_is_exactly_mirrored_on_mirrored_tets():
    TV, TT, tmirror, tet_mirror = _mirrored_block()
    left = _box_muscle([0.003, 0.004, 0.002], [0.031, 0.027, 0.013], axis=0, name="m_left")
    right = _mirror_muscle(left, "m_right")
    # a midline muscle across z = 0 with its fibres along z (mirror fibre: -z)
    mid = _box_muscle([0.012, 0.013, -0.011], [0.027, 0.029, 0.011], axis=2, name="mid")
    ms = [left, right, mid]
    raw, _ = core.embed_muscles(TV, TT, ms, spacing=1e-3)
    arr, st = core.embed_muscles(TV, TT, ms, spacing=1e-3, tet_mirror=tet_mirror)
    assert st["_mirror"]["symmetrized"]
    mm = core.muscle_mirror([m.name for m in ms])
    ids = arr["muscle_id"]
    mirrored_ids = np.where(ids[tet_mirror] >= 0, mm[np.maximum(ids[tet_mirror], 0)], -1)
    assert np.array_equal(mirrored_ids, ids)
    assert np.array_equal(arr["weight"][tet_mirror], arr["weight"])
    on = ids >= 0
    f, fm = arr["fibre"], arr["fibre"][tet_mirror] * [1, 1, -1]
    s = np.sign(np.einsum("tkj,tkj->tk", f, fm))
    assert (s[on] != 0).all() and np.array_equal((fm * s[..., None])[on], f[on])
    # the symmetrized embedding is the raw one where that was already symmetric
    same = on & (raw["muscle_id"] == ids)
    assert same.sum() >= 0.9 * on.sum()
    np.testing.assert_allclose(arr["weight"][same], raw["weight"][same], atol=0.1)
    np.testing.assert_allclose(np.abs(np.einsum("tkj,tkj->tk", arr["fibre"], raw["fibre"]))[same], 1.0,
                               atol=1e-9)
    with pytest.raises(MeshError):
        core.embed_muscles(TV, TT, ms, tet_mirror=tet_mirror[:-1])


def test_mirror_binding_of_a_symmetric_surface():
    from anatomorph.tasks.tetmesh import boundary_faces, exact_mirror_map

    TV, TT, tmirror, _ = _mirrored_block()
    BF, _, _ = boundary_faces(TT)
    rng = np.random.default_rng(5)
    # points on the y = 0.04 side face, exactly symmetric, some on z = 0
    h = np.c_[rng.random((15, 1)) * 0.04, np.full(15, 0.04), rng.random((15, 1)) * 0.02]
    z0 = np.c_[rng.random((5, 1)) * 0.04, np.full(5, 0.04), np.zeros(5)]
    P = np.r_[h, h * [1, 1, -1], z0]
    N = np.tile([0, 1.0, 0], (len(P), 1))
    tri, bary, dist, _ = core.bind_surface(TV, BF, P, VN=N)
    tri2, bary2, dist2, n = core.mirror_binding(tri, bary, dist, P, TV, tmirror, BF)
    vmap = exact_mirror_map(P)
    neg = P[:, 2] < 0
    assert n >= neg.sum()
    assert np.array_equal(tri2[neg], tmirror[tri2[vmap[neg]]]) and np.array_equal(bary2[neg], bary2[vmap[neg]])
    # points still reproduced; those on z = 0 from nodes on z = 0 only
    np.testing.assert_allclose(np.einsum("pk,pkj->pj", bary2, TV[tri2]), P, atol=1e-12)
    m0 = P[:, 2] == 0
    assert (TV[tri2[m0]][..., 2][bary2[m0] > 0] == 0).all()
    # an asymmetric surface is left as it is
    Q = P + [0, 0, 1e-4]
    t3, b3, d3, n3 = core.mirror_binding(tri, bary, dist, Q, TV, tmirror)
    assert n3 == -1 and np.array_equal(t3, tri)
