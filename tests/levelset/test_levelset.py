"""Tests for the shrink-wrapped level set (tasks.levelset)."""

from __future__ import annotations


import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from anatomorph.tasks.levelset import LevelSet, sample_normals, sample_phi, shrinkwrap_levelset


def _nodes(ls: LevelSet) -> np.ndarray:
    g = [ls.node_coords(a) for a in range(3)]
    return np.stack(np.meshgrid(*g, indexing="ij"), axis=-1)


def _unit_dirs(k=1500, seed=0):
    d = np.random.default_rng(seed).normal(size=(k, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_sphere_distance_and_normals(make_sphere):
    R = 2.0
    V, F = make_sphere(4, radius=R, center=(0.3, -0.1, 0.2))
    c = np.array([0.3, -0.1, 0.2])
    ls = shrinkwrap_levelset(V, F, resolution=40)
    assert ls.phi.dtype == np.float32 and ls.phi.ndim == 3 and ls.origin.shape == (3,)
    h = ls.spacing
    assert abs(h - 2 * R / 40) < 1e-3 * h
    # grid is padded: boundary nodes are at least a few cells outside
    assert ls.phi[0].min() > 2 * h and ls.phi[:, :, -1].min() > 2 * h
    X = _nodes(ls)
    exact = np.linalg.norm(X - c, axis=-1) - R
    assert np.abs(ls.phi - exact).max() < h  # within one cell everywhere
    near = np.abs(exact) < 2 * h
    assert np.abs(ls.phi - exact)[near].max() < 0.15 * h  # exact near the surface
    d = _unit_dirs()
    for r in (R - 0.5 * h, R, R + 0.5 * h):
        P = c + r * d
        np.testing.assert_allclose(sample_phi(ls, P), r - R, atol=0.15 * h)
        N = sample_normals(ls, P)
        np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-9)
        ang = np.degrees(np.arccos(np.clip((N * d).sum(axis=1), -1, 1)))
        assert ang.max() < 3.0, ang.max()
    # methods mirror the functions
    np.testing.assert_array_equal(ls.sample_phi(c + R * d), sample_phi(ls, c + R * d))


def test_grid_centred_on_bbox(make_sphere):
    V, F = make_sphere(2, center=(5.0, -3.0, 1.0))
    ls = shrinkwrap_levelset(V, F, resolution=16)
    centre = ls.origin + ls.spacing * (np.asarray(ls.phi.shape) - 1) / 2
    np.testing.assert_allclose(centre, 0.5 * (V.min(0) + V.max(0)), atol=1e-12)


def test_sphere_with_small_hole_is_closed(make_sphere):
    V, F = make_sphere(4)
    res = 40
    h = 2.0 / res
    hole_r = 1.5 * h  # narrower than twice the band: must not leak
    c = V[F].mean(axis=1)
    F = F[np.linalg.norm(c[:, :2], axis=1) > hole_r * (c[:, 2] > 0)]
    assert len(F) < 5120
    ls = shrinkwrap_levelset(V, F, resolution=res, band_cells=1.5)
    inside = ls.phi < 0
    lab, n = ndimage.label(inside)
    assert n >= 1
    big = lab == np.argmax(np.bincount(lab.ravel())[1:]) + 1
    # the inside does not touch the grid boundary and has the sphere's volume
    assert not (big[0].any() or big[-1].any() or big[:, 0].any() or big[:, :, -1].any())
    vol = big.sum() * ls.spacing ** 3
    assert abs(vol - 4 / 3 * np.pi) < 0.1 * 4 / 3 * np.pi
    # deep inside under the hole is inside; far outside above it is outside
    assert sample_phi(ls, [[0, 0, 0.5]])[0] < -0.4
    assert sample_phi(ls, [[0, 0, 1.2]])[0] > 0.1


def test_inner_structure_does_not_dent_phi(make_sphere):
    V, F = make_sphere(3)
    Vi, Fi = make_sphere(2, radius=0.4)
    ls = shrinkwrap_levelset(np.r_[V, Vi], np.r_[F, Fi + len(V)], resolution=32)
    d = _unit_dirs(300)
    phi = sample_phi(ls, 0.4 * d)
    np.testing.assert_allclose(phi, -0.6, atol=ls.spacing)


def _mirror_symmetric_blob(make_sphere):
    """A lumpy closed surface, exactly mirror symmetric about z = 0 (not about x, y)."""
    V, F = make_sphere(3)
    M = V * [1.0, 1.0, -1.0]
    _, j = cKDTree(V).query(M)
    assert np.allclose(V[j], M, atol=1e-9)
    assert (j[j] == np.arange(len(V))).all()
    own = j == np.arange(len(V))
    lo = np.minimum(np.arange(len(V)), j)
    V = V[lo] * np.where((np.arange(len(V)) == lo)[:, None], 1.0, [1.0, 1.0, -1.0])
    V[own, 2] = 0.0
    s = 1.0 + 0.25 * V[:, 0] + 0.15 * np.sin(3.0 * V[:, 1]) + 0.2 * V[:, 2] ** 2
    V = V * s[:, None] * [1.3, 1.0, 0.8]
    np.testing.assert_array_equal(V[j], V * [1.0, 1.0, -1.0])  # exact mirror
    return V + [0.7, -0.2, 0.0], F


@pytest.mark.parametrize("mirror_axis", [None, 2])
def test_mirror_symmetry(make_sphere, mirror_axis):
    V, F = _mirror_symmetric_blob(make_sphere)
    ls = shrinkwrap_levelset(V, F, resolution=32, mirror_axis=mirror_axis)
    z = ls.node_coords(2)
    np.testing.assert_array_equal(z, -z[::-1])  # nodes placed symmetrically
    flipped = ls.phi[:, :, ::-1]
    np.testing.assert_array_equal(np.sign(ls.phi), np.sign(flipped))
    if mirror_axis is None:
        np.testing.assert_allclose(ls.phi, flipped, rtol=0, atol=1e-5 * ls.spacing)
    else:
        np.testing.assert_array_equal(ls.phi, flipped)  # exactly


def test_sample_outside_grid_is_finite(make_sphere):
    V, F = make_sphere(2)
    ls = shrinkwrap_levelset(V, F, resolution=16)
    P = np.array([[100.0, 0, 0], [0, -50.0, 3.0]])
    assert np.isfinite(sample_phi(ls, P)).all() and (sample_phi(ls, P) > 0).all()
    assert np.isfinite(sample_normals(ls, P)).all()


@pytest.mark.slow
def test_levelset_330k_faces(make_sphere):
    """A large mesh gives the analytic distance (timings live in bench/clean_scaling.py)."""
    V, F = make_sphere(7)
    ls = shrinkwrap_levelset(V, F, resolution=96)
    X = _nodes(ls)
    assert np.abs(ls.phi - (np.linalg.norm(X, axis=-1) - 1.0)).max() < ls.spacing
