"""Tests for tasks.target.ingest.core: parsing every supported format and every rejection."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.target.ingest.core import MIN_FACES, SUPPORTED, check_extension, parse_mesh, validate


def _load(data: bytes, ft: str):
    V, F = parse_mesh(data, ft)
    validate(V, F)
    return V, F


def _obj(lines: str) -> bytes:
    return lines.strip().encode() + b"\n"


# ---------------------------------------------------------------- valid input

@pytest.mark.parametrize("ft", [s[1:] for s in SUPPORTED])
def test_icosphere_each_format(ft, icosphere):
    V0, F0 = icosphere
    data = trimesh.Trimesh(V0, F0, process=False).export(file_type=ft)
    V, F = _load(data, ft)
    assert V.dtype == np.float64 and F.dtype == np.int64
    assert V.flags.c_contiguous and F.flags.c_contiguous
    assert V.shape[1] == 3 and F.shape == (len(F0), 3)
    if ft == "stl":  # triangle soup: 3 vertices per face, same geometry
        assert len(V) == 3 * len(F0)
        np.testing.assert_allclose(V[F], V0[F0], atol=1e-6)
    else:  # never reordered or merged
        assert len(V) == len(V0)
        np.testing.assert_allclose(V, V0, atol=1e-6)
        np.testing.assert_array_equal(F, F0)


def test_obj_quads_are_triangulated_without_reordering(icosphere):
    V0, F0 = icosphere
    text = "".join(f"v {x:.17g} {y:.17g} {z:.17g}\n" for x, y, z in V0)
    text += "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in F0)
    text += "v 5 0 0\nv 6 0 0\nv 6 1 0\nv 5 1 0\n"
    n = len(V0)
    text += f"f {n + 1} {n + 2} {n + 3} {n + 4}\n"
    V, F = _load(text.encode(), "obj")
    assert len(V) == n + 4 and len(F) == len(F0) + 2
    np.testing.assert_array_equal(V[:n], V0)
    quad = F[len(F0):]
    assert set(quad.ravel().tolist()) == {n, n + 1, n + 2, n + 3}


def test_glb_two_nodes_with_transforms():
    A = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    B = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    TA = trimesh.transformations.translation_matrix([10.0, 0.0, 0.0])
    TB = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1])
    TB[:3, 3] = [0.0, -5.0, 1.0]
    scene = trimesh.Scene()
    scene.add_geometry(A, node_name="a", geom_name="sphere", transform=TA)
    scene.add_geometry(B, node_name="b", geom_name="box", transform=TB)
    V, F = parse_mesh(scene.export(file_type="glb"), "glb")
    assert len(V) == len(A.vertices) + len(B.vertices)
    assert len(F) == len(A.faces) + len(B.faces)
    VA = trimesh.transform_points(A.vertices, TA)
    VB = trimesh.transform_points(B.vertices, TB)
    # locate each block (scene-graph order is not part of the contract)
    ia = 0 if np.allclose(V[: len(VA)], VA, atol=1e-5) else len(VB)
    ib = len(VA) if ia == 0 else 0
    np.testing.assert_allclose(V[ia:ia + len(VA)], VA, atol=1e-5)
    np.testing.assert_allclose(V[ib:ib + len(VB)], VB, atol=1e-5)
    # faces point at the right block, with their geometry intact
    np.testing.assert_allclose(np.sort(trimesh.Trimesh(V, F, process=False).area_faces),
                               np.sort(np.r_[A.area_faces, B.area_faces]), rtol=1e-5)


def test_file_type_with_dot_and_case(icosphere):
    V0, F0 = icosphere
    data = trimesh.Trimesh(V0, F0, process=False).export(file_type="off")
    V, F = parse_mesh(data, ".OFF")
    assert len(F) == len(F0)


# ---------------------------------------------------------------- rejections

def _reason(fn, *a, **k) -> str:
    with pytest.raises(MeshError) as info:
        fn(*a, **k)
    msg = str(info.value)
    assert msg and "\n" not in msg and "Traceback" not in msg
    return msg.lower()


@pytest.mark.parametrize("ft", [s[1:] for s in SUPPORTED])
def test_empty_file(ft):
    assert "empty" in _reason(parse_mesh, b"", ft)


@pytest.mark.parametrize("ft", [s[1:] for s in SUPPORTED])
def test_random_bytes(ft):
    junk = np.random.default_rng(1234).integers(0, 256, 4096, dtype=np.uint8).tobytes()

    def go():
        V, F = parse_mesh(junk, ft)
        validate(V, F)

    msg = _reason(go)
    # obj/stl loaders may "succeed" with nothing; either way the reason is specific
    assert ("cannot read" in msg or "no vertices" in msg or "no faces" in msg
            or "point cloud" in msg)


def test_nan_coordinates():
    data = _obj("v 0 0 0\nv 1 0 nan\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4")
    msg = _reason(_load, data, "obj")
    assert "nan" in msg and "infinite" in msg


def test_inf_coordinates_arrays(icosphere):
    V, F = icosphere
    V = V.copy()
    V[5, 1] = np.inf
    assert "nan or infinite" in _reason(validate, V, F)


def test_face_index_out_of_range_obj():
    data = _obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99")
    assert "out of range" in _reason(_load, data, "obj")


def test_face_index_out_of_range_off():
    data = b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n"
    assert "out of range" in _reason(_load, data, "off")


def test_face_index_out_of_range_arrays(icosphere):
    V, F = icosphere
    F = F.copy()
    F[3, 2] = len(V)
    assert "out of range" in _reason(validate, V, F)


def test_negative_face_index_arrays(icosphere):
    V, F = icosphere
    F = F.copy()
    F[0, 0] = -1
    assert "negative" in _reason(validate, V, F)


def test_point_cloud_obj():
    data = _obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1")
    assert "point cloud" in _reason(_load, data, "obj")


def test_point_cloud_ply():
    pts = np.random.default_rng(0).random((20, 3))
    data = trimesh.PointCloud(pts).export(file_type="ply")
    assert "point cloud" in _reason(_load, data, "ply")


def test_too_few_triangles():
    data = _obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3")
    msg = _reason(_load, data, "obj")
    assert "only 2 triangles" in msg and str(MIN_FACES) in msg


def test_min_faces_option(tetrahedron):
    V, F = tetrahedron
    validate(V, F, min_faces=4)
    assert "at least 5" in _reason(validate, V, F, min_faces=5)


def test_all_degenerate(icosphere):
    V, F = icosphere
    Vd = V.copy()
    Vd[:, 2] = 0.0  # flat ...
    Vd[:, 1] = 0.0  # ... and collinear: every triangle has zero area
    assert "degenerate" in _reason(validate, Vd, F)
    Vz = np.zeros_like(V)
    assert "degenerate" in _reason(validate, Vz, F)


def test_some_degenerate_is_fine(icosphere):
    V, F = icosphere
    F = np.r_[F, [[0, 0, 1]]]
    validate(V, F)


@pytest.mark.parametrize("name", ["head.fbx", "head.blend", "head", "head.obj.gz"])
def test_unsupported_extension(name):
    assert "unsupported file type" in _reason(check_extension, name)


@pytest.mark.parametrize("name,ft", [("a/b/Head.OBJ", "obj"), ("x.ply", "ply"),
                                     ("x.stl", "stl"), ("x.off", "off"), ("x.glb", "glb")])
def test_supported_extension(name, ft):
    assert check_extension(name) == ft


def test_parse_unsupported_type():
    assert "unsupported" in _reason(parse_mesh, b"abc", "fbx")


def test_reasons_are_distinct(icosphere):
    V, F = icosphere
    junk = np.random.default_rng(7).integers(0, 256, 512, dtype=np.uint8).tobytes()
    Vn = V.copy()
    Vn[0, 0] = np.nan
    Fo = F.copy()
    Fo[0, 0] = 10_000
    reasons = {
        _reason(parse_mesh, b"", "ply"),
        _reason(parse_mesh, junk, "ply"),
        _reason(validate, Vn, F),
        _reason(validate, V, Fo),
        _reason(validate, V, np.zeros((0, 3), np.int64)),
        _reason(validate, V, F[:2]),
        _reason(validate, np.zeros_like(V), F),
        _reason(check_extension, "x.fbx"),
    }
    assert len(reasons) == 8
