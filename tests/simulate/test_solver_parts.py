"""The simulation's solver parts against plain references: the sparse assembly against
a dense sum of element matrices, the line search's energy-only evaluation against the
full one, on small tet blocks made in code."""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.simulation.simulate import core
from tests.simulate._block import block


def _dense(TT, n, free, Ke):
    """The free-dof stiffness summed element by element into a dense matrix."""
    K = np.zeros((3 * n, 3 * n))
    for t, tet in enumerate(TT):
        dof = (3 * tet[:, None] + np.arange(3)).ravel()
        K[np.ix_(dof, dof)] += Ke[t]
    fd = np.flatnonzero(np.repeat(free, 3))
    return K[np.ix_(fd, fd)]


def test_assembler_matches_dense_sum_with_fixed_nodes():
    TV, TT = block(3, 2, 2)
    rng = np.random.default_rng(3)
    free = rng.random(len(TV)) > 0.35
    free[0] = False  # at least one fixed node, whatever the draw
    Ke = rng.standard_normal((len(TT), 12, 12))
    asm = core._Assembler(TT, len(TV), free)
    K = asm.matrix(Ke)
    np.testing.assert_allclose(K.toarray(), _dense(TT, len(TV), free, Ke), rtol=0, atol=1e-12)
    assert K.has_sorted_indices
    assert np.array_equal(asm.free_dofs, np.flatnonzero(np.repeat(free, 3)))
    # the pattern is exactly the free node pairs sharing a tet, 9 entries each
    pairs = {(a, b) for tet in TT for a in tet for b in tet if free[a] and free[b]}
    assert asm.nnz == K.nnz == 9 * len(pairs)


def test_assembler_all_free_and_isolated_rows():
    """Every node free; and a free node no tet holds has an empty row (no crash)."""
    TV, TT = block(2, 1, 1)
    rng = np.random.default_rng(4)
    Ke = rng.standard_normal((len(TT), 12, 12))
    free = np.ones(len(TV) + 1, bool)  # one extra node no tet holds
    K = core._Assembler(TT, len(TV) + 1, free).matrix(Ke)
    np.testing.assert_allclose(K.toarray(), _dense(TT, len(TV) + 1, free, Ke), rtol=0, atol=1e-12)
    assert K.shape == (3 * len(free), 3 * len(free)) and K[-3:].nnz == 0


def test_energy_only_evaluation_equals_the_full_one():
    """The line search's energy (need_grad=False) is the very number the full evaluation
    gives, with fibres, barrier and stressed tets."""
    TV, TT = block(3, 2, 2)
    rng = np.random.default_rng(5)
    X = TV + 0.02 * rng.standard_normal(TV.shape) * (TV.max() - TV.min())
    G, vol = core.rest_geometry(TV, TT)
    mu, lam = core.lame(core.Material())
    t = len(TT)
    fib = rng.standard_normal((t, 2, 3))
    fib /= np.linalg.norm(fib, axis=2, keepdims=True)
    w = np.where(rng.random((t, 2)) > 0.3, rng.random((t, 2)), 0.0)
    tg = 1.0 - 0.3 * rng.random((t, 2))
    J = np.linalg.det(np.einsum("tai,taj->tij", X[TT], G))
    bar = (float(np.quantile(J, 0.5)), lam)  # half the tets under the barrier
    full = core.energy_grad_hess(X, TT, G, vol, mu, lam, fib, w, tg, 1e6, barrier=bar)
    only = core.energy_grad_hess(X, TT, G, vol, mu, lam, fib, w, tg, 1e6, barrier=bar,
                                 need_hess=False, need_grad=False)
    assert np.isfinite(full[0]) and only[0] == full[0]
    assert only[1] is None and only[2] is None
    # the gradient of the Hessian pass and of the gradient-only pass agree too
    grad = core.energy_grad_hess(X, TT, G, vol, mu, lam, fib, w, tg, 1e6, barrier=bar, need_hess=False)
    np.testing.assert_array_equal(grad[1], full[1])


def test_rest_hessian_needs_no_projection():
    """At rest (the first load step's predictor) every element Hessian is positive
    semi-definite with fibres at any activation and the barrier on: the clamp changes
    nothing but round-off, so the solver skips it there. Off rest it does change them."""
    TV, TT = block(3, 2, 2)
    rng = np.random.default_rng(6)
    G, vol = core.rest_geometry(TV, TT)
    mu, lam = core.lame(core.Material())
    t = len(TT)
    fib = rng.standard_normal((t, 2, 3))
    fib /= np.linalg.norm(fib, axis=2, keepdims=True)
    k = rng.random((t, 2)) * 1e6
    tg = 1.0 - 0.3 * rng.random((t, 2))  # every slot shortening, by up to c_max
    bar = (0.1, lam)
    kw = dict(barrier=bar)
    Kp = core.energy_grad_hess(TV, TT, G, vol, mu, lam, fib, k, tg, 1.0, **kw)[2]
    Ku = core.energy_grad_hess(TV, TT, G, vol, mu, lam, fib, k, tg, 1.0, project=False, **kw)[2]
    scale = np.abs(Ku).max()
    assert np.abs(Kp - Ku).max() <= 1e-10 * scale
    assert np.linalg.eigvalsh(Ku).min() >= -1e-10 * scale
    X = TV + 0.05 * rng.standard_normal(TV.shape) * (TV.max() - TV.min())
    Kp = core.energy_grad_hess(X, TT, G, vol, mu, lam, fib, k, tg, 1.0, **kw)[2]
    Ku = core.energy_grad_hess(X, TT, G, vol, mu, lam, fib, k, tg, 1.0, project=False, **kw)[2]
    assert np.abs(Kp - Ku).max() > 1e-3 * scale  # a stressed state: the clamp acts


def test_exact_hessian_first_reaches_the_clamped_policys_equilibrium(monkeypatch):
    """Newton trying the exact Hessian first at every iteration (the default) and the
    clamped-while-far policy (exact only below 1e-2 relative residual) take different
    paths and converge to the same state: a beam with a contracting oblique fibre in its
    upper half and its free end turned by 15 degrees in one load step."""
    TV, TT = block(6, 2, 2, size=(0.03, 0.01, 0.01))
    fixed = np.flatnonzero(TV[:, 0] < 1e-9)
    jaw = np.flatnonzero(TV[:, 0] > 0.03 - 1e-9)
    t = len(TT)
    fib = np.tile(np.array([1.0, 1.0, 0.0]) / np.sqrt(2), (t, 1, 1))
    act = np.where(TV[TT].mean(1)[:, 1] > 0.005, 1.0, 0.0)[:, None]
    kw = dict(fixed_nodes=fixed, jaw_nodes=jaw, jaw_point=np.array([0.0, 0.005, 0.005]),
              jaw_axis=np.array([0.0, 0.0, 1.0]), jaw_deg=15.0, max_step_deg=15.0, fib=fib,
              fib_w=np.ones((t, 1)), fib_act=act, tol=1e-9)
    new = core.solve(TV, TT, **kw)
    real = core._newton
    monkeypatch.setattr(core, "_newton", lambda *a, **k: real(*a, **dict(k, exact_below=1e-2)))
    old = core.solve(TV, TT, **kw)
    assert new.report["converged"] and old.report["converged"]
    assert new.report["n_inverted"] == 0 and np.abs(new.X - TV).max() > 5e-3  # a real load
    s_new, s_old = new.report["load_steps"][0], old.report["load_steps"][0]
    assert s_old["history"][1] > 1e-2 or s_old["history"][0] > 1e-2  # the old policy clamped
    assert s_new["exact_hessian_iterations"] > s_old["exact_hessian_iterations"]
    np.testing.assert_allclose(new.X, old.X, rtol=0, atol=1e-9)


def test_loose_intermediate_load_steps_reach_the_same_equilibrium(monkeypatch):
    """A jaw opening in several load steps: intermediate steps stopped at the loose
    ``_STEP_TOL`` and every step solved to ``tol`` end in the same state, the loose path
    with fewer Newton iterations; the last step is held to ``tol`` either way."""
    TV, TT = block(6, 2, 2, size=(0.03, 0.01, 0.01))
    fixed = np.flatnonzero(TV[:, 0] < 1e-9)
    jaw = np.flatnonzero(TV[:, 0] > 0.03 - 1e-9)
    t = len(TT)
    kw = dict(fixed_nodes=fixed, jaw_nodes=jaw, jaw_point=np.array([0.0, 0.005, 0.005]),
              jaw_axis=np.array([0.0, 0.0, 1.0]), jaw_deg=20.0, max_step_deg=5.0,
              fib=np.tile([1.0, 0.0, 0.0], (t, 1, 1)), fib_w=np.ones((t, 1)),
              fib_act=np.full((t, 1), 0.5), tol=1e-9)
    loose = core.solve(TV, TT, **kw)
    monkeypatch.setattr(core, "_STEP_TOL", 0.0)
    tight = core.solve(TV, TT, **kw)
    steps = loose.report["load_steps"]
    assert len(steps) == 4 and loose.report["converged"] and tight.report["converged"]
    assert all(s["rel_residual"] <= 1e-3 for s in steps[:-1])
    assert steps[-1]["rel_residual"] <= 1e-9
    assert any(s["rel_residual"] > 1e-9 for s in steps[:-1])  # the loose stop was used
    np.testing.assert_allclose(loose.X, tight.X, rtol=0, atol=1e-9)
    assert loose.report["newton_iterations"] < tight.report["newton_iterations"]
