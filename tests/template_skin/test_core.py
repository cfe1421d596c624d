"""Template skin: Catmull-Clark, symmetrize, cap, intersections (tiny meshes), and the
real HM08 template (``sources``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import boundary_loops
from anatomorph.tasks.heads import core as heads_core
from anatomorph.tasks.template.skin import core

REFLECT = np.array([1.0, 1.0, -1.0])


# ------------------------------------------------------------------ tiny meshes
def _cube_quads():
    V = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])
    # outward quads (counter-clockwise seen from outside)
    Q = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6],
                  [0, 2, 6, 4], [1, 5, 7, 3]], dtype=np.int64)
    mirror = np.array([1, 0, 3, 2, 5, 4, 7, 6])  # z -> -z flips the last bit
    return V, Q, mirror


def _grid(n=3):
    """Open n x n quad grid in the plane y = 0, symmetric about z = 0."""
    xs = np.linspace(-1, 1, n + 1)
    V = np.array([[x, 0.0, z] for x in xs for z in xs])
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    Q = np.array([[idx[i, j], idx[i, j + 1], idx[i + 1, j + 1], idx[i + 1, j]]
                  for i in range(n) for j in range(n)])
    mirror = idx[:, ::-1].ravel()
    return V, Q, mirror


def test_catmull_clark_cube_keeps_ids_counts_and_known_positions():
    V, Q, mirror = _cube_quads()
    r = core.catmull_clark(V, Q, mirror)
    assert len(r.V) == 8 + 12 + 6 and r.Q.shape == (24, 4)
    # face points are the face centres, edge points of a cube: 3/4 of the edge midpoint
    assert np.allclose(r.V[20:], V[Q].mean(axis=1))
    mid = V[r.edges].mean(axis=1)
    assert np.allclose(r.V[8:20], 0.75 * mid)
    # the original corners keep their index and move to 5/9 of the way (valence 3)
    assert np.allclose(r.V[:8], V * (5.0 / 9.0))
    # sub-quad of corner c starts at the original vertex
    assert (r.Q[:, 0] == Q.ravel()).all()
    assert core.symmetry_error(r.V, r.mirror) == 0.0
    F = core.split_quads(r.Q)
    assert (core.edge_use_counts(F) == 2).all() and core.signed_volume(r.V, F) > 0
    fm = core.mirror_faces(F, r.mirror)
    assert (np.sort(r.mirror[F], axis=1) == np.sort(F[fm], axis=1)).all()


def test_catmull_clark_boundary_rules_on_open_grid():
    V, Q, mirror = _grid(2)
    r = core.catmull_clark(V, Q, mirror)
    # a flat grid stays flat; boundary edge points are midpoints; boundary vertices follow
    # the crease rule (a + 6 p + b) / 8
    assert np.allclose(r.V[:, 1], 0.0)
    onb = np.isclose(np.abs(V[:, [0, 2]]), 1).any(axis=1)
    for i, (a, b) in enumerate(r.edges):
        same_side = (np.isclose(V[a], V[b]) & np.isclose(np.abs(V[a]), 1))[[0, 2]].any()
        if onb[a] and onb[b] and same_side:
            assert np.allclose(r.V[len(V) + i], 0.5 * (V[a] + V[b]))
    assert np.allclose(r.V[0], 0.75 * V[0] + 0.125 * (V[1] + V[3]))  # corner (-1, -1)
    assert np.allclose(r.V[1], 0.75 * V[1] + 0.125 * (V[0] + V[2]))  # side midpoint
    assert np.allclose(r.V[4], V[4])  # centre of a flat regular grid stays
    assert core.symmetry_error(r.V, r.mirror) < 1e-15


def test_catmull_clark_rejects_nonmanifold():
    V = np.zeros((6, 3))
    V[:, 0] = np.arange(6)
    Q = np.array([[0, 1, 2, -1], [0, 1, 3, -1], [0, 1, 4, -1]])
    with pytest.raises(MeshError):
        core.catmull_clark(V, Q)


def test_symmetrize_is_exact_and_snaps_plane():
    rng = np.random.default_rng(0)
    V, Q, mirror = _grid(4)
    W = core.symmetrize(V + rng.normal(scale=1e-3, size=V.shape), mirror)
    assert (W[mirror] == W * REFLECT).all()
    assert (W[mirror == np.arange(len(V)), 2] == 0).all()
    with pytest.raises(MeshError):
        core.symmetrize(V, np.zeros(len(V), dtype=np.int64))


def test_cap_closes_an_open_box_symmetrically():
    V, Q, mirror = _cube_quads()
    F = core.split_quads(Q[1:])  # drop the x = -1 face: one boundary loop of 4
    V2, F2, m2, loops = core.cap_boundary(V, F, mirror)
    assert [len(x) for x in loops] == [4] and len(V2) == 9 and V2[8, 2] == 0
    assert (core.edge_use_counts(F2) == 2).all() and core.signed_volume(V2, F2) > 0
    assert core.symmetry_error(V2, m2) == 0.0


def test_meshes_intersect_detects_crossings(make_sphere):
    Va, Fa = make_sphere(2, 1.0)
    Vb, Fb = make_sphere(2, 0.5, (0.9, 0, 0))
    Vc, Fc = make_sphere(2, 0.3)
    assert core.meshes_intersect(Va, Fa, Vb, Fb) > 0
    assert core.meshes_intersect(Va, Fa, Vc, Fc) == 0


# ------------------------------------------------------------------ real HM08 data
@pytest.fixture(scope="module")
def hm():
    from anatomorph.tasks.store import default_root
    from anatomorph.tasks.sources.core import acquire
    from anatomorph.tasks.template.skin.task import load_hm08

    tree = acquire("anny", default_root() / "sources")
    base, mirror, side = load_hm08(tree)
    info = json.loads((Path(__file__).resolve().parents[2] / "templates"
                       / "hm08_landmarks.json").read_text())
    return tree, base, mirror, side, info


@pytest.fixture(scope="module")
def T(hm):
    _, base, mirror, side, info = hm
    return core.build_skin(base, mirror, side, info, refine=1)


@pytest.mark.sources
def test_exact_mirror_symmetry(T):
    assert np.abs(T.V[T.mirror] - T.V * REFLECT).max() <= 1e-12
    for k in ("teeth_upper", "teeth_lower", "tongue"):
        p = T.parts[k]
        assert np.abs(p["V"][p["mirror"]] - p["V"] * REFLECT).max() <= 1e-12, k
    L, R = T.parts["eye_l"], T.parts["eye_r"]
    assert np.abs(R["V"][L["mirror"]] - L["V"] * REFLECT).max() <= 1e-12
    assert np.abs(L["V"][R["mirror"]] - R["V"] * REFLECT).max() <= 1e-12
    assert (L["V"][:, 2] < 0).all() and (R["V"][:, 2] > 0).all()  # left = -Z
    # the triangle mesh is topologically symmetric too
    assert (np.sort(T.mirror[T.F], axis=1) == np.sort(T.F[T.face_mirror], axis=1)).all()


@pytest.mark.sources
def test_skin_size_and_same_vertices_as_test_heads(T, hm):
    tree = hm[0]
    assert 15_000 <= T.n_open <= 20_000
    data = heads_core.load_head_data(tree)
    n0 = data.n_skin
    assert (T.hm08_vid[:n0] == data.hm08_vid[:n0]).all() and (T.hm08_vid[n0:] == -1).all()
    # same origin as the neutral test head: unrefined vertices coincide exactly
    h = heads_core.make_head(data, heads_core.NEUTRAL_SPEC)
    assert np.abs(T.base_V - h.V[:n0]).max() < 1e-12


@pytest.mark.sources
def test_catmull_clark_keeps_original_ids(T, hm):
    base = hm[1]
    n0 = len(T.base_V)
    assert (T.level[:n0] == 0).all() and (T.level[n0:T.n_open] == 1).all()
    # CC moves each HM08 vertex only a little; the first sub-quad corners are HM08 ids
    shift = np.linalg.norm(T.V[:n0] - T.base_V, axis=1)
    assert np.median(shift) < 1e-3 and shift.max() < 6e-3
    assert (T.Q[:, 0] < n0).all()
    E = T.cc_edges[0]
    assert len(E) + len(T.cc_faces[0]) + n0 == T.n_open
    lm = json.loads((Path(__file__).resolve().parents[2] / "templates"
                     / "hm08_landmarks.json").read_text())["landmarks"]
    for name, v in lm.items():
        if "hm08_vid" in v:
            assert T.hm08_vid[T.landmarks[name]["vid"]] == v["hm08_vid"], name
    del base


@pytest.mark.sources
def test_closed_oriented_skin_after_cap(T):
    assert T.boundary_loops_open == [92] and T.boundary_loops_closed == []
    assert (core.edge_use_counts(T.F) == 2).all()
    assert (core.edge_use_counts(T.F[:T.m_open]) != 2).sum() == 92
    assert core.signed_volume(T.V, T.F) > 0
    # consistent orientation: every undirected edge used once in each direction
    E = np.concatenate([T.F[:, [0, 1]], T.F[:, [1, 2]], T.F[:, [2, 0]]])
    assert len(np.unique(E, axis=0)) == len(E)
    for k in ("eye_l", "eye_r", "tongue"):
        p = T.parts[k]
        assert (core.edge_use_counts(p["F"]) == 2).all(), k
        assert core.signed_volume(p["V"], p["F"]) > 0, k
    for k in ("teeth_upper", "teeth_lower"):  # open horseshoe shells, as in HM08
        assert [len(x) for x in boundary_loops(T.parts[k]["F"])] == [76]


@pytest.mark.sources
def test_parts_do_not_intersect_the_skin(T):
    import igl

    for k in ("eye_l", "eye_r", "tongue", "teeth_lower"):
        p = T.parts[k]
        assert core.meshes_intersect(T.V, T.F, p["V"], p["F"]) == 0, k
        # the parts sit in the cavities (eye pockets, mouth bag): outside the flesh
        w = igl.fast_winding_number(T.V, T.F, p["V"])
        assert (w < 0.5).all(), k


@pytest.mark.sources
def test_landmarks(T):
    L = T.landmarks
    assert list(L) == list(heads_core.LANDMARK_NAMES)
    for a in ("side_extreme", "eye_inner", "eye_outer", "mouth_corner", "alar"):
        pl, pr = L[f"{a}_left"], L[f"{a}_right"]
        assert (pl["position"] * REFLECT == pr["position"]).all(), a
        assert pl["position"][2] < 0 < pr["position"][2], a
        assert T.mirror[pl["vid"]] == pr["vid"], a
    for a in ("head_top", "nose_bridge", "nose_tip", "subnasale", "upper_lip", "lower_lip",
              "chin", "neck_start"):
        assert L[a]["position"][2] == 0.0, a
    P = {k: v["position"] for k, v in L.items()}
    assert P["head_top"][1] > P["nose_bridge"][1] > P["nose_tip"][1] > P["subnasale"][1] \
        > P["upper_lip"][1] > P["chin"][1] > P["neck_start"][1]
    assert P["nose_tip"][0] == max(p[0] for p in P.values())


@pytest.mark.sources
@pytest.mark.slow
def test_cached_step_outputs_and_cache_hit(tmp_path):
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.store import Store, default_root
    from anatomorph.tasks.sources.task import pin_params, sources
    from anatomorph.tasks.template.skin.task import template_skin

    (tmp_path / "sources").symlink_to(default_root() / "sources", target_is_directory=True)
    st = Store(tmp_path)
    with run_context(st, mode="direct") as rc:
        src = sources(**pin_params("anny"))
        out = template_skin(sources=src["manifest"])
        again = template_skin(sources=src["manifest"])
    assert [e.status for e in rc.events][-2:] == ["ran", "reused"] and out == again
    assert set(out) == {"skin", "parts", "mirror", "landmarks", "report"}
    V, F, fields = st.load_mesh(out["skin"])
    mir = st.load_arrays(out["mirror"])
    assert np.abs(V[mir["mirror"]] - V * REFLECT).max() <= 1e-12
    assert (core.edge_use_counts(F) == 2).all() and int(fields["is_cap"].sum()) == 1
    parts = st.load_arrays(out["parts"])
    for k in core.PART_GROUPS:
        assert parts[f"{k}_V"].shape[1] == 3 and parts[f"{k}_F"].shape[1] == 3
    rep = st.load_json(out["report"])
    assert rep["skin"]["boundary_loops_after_cap"] == [] and rep["skin"]["symmetry_error"] == 0
    lm = st.load_json(out["landmarks"])["landmarks"]
    assert set(lm) == set(heads_core.LANDMARK_NAMES)
