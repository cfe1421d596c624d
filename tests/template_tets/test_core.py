"""Flesh tets (issue 3, item 4): analytic oracles on a spherical shell, tiny helpers, and
one coarse run on the real template (slow, needs the sources)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from tasks.errors import MeshError
from tasks.template_tets import core

R_OUT, R_IN = 0.1, 0.05


def _poly_volume(V, F):
    return float(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0)


@pytest.fixture(scope="module")
def shell():
    o = trimesh.creation.icosphere(3, R_OUT)
    i = trimesh.creation.icosphere(2, R_IN)
    so = (np.asarray(o.vertices, np.float64), np.asarray(o.faces, np.int64))
    si = (np.asarray(i.vertices, np.float64), np.asarray(i.faces, np.int64))
    TV, TT, info = core.flesh_tets(so, [si], edge_length_rel=0.15, epsilon_rel=3e-3,
                                   num_opt_iter=20, num_threads=2)
    return so, si, TV, TT, info


# ------------------------------------------------------------------ helpers
def test_regular_tet_dihedral_and_orientation():
    TV = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], np.float64)
    TT = np.array([[0, 1, 2, 3]])
    TT2, nflip = core.orient_tets(TV, TT)
    assert core.tet_volumes(TV, TT2)[0] > 0
    assert nflip + (core.tet_volumes(TV, TT)[0] > 0) == 1
    A = core.dihedral_angles(TV, TT2)
    np.testing.assert_allclose(A, np.degrees(np.arccos(1 / 3)), atol=1e-9)


def test_right_corner_dihedral():
    TV = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64)
    A = core.dihedral_angles(TV, np.array([[0, 1, 2, 3]]))[0]
    # edges at the corner: 90 deg; edges of the slanted face: arccos(1/sqrt(3))
    np.testing.assert_allclose(np.sort(A), np.sort([90, 90, 90] + [np.degrees(np.arccos(1 / np.sqrt(3)))] * 3))


def test_boundary_faces_outward_on_two_tets():
    TV = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], np.float64)
    TT, _ = core.orient_tets(TV, np.array([[0, 1, 2, 3], [1, 2, 3, 4]]))
    BF, bt, _ = core.boundary_faces(TT)
    assert len(BF) == 6
    c = TV.mean(0)
    n = np.cross(TV[BF[:, 1]] - TV[BF[:, 0]], TV[BF[:, 2]] - TV[BF[:, 0]])
    assert (np.einsum("ij,ij->i", n, TV[BF].mean(1) - c) > 0).all()


def test_peel_removes_boundary_sliver_only():
    # a flat sliver glued on one face of a good tet: it is all boundary, peeled
    TV = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.4, 0.4, -0.01]], np.float64)
    TT, _ = core.orient_tets(TV, np.array([[0, 1, 2, 3], [0, 1, 2, 4]]))
    keep, n = core.peel_slivers(TV, TT, min_dihedral=5.0)
    assert n == 1 and keep.tolist() == [True, False]


def test_bad_input_raises():
    with pytest.raises(MeshError):
        core.flesh_tets((np.zeros((3, 3)), np.zeros((1, 3), np.int64)), [])
    V, F = np.eye(4, 3), np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 9]])
    with pytest.raises(MeshError):
        core.flesh_tets((V, F), [])


def test_mirror_asymmetry_zero_for_symmetric_points():
    P = np.array([[0, 0, 1], [0, 0, -1], [1, 2, 0.5], [1, 2, -0.5]], np.float64)
    a = core.mirror_asymmetry(P, size=2.0)
    assert a["max"] == 0.0
    b = core.mirror_asymmetry(P + [0, 0, 0.1], size=2.0)
    assert b["max"] == pytest.approx(0.2) and b["max_rel"] == pytest.approx(0.1)


# ------------------------------------------------------------------ spherical shell
@pytest.mark.slow
def test_shell_volume_and_quality(shell):
    so, si, TV, TT, info = shell
    vol = core.tet_volumes(TV, TT)
    assert (vol > 0).all()
    exact = 4 / 3 * np.pi * (R_OUT ** 3 - R_IN ** 3)
    assert vol.sum() == pytest.approx(exact, rel=0.03)
    # and much closer to the polyhedral shell it was given
    assert vol.sum() == pytest.approx(_poly_volume(*so) - _poly_volume(*si), rel=0.01)
    assert core.dihedral_angles(TV, TT).min() >= 5.0
    assert info.report["quality"]["n_inverted"] == 0
    r = np.linalg.norm(TV[TT].mean(1), axis=1)
    assert r.min() > R_IN * 0.9 and r.max() < R_OUT  # centroids in the shell


@pytest.mark.slow
def test_shell_labels_and_binding(shell):
    so, si, TV, TT, info = shell
    r = np.linalg.norm(TV[info.bface].mean(1), axis=1)
    lab = info.bface_label
    assert set(lab.tolist()) <= {1, 2}
    assert (lab[r > 0.5 * (R_IN + R_OUT)] == core.LABEL_SKIN).all()
    assert (lab[r < 0.5 * (R_IN + R_OUT)] == core.LABEL_SKIN + 1).all()
    # boundary is closed: outer and inner spheres each fully covered
    a = 0.5 * np.linalg.norm(np.cross(TV[info.bface[:, 1]] - TV[info.bface[:, 0]],
                                      TV[info.bface[:, 2]] - TV[info.bface[:, 0]]), axis=1)
    assert a[lab == 1].sum() == pytest.approx(4 * np.pi * R_OUT ** 2, rel=0.03)
    assert a[lab == 2].sum() == pytest.approx(4 * np.pi * R_IN ** 2, rel=0.05)
    # skin binding reproduces the node positions
    V, F = so
    P = np.einsum("pk,pkj->pj", info.skin_bary, V[F[info.skin_face]])
    np.testing.assert_allclose(P, TV[info.skin_nodes], atol=info.report["settings"]["label_tol_m"])
    assert np.allclose(info.skin_bary.sum(1), 1.0) and (info.skin_bary >= 0).all()
    BV, BF = si
    Pb = np.einsum("pk,pkj->pj", info.bone_bary, BV[BF[info.bone_face]])
    np.testing.assert_allclose(Pb, TV[info.bone_nodes], atol=info.report["settings"]["label_tol_m"])
    assert (info.bone_id == 0).all()
    # orientation of the boundary faces: outward on the outer sphere, inward on the inner
    cen = TV[info.bface].mean(1)
    n = np.cross(TV[info.bface[:, 1]] - TV[info.bface[:, 0]], TV[info.bface[:, 2]] - TV[info.bface[:, 0]])
    s = np.einsum("ij,ij->i", n, cen)
    assert (s[lab == 1] > 0).all() and (s[lab == 2] < 0).all()


@pytest.mark.slow
def test_shell_asymmetry_recorded(shell):
    _, _, TV, TT, info = shell
    a = info.report["asymmetry"]["all_nodes"]
    assert 0 <= a["median_rel"] <= a["max_rel"] < 0.5


@pytest.mark.slow
def test_task_outputs_roundtrip(shell, tmp_path):
    """The VTU the step writes reads back with meshio, with its point and cell data."""
    import meshio

    from tasks.template_tets import task

    _, _, TV, TT, info = shell
    pd, cd, arrays = task.outputs(TV, TT, info)
    data = task.vtu_bytes(TV, TT, pd, cd)
    p = tmp_path / "t.vtu"
    p.write_bytes(data)
    m = meshio.read(p)
    assert m.cells_dict["tetra"].shape == TT.shape
    assert set(m.point_data) >= {"surface_label", "skin_bound"}
    assert set(m.cell_data) >= {"volume_m3", "min_dihedral_deg"}
    assert task.vtu_bytes(TV, TT, pd, cd) == data  # deterministic bytes


# ------------------------------------------------------------------ real template
@pytest.mark.slow
@pytest.mark.sources
def test_template_tets_coarse(coarse_template):
    """The step on the real template (the session's coarse skin and bones) at a coarse
    setting."""
    from tasks._step import run_context
    from tasks.template_tets.task import template_tets

    store, outs = coarse_template
    with run_context(store, "template-coarse", mode="direct"):
        tets = template_tets(skin=outs["skin"], cranium=outs["cranium"], jaw=outs["jaw"],
                             edge_length_mm=16.0, epsilon_rel=4e-3, num_opt_iter=10)
    rep = store.load_json(tets["report"])
    A = store.load_arrays(tets["tets_npz"])
    TV, TT = A["TV"], A["TT"]
    assert rep["quality"]["n_inverted"] == 0 and (core.tet_volumes(TV, TT) > 0).all()
    assert rep["quality"]["min_dihedral_deg"]["min"] >= 5.0
    V, F, _ = store.load_mesh(outs["skin"])
    CV, CF, _ = store.load_mesh(outs["cranium"])
    JV, JF, _ = store.load_mesh(outs["jaw"])
    flesh = _poly_volume(V, F) - _poly_volume(CV, CF) - _poly_volume(JV, JF)
    assert core.tet_volumes(TV, TT).sum() == pytest.approx(flesh, rel=0.03)
    by = rep["counts"]["boundary_faces_by_label"]
    assert by["1"] > 0 and by["2"] > 0 and by["3"] > 0
    assert by["0"] <= 0.01 * sum(by.values())
    assert rep["asymmetry"]["all_nodes"]["max_rel"] < 0.1
