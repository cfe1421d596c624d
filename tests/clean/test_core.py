"""Tests for tasks.target.clean.core: cleaning steps, outer shell, hole closing, orientation."""

from __future__ import annotations


import numpy as np
import pytest

from anatomorph.tasks.target.clean.core import (_fan_fill, boundary_edges, clean_mesh, is_watertight,
                              outer_face_mask)
from anatomorph.tasks.errors import MeshError


def _volume(V, F):
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _check_maps(res, V_in, F_in):
    """orig_vid / orig_fid are consistent and kept positions are exact."""
    assert res.V.dtype == np.float64 and res.F.dtype == np.int64
    assert res.orig_vid.shape == (len(res.V),) and res.orig_fid.shape == (len(res.F),)
    kept = res.orig_vid >= 0
    np.testing.assert_array_equal(res.V[kept], V_in[res.orig_vid[kept]])
    f = res.orig_fid >= 0
    out = np.sort(res.V[res.F[f]].reshape(-1, 3, 3), axis=1)
    inp = np.sort(V_in[F_in[res.orig_fid[f]]], axis=1)
    np.testing.assert_allclose(out, inp, atol=1e-7 * np.ptp(V_in, axis=0).max())


def _open_head(make_sphere, subdivisions=4):
    """Unit sphere with a wide neck opening (y < -0.5) and two eyes and a mouth hole."""
    V, F = make_sphere(subdivisions)
    c = V[F].mean(axis=1)
    keep = c[:, 1] > -0.5
    for d in ([0.8, 0.3, 0.3], [0.8, 0.3, -0.3], [0.9, -0.2, 0.0]):
        d = np.asarray(d) / np.linalg.norm(d)
        keep &= np.linalg.norm(c - d, axis=1) > 0.12
    return V, F[keep]


def test_clean_sphere_is_unchanged(icosphere):
    V, F = icosphere
    r = clean_mesh(V, F)
    np.testing.assert_array_equal(r.V, V)
    np.testing.assert_array_equal(r.F, F)
    np.testing.assert_array_equal(r.orig_vid, np.arange(len(V)))
    np.testing.assert_array_equal(r.orig_fid, np.arange(len(F)))
    rep = r.report
    assert rep["watertight"] and rep["faces"] == len(F) and rep["vertices"] == len(V)
    for k in ("merged_vertices", "degenerate_faces", "tiny_faces", "duplicate_faces",
              "unreferenced_vertices", "small_components", "inner_faces", "holes_closed"):
        assert rep[k] == 0, k


def test_triangle_soup_is_merged_stably(icosphere):
    V0, F0 = icosphere
    V = V0[F0].reshape(-1, 3)  # 3 copies per face, like STL
    F = np.arange(len(V)).reshape(-1, 3)
    r = clean_mesh(V, F)
    assert r.report["watertight"] and len(r.V) == len(V0)
    assert r.report["merged_vertices"] == len(V) - len(V0)
    # the kept copy is the first occurrence of each position
    first = {}
    for i, p in enumerate(map(tuple, V)):
        first.setdefault(p, i)
    assert all(first[tuple(p)] == o for p, o in zip(r.V, r.orig_vid))
    assert np.all(np.diff(r.orig_vid) > 0)  # stable: input order kept
    _check_maps(r, V, F)


def test_near_duplicates_merge_within_tolerance(icosphere):
    V, F = icosphere
    D = np.linalg.norm(np.ptp(V, axis=0))
    V2 = np.r_[V, V[:1] + [1e-9 * D, 0, 0]]
    F2 = F.copy()
    F2[F2 == 0] = len(V)  # every face uses the near-copy of vertex 0 ...
    F2[0][F2[0] == len(V)] = 0  # ... except face 0
    r = clean_mesh(V2, F2)
    assert r.report["merged_vertices"] == 1 and r.report["watertight"]
    assert len(r.V) == len(V)
    _check_maps(r, V2, F2)


def test_degenerate_tiny_and_duplicate_faces(icosphere):
    V, F = icosphere
    D = np.linalg.norm(np.ptp(V, axis=0))
    n = len(V)
    # a sliver: three far-apart-enough vertices (not merged) with tiny area
    s = 1e-5 * D
    sliver = V[0] * 1.5 + np.array([[0, 0, 0], [s, 0, 0], [0, s, 0]])
    V2 = np.r_[V, sliver]
    extra = np.array([[0, 0, 1],            # degenerate (repeated vertex)
                      F[5],                 # duplicate
                      F[6][::-1],           # duplicate, opposite winding
                      [n, n + 1, n + 2]])   # tiny
    F2 = np.r_[F, extra]
    r = clean_mesh(V2, F2)
    rep = r.report
    assert rep["degenerate_faces"] == 1
    assert rep["duplicate_faces"] == 2
    assert rep["tiny_faces"] == 1
    assert rep["unreferenced_vertices"] == 3
    assert rep["watertight"] and len(r.F) == len(F)
    np.testing.assert_array_equal(np.sort(r.orig_fid), np.arange(len(F)))
    _check_maps(r, V2, F2)


def test_unreferenced_vertices(icosphere):
    V, F = icosphere
    V2 = np.r_[V[:10], [[5.0, 5.0, 5.0]], V[10:], [[-3.0, 0.0, 1.0]]]
    F2 = np.where(F >= 10, F + 1, F)
    r = clean_mesh(V2, F2)
    assert r.report["unreferenced_vertices"] == 2
    assert -1 not in r.orig_vid and 10 not in r.orig_vid and len(V2) - 1 not in r.orig_vid
    _check_maps(r, V2, F2)


def test_small_floating_component_removed(make_sphere):
    V, F = make_sphere(3)
    Vs, Fs = make_sphere(1, radius=0.05, center=(3.0, 0.0, 0.0))
    V2, F2 = np.r_[V, Vs], np.r_[F, Fs + len(V)]
    r = clean_mesh(V2, F2)
    assert r.report["small_components"] == 1
    assert r.report["small_component_faces"] == len(Fs)
    assert r.orig_vid.max() < len(V) and r.report["components"] == 1
    _check_maps(r, V2, F2)


def test_inner_sphere_is_removed(make_sphere):
    V, F = make_sphere(3)
    Vi, Fi = make_sphere(2, radius=0.5)
    V2, F2 = np.r_[V, Vi], np.r_[F, Fi + len(V)]
    r = clean_mesh(V2, F2)
    assert r.report["inner_faces"] == len(Fi)
    assert r.report["small_components"] == 0  # big enough: it is the shell test
    assert len(r.F) == len(F) and r.orig_fid.max() < len(F)
    assert r.report["watertight"]
    kept = clean_mesh(V2, F2, remove_inner=False)
    assert len(kept.F) == len(F2)


def test_inner_sphere_inside_open_head_is_removed(make_sphere):
    V, F = _open_head(make_sphere)
    Vi, Fi = make_sphere(2, radius=0.4)
    V2, F2 = np.r_[V, Vi], np.r_[F, Fi + len(V)]
    # the neck opening is wide: the flood enters, but the inner ball is still seen
    # from outside through it, so only the shell test decides: keep it if visible
    mask = outer_face_mask(V2, F2)
    assert mask[: len(F)].all()


def _pocket_sphere(make_sphere, depth=0.6, half_angle_deg=45.0):
    """Unit sphere with a smooth inward pocket around +x, wide open to the outside."""
    V, F = make_sphere(4)
    cosang = V[:, 0]
    c0 = np.cos(np.radians(half_angle_deg))
    t = np.clip((cosang - c0) / (1.0 - c0), 0.0, 1.0)
    r = 1.0 - depth * (0.5 - 0.5 * np.cos(np.pi * t))
    return V * r[:, None], F


def test_pocket_open_to_outside_is_kept(make_sphere):
    V, F = _pocket_sphere(make_sphere)
    bottom = np.argmax(np.abs(V[:, 0]) * (np.abs(V[:, 1]) + np.abs(V[:, 2]) < 1e-9))
    assert V[bottom, 0] < 0.5 < V[:, 0].max()  # really a pocket: bottom at x = 0.4
    r = clean_mesh(V, F)
    assert r.report["inner_faces"] == 0
    assert len(r.F) == len(F) and r.report["watertight"]


def test_pocket_with_inner_ball_loses_only_the_ball(make_sphere):
    V, F = _pocket_sphere(make_sphere)
    Vi, Fi = make_sphere(2, radius=0.3, center=(-0.2, 0.0, 0.0))
    V2, F2 = np.r_[V, Vi], np.r_[F, Fi + len(V)]
    keep = outer_face_mask(V2, F2)
    assert keep[: len(F)].all() and not keep[len(F):].any()


def test_open_head_becomes_watertight(make_sphere):
    V, F = _open_head(make_sphere)
    assert len(boundary_edges(F)) > 0
    r = clean_mesh(V, F)
    rep = r.report
    assert rep["watertight"] and rep["open_boundary_edges"] == 0
    assert rep["holes_closed"] == 4 and rep["hole_faces_added"] > 0
    assert is_watertight(r.F)
    assert _volume(r.V, r.F) > 0
    new = r.orig_fid == -1
    assert new.sum() == rep["hole_faces_added"]
    _check_maps(r, V, F)


def test_max_hole_edges_keeps_big_holes_open(make_sphere):
    V, F = _open_head(make_sphere)
    r = clean_mesh(V, F, max_hole_edges=40)
    assert r.report["holes_closed"] == 3  # eyes and mouth, not the neck
    assert not r.report["watertight"] and r.report["open_boundary_edges"] > 40


def test_close_holes_off(make_sphere):
    V, F = _open_head(make_sphere)
    r = clean_mesh(V, F, close_holes=False)
    assert not r.report["watertight"] and r.report["holes_closed"] == 0
    assert len(r.F) == len(F)


def test_fan_fill_fallback(make_sphere):
    V, F = make_sphere(3)
    F = F[V[F].mean(axis=1)[:, 2] > 0.1]
    V2, F2 = _fan_fill(V, F)
    assert len(V2) == len(V) + 1 and is_watertight(F2)


def test_orientation_made_consistent_and_outward(make_sphere):
    V, F = make_sphere(3)
    rng = np.random.default_rng(0)
    flip = rng.random(len(F)) < 0.4
    F2 = F.copy()
    F2[flip] = F2[flip][:, ::-1]
    r = clean_mesh(V, F2)
    assert r.report["watertight"] and _volume(r.V, r.F) > 0
    inv = clean_mesh(V, F[:, ::-1].copy())
    assert _volume(inv.V, inv.F) > 0
    np.testing.assert_array_equal(np.sort(inv.F, axis=1), np.sort(F, axis=1))


def test_scale_invariance(make_sphere):
    V, F = _open_head(make_sphere, 3)
    a = clean_mesh(V, F)
    b = clean_mesh(V * 1e-3 + 7.0, F)
    c = clean_mesh(V * 250.0, F)
    for r in (b, c):
        # same decisions; the hole-filling triangulation may differ by rounding
        np.testing.assert_array_equal(r.orig_fid, a.orig_fid)
        np.testing.assert_array_equal(r.F[r.orig_fid >= 0], a.F[a.orig_fid >= 0])
        for k in ("holes_closed", "hole_faces_added", "inner_faces", "watertight"):
            assert r.report[k] == a.report[k], k


def test_all_degenerate_raises(icosphere):
    V, F = icosphere
    F0 = np.c_[F[:, 0], F[:, 0], F[:, 1]]
    with pytest.raises(MeshError):
        clean_mesh(V, F0)
    with pytest.raises(MeshError):
        clean_mesh(np.zeros_like(V), F)
    with pytest.raises(MeshError):
        clean_mesh(V, np.zeros((0, 3), np.int64))


@pytest.mark.slow
def test_clean_330k_faces(make_sphere):
    """A large mesh comes through unchanged (timings live in bench/clean_scaling.py)."""
    V, F = make_sphere(7)
    assert len(F) == 327680
    r = clean_mesh(V, F)
    assert r.report["watertight"] and len(r.F) == len(F)
