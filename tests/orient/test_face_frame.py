"""The orientation's face-prior fallback (tasks.target.orient.face_frame) on generated HM08 heads
(the pinned anny and mediapipe wheels): a posed head gets its frame back, non-faces are
refused, the result is deterministic, and the step falls back only when the rules fail."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from anatomorph.tasks.errors import InputError
from anatomorph.tasks.target.orient import face_frame

pytestmark = pytest.mark.sources


def _angle(A, B):
    Ra = A[:3, :3] / np.cbrt(np.linalg.det(A[:3, :3]))
    Rb = B[:3, :3] / np.cbrt(np.linalg.det(B[:3, :3]))
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra @ Rb.T) - 1) / 2, -1, 1))))


def test_axis_frames_are_the_24_rotations():
    Rs = face_frame.axis_frames()
    assert len(Rs) == 24 and len({tuple(R.ravel()) for R in Rs}) == 24
    for R in Rs:
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)


def test_posed_head_gets_its_frame_back_deterministically(face_models, face_heads):
    h = face_heads[1]  # random shape, pose, unit and scale
    T_true = np.linalg.inv(h.T_canonical_to_target)
    r = face_frame.frame_from_face(h.V, h.F, face_models)
    assert r.orientation is not None, r.reason
    o = r.orientation
    assert _angle(o.T_target_to_canonical, T_true) < 5.0, r.details
    # the nose tip at the origin, the scale to template size within the spread of heads
    nose = o.T_target_to_canonical[:3, :3] @ np.asarray(h.landmarks["nose_tip"]) \
        + o.T_target_to_canonical[:3, 3]
    assert np.linalg.norm(nose) * 1000 < 8.0, nose
    s_true = np.cbrt(np.linalg.det(T_true[:3, :3]))
    assert 0.8 < o.scale / s_true < 1.25
    # a real profile on Z = 0 through the origin
    assert len(o.profile) > 100 and np.abs(o.profile[:, 2]).max() < 1e-6
    assert np.allclose(o.T_canonical_to_target @ o.T_target_to_canonical, np.eye(4), atol=1e-9)
    assert r.details["face_score"] >= face_frame.MIN_FACE_SCORE
    again = face_frame.frame_from_face(h.V, h.F, face_models)
    assert np.array_equal(again.orientation.T_target_to_canonical, o.T_target_to_canonical)


@pytest.mark.parametrize("shape", ["torus", "bumpy sphere"])
def test_non_faces_are_refused(face_models, shape):
    if shape == "torus":
        m = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=48,
                                   minor_sections=24)
        V, F = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    else:
        m = trimesh.creation.icosphere(subdivisions=4)
        V, F = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
        rng = np.random.default_rng(3)
        bumps = rng.normal(size=(6, 3))
        bumps /= np.linalg.norm(bumps, axis=1, keepdims=True)
        d = V @ bumps.T
        V = V * (1 + 0.25 * np.exp(-((1 - d) / 0.05)).sum(1))[:, None]
    r = face_frame.frame_from_face(V * 90.0, F, face_models)
    assert r.orientation is None and r.reason


def test_step_falls_back_only_when_the_rules_fail(face_models, face_heads):
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.store import Store
    from anatomorph.tasks.target.orient.task import orient
    from anatomorph.tasks.sources.task import pin_params, sources

    h = face_heads[1]
    store = Store()
    mesh = store.put_mesh(h.V, h.F)
    ball = trimesh.creation.icosphere(subdivisions=3)
    sphere = store.put_mesh(np.asarray(ball.vertices) * 0.1, np.asarray(ball.faces, np.int64))
    with run_context(store, "test-orient-face-frame", mode="direct"):
        models = sources(**pin_params("mediapipe"))["manifest"]
        # rules forced to fail (no confidence is enough): the face prior's frame
        out = orient(mesh=mesh, models=models, min_confidence=1.01)
        o = store.load_json(out["orientation"])
        ff = o["details"]["face_frame"]
        assert "not found reliably" in ff["rule_failed"] and ff["face_score"] >= 0.75
        assert _angle(np.asarray(o["T_target_to_canonical"]),
                      np.linalg.inv(h.T_canonical_to_target)) < 5.0
        assert len(store.load_arrays(out["profile"])["profile_canonical"]) > 100
        # without the models the rules' error stands; a sphere shows no face either way
        with pytest.raises(InputError, match="not found reliably"):
            orient(mesh=mesh, min_confidence=1.01)
        with pytest.raises(InputError, match="the face prior found no face frame"):
            orient(mesh=sphere, models=models)
