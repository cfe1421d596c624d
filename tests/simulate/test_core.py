"""Quasistatic muscle simulation core: analytic oracles on a small tet block."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.simulation.simulate import core
from tests.simulate._block import block

L = 0.04


@pytest.fixture(scope="module")
def beam():
    return block(8, 2, 2, size=(L, 0.01, 0.01))


def _fibres(TT, d=(1.0, 0, 0), w=1.0, a=0.0):
    t = len(TT)
    fib = np.tile(np.asarray(d, float), (t, 1, 1))
    return fib, np.full((t, 1), w), np.full((t, 1), a)


def test_energy_derivatives_match_finite_differences():
    TV, TT = block(2, 1, 1)
    rng = np.random.default_rng(0)
    X = TV + 0.002 * rng.standard_normal(TV.shape)
    G, vol = core.rest_geometry(TV, TT)
    mu, lam = core.lame(core.Material())
    fib = rng.standard_normal((len(TT), 1, 3))
    fib /= np.linalg.norm(fib, axis=2, keepdims=True)
    w, tg, kf = np.full((len(TT), 1), 0.5), np.full((len(TT), 1), 0.8), 2e5
    E, g, Ke, _ = core.energy_grad_hess(X, TT, G, vol, mu, lam, fib, w, tg, kf)
    h = 1e-7
    gfd = np.zeros_like(X)
    for i in range(len(X)):
        for j in range(3):
            Xp, Xm = X.copy(), X.copy()
            Xp[i, j] += h
            Xm[i, j] -= h
            gfd[i, j] = (core.energy_grad_hess(Xp, TT, G, vol, mu, lam, fib, w, tg, kf, need_hess=False)[0]
                         - core.energy_grad_hess(Xm, TT, G, vol, mu, lam, fib, w, tg, kf, need_hess=False)[0]) / (2 * h)
    np.testing.assert_allclose(g, gfd, atol=1e-6 * np.abs(g).max())
    # element Hessians are symmetric positive semi-definite (projected)
    np.testing.assert_allclose(Ke, Ke.transpose(0, 2, 1), atol=1e-9 * np.abs(Ke).max())
    assert np.linalg.eigvalsh(Ke).min() > -1e-9 * np.abs(Ke).max()


def test_barrier_derivatives_match_finite_differences():
    """The inversion barrier (active below J = J_b): energy, gradient and exact Hessian
    against central differences on a strongly compressed block; zero above J_b."""
    TV, TT = block(1, 1, 1)
    G, vol = core.rest_geometry(TV, TT)
    mu, lam = core.lame(core.Material())
    X = TV * [1.0, 1.0, 0.06] + 1e-4 * np.random.default_rng(1).standard_normal(TV.shape)
    bar = (0.1, lam)
    E0, _, _, J = core.energy_grad_hess(X, TT, G, vol, mu, lam)
    E, g, Ke, _ = core.energy_grad_hess(X, TT, G, vol, mu, lam, barrier=bar, project=False)
    assert (J < 0.1).all() and E > E0
    h = 1e-8
    x = X.ravel()
    f = lambda y: core.energy_grad_hess(y.reshape(-1, 3), TT, G, vol, mu, lam, barrier=bar,  # noqa: E731
                                        need_hess=False)
    gfd = np.array([(f(x + h * e)[0] - f(x - h * e)[0]) / (2 * h) for e in np.eye(len(x))])
    np.testing.assert_allclose(g.ravel(), gfd, rtol=1e-4, atol=1e-6 * np.abs(gfd).max())
    # Hessian of one element against differences of the gradient
    t = 0
    dof = (3 * TT[t][:, None] + np.arange(3)).ravel()
    Hfd = np.zeros((12, 12))
    for c, d_ in enumerate(dof):
        e = np.zeros_like(x); e[d_] = 1e-9
        gp = core.energy_grad_hess((x + e).reshape(-1, 3), TT[t:t + 1], G[t:t + 1], vol[t:t + 1], mu,
                                   lam, barrier=bar, need_hess=False)[1].ravel()
        gm = core.energy_grad_hess((x - e).reshape(-1, 3), TT[t:t + 1], G[t:t + 1], vol[t:t + 1], mu,
                                   lam, barrier=bar, need_hess=False)[1].ravel()
        Hfd[:, c] = (gp - gm)[dof] / 2e-9
    np.testing.assert_allclose(Ke[t], Hfd, rtol=1e-4, atol=1e-5 * np.abs(Hfd).max())
    # no effect where every J >= J_b
    Y = TV * [1.0, 1.0, 0.5]
    a = core.energy_grad_hess(Y, TT, G, vol, mu, lam)
    b = core.energy_grad_hess(Y, TT, G, vol, mu, lam, barrier=bar)
    assert a[0] == b[0] and np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])


def test_zero_activation_zero_displacement(beam):
    TV, TT = beam
    fixed = np.flatnonzero(TV[:, 0] < 1e-9)
    fib, w, a = _fibres(TT)
    r = core.solve(TV, TT, fixed_nodes=fixed, fib=fib, fib_w=w, fib_act=a)
    assert np.abs(r.X - TV).max() == 0.0
    assert r.report["converged"] and r.report["n_inverted"] == 0


def test_fibre_aligned_block_contracts_along_its_fibre(beam):
    TV, TT = beam
    fixed = np.flatnonzero(TV[:, 0] < 1e-9)
    fib, w, a = _fibres(TT, a=1.0)
    mat = core.Material(fibre_pa=1e6, max_contraction=0.3)
    r = core.solve(TV, TT, fixed_nodes=fixed, fib=fib, fib_w=w, fib_act=a, material=mat)
    assert r.report["converged"] and r.report["rel_residual"] <= 1e-6
    assert r.report["n_inverted"] == 0
    tip = TV[:, 0] > L - 1e-9
    shortening = 1 - r.X[tip, 0].mean() / L
    # towards the 30 % target, held back a little by the flesh
    assert 0.2 < shortening < 0.3
    # little net sideways motion (fibres along x; the Kuhn tets are not symmetric)
    assert abs(r.X[tip, 1:].mean(0) - TV[tip, 1:].mean(0)).max() < 0.05 * 0.01
    # half activation contracts less
    r2 = core.solve(TV, TT, fixed_nodes=fixed, fib=fib, fib_w=w, fib_act=a * 0.5, material=mat)
    s2 = 1 - r2.X[tip, 0].mean() / L
    assert 0.3 * shortening < s2 < 0.7 * shortening


def test_fibre_across_does_not_shorten_the_beam(beam):
    TV, TT = beam
    fixed = np.flatnonzero(TV[:, 0] < 1e-9)
    fib, w, a = _fibres(TT, d=(0, 1.0, 0), a=1.0)
    r = core.solve(TV, TT, fixed_nodes=fixed, fib=fib, fib_w=w, fib_act=a)
    tip = TV[:, 0] > L - 1e-9
    width = r.X[tip, 1].max() - r.X[tip, 1].min()
    assert width < 0.01 * 0.8                          # thinner along the fibre (y)
    assert abs(r.X[tip, 0].mean() - L) < 0.2 * L  # far less change of length than 30 %


def test_patch_test_affine_dirichlet_is_reproduced():
    """Boundary nodes moved by an affine map: the equilibrium is that affine map (any
    hyperelastic material: homogeneous F is in equilibrium)."""
    TV, TT = block(3, 3, 3, size=(0.02, 0.02, 0.02))
    A = np.array([[1.05, 0.02, 0.0], [0.01, 0.97, 0.03], [0.0, -0.02, 1.02]])
    bnd = np.flatnonzero((np.isclose(TV, 0) | np.isclose(TV, 0.02)).any(1))
    # impose the affine map through the "jaw" mechanism is rotation-only, so use fixed
    # nodes on a pre-deformed rest state instead: solve with TV' = affine(TV) on the
    # boundary by a solve whose rest is TV and whose Dirichlet moves come from jaw=0 ...
    # here: start X = affine at the boundary, free interior, minimise directly.
    G, vol = core.rest_geometry(TV, TT)
    mu, lam = core.lame(core.Material())
    free = np.ones(len(TV), bool)
    free[bnd] = False
    X = TV.copy()
    X[bnd] = TV[bnd] @ A.T
    asm = core._Assembler(TT, len(TV), free)
    lin = core._LinearSolver("splu", TV[free])
    E, g, Ke, J = core.energy_grad_hess(X, TT, G, vol, mu, lam)
    r0 = np.linalg.norm(g[free])
    X, info = core._newton(X, TT, G, vol, mu, lam, None, None, None, 0.0, free, asm,
                           r_ref=max(r0, 1e-12), tol=1e-10, max_iter=30, lin=lin, log=None)
    np.testing.assert_allclose(X, TV @ A.T, atol=1e-9)


def test_rigid_rotation_of_all_nodes_is_exact():
    """The whole boundary on the 'jaw': the free interior follows the rotation exactly
    (a rigid motion has no stress)."""
    TV, TT = block(3, 3, 3, size=(0.02, 0.02, 0.02))
    bnd = np.flatnonzero((np.isclose(TV, 0) | np.isclose(TV, 0.02)).any(1))
    fixed = np.array([0])
    jaw = bnd[bnd != 0]
    # node 0 on the axis so the rotation keeps it fixed
    p0, ax = TV[0], np.array([0.0, 0.0, 1.0])
    r = core.solve(TV, TT, fixed_nodes=fixed, jaw_nodes=jaw, jaw_point=p0, jaw_axis=ax, jaw_deg=12.0)
    R = core.rotation_about_axis(ax, -np.radians(12.0))
    np.testing.assert_allclose(r.X, (TV - p0) @ R.T + p0, atol=1e-9)


def test_jaw_rotation_converges_without_inversion(beam):
    TV, TT = beam
    fixed = np.flatnonzero(TV[:, 0] < 1e-9)
    jaw = np.flatnonzero(TV[:, 0] > L - 1e-9)
    p0, ax = np.array([0.0, 0.005, 0.005]), np.array([0, 0, 1.0])
    r = core.solve(TV, TT, fixed_nodes=fixed, jaw_nodes=jaw, jaw_point=p0, jaw_axis=ax, jaw_deg=20.0)
    assert r.report["converged"] and r.report["n_inverted"] == 0
    assert len(r.report["load_steps"]) == 4  # 5 degrees per load step (no halving needed)
    # the jaw nodes are exactly rotated by the angle about the axis
    R = core.rotation_about_axis(ax, -np.radians(20.0))
    np.testing.assert_allclose(r.X[jaw], (TV[jaw] - p0) @ R.T + p0, atol=1e-12)
    np.testing.assert_array_equal(r.X[fixed], TV[fixed])


def test_amg_and_splu_agree(beam):
    TV, TT = beam
    fixed = np.flatnonzero(TV[:, 0] < 1e-9)
    fib, w, a = _fibres(TT, d=(1.0, 0.3, 0.0), a=0.8)
    fib /= np.linalg.norm(fib, axis=2, keepdims=True)
    r1 = core.solve(TV, TT, fixed_nodes=fixed, fib=fib, fib_w=w, fib_act=a, method="splu")
    r2 = core.solve(TV, TT, fixed_nodes=fixed, fib=fib, fib_w=w, fib_act=a, method="amg")
    assert r2.report["converged"]
    np.testing.assert_allclose(r1.X, r2.X, atol=1e-5 * L)


def test_bad_inputs_raise():
    TV, TT = block(1, 1, 1)
    with pytest.raises(MeshError):
        core.solve(TV, TT, fixed_nodes=[])
    with pytest.raises(MeshError):
        core.solve(TV, TT[:, [1, 0, 2, 3]], fixed_nodes=[0])
    with pytest.raises(MeshError):
        core.solve(TV, TT, fixed_nodes=[0], jaw_nodes=[1], jaw_deg=5.0)

