"""Landmark detection (§6): HM08 heads with ground truth, mirror symmetry, error cases."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.target.landmarks.core import LANDMARK_NAMES, Landmark, detect_landmarks

#: landmarks the rules place reliably within a few mm on HM08 heads (bench/landmarks.py)
RELIABLE = ("nose_tip", "nose_bridge", "subnasale", "upper_lip", "lower_lip", "chin",
            "mouth_corner_left", "mouth_corner_right")
#: eye corners from the eye-opening loop
EYES = ("eye_inner_left", "eye_inner_right", "eye_outer_left", "eye_outer_right")
LOOSE = EYES
#: tuning heads (seeds 100-129 were used to tune the rules; the bench uses 1000-1029)
TUNE_SEEDS = (100, 101, 102, 103)


@pytest.fixture(scope="module")
def head_data():
    from anatomorph.tasks.heads.core import load_head_data
    from anatomorph.tasks.sources.core import acquire
    return load_head_data(acquire("anny", "cache/sources"))


def _canonical_case(data, spec):
    from anatomorph.tasks.target.clean.core import clean_mesh
    from anatomorph.tasks.heads.core import make_head
    h = make_head(data, spec)
    T = h.T_canonical_to_target
    A, t = T[:3, :3], T[:3, 3]
    Vc = np.linalg.solve(A, (h.V - t).T).T
    gt = {k: np.linalg.solve(A, p - t) for k, p in h.landmarks.items()}
    c = clean_mesh(Vc, h.F)
    return c.V, c.F, gt


def _err_mm(L, gt, names):
    return {k: 1000 * float(np.linalg.norm(L[k].position - gt[k])) for k in names}


@pytest.mark.sources
def test_neutral_head_fixed_landmarks(head_data):
    from anatomorph.tasks.heads.core import NEUTRAL_SPEC
    V, F, gt = _canonical_case(head_data, NEUTRAL_SPEC)
    L = detect_landmarks(V, F)
    assert tuple(L) == LANDMARK_NAMES
    for k, lm in L.items():
        assert isinstance(lm, Landmark) and lm.position.shape == (3,)
        assert 0.0 <= lm.confidence <= 1.0 and lm.rule
    e = _err_mm(L, gt, RELIABLE + ("head_top", "neck_start"))
    assert max(e.values()) < 4.0, e
    e = _err_mm(L, gt, LOOSE)
    assert max(e.values()) < 10.0, e


@pytest.mark.sources
def test_neutral_head_mirror_symmetric(head_data):
    from anatomorph.tasks.heads.core import NEUTRAL_SPEC
    V, F, _ = _canonical_case(head_data, NEUTRAL_SPEC)
    L = detect_landmarks(V, F)
    M = np.array([1.0, 1.0, -1.0])
    for k in LANDMARK_NAMES:
        if k.endswith("_left"):
            r = k[: -len("_left")] + "_right"
            d = 1000 * np.linalg.norm(L[k].position * M - L[r].position)
            assert d < 1.0, (k, d)
        elif not k.endswith("_right"):
            assert abs(L[k].position[2]) < 1e-3, k


@pytest.fixture(scope="module")
def tune_errors(head_data):
    from anatomorph.tasks.heads.core import random_spec
    rows = []
    for seed in TUNE_SEEDS:
        spec = random_spec(seed, remesh=(seed % 2 == 1), pose="random",
                           modifiers=head_data.modifiers)
        V, F, gt = _canonical_case(head_data, spec)
        rows.append(_err_mm(detect_landmarks(V, F), gt, RELIABLE + EYES))
    return rows


@pytest.mark.sources
@pytest.mark.slow
def test_accuracy_on_varied_heads(tune_errors):
    # medians over 4 varied heads (2 remeshed); measured 1.3 mm / 2.5 mm (30 heads:
    # see bench/landmarks.py)
    rel = [r[k] for r in tune_errors for k in RELIABLE]
    eye = [r[k] for r in tune_errors for k in EYES]
    assert np.median(rel) < 2.0, np.median(rel)
    assert np.median(eye) < 3.5, np.median(eye)
    for k in EYES:  # every eye corner, not just the pooled median
        assert np.median([r[k] for r in tune_errors]) < 6.0, k


def test_no_nose_raises():
    # an ellipsoid "head": symmetric, no nose on the profile
    m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    V = np.asarray(m.vertices) * np.array([0.1, 0.12, 0.08])
    F = np.asarray(m.faces, dtype=np.int64)
    with pytest.raises(MeshError, match="landmarks.json"):
        detect_landmarks(V, F)


def test_no_profile_raises():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    V = np.asarray(m.vertices) + np.array([0.0, 0.0, 0.3])  # entirely off Z = 0
    with pytest.raises(MeshError, match="landmarks.json"):
        detect_landmarks(V, np.asarray(m.faces, dtype=np.int64))


def test_bad_arrays_raise():
    with pytest.raises(MeshError):
        detect_landmarks(np.zeros((3, 2)), np.zeros((1, 3), dtype=np.int64))


def test_filled_faces_from_maps():
    from anatomorph.tasks.target.landmarks.task import filled_faces
    clean_fid = np.array([0, 1, -1, 3, -1])   # clean: faces 2 and 4 filled holes
    head_fid = np.array([0, 2, 3, -1, 4])     # headcut: kept faces + one cap face
    assert filled_faces(clean_fid, head_fid).tolist() == [False, True, False, True, True]


def test_render_landmarks_png(tmp_path):
    from anatomorph.tasks.previews.landmarks import render_landmarks
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    p = render_landmarks(np.asarray(m.vertices), np.asarray(m.faces), {"nose_tip": [0.1, 0, 0]},
                         tmp_path / "l.png", truth={"nose_tip": [0.1, 0.01, 0]}, zoom=True)
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_binned_ray_hits_match_testing_every_triangle():
    """The gridded visibility test gives exactly the all-pairs answer (random triangles,
    rays from one origin; some triangles reach behind the origin)."""
    from anatomorph.tasks.target.landmarks.features import _ray_hits, _ray_hits_all

    rng = np.random.default_rng(5)
    C0 = rng.normal(size=(3000, 3)) * 0.05 + [0.0, 0.2, 0.0]
    A, B, C = (C0 + rng.normal(size=C0.shape) * 0.01 for _ in range(3))
    A[:20] = rng.normal(size=(20, 3)) * 0.3          # long triangles, some behind
    O = np.zeros(3)
    D = rng.normal(size=(800, 3)) * 0.06 + [0.0, 0.25, 0.0]
    got = _ray_hits(O, D, A, B, C, cells=16)
    assert 0 < got.sum() < len(D)
    assert np.array_equal(got, _ray_hits_all(O, D, A, B, C))
