"""anatomorph.tasks.faceprior.core without the models: anchors, decoding, NMS, the crop's frame."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.faceprior import core as fp
from anatomorph.tasks.faceprior import render as rnd


def test_anchors_follow_mediapipe_face_detection_options():
    a = fp.ssd_anchors()
    assert a.shape == (896, 2)
    # 16 x 16 cells x 2 anchors (stride 8), then 8 x 8 cells x 6 (three stride-16 layers)
    assert np.allclose(a[0], a[1]) and np.allclose(a[0], [0.5 / 16, 0.5 / 16])
    assert np.allclose(a[2], [1.5 / 16, 0.5 / 16])  # columns first within a row
    assert np.allclose(a[32], [0.5 / 16, 1.5 / 16])
    assert np.allclose(a[512:518], [0.5 / 8, 0.5 / 8]) and np.allclose(a[518], [1.5 / 8, 0.5 / 8])
    assert np.allclose(a[-1], [7.5 / 8, 7.5 / 8])


def test_decode_scales_by_the_input_and_offsets_by_the_anchor():
    anchors = fp.ssd_anchors()
    reg = np.zeros((896, 16))
    logit = np.full(896, -10.0)
    reg[600] = [12.8, -6.4, 64.0, 32.0] + [1.28 * k for k in range(12)]
    logit[600] = 1000.0  # clipped to 100 before the sigmoid
    boxes, kp, scores = fp.decode_detections(reg, logit, anchors, min_score=0.5)
    assert len(boxes) == 1 and scores[0] == pytest.approx(1.0)
    assert np.allclose(boxes[0], [anchors[600, 0] + 0.1, anchors[600, 1] - 0.05, 0.5, 0.25])
    assert np.allclose(kp[0], anchors[600] + 0.01 * np.arange(12).reshape(6, 2))
    assert len(fp.decode_detections(reg, logit, anchors)[0]) == 896


def test_weighted_nms_merges_overlaps_and_keeps_the_best_score():
    boxes = np.array([[0.5, 0.5, 0.4, 0.4], [0.52, 0.5, 0.4, 0.4], [0.1, 0.1, 0.1, 0.1]])
    kp = np.zeros((3, 6, 2))
    kp[1] += 0.3
    scores = np.array([0.6, 0.9, 0.8])
    dets = fp.weighted_nms(boxes, kp, scores)
    assert [d.score for d in dets] == [0.9, 0.8]
    w = np.array([0.6, 0.9]) / 1.5
    assert np.allclose(dets[0].box, w[0] * boxes[0] + w[1] * boxes[1])
    assert np.allclose(dets[0].keypoints, w[1] * 0.3)
    assert np.allclose(dets[1].box, boxes[2])


def test_crop_view_levels_the_eyes_and_is_centred_on_the_box():
    view = rnd.View(R=rnd.camera(), center=np.array([0.01, 0.02]), half=0.15, size=128)
    kp = np.zeros((6, 2))
    kp[0], kp[1] = [0.35, 0.45], [0.65, 0.35]  # right eye (image left) lower: face rolled
    det = fp.Detection(score=0.9, box=np.array([0.5, 0.5, 0.4, 0.3]), keypoints=kp)
    cv = fp.crop_view(det, view)
    assert cv.size == 192 and cv.half == pytest.approx(0.5 * 0.4 * 1.5 * 0.3)
    uv = rnd.image_to_view(np.array([[64.0, 64.0], *(kp[:2] * 128)]), view)
    # back to canonical points on the view plane, then into the crop's image
    P = uv @ view.R[:2]
    xy = rnd.view_to_image(P @ cv.R[:2].T, cv)
    assert np.allclose(xy[0], [96.0, 96.0])
    assert xy[1, 1] == pytest.approx(xy[2, 1]) and xy[1, 0] < xy[2, 0]
    assert np.allclose(cv.R @ cv.R.T, np.eye(3)) and cv.R[2] @ view.R[2] == pytest.approx(1.0)


def test_bad_frame_and_image_sizes_raise_mesh_error():
    with pytest.raises(MeshError):
        fp.apply_transform(np.eye(3), np.zeros((2, 3)))
    with pytest.raises(MeshError):
        fp.detect_faces(np.zeros((64, 64), np.uint8), detector=None)
    with pytest.raises(MeshError):
        fp.run_landmarks(np.zeros((128, 128), np.uint8), landmarker=None)
