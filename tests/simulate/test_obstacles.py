"""Rigid obstacles in the quasistatic solve (:class:`tasks.simulation.simulate.core.Obstacles`,
the eyeballs the lids slide on): a one-sided penalty keeps the nodes outside a closed
surface. Tiny cases made in code: a bilayer bar whose muscle half curls it up into a box
placed above its free end."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from anatomorph.tasks.simulation.simulate import core
from tests.simulate._block import block

L, H, W = 0.04, 0.01, 0.01


def _box(lo, hi):
    m = trimesh.creation.box(bounds=np.array([lo, hi], np.float64))
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _bar():
    """A bar along X clamped at X = 0, its upper half (Y > H/2) a muscle along X: at full
    activation the upper half shortens and the bar curls up (+Y)."""
    TV, TT = block(8, 2, 2, size=(L, H, W))
    fixed = np.flatnonzero(TV[:, 0] < 1e-9)
    C = TV[TT].mean(1)
    on = C[:, 1] > H / 2
    fib = np.zeros((len(TT), 1, 3))
    fib[on, 0, 0] = 1.0
    return TV, TT, fixed, fib, on.astype(float)[:, None]


def _solve(act, obstacles=None):
    TV, TT, fixed, fib, w = _bar()
    return core.solve(TV, TT, fixed_nodes=fixed, fib=fib, fib_w=w, fib_act=np.full_like(w, act),
                      tol=1e-7, max_iter=60, obstacles=obstacles)


#: a box 1 mm above the bar's top over its outer third
BOX = _box([0.025, H + 1e-3, -0.01], [0.06, H + 0.02, W + 0.01])


def _obstacles():
    TV, TT, _, _, _ = _bar()
    mu = core.lame(core.Material())[0]
    return core.Obstacles([BOX], [np.arange(len(TV))], TV, TT, mu)


def test_without_the_obstacle_the_bar_curls_into_the_box():
    r = _solve(1.0)
    assert r.report["converged"]
    assert r.X[:, 1].max() > H + 2e-3  # the free end rises past the box's underside


def test_the_box_stops_the_bar_and_it_still_moves():
    r = _solve(1.0, _obstacles())
    assert r.report["converged"] and r.report["n_inverted"] == 0
    inside = trimesh.Trimesh(*BOX, process=False).contains(r.X)
    assert not inside.any()
    assert r.report["load_steps"][-1]["obstacle_penetration_m"] < 5e-5
    TV = _bar()[0]
    tip = TV[:, 0] > L - 1e-9
    assert (r.X[tip, 1] - TV[tip, 1]).max() > 5e-4  # it rose up to the box, pressing on it
    # pressed against the box's underside: the top of the tip stops the clearance below it
    gap = _obstacles().gaps[0].max()
    assert 0 < gap < 1e-3
    assert r.X[:, 1].max() == pytest.approx(H + 1e-3 - gap, abs=5e-5)


def test_no_activation_no_motion_with_the_obstacle():
    r = _solve(0.0, _obstacles())
    assert np.abs(r.X - _bar()[0]).max() == 0.0


def test_penalty_gradient_matches_finite_differences():
    TV, TT, _, _, _ = _bar()
    ob = _obstacles()
    rng = np.random.default_rng(0)
    X = TV.copy()
    X[:, 1] += 2.5e-3 * (TV[:, 0] > 0.03)  # the outer nodes pushed into the box
    X += 1e-5 * rng.standard_normal(X.shape)
    g = np.zeros_like(X)
    E, g, _, _ = ob.add(X, 0.0, g, None, None, need_hess=False)
    assert E > 0
    i = int(np.argmax(np.linalg.norm(g, axis=1)))
    h = 1e-8
    for k in range(3):
        Xp, Xm = X.copy(), X.copy()
        Xp[i, k] += h
        Xm[i, k] -= h
        fd = (ob.add(Xp, 0.0, None, None, None, need_grad=False, need_hess=False)[0]
              - ob.add(Xm, 0.0, None, None, None, need_grad=False, need_hess=False)[0]) / (2 * h)
        assert fd == pytest.approx(g[i, k], rel=1e-4, abs=1e-9 * np.abs(g).max())


def test_a_node_inside_at_rest_is_left_out_and_a_near_one_feels_no_rest_force():
    TV, TT, _, _, _ = _bar()
    mu = core.lame(core.Material())[0]
    inner = _box([0.03, 0.004, -0.01], [0.05, 0.02, W + 0.01])  # holds some of the bar's nodes
    ob = core.Obstacles([inner], [np.arange(len(TV))], TV, TT, mu)
    held = (TV[:, 0] > 0.03) & (TV[:, 1] > 0.004)
    assert not np.isin(np.flatnonzero(held), ob.nodes[0]).any()
    E, g, _, _ = ob.add(TV, 0.0, np.zeros_like(TV), None, None, need_hess=False)
    assert E == 0.0 and not g.any()


def test_eye_obstacle_is_the_convex_hull_wound_outward():
    """A sphere with a notch cut in (a concave dent): the obstacle is its hull, whose
    signed distance is positive outside and negative inside."""
    from anatomorph.tasks.geometry import signed_volume, winding_number
    from anatomorph.tasks.simulation.simulate import task as st
    from tests.conftest import make_icosphere

    V, F = make_icosphere(3, radius=0.012)
    dent = V[:, 0] > 0.011
    V = V.copy()
    V[dent] *= 0.7  # the front pushed in: no longer convex
    HV, HF = st.convex_hull(V)
    assert signed_volume(HV, HF) > signed_volume(V, F) > 0
    P = np.array([[0.0, 0.0, 0.0], [0.0095, 0.0, 0.0], [0.02, 0.0, 0.0]])  # centre, in the dent, outside
    w = winding_number(HV, HF, P)
    assert w[0] > 0.5 and w[1] > 0.5 and w[2] < 0.5
    assert winding_number(V, F, P[1:2])[0] < 0.5  # the dent itself is outside the mesh
