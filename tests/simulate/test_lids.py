"""The lid muscles move the lid margins (tasks/simulation/simulate/lids.py,
``task.lid_targets``, ``core.PointTargets``): a tiny face made in code, a flat flesh slab
with a slit (the fissure) in front of a sphere (the eyeball), its border held. Closing
(palpebral orbicularis) must shut the slit along its whole length, opening (levator)
must widen it, no activation must move nothing."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.geometry import TET_FACES
from anatomorph.tasks.simulation.metrics import visible_eyeball_fraction
from anatomorph.tasks.simulation.simulate import core
from anatomorph.tasks.simulation.simulate import task as st
from anatomorph.tasks.simulation.simulate.lids import CLOSED_GAP_M, MEET, OPEN_LIFT, lid_margins
from tests.conftest import make_icosphere
from tests.simulate._block import block

R = 0.012              # eyeball radius
Z0 = -0.03             # the subject's left eye (canonical -z)
HALF, CELL = 0.018, 0.0015
SLIT_H, SLIT_W = 0.006, 0.018
NAMES = ["orbicularis_oculi_palpebral_left", "levator_palpebrae_superioris_left"]
JOINT = {"condyle_left": [0.0, 0.0, -1.0], "condyle_right": [0.0, 0.0, 1.0], "axis": [0.0, 0.0, 1.0]}


def _face():
    """Slab x in [R + 0.5 mm, R + 3.5 mm], y and z within 18 mm of the eye's axis, minus
    the slit |y| < 3 mm, |z - Z0| < 9 mm; the skin is its boundary (skin vertex i = node
    i); the slab's rim is held (the cranium)."""
    n = int(round(2 * HALF / CELL))
    TV, TT = block(2, n, n, size=(0.003, 2 * HALF, 2 * HALF))
    TV = TV + [R + 5e-4, -HALF, Z0 - HALF]
    C = TV[TT].mean(1)
    keep = ~((np.abs(C[:, 1]) < SLIT_H / 2) & (np.abs(C[:, 2] - Z0) < SLIT_W / 2))
    TT = TT[keep]
    used = np.unique(TT)
    remap = -np.ones(len(TV), np.int64)
    remap[used] = np.arange(len(used))
    TV, TT = TV[used], remap[TT]
    f = TT[:, TET_FACES].reshape(-1, 3)
    key = np.sort(f, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    SF = f[cnt[inv.ravel()] == 1]  # boundary faces, outward
    rim = np.flatnonzero((np.abs(TV[:, 1]) > HALF - 1e-9) | (np.abs(TV[:, 2] - Z0) > HALF - 1e-9))
    A = {"TV": TV, "TT": TT, "bone_nodes": rim, "bone_id": np.zeros(len(rim), np.int64)}
    t = len(TT)
    E = {"muscle_id": -np.ones((t, 1), np.int64), "weight": np.zeros((t, 1)), "fibre": np.zeros((t, 1, 3)),
         "skin_tri": np.repeat(np.arange(len(TV))[:, None], 3, 1),
         "skin_tri_bary": np.tile([1.0, 0.0, 0.0], (len(TV), 1))}
    EV, EF = make_icosphere(3, radius=R, center=(0.0, 0.0, Z0))
    return A, E, SF, (EV, EF)


def _run(acts, *, lids=True):
    A, E, SF, eye = _face()
    res, Us, _, _, _ = st.run(A, E, NAMES, JOINT, A["TV"], activations=acts, jaw_deg=0.0, tol=1e-7,
                              max_iter=40, fix_neck=False, material=core.Material(), eyes=[eye],
                              skin_F=SF if lids else None)
    assert res.report["converged"] and res.report["n_inverted"] == 0
    frac = visible_eyeball_fraction(*eye, A["TV"] + Us, SF, [1.0, 0.0, 0.0])["fraction"]
    return res, Us, frac


def test_margins_of_a_slit_and_their_displacements():
    A, E, SF, (EV, EF) = _face()
    m = lid_margins(A["TV"], SF, EV, EF, front=[1, 0, 0], up=[0, 1, 0])
    P = A["TV"][m["vid"]]
    assert m["upper"].sum() > 5 and (~m["upper"]).sum() > 5
    # the margin points lie on the slit's edges, on the front face
    np.testing.assert_allclose(np.abs(P[:, 1]), SLIT_H / 2, atol=1e-9)
    assert (P[m["upper"], 1] > 0).all() and (P[~m["upper"], 1] < 0).all()
    assert (np.abs(P[:, 2] - Z0) <= SLIT_W / 2 + 1e-9).all()
    # closing: along up only, to the meeting height MEET of the way up the slit, less
    # half the closed gap on either side
    assert not m["close"][:, [0, 2]].any()
    meet = -SLIT_H / 2 + MEET * SLIT_H
    cell = 2 * R / 96
    side = np.where(m["upper"], 0.5, -0.5) * CLOSED_GAP_M
    np.testing.assert_allclose(P[:, 1] + m["close"][:, 1], meet + side, atol=cell)
    assert (m["close"][m["upper"], 1] < 0).all() and (m["close"][~m["upper"], 1] > 0).all()
    # no gap asked: both lids go to the meeting height itself
    m0 = lid_margins(A["TV"], SF, EV, EF, front=[1, 0, 0], up=[0, 1, 0], gap_m=0.0)
    np.testing.assert_allclose(A["TV"][m0["vid"], 1] + m0["close"][:, 1], meet, atol=cell)
    # opening: the upper lid rises by OPEN_LIFT of the slit's height, the lower one stays
    np.testing.assert_allclose(m["open"][m["upper"], 1], OPEN_LIFT * SLIT_H, atol=cell)
    assert not m["open"][~m["upper"]].any()
    # a skin without a slit in front of the eye: no fissure, no margins, nothing to move
    plane = np.array([[R + 1e-3, -0.05, Z0 - 0.05], [R + 1e-3, 0.05, Z0 - 0.05],
                      [R + 1e-3, 0.05, Z0 + 0.05], [R + 1e-3, -0.05, Z0 + 0.05]])
    shut = lid_margins(plane, np.array([[0, 1, 2], [0, 2, 3]]), EV, EF, front=[1, 0, 0], up=[0, 1, 0])
    assert len(shut["vid"]) == 0 and shut["close"].shape == (0, 3)


@pytest.mark.slow
def test_closing_shuts_the_slit_opening_widens_it_rest_stays():
    _, U0, f0 = _run({})
    assert not U0.any()
    assert f0 == pytest.approx(SLIT_H * SLIT_W / (np.pi * R ** 2), abs=0.03)
    res, _, f_closed = _run({"orbicularis_oculi_palpebral": 1.0})
    assert f_closed <= 0.02, f_closed
    assert res.report["lid_margins"]["left"]["closing"] == 1.0
    _, _, f_open = _run({"levator_palpebrae_superioris": 1.0})
    assert f_open > f0 + 0.015, (f_open, f0)
    # the same closing without the margin targets (only the muscles, here none in the
    # slab): the slit stays as it was
    _, U_no, f_no = _run({"orbicularis_oculi_palpebral": 1.0}, lids=False)
    assert not U_no.any() and f_no == pytest.approx(f0)


def test_point_targets_gradient_and_hessian_match_finite_differences():
    TV, TT = block(2, 2, 2, size=(0.01, 0.01, 0.01))
    mu = core.lame(core.Material())[0]
    rng = np.random.default_rng(1)
    faces = np.sort(TT[:5][:, TET_FACES[0]], axis=1)          # three nodes of one tet's face
    apart = np.array([[0, len(TV) - 1, 5]])                   # three nodes of no common tet
    nodes = np.vstack([faces, apart])
    bary = rng.dirichlet(np.ones(3), len(nodes))
    D = 1e-3 * rng.standard_normal((len(nodes), 3))
    pt = core.PointTargets(nodes, bary, D, TV, TT, mu).at_load(0.7)
    assert (pt.face_tet[:5] >= 0).all() and pt.face_tet[5] == -1
    X = TV + 1e-4 * rng.standard_normal(TV.shape)
    E, g, Ke, _ = pt.add(X, 0.0, np.zeros_like(X), np.zeros((len(TT), 12, 12)), None)
    x = np.einsum("kj,kji->ki", bary, X[nodes])
    r = x - (pt.rest + 0.7 * D)
    assert E == pytest.approx(0.5 * pt.k * (r * r).sum())
    h = 1e-7
    for i, k in ((nodes[0, 1], 2), (nodes[5, 2], 0)):
        Xp, Xm = X.copy(), X.copy()
        Xp[i, k] += h
        Xm[i, k] -= h
        fd = (pt.add(Xp, 0.0, None, None, None, need_grad=False, need_hess=False)[0]
              - pt.add(Xm, 0.0, None, None, None, need_grad=False, need_hess=False)[0]) / (2 * h)
        assert fd == pytest.approx(g[i, k], rel=1e-5)
    # the Hessian of a point on a face: k b_j b_l on the coupled blocks of its tet
    t = pt.face_tet[0]
    a, b = pt.face_slot[0, 0], pt.face_slot[0, 1]
    own = np.zeros((len(TT), 12, 12))
    one = core.PointTargets(nodes[:1], bary[:1], D[:1], TV, TT, mu)
    one.add(X, 0.0, None, own, None, need_grad=False)
    assert own[t, 3 * a, 3 * b] == pytest.approx(one.k * bary[0, 0] * bary[0, 1])
    assert np.linalg.eigvalsh(own[t]).min() > -1e-9 * one.k
