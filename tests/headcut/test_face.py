"""anatomorph.tasks.target.headcut.face: a head cut whose head shows no face is moved below the face (the
pinned anny and mediapipe wheels)."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.target.headcut import core, face

pytestmark = pytest.mark.sources


def _cut(V, F, p0, n):
    V3, F3, ovid, ofid, kept = core.cut_plane(V, F, p0, n)
    return core.HeadCut(V=V3, F=F3, orig_vid=ovid, orig_fid=ofid, kept_faces=kept, cut=True,
                        plane_point=p0, plane_normal=n, area_removed_frac=0.5,
                        description="test cut", details={})


def test_a_cut_through_the_forehead_is_moved_below_the_face(face_models, face_heads):
    h = face_heads[1]  # random pose, unit and scale
    T = h.T_canonical_to_target
    up = T[:3, :3] @ [0.0, 1.0, 0.0]
    up /= np.linalg.norm(up)
    nose = np.asarray(h.landmarks["nose_tip"], np.float64)
    eye = np.asarray(h.landmarks["eye_outer_right"], np.float64)
    # the rules' mistake: a cap of the skull above the eyes
    cap = _cut(h.V, h.F, eye + 0.4 * np.linalg.norm(eye - nose) * up, up)
    assert face.face_evidence(cap.V, cap.F, face_models)[0] < face.MIN_FACE_SCORE
    new = face.face_checked(h.V, h.F, cap, face_models)
    fc = new.details["face_check"]
    assert fc.get("moved"), fc
    assert fc["new_head_face_score"] >= face.MIN_FACE_SCORE
    # the face is kept: the nose tip and the chin lie on the new head
    for k in ("nose_tip", "chin"):
        p = np.asarray(h.landmarks[k], np.float64)
        assert np.linalg.norm(new.V - p, axis=1).min() < 0.02 * np.ptp(h.V, axis=0).max(), k


def test_a_cut_that_shows_the_face_stands(face_models, face_heads):
    h = face_heads[0]
    up = np.array([0.0, 1.0, 0.0])
    chin = np.asarray(h.landmarks["chin"], np.float64)
    neck = _cut(h.V, h.F, chin - 0.03 * up, up)
    out = face.face_checked(h.V, h.F, neck, face_models)
    assert out is neck and not out.details["face_check"].get("moved")
