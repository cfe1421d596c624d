"""The analysis check: its frames and confidence arithmetic (no models), and on generated
HM08 heads (the pinned anny and mediapipe wheels): the true frame and landmarks pass, a
wrong frame or landmarks one feature off do not."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.target.analysis import core
from anatomorph.tasks.target.analysis.task import THRESHOLD
from anatomorph.tasks.faceprior import render as rnd


def test_hypotheses_keep_the_symmetry_plane_and_start_with_the_found_frame():
    hyps = core.hypotheses()
    assert len(hyps) == 2 * 360 // core.STEP_DEG
    assert hyps[0][0] == "as found" and np.array_equal(hyps[0][1], np.eye(3))
    assert len({n for n, _ in hyps}) == len(hyps)
    for _, R in hyps:
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        assert np.isclose(abs(R[2, 2]), 1.0)  # +Z (the plane normal) maps to +-Z
    # every rotation appears once
    keys = {tuple(np.round(R, 6).ravel()) for _, R in hyps}
    assert len(keys) == len(hyps)


def test_confidence_parts():
    p = core.confidence(0.9, 0.1, 3.0)
    assert p == {"face": 0.9, "margin": 1.0, "tilt": 1.0, "agreement": 1.0}
    # a clearly better frame elsewhere: margin 0; a tie: 0.5
    assert core.confidence(0.6, 0.8, 3.0)["margin"] == 0.0
    assert core.confidence(0.8, 0.8, 3.0)["margin"] == pytest.approx(0.5)
    # tilted by more than PITCH_ZERO_DEG, or the eye line far from level: tilt 0
    assert core.confidence(0.9, 0.1, 3.0, (core.PITCH_DEG + core.PITCH_ZERO_DEG + 1, 0.0))["tilt"] == 0.0
    assert core.confidence(0.9, 0.1, 3.0, (core.PITCH_DEG - core.PITCH_ZERO_DEG - 1, 0.0))["tilt"] == 0.0
    assert core.confidence(0.9, 0.1, 3.0, (core.PITCH_DEG, core.EYE_LINE_ZERO_DEG))["tilt"] == 0.0
    assert core.confidence(0.9, 0.1, 3.0, (float("nan"), 0.0))["tilt"] == 0.0
    # landmarks far off: agreement 0
    assert core.confidence(0.9, 0.1, core.AGREE_ZERO_MM + 1)["agreement"] == 0.0
    assert core.confidence(0.9, 0.1, float("nan"))["agreement"] == 0.0
    mid = (core.AGREE_FULL_MM + core.AGREE_ZERO_MM) / 2
    assert core.confidence(0.9, 0.1, mid)["agreement"] == pytest.approx(0.5)


def test_face_tilt_of_made_up_points():
    from anatomorph.tasks.faceprior.core import MEDIAPIPE_INDEX as I

    P = np.full((468, 3), np.nan)
    for k, (x, y, z) in {"eye_outer_right": (0, 0.04, 0.045), "eye_inner_right": (0, 0.04, 0.015),
                         "eye_inner_left": (0, 0.04, -0.015), "eye_outer_left": (0, 0.04, -0.045),
                         "mouth_corner_right": (0.0, -0.03, 0.025),
                         "mouth_corner_left": (0.0, -0.03, -0.025)}.items():
        P[I[k]] = (x, y, z)
    assert core.face_tilt(P) == pytest.approx((0.0, 0.0))
    R = rnd.axis_rotation("z", 30.0)  # pitched 30 deg about +Z: +Y turns towards -X
    pitch, eye = core.face_tilt(P @ R.T)
    assert pitch == pytest.approx(-30.0) and eye == pytest.approx(0.0, abs=1e-9)
    P[I["mouth_corner_left"]] = np.nan
    assert np.isnan(core.face_tilt(P)[0])


def _truth(h):
    T = np.linalg.inv(h.T_canonical_to_target)
    L = {k: np.asarray(p, np.float64) @ T[:3, :3].T + T[:3, 3] for k, p in h.landmarks.items()}
    return T, L


@pytest.mark.sources
@pytest.mark.parametrize("which", [0, 1])
def test_true_frame_passes_and_a_wrong_one_does_not(face_models, face_heads, which):
    h = face_heads[which]
    T, L = _truth(h)
    ok = core.check_frame(h.V, h.F, T, L, face_models)
    assert ok.confidence >= THRESHOLD, (ok.parts, ok.best_other_name)
    assert ok.median_mm < core.AGREE_FULL_MM
    assert not core.reasons(ok, THRESHOLD) and ok.suggested_frame is None
    # the frames the orientation can mistake for the right one, with the rules' landmarks
    # carried along (what a run in that frame would hand on); the second head is random in
    # shape, pose and units: a nod either way and upside down
    wrong = ((25, False), (-25, False), (90, False), (180, False), (0, True)) if which == 0 else \
        ((25, False), (-25, False), (0, True))
    for deg, flip in wrong:
        R = rnd.axis_rotation("z", deg)
        if flip:
            R = rnd.axis_rotation("x", 180.0) @ R
        A = np.eye(4)
        A[:3, :3] = R
        bad = core.check_frame(h.V, h.F, A @ T, {k: R @ p for k, p in L.items()}, face_models)
        assert bad.confidence < THRESHOLD, (deg, flip, bad.parts)
        assert any("orientation" in r or "no clear face" in r for r in core.reasons(bad, THRESHOLD)), deg
        # the suggested frame is the true one, up to the spread of faces' tilt and the
        # detector's nose tip (Face Mesh point 4 sits up to ~10 mm below the pronasale on
        # these heads): rotation within 10 deg, the true nose tip within 12 mm of the
        # origin, the scale kept
        S = bad.suggested_frame
        assert S is not None, (deg, flip)
        Rs, Rt = S[:3, :3], T[:3, :3]
        s_s, s_t = np.cbrt(np.linalg.det(Rs)), np.cbrt(np.linalg.det(Rt))
        assert s_s == pytest.approx(s_t, rel=1e-9)
        cos = (np.trace((Rs / s_s) @ (Rt / s_t).T) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 10.0, (deg, flip)
        nose = S[:3, :3] @ np.asarray(h.landmarks["nose_tip"], np.float64) + S[:3, 3]
        assert np.linalg.norm(nose) * 1000 < 12.0, (deg, flip, nose)


@pytest.mark.sources
def test_landmarks_one_feature_off_are_flagged(face_models, face_heads):
    h = face_heads[0]
    T, L = _truth(h)
    # every landmark slid up the face by about one feature (25 mm at template scale)
    up = {k: p + np.array([0.0, 0.025, 0.0]) for k, p in L.items()}
    chk = core.check_frame(h.V, h.F, T, up, face_models)
    assert chk.parts["agreement"] < THRESHOLD and chk.confidence < THRESHOLD
    assert any("disagree" in r for r in core.reasons(chk, THRESHOLD))


@pytest.mark.sources
def test_the_face_artifact_carries_what_the_picture_needs(face_models, face_heads):
    """The analysis step stores the detector's crop (crop_arrays); the analysis_preview
    step draws from it the same picture as from the live answer, byte for byte."""
    from anatomorph.tasks.faceprior.core import crop_arrays, crop_from_arrays
    from anatomorph.tasks.previews.analysis import check_png
    from anatomorph.tasks.store import decode_npz, encode_npz

    h = face_heads[0]
    T, L = _truth(h)
    chk = core.check_frame(h.V, h.F, T, L, face_models)
    back = crop_from_arrays(decode_npz(encode_npz(crop_arrays(chk.prior))))
    v0, v1 = chk.prior.crop_view, back.crop_view
    assert np.array_equal(v0.R, v1.R) and np.array_equal(v0.center, v1.center)
    assert (v0.half, v0.size) == (v1.half, v1.size)
    assert check_png(back, L, title="t") == check_png(chk.prior, L, title="t")
