"""The shared fTetWild wrapper (tasks/ftetwild.py): the same closed surface gives the same bytes."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from anatomorph.tasks import ftetwild as tetwild
from anatomorph.tasks.errors import MeshError


def _ellipsoid(n_theta: int = 10, n_phi: int = 16):
    """A closed, outward UV ellipsoid (poles + rings), made in code."""
    th = np.linspace(0.0, np.pi, n_theta + 1)[1:-1]
    ph = np.linspace(0.0, 2.0 * np.pi, n_phi, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    ring = np.c_[np.sin(T).ravel() * np.cos(P).ravel(), 0.8 * np.sin(T).ravel() * np.sin(P).ravel(),
                 0.6 * np.cos(T).ravel()]
    V = np.vstack([[0.0, 0.0, 0.6], ring, [0.0, 0.0, -0.6]])
    F = []
    r = lambda i, j: 1 + i * n_phi + (j % n_phi)  # noqa: E731
    for j in range(n_phi):
        F.append([0, r(0, j), r(0, j + 1)])
        F.append([len(V) - 1, r(n_theta - 2, j + 1), r(n_theta - 2, j)])
    for i in range(n_theta - 2):
        for j in range(n_phi):
            F.append([r(i, j), r(i + 1, j), r(i + 1, j + 1)])
            F.append([r(i, j), r(i + 1, j + 1), r(i, j + 1)])
    return V, np.asarray(F, np.int64)


def _digest(TV, TT) -> str:
    return hashlib.sha256(np.ascontiguousarray(TV).tobytes()
                          + np.ascontiguousarray(TT).tobytes()).hexdigest()


def test_ellipsoid_is_closed_and_outward():
    V, F = _ellipsoid()
    e = np.sort(np.c_[F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts == 2).all()
    vol = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0
    assert vol > 0


def test_same_surface_same_bytes():
    """Two calls on the same input: identical nodes and tets, bit for bit (without the
    fixed seed fTetWild's triangle-insertion order, and so its tets, vary call to call)."""
    V, F = _ellipsoid()
    runs = [tetwild.tetrahedralize(V, F, edge_abs=0.3, epsilon=5e-3, num_opt_iter=2)
            for _ in range(2)]
    (TV0, TT0, r0), (TV1, TT1, r1) = runs
    assert TV0.dtype == np.float64 and TT0.dtype == np.int64 and len(TT0) > 0
    assert _digest(TV0, TT0) == _digest(TV1, TT1)
    assert r0.seeded, r0.reason
    assert r0.draws > 0 and r0.num_threads == tetwild.NUM_THREADS == 1
    assert r0 == r1


def test_unusable_input_is_a_mesh_error():
    with pytest.raises(MeshError):
        tetwild.tetrahedralize(np.zeros((0, 3)), np.zeros((0, 3), np.int64),
                               edge_abs=0.1, epsilon=1e-3)
