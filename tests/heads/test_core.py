"""anatomorph.tasks.heads: HM08 parsing and the varied-head generator (ground-truth landmarks)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import boundary_loops, closest_on_mesh
from anatomorph.tasks.heads import core, hm08


# ------------------------------------------------------------------ no sources needed
def test_macro_weights_partition_of_unity():
    for spec in (core.Spec(), core.Spec(gender=0.2, age=0.1, muscle=0.9, weight=0.3),
                 core.Spec(age=0.8, african=2, asian=0, caucasian=1)):
        w = core.macro_target_weights(spec)
        uni = sum(v for k, v in w.items() if "/universal-" in k)
        race = sum(v for k, v in w.items() if k.split("/")[-1].split("-")[0]
                   in ("african", "asian", "caucasian"))
        assert uni == pytest.approx(1.0) and race == pytest.approx(1.0)
        assert all(v > 0 for v in w.values())
    w = core.macro_target_weights(core.Spec(age=0.5, gender=1.0, muscle=0.5, weight=0.5))
    assert w["macrodetails/universal-male-young-averagemuscle-averageweight"] == 1.0
    assert not any("proportions" in k or "height" in k for k in w)  # 0.5 = no effect
    with pytest.raises(MeshError):
        core.macro_target_weights(core.Spec(age=1.5))


def test_spec_json_round_trip_and_transform():
    spec = core.random_spec(7)
    again = core.Spec.from_json(spec.to_json())
    assert again == spec and again.to_json() == spec.to_json()
    assert core.random_spec(7) == spec and core.random_spec(8) != spec
    T = spec.transform()
    A = T[:3, :3]
    s = spec.scale * core.UNITS[spec.unit]
    assert np.allclose(A @ A.T, s * s * np.eye(3)) and np.linalg.det(A) > 0
    assert 0.3 <= spec.scale <= 3.0
    with pytest.raises(MeshError, match="unit"):
        dataclasses.replace(spec, unit="ft").transform()
    with pytest.raises(MeshError, match="rotation"):
        dataclasses.replace(spec, rotation=np.diag([1.0, 1.0, -1.0]).tolist()).transform()


def test_parse_target_and_obj_tiny(tmp_path):
    (tmp_path / "a.target").write_text("# comment\n3 0.1 -0.2 0.3\n7 0 0 .001\n")
    vid, D = hm08.parse_target(tmp_path / "a.target")
    assert vid.tolist() == [3, 7] and np.allclose(D, [[0.1, -0.2, 0.3], [0, 0, 0.001]])
    (tmp_path / "m.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\nvt 0 0\ng body\n"
        "f 1/1 2/1 3/1 4/1\ng helper-x\nf 2 5 3\n")
    B = hm08.parse_obj(tmp_path / "m.obj")
    assert B.groups == ("body", "helper-x")
    F, src = B.triangulate(np.arange(2))
    assert F.tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 2]] and src.tolist() == [0, 0, 1]
    assert np.allclose(hm08.hm_to_canonical(np.array([[1.0, 2.0, 3.0]])), [[0.3, 0.2, -0.1]])
    assert np.linalg.det(hm08.R_HM_TO_CANON) == pytest.approx(1.0)


# ------------------------------------------------------------------ real HM08 data
@pytest.fixture(scope="session")
def anny_tree(tmp_path_factory):
    from anatomorph.tasks.sources.core import acquire

    cache = os.environ.get("ANATOMORPH_CACHE")
    root = Path(cache) / "sources" if cache else tmp_path_factory.mktemp("sources")
    return acquire("anny", root)


@pytest.fixture(scope="session")
def data(anny_tree):
    return core.load_head_data(anny_tree)


@pytest.mark.sources
def test_parse_base_obj(anny_tree):
    obj = hm08.anny_data_dir(anny_tree) / "mpfb2" / "3dobjs" / "base.obj"
    B = hm08.parse_obj(obj)
    assert B.V.shape == (19158, 3) and B.faces.shape == (18486, 4)


@pytest.mark.sources
def test_head_selection(data):
    assert data.n_skin == len(np.unique(data.F[: data.skin_faces]))
    assert len(data.hm08_vid) == len(np.unique(data.hm08_vid))
    # the selection is mirror-closed, so the same cut serves every head
    assert set(data.mirror[data.hm08_vid].tolist()) == set(data.hm08_vid.tolist())
    base_y = data.base.V[data.hm08_vid[: data.n_skin], 1]
    assert base_y.min() >= data.neck_cut_y_hm
    assert set(core.GEOMETRIC_LANDMARKS) | set(data.landmark_hm08) == set(core.LANDMARK_NAMES)


@pytest.mark.sources
def test_neutral_head_is_mirror_symmetric(data):
    h = core.make_head(data, core.NEUTRAL_SPEC)
    V = h.canonical()
    local = {v: i for i, v in enumerate(h.hm08_vid.tolist())}
    mi = np.array([local[m] for m in data.mirror[h.hm08_vid].tolist()])
    assert np.abs(V[mi] * [1, 1, -1] - V).max() < 1e-9
    for name, info in data.landmark_info["landmarks"].items():
        if "mirror" in info:
            twin = info["mirror"]
            assert data.mirror[info["hm08_vid"]] == data.landmark_hm08[twin], name
            assert np.allclose(h.landmarks[name] * [1, 1, -1], h.landmarks[twin], atol=1e-9)
        if name.endswith("_left"):
            assert h.landmarks[name][2] < 0, f"{name} is not on the subject's left (-Z)"
    for name in ("head_top", "nose_tip", "chin", "neck_start", "nose_bridge"):
        assert h.landmarks[name][2] == 0.0


@pytest.mark.sources
@pytest.mark.parametrize("spec", ["neutral", "demo", 3, 11])
def test_landmarks_sane_and_on_vertices(data, spec):
    demo = dataclasses.replace(core.DEMO_SPEC, unit="m")  # check in canonical metres
    spec = {"neutral": core.NEUTRAL_SPEC, "demo": demo}.get(spec) or \
        core.random_spec(spec, modifiers=data.modifiers, pose="identity")
    h = core.make_head(data, spec)
    L = h.landmarks
    for name in core.LANDMARK_NAMES:
        i = h.landmark_vid[name]
        if name in data.landmark_hm08:
            assert h.hm08_vid[i] == data.landmark_hm08[name]
        if i >= 0:
            assert np.array_equal(L[name], h.V[i])
    y = {k: p[1] for k, p in L.items()}
    assert y["head_top"] > y["nose_bridge"] > y["nose_tip"] > y["subnasale"] > y["upper_lip"]
    assert y["upper_lip"] >= y["lower_lip"] > y["chin"] > y["neck_start"]
    assert L["neck_start"][1] == pytest.approx(y["chin"] - 0.02)
    assert L["nose_tip"][0] == max(p[0] for p in L.values())  # most forward
    assert y["head_top"] == h.V[: h.n_skin, 1].max() or y["head_top"] > y["nose_bridge"]
    for side, sgn in (("left", -1), ("right", 1)):
        assert sgn * L[f"side_extreme_{side}"][2] == pytest.approx(
            sgn * (h.V[: h.n_skin, 2].min() if sgn < 0 else h.V[: h.n_skin, 2].max()), abs=0.02)
        assert sgn * L[f"eye_outer_{side}"][2] > sgn * L[f"eye_inner_{side}"][2] > 0
        assert sgn * L[f"mouth_corner_{side}"][2] > sgn * L[f"alar_{side}"][2] > 0


@pytest.mark.sources
def test_same_spec_same_bytes(data):
    spec = core.random_spec(5, modifiers=data.modifiers)
    a, b = core.make_head(data, spec), core.make_head(data, core.Spec.from_json(spec.to_json()))
    assert a.V.tobytes() == b.V.tobytes() and a.F.tobytes() == b.F.tobytes()
    assert all(a.landmarks[k].tobytes() == b.landmarks[k].tobytes() for k in a.landmarks)
    assert a.landmark_vid == b.landmark_vid


@pytest.mark.sources
@pytest.mark.parametrize("seed", [1, 2])
def test_pose_and_units_round_trip(data, seed):
    spec = core.random_spec(seed, modifiers=data.modifiers)
    h = core.make_head(data, spec)
    canon = dataclasses.replace(spec, rotation=np.eye(3).tolist(), scale=1.0, unit="m",
                                offset=[0.0, 0.0, 0.0])
    c = core.make_head(data, canon)
    assert np.allclose(c.T_canonical_to_target, np.eye(4))
    assert np.abs(h.canonical() - c.V).max() < 1e-9
    T = h.T_canonical_to_target
    for k, p in h.landmarks.items():
        assert np.allclose(np.linalg.solve(T[:3, :3], p - T[:3, 3]), c.landmarks[k], atol=1e-9)
    # the size really is in the requested unit
    d = lambda H: np.linalg.norm(H.landmarks["head_top"] - H.landmarks["chin"])  # noqa: E731
    assert d(h) == pytest.approx(d(c) * spec.scale * core.UNITS[spec.unit], rel=1e-9)
    assert 0.15 < d(c) < 0.35  # a human head, in metres


@pytest.mark.sources
@pytest.mark.parametrize("seed", [4, 9])
def test_random_head_is_one_closed_skin_but_the_neck(data, seed):
    h = core.make_head(data, core.random_spec(seed, modifiers=data.modifiers))
    Fs = h.F[: data.skin_faces]
    loops = boundary_loops(Fs)
    assert len(loops) == 1, [len(lp) for lp in loops]
    # the one loop is the neck cut: its base-mesh vertices lie just above the cut plane
    y = data.base.V[h.hm08_vid[loops[0]], 1]
    assert y.max() < data.base.V[data.landmark_hm08["chin"], 1]  # all below the chin
    assert boundary_loops(h.F[data.skin_faces:]) == []  # eyeballs are closed
    assert len(np.unique(core._components(Fs, len(h.V))[np.unique(Fs)])) == 1
    assert np.isfinite(h.V).all()


@pytest.mark.sources
@pytest.mark.slow
def test_remeshed_head(data):
    spec = dataclasses.replace(core.random_spec(6, modifiers=data.modifiers, pose="identity"),
                               remesh_edge=0.004)
    plain = core.make_head(data, dataclasses.replace(spec, remesh_edge=None))
    h = core.make_head(data, spec)
    E = np.concatenate([h.F[:, [0, 1]], h.F[:, [1, 2]], h.F[:, [2, 0]]])
    L = np.linalg.norm(h.V[E[:, 0]] - h.V[E[:, 1]], axis=1)
    assert 0.7 * 0.004 < np.median(L) < 1.3 * 0.004
    assert (h.hm08_vid == -1).all() and set(h.landmark_vid.values()) == {-1}
    # the landmarks are on the remeshed skin: fixed ones at the closest point to the HM08
    # vertex (within the remesh's deviation of it), rule-defined ones by their rule
    Fs = h.F[(h.F < h.n_skin).all(axis=1)]
    d, _, _, _ = closest_on_mesh(h.V[: h.n_skin], Fs, np.array(list(h.landmarks.values())))
    assert np.all(np.abs(d) < 1e-9)
    for k in h.landmarks:
        moved = np.linalg.norm(h.landmarks[k] - plain.landmarks[k])
        if k in core.GEOMETRIC_LANDMARKS:
            assert moved < 0.02, k
        else:
            assert moved < 0.004, k
    Vs = h.V[: h.n_skin]
    above = Vs[:, 1] > h.landmarks["chin"][1]
    assert h.landmarks["side_extreme_left"][2] == Vs[above, 2].min()
    assert h.landmarks["side_extreme_right"][2] == Vs[above, 2].max()
    assert 0 < h.n_skin < len(h.V)


@pytest.mark.sources
def test_bad_spec_names(data):
    with pytest.raises(MeshError, match="unknown local target"):
        core.make_head(data, core.Spec(targets={"nose/no-such|thing": 0.5}))
    with pytest.raises(MeshError, match="unknown expression"):
        core.make_head(data, core.Spec(expressions={"wink": 0.5}))
    with pytest.raises(MeshError, match="out of range"):
        core.make_head(data, core.Spec(targets={"head/head-oval": -0.5}))


@pytest.mark.sources
def test_landmark_table_matches_names():
    info = json.loads(core._LANDMARK_JSON.read_text())
    assert set(info["landmarks"]) == set(core.LANDMARK_NAMES)
    for name, rec in info["landmarks"].items():
        assert rec["kind"] == ("geometric" if name in core.GEOMETRIC_LANDMARKS else "fixed")
