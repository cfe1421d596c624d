"""Flesh tets: analytic oracles on a spherical shell, tiny helpers, and
one coarse run on the real template (slow, needs the sources)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks import tetmesh
from anatomorph.tasks.template.tets import core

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
                                   num_opt_iter=20)
    return so, si, TV, TT, info


# ------------------------------------------------------------------ helpers
def test_regular_tet_dihedral_and_orientation():
    TV = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], np.float64)
    TT = np.array([[0, 1, 2, 3]])
    TT2, nflip = tetmesh.orient_tets(TV, TT)
    assert tetmesh.tet_volumes(TV, TT2)[0] > 0
    assert nflip + (tetmesh.tet_volumes(TV, TT)[0] > 0) == 1
    A = tetmesh.dihedral_angles(TV, TT2)
    np.testing.assert_allclose(A, np.degrees(np.arccos(1 / 3)), atol=1e-9)


def test_right_corner_dihedral():
    TV = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64)
    A = tetmesh.dihedral_angles(TV, np.array([[0, 1, 2, 3]]))[0]
    # edges at the corner: 90 deg; edges of the slanted face: arccos(1/sqrt(3))
    np.testing.assert_allclose(np.sort(A), np.sort([90, 90, 90] + [np.degrees(np.arccos(1 / np.sqrt(3)))] * 3))


def test_boundary_faces_outward_on_two_tets():
    TV = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], np.float64)
    TT, _ = tetmesh.orient_tets(TV, np.array([[0, 1, 2, 3], [1, 2, 3, 4]]))
    BF, bt, _ = tetmesh.boundary_faces(TT)
    assert len(BF) == 6
    c = TV.mean(0)
    n = np.cross(TV[BF[:, 1]] - TV[BF[:, 0]], TV[BF[:, 2]] - TV[BF[:, 0]])
    assert (np.einsum("ij,ij->i", n, TV[BF].mean(1) - c) > 0).all()


def test_peel_removes_boundary_sliver_only():
    # a flat sliver glued on one face of a good tet: it is all boundary, peeled
    TV = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.4, 0.4, -0.01]], np.float64)
    TT, _ = tetmesh.orient_tets(TV, np.array([[0, 1, 2, 3], [0, 1, 2, 4]]))
    keep, n = tetmesh.peel_slivers(TV, TT, min_dihedral=5.0)
    assert n == 1 and keep.tolist() == [True, False]


def test_bad_input_raises():
    with pytest.raises(MeshError):
        core.flesh_tets((np.zeros((3, 3)), np.zeros((1, 3), np.int64)), [])
    V, F = np.eye(4, 3), np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 9]])
    with pytest.raises(MeshError):
        core.flesh_tets((V, F), [])


def test_mirror_asymmetry_zero_for_symmetric_points():
    P = np.array([[0, 0, 1], [0, 0, -1], [1, 2, 0.5], [1, 2, -0.5]], np.float64)
    a = tetmesh.mirror_asymmetry(P, size=2.0)
    assert a["max"] == 0.0
    b = tetmesh.mirror_asymmetry(P + [0, 0, 0.1], size=2.0)
    assert b["max"] == pytest.approx(0.2) and b["max_rel"] == pytest.approx(0.1)


# ------------------------------------------------------------------ spherical shell
@pytest.mark.slow
def test_shell_volume_and_quality(shell):
    so, si, TV, TT, info = shell
    vol = tetmesh.tet_volumes(TV, TT)
    assert (vol > 0).all()
    exact = 4 / 3 * np.pi * (R_OUT ** 3 - R_IN ** 3)
    assert vol.sum() == pytest.approx(exact, rel=0.03)
    # and much closer to the polyhedral shell it was given
    assert vol.sum() == pytest.approx(_poly_volume(*so) - _poly_volume(*si), rel=0.01)
    assert tetmesh.dihedral_angles(TV, TT).min() >= 5.0
    assert info.report["quality"]["n_inverted"] == 0
    r = np.linalg.norm(TV[TT].mean(1), axis=1)
    assert r.min() > R_IN * 0.9 and r.max() < R_OUT  # centroids in the shell


@pytest.mark.slow
def test_shell_labels_and_binding(shell):
    so, si, TV, TT, info = shell
    r = np.linalg.norm(TV[info.bface].mean(1), axis=1)
    lab = info.bface_label
    assert set(lab.tolist()) <= {1, 2}
    assert (lab[r > 0.5 * (R_IN + R_OUT)] == tetmesh.LABEL_SKIN).all()
    assert (lab[r < 0.5 * (R_IN + R_OUT)] == tetmesh.LABEL_SKIN + 1).all()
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

    _, _, TV, TT, info = shell
    pd, cd, arrays = tetmesh.output_fields(TV, TT, info)
    data = tetmesh.vtu_bytes(TV, TT, pd, cd)
    p = tmp_path / "t.vtu"
    p.write_bytes(data)
    m = meshio.read(p)
    assert m.cells_dict["tetra"].shape == TT.shape
    assert set(m.point_data) >= {"surface_label", "skin_bound"}
    assert set(m.cell_data) >= {"volume_m3", "min_dihedral_deg"}
    assert tetmesh.vtu_bytes(TV, TT, pd, cd) == data  # deterministic bytes


# ------------------------------------------------------------------ real template
@pytest.mark.slow
@pytest.mark.sources
def test_template_tets_coarse(coarse_template):
    """The step on the real template (the session's coarse skin and bones) at a coarse
    setting."""
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.template.tets.task import template_tets

    store, outs = coarse_template
    with run_context(store, "template-coarse", mode="direct"):
        tets = template_tets(skin=outs["skin"], cranium=outs["cranium"], jaw=outs["jaw"],
                             edge_length_mm=16.0, epsilon_rel=4e-3, num_opt_iter=10)
    rep = store.load_json(tets["report"])
    A = store.load_arrays(tets["tets_npz"])
    TV, TT = A["TV"], A["TT"]
    assert rep["quality"]["n_inverted"] == 0 and (tetmesh.tet_volumes(TV, TT) > 0).all()
    assert rep["quality"]["min_dihedral_deg"]["min"] >= 5.0
    V, F, _ = store.load_mesh(outs["skin"])
    CV, CF, _ = store.load_mesh(outs["cranium"])
    JV, JF, _ = store.load_mesh(outs["jaw"])
    flesh = _poly_volume(V, F) - _poly_volume(CV, CF) - _poly_volume(JV, JF)
    assert tetmesh.tet_volumes(TV, TT).sum() == pytest.approx(flesh, rel=0.03)
    by = rep["counts"]["boundary_faces_by_label"]
    assert by["1"] > 0 and by["2"] > 0 and by["3"] > 0
    assert by["0"] <= 0.01 * sum(by.values())
    # exactly mirror symmetric (the template skin and bones are): the node mirror map
    tm, te = A["tmirror"], A["tet_mirror"]
    assert np.array_equal(TV[tm], TV * [1, 1, -1]) and np.array_equal(tm[tm], np.arange(len(TV)))
    assert np.array_equal(np.sort(tm[TT[te]], axis=1), np.sort(TT, axis=1))
    assert rep["asymmetry"]["exact_node_mirror_map"] and rep["asymmetry"]["all_nodes"]["max_rel"] == 0.0
    c = tetmesh.mesh_checks(TT)
    assert c["manifold"] and c["closed"]
    # the Dirichlet node sets of the simulation (bone nodes by bone, skin nodes) are symmetric
    for ids in (A["bone_nodes"][A["bone_id"] == 0], A["bone_nodes"][A["bone_id"] == 1], A["skin_nodes"],
                A["skin_nodes"][A["skin_on_cap"].astype(bool)]):
        assert np.array_equal(np.sort(tm[ids]), np.sort(ids))


# ------------------------------------------------------------------ exact mirror symmetry
def _symmetric_sphere(sub, r):
    """An icosphere made exactly mirror symmetric about Z = 0 (pairs matched, one side
    copied with z negated, the midline at z = 0)."""
    from scipy.spatial import cKDTree

    m = trimesh.creation.icosphere(sub, r)
    V = np.array(m.vertices, np.float64)
    F = np.array(m.faces, np.int64)
    _, j = cKDTree(V).query(V * [1, 1, -1])
    assert (j[j] == np.arange(len(V))).all()
    V[j[V[:, 2] < 0]] = V[V[:, 2] < 0] * [1, 1, -1]  # the z > 0 side from the z < 0 side
    V[j == np.arange(len(V)), 2] = 0.0
    assert tetmesh.exact_mirror_map(V) is not None
    return V, F


def test_exact_mirror_map_and_surface_mirror():
    V, F = _symmetric_sphere(1, 1.0)
    m = tetmesh.exact_mirror_map(V)
    assert np.array_equal(V[m], V * [1, 1, -1]) and (m[m] == np.arange(len(V))).all()
    vmap, fmap, perm = core.surface_mirror(V, F)
    for f in range(len(F)):
        assert list(F[fmap[f]]) == [vmap[F[f, p]] for p in perm[f]]
    W = V.copy()
    W[0, 2] += 1e-12
    assert tetmesh.exact_mirror_map(W) is None and core.surface_mirror(W, F) is None


def test_mesh_checks_on_two_tets():
    TV = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], np.float64)
    TT, _ = tetmesh.orient_tets(TV, np.array([[0, 1, 2, 3], [1, 2, 3, 4]]))
    c = tetmesh.mesh_checks(TT)
    assert c["manifold"] and c["closed"] and c["nonmanifold_boundary_edges"] == 0
    # two tets glued along an edge only: closed, but that edge is in 4 boundary faces
    TV2 = np.r_[TV, [[2, 2, 2], [2, 1, 1]]]
    T2, _ = tetmesh.orient_tets(TV2, np.array([[0, 1, 2, 3], [1, 2, 5, 6]]))
    c2 = tetmesh.mesh_checks(T2)
    assert c2["closed"] and c2["nonmanifold_boundary_edges"] == 1


@pytest.fixture(scope="module")
def sym_shell():
    so = _symmetric_sphere(3, R_OUT)
    si = _symmetric_sphere(2, R_IN)
    TV, TT, info = core.flesh_tets(so, [si], edge_length_rel=0.15, epsilon_rel=3e-3,
                                   num_opt_iter=20, symmetric=True)
    return so, si, TV, TT, info


def _assert_exact_mirror(TV, TT, info):
    tm, te = info.tmirror, info.tet_mirror
    assert np.array_equal(TV[tm], TV * [1, 1, -1])          # exact, floating-point equality
    assert np.array_equal(tm[tm], np.arange(len(TV)))        # an involution
    assert np.array_equal(np.sort(tm[TT[te]], axis=1), np.sort(TT, axis=1))  # tets -> tets
    assert (te != np.arange(len(TT))).all() and np.array_equal(te[te], np.arange(len(TT)))
    assert (tetmesh.tet_volumes(TV, TT) > 0).all()
    c = tetmesh.mesh_checks(TT)
    assert c["manifold"] and c["closed"]
    # node labels (which surfaces a node's boundary faces lie on) are mirror symmetric
    lab = np.zeros(len(TV), np.int64)
    for k in range(int(info.bface_label.max()) + 1):
        lab[np.unique(info.bface[info.bface_label == k])] |= 1 << k
    assert np.array_equal(lab[tm], lab)
    a = info.report["asymmetry"]
    assert a["exact_node_mirror_map"] and a["all_nodes"]["max"] == 0.0
    assert info.report["symmetry"]["checks"]["closed"]


@pytest.mark.slow
def test_symmetric_shell_exact_mirror(sym_shell):
    so, si, TV, TT, info = sym_shell
    _assert_exact_mirror(TV, TT, info)
    vol = tetmesh.tet_volumes(TV, TT)
    assert vol.sum() == pytest.approx(_poly_volume(*so) - _poly_volume(*si), rel=0.01)
    assert tetmesh.dihedral_angles(TV, TT).min() >= 5.0
    assert set(info.bface_label.tolist()) <= {1, 2}
    # the skin binding of mirror nodes is the mirror binding (face, barycentrics)
    V, F = so
    P = np.einsum("pk,pkj->pj", info.skin_bary, V[F[info.skin_face]])
    j = np.searchsorted(info.skin_nodes, info.tmirror[info.skin_nodes])
    assert np.array_equal(info.skin_nodes[j], info.tmirror[info.skin_nodes])
    pair = info.tmirror[info.skin_nodes] != info.skin_nodes  # (a cap node binds to either side)
    assert pair.sum() > 0.8 * len(pair)
    np.testing.assert_allclose(P[j][pair], (P * [1, 1, -1])[pair], atol=1e-15)
    # the task's outputs carry the mirror maps
    _, _, arrays = tetmesh.output_fields(TV, TT, info)
    assert np.array_equal(arrays["tmirror"], info.tmirror)
    assert np.array_equal(arrays["tet_mirror"], info.tet_mirror)


@pytest.mark.slow
def test_symmetric_needs_symmetric_input():
    V, F = _symmetric_sphere(1, R_OUT)
    W = V.copy()
    W[np.argmax(W[:, 2]), 2] += 1e-3
    with pytest.raises(MeshError, match="not symmetric"):
        core.flesh_tets((W, F), [], symmetric=True)
    # "auto" meshes the whole domain instead, and says why
    TV, TT, info = core.flesh_tets((W, F), [], edge_length_rel=0.3, epsilon_rel=3e-3,
                                   num_opt_iter=5, symmetric="auto")
    assert info.tmirror is None and len(TT) > 0
    assert "not exactly" in info.report["symmetry"]["reason"]
