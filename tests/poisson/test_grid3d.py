"""3D grid Poisson (§8 end): exact for constant/linear skin displacements, second order."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as sla
import trimesh

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.poisson import grid3d


def sphere(sub=4, radius=1.0):
    m = trimesh.creation.icosphere(subdivisions=sub, radius=radius)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def ball_points(n, r, seed=0):
    rng = np.random.default_rng(seed)
    Q = rng.normal(size=(n, 3))
    return Q * (r * rng.random(n) ** (1 / 3) / np.linalg.norm(Q, axis=1))[:, None]


A3 = np.array([[0.3, -0.2, 0.5], [1.0, 0.1, -0.3], [0.2, 0.4, 0.7]])
B3 = np.array([0.1, -2.0, 3.0])


@pytest.fixture(scope="module")
def system():
    V, F = sphere(3)
    return V, F, grid3d.build_grid_system(V, F, spacing=0.17)


def test_constant_and_linear_displacements_exact(system):
    V, F, S = system
    assert S.n_dropped == 0
    Q = np.vstack([ball_points(3000, 0.99 * np.cos(0.2)), V])  # inside the polyhedron, and on it
    for A, b in ((np.zeros((3, 3)), np.array([0.01, -0.02, 0.03])), (A3, B3)):
        U = V @ A.T + b
        field = grid3d.solve(S, U)
        P = S.node_positions()
        assert np.abs(field - (P @ A.T + b)).max() < 1e-10
        d = grid3d.interpolate(S, field, Q, outside="raise")
        assert np.abs(d - (Q @ A.T + b)).max() < 1e-10


def _harmonic_error(h, sub=6):
    # icosphere(6): the barycentric interpolation of the vertex data on the skin is off by
    # <= e^2/4 ~ 1e-4 (edge e ~ 0.02), well below the grid errors measured here
    V, F = sphere(sub)
    exact = lambda X: X[:, 0] ** 2 - X[:, 1] ** 2 + 0.5 * X[:, 2]
    S = grid3d.build_grid_system(V, F, spacing=h, method="splu")
    # values interpolated barycentrically from the vertex values
    field = grid3d.solve(S, exact(V))
    P = S.node_positions()[: S.n_inside]
    err_nodes = np.abs(field[: S.n_inside] - exact(P)).max()
    Q = ball_points(2000, 0.95, seed=1)
    err_pts = np.abs(grid3d.interpolate(S, field, Q, outside="raise") - exact(Q)).max()
    return err_nodes, err_pts


@pytest.mark.slow
def test_second_order_harmonic():
    hs = (0.25, 0.125, 0.0625)
    errs = np.array([_harmonic_error(h) for h in hs])
    orders = np.log2(errs[:-1] / errs[1:])
    print("grid3d x^2-y^2+z/2 in unit sphere: max node errors", errs[:, 0], "orders", orders[:, 0],
          "| interpolated", errs[:, 1], "orders", orders[:, 1])
    assert (orders[:, 0] > 1.5).all()
    assert (orders[:, 1] > 1.7).all()


@pytest.mark.parametrize("method", ["splu", "cg-ilu", "cg-amg"])
def test_cached_solve_matches_direct(system, method):
    if method == "cg-amg":
        pytest.importorskip("pyamg")
    V, F, S0 = system
    S = grid3d.build_grid_system(V, F, spacing=0.17, method=method, rtol=1e-13)
    U = np.random.default_rng(0).normal(size=(len(V), 3))
    field = grid3d.solve(S, U)
    direct = sla.spsolve(S.solver.A.tocsc(), S.R @ U)
    assert np.abs(field[: S.n_inside] - direct).max() < 1e-10 * np.abs(direct).max()
    arrs = S.to_arrays()
    assert all(isinstance(v, np.ndarray) for v in arrs.values())
    S2 = grid3d.GridSystem.from_arrays(arrs)
    assert np.abs(grid3d.solve(S2, U) - field).max() < 1e-10 * np.abs(field).max()


def test_outside_points_nan_or_raise(system):
    V, F, S = system
    field = grid3d.solve(S, V)
    far = np.array([[1.6, 0.0, 0.0]])
    assert np.isnan(grid3d.interpolate(S, field, far)).all()
    with pytest.raises(MeshError):
        grid3d.interpolate(S, field, far, outside="raise")


def test_bad_input_raises():
    V, F = sphere(1)
    with pytest.raises(MeshError):
        grid3d.build_grid_system(V, F, spacing=0.0)
    S = grid3d.build_grid_system(V, F, spacing=0.3)
    with pytest.raises(MeshError):
        grid3d.solve(S, np.zeros((3, 3)))
