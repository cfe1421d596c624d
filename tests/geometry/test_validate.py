"""Oracles for geometry.validate_mesh / validate_tets: one tiny broken mesh per rule, each
rejected with a one-line MeshError naming the mesh and what is wrong; a good mesh passes."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import validate_mesh, validate_tets

V4 = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
F4 = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])  # the outward unit tetrahedron
T1 = np.array([[0, 1, 2, 3]])                                # one positive tet


def _reason(fn, *a, **k) -> str:
    with pytest.raises(MeshError) as info:
        fn(*a, **k)
    msg = str(info.value)
    assert msg and "\n" not in msg
    return msg


def test_a_good_mesh_passes_as_float64_int64():
    V, F = validate_mesh(V4.astype(np.float32), F4.astype(np.int32), name="skin", min_vertices=4,
                         min_faces=4, nondegenerate=True)
    assert V.dtype == np.float64 and F.dtype == np.int64
    assert np.array_equal(V, V4) and np.array_equal(F, F4)


def test_the_name_prefixes_the_message():
    assert _reason(validate_mesh, V4, F4[:, :2], name="bone 1").startswith("bone 1: faces must be")
    assert _reason(validate_mesh, V4, F4[:, :2]).startswith("faces must be")  # no name: none


def test_vertices_not_n_by_3():
    assert "vertices must be an (n, 3) array, got shape (4, 2)" in _reason(validate_mesh, V4[:, :2], F4)


def test_faces_not_m_by_3():
    assert "faces must be an (m, 3) array of triangles, got shape (4, 4)" in _reason(
        validate_mesh, V4, np.c_[F4, F4[:, :1]])


def test_vertices_not_real_numbers():
    assert "real numbers, got dtype complex128" in _reason(validate_mesh, V4.astype(complex), F4)
    assert "real numbers" in _reason(validate_mesh, V4.astype(str), F4)


def test_faces_not_integers():
    assert "face indices must be integers, got dtype float64" in _reason(validate_mesh, V4, F4.astype(float))


def test_no_vertices():
    assert "mesh has no vertices" in _reason(validate_mesh, np.zeros((0, 3)), F4)


def test_too_few_vertices():
    assert "only 3 vertices; at least 4 needed" in _reason(validate_mesh, V4[:3], F4[:1], min_vertices=4)


def test_nan_vertex_named_with_count_and_first():
    V = V4.copy()
    V[2, 1] = np.nan
    V[3, 0] = np.inf
    assert "2 vertices have NaN or infinite coordinates (first is vertex 2)" in _reason(validate_mesh, V, F4)


def test_no_faces_is_a_point_cloud():
    assert "4 points but no faces (a point cloud" in _reason(validate_mesh, V4, np.zeros((0, 3), np.int64))


def test_negative_index():
    F = F4.copy()
    F[1, 2] = -3
    assert "negative vertex index (-3" in _reason(validate_mesh, V4, F)


def test_index_past_the_end():
    F = F4.copy()
    F[0, 0] = 4
    assert "faces refer to vertex 4 but the mesh has only 4 vertices (face index out of range)" in _reason(
        validate_mesh, V4, F)


def test_too_few_faces_says_what_for():
    msg = _reason(validate_mesh, V4, F4[:3], min_faces=4, needs="a head surface")
    assert "only 3 triangles; a head surface needs at least 4" in msg


def test_all_faces_degenerate_only_when_asked():
    flat = V4 * [1.0, 0.0, 0.0]  # every vertex on the x axis: every triangle has zero area
    validate_mesh(flat, F4)
    assert "all 4 triangles are degenerate (zero area)" in _reason(validate_mesh, flat, F4, nondegenerate=True)
    some = np.r_[F4, [[0, 0, 1]]]  # one degenerate triangle among good ones is fine
    validate_mesh(V4, some, nondegenerate=True)


def test_the_first_broken_rule_is_reported():
    V = V4.copy()
    V[0, 0] = np.nan
    F = F4.copy()
    F[0, 0] = 9
    assert "NaN" in _reason(validate_mesh, V, F)  # finiteness (rule 4) before the index range (rule 5)


# ------------------------------------------------------------------ tets
def test_good_tets_pass():
    TV, TT = validate_tets(V4.astype(np.float32), T1.astype(np.int32), positive=True)
    assert TV.dtype == np.float64 and TT.dtype == np.int64


def test_tet_nodes_not_n_by_3():
    assert "flesh: tet nodes must be an (n, 3) array, got shape (4, 2)" in _reason(
        validate_tets, V4[:, :2], T1, name="flesh")


def test_tet_nodes_not_finite():
    V = V4.copy()
    V[1, 2] = np.nan
    assert "1 tet nodes have NaN or infinite coordinates (first is node 1)" in _reason(validate_tets, V, T1)


def test_no_tets():
    assert _reason(validate_tets, V4, np.zeros((0, 4), np.int64), name="the flesh") == "the flesh: no tets"


def test_tets_not_t_by_4():
    assert "tets must be a (t, 4) array, got shape (1, 3)" in _reason(validate_tets, V4, T1[:, :3])


def test_tet_indices_not_integers():
    assert "tet node indices must be integers" in _reason(validate_tets, V4, T1.astype(float))


def test_tet_index_out_of_range():
    assert "refers to node 7 but there are 4 nodes (tet index out of range)" in _reason(
        validate_tets, V4, np.array([[0, 1, 2, 7]]))


def test_inverted_and_flat_tets_only_when_asked():
    TT = np.array([[0, 1, 2, 3], [0, 2, 1, 3], [0, 1, 2, 2]])  # good, inverted, flat
    validate_tets(V4, TT)
    assert "2 tets are degenerate or inverted" in _reason(validate_tets, V4, TT, positive=True)
