"""2D image Poisson (§7): linear exactness inside closed curves, second order, caching."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as sla

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.poisson import image2d

C = np.array([0.031, -0.017])


def circle(r, n):
    th = np.linspace(0, 2 * np.pi, n + 1) + 0.3
    th[-1] = th[0]
    return C + r * np.c_[np.cos(th), np.sin(th)]


def grid_for(h, half=1.0):
    n = int(np.ceil(2 * half / h)) + 1
    return dict(origin=(-half, -half), spacing=h, shape=(n, n))


def inside_polygon(X, r, n):
    return np.linalg.norm(X - C, axis=1) < r * np.cos(np.pi / n) - 1e-9


A2 = np.array([[1.0, 2.0], [0.5, -1.0]])
lin = lambda X: X @ A2.T + [0.3, -0.7]


def test_linear_field_exact_inside_closed_curve():
    pl = circle(0.8, 300)
    S = image2d.build_image_system([pl], **grid_for(0.05))
    u = image2d.solve(S, lin(pl))
    X = image2d.node_positions(S)
    m = inside_polygon(X, 0.8, 300)
    assert np.abs(u[m] - lin(X[m])).max() < 1e-10
    # bilinear interpolation at points whose cell is inside the curve
    rng = np.random.default_rng(0)
    P = C + 0.7 * rng.uniform(-1, 1, (500, 2)) / np.sqrt(2)
    assert np.abs(image2d.interpolate(S, u, P) - lin(P)).max() < 1e-10


def test_open_curves_inside_a_closed_one_still_exact():
    outer = circle(0.85, 200)
    inner = np.array([[-0.3, -0.2], [0.0, 0.1], [0.35, 0.05]])     # an open polyline inside
    S = image2d.build_image_system([outer, inner], **grid_for(0.04))
    u = image2d.solve(S, lin(np.vstack([outer, inner])))
    X = image2d.node_positions(S)
    m = inside_polygon(X, 0.85, 200)
    assert np.abs(u[m] - lin(X[m])).max() < 1e-10


def _error(h):
    pl = circle(0.77, 4000)
    exact = lambda X: np.exp(X[:, 0]) * np.sin(X[:, 1])
    S = image2d.build_image_system([pl], **grid_for(h))
    u = image2d.solve(S, exact(pl))
    X = image2d.node_positions(S)
    m = inside_polygon(X, 0.77, 4000)
    return np.abs(u[m] - exact(X[m])).max()


def test_second_order():
    errs = np.array([_error(h) for h in (0.1, 0.05, 0.025, 0.0125)])
    orders = np.log2(errs[:-1] / errs[1:])
    print("image2d e^x sin y in a circle: max errors", errs, "observed orders", orders)
    assert (orders > 1.7).all()


def test_cached_matches_direct_and_roundtrip():
    pl = circle(0.6, 50)
    S = image2d.build_image_system([pl, np.array([[0.7, 0.7], [0.9, 0.2]])], **grid_for(0.07))
    g = np.random.default_rng(1).normal(size=(S.n_points, 2))
    u = image2d.solve(S, g)
    direct = sla.spsolve(S.solver.A.tocsc(), S.R @ g)
    assert np.abs(u - direct).max() < 1e-10 * np.abs(direct).max()
    arrs = S.to_arrays()
    assert all(isinstance(v, np.ndarray) for v in arrs.values())
    S2 = image2d.ImageSystem.from_arrays(arrs)
    assert np.abs(image2d.solve(S2, g) - u).max() < 1e-10 * np.abs(u).max()


def test_errors():
    with pytest.raises(MeshError):
        image2d.build_image_system([np.array([[5.0, 5.0], [6.0, 6.0]])], **grid_for(0.1))
    with pytest.raises(MeshError):
        image2d.build_image_system([np.array([[0.0, 0.0]])], **grid_for(0.1))
    S = image2d.build_image_system([circle(0.5, 20)], **grid_for(0.1))
    with pytest.raises(MeshError):
        image2d.solve(S, np.zeros((3, 2)))
    with pytest.raises(MeshError):
        image2d.interpolate(S, np.zeros(S.solver.A.shape[0]), np.array([[3.0, 0.0]]), outside="raise")
