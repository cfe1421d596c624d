"""pyamg hierarchies are built with a fixed seed (tasks.poisson.linsolve.seeded_sa_solver)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

pytest.importorskip("pyamg")

from anatomorph.tasks.poisson.linsolve import seeded_sa_solver  # noqa: E402


def _laplacian(n: int) -> sp.csr_matrix:
    """3-D 7-point Laplacian on an n^3 grid (SPD with a Dirichlet boundary)."""
    T = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(n, n))
    I = sp.identity(n)
    return (sp.kron(sp.kron(T, I), I) + sp.kron(sp.kron(I, T), I) + sp.kron(sp.kron(I, I), T)).tocsr()


def _ops(ml):
    return [lvl.P.toarray() for lvl in ml.levels[:-1]]


def test_the_same_matrix_gives_the_same_hierarchy_whatever_the_global_generator():
    A = _laplacian(12)
    np.random.seed(1)
    a = _ops(seeded_sa_solver(A, symmetry="symmetric"))
    np.random.seed(2)
    np.random.rand(17)
    b = _ops(seeded_sa_solver(A, symmetry="symmetric"))
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_unseeded_pyamg_differs_so_the_seed_matters():
    import pyamg

    A = _laplacian(12)
    np.random.seed(1)
    a = _ops(pyamg.smoothed_aggregation_solver(A, symmetry="symmetric"))
    np.random.seed(2)
    b = _ops(pyamg.smoothed_aggregation_solver(A, symmetry="symmetric"))
    assert any(not np.array_equal(x, y) for x, y in zip(a, b))


def test_the_callers_generator_state_is_restored():
    np.random.seed(5)
    want = np.random.rand(3)
    np.random.seed(5)
    seeded_sa_solver(_laplacian(8), symmetry="symmetric")
    np.testing.assert_array_equal(np.random.rand(3), want)
