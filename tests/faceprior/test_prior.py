"""The face prior on rendered generated HM08 heads, and the refusal of tampered models
(needs the pinned anny and mediapipe wheels)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from anatomorph.tasks.errors import SourceError
from anatomorph.tasks.faceprior import core as fp
from anatomorph.tasks.faceprior import models as fm
from anatomorph.tasks.sources import core as sources

pytestmark = pytest.mark.sources

CORNERS = ("eye_outer_right", "eye_inner_right", "eye_inner_left", "eye_outer_left",
           "mouth_corner_right", "mouth_corner_left")
#: back-projected eye and mouth corners vs the heads' truth: at most 9.0 mm over 4 ICT and
#: 6 random HM08 heads, 90 % within 5.6 mm (bench/faceprior.py); these two heads: <= 5.4 mm
CORNER_MM = 8.0
BEHIND = np.diag([-1.0, 1.0, -1.0, 1.0])  # the frame turned 180 degrees about +Y


def _mm(head) -> float:
    from anatomorph.tasks.heads.core import UNITS

    return 1000.0 / (head.spec.scale * UNITS[head.spec.unit])


@pytest.mark.parametrize("which", [0, 1])
def test_face_found_from_the_front_with_corners_on_the_truth(face_models, face_heads, which):
    h = face_heads[which]
    T = np.linalg.inv(h.T_canonical_to_target)
    res = fp.face_prior(h.V, h.F, T, face_models)
    assert res.face_score > 0.95 and res.detection_score > 0.8 and res.score > 0.8
    assert (res.face_ids[list(fp.MEDIAPIPE_INDEX.values())] >= 0).all()
    for name in CORNERS:
        err = np.linalg.norm(res.landmark(name) - h.landmarks[name]) * _mm(h)
        assert err < CORNER_MM, f"{name}: {err:.1f} mm"
    # the canonical points are the same surface points mapped by the frame
    assert np.allclose(fp.apply_transform(T, res.points[res.face_ids >= 0]),
                       res.points_canonical[res.face_ids >= 0])
    again = fp.face_prior(h.V, h.F, T, face_models)
    assert again.image.tobytes() == res.image.tobytes()
    assert again.points.tobytes() == res.points.tobytes() and again.face_score == res.face_score


UPSIDE_DOWN = np.diag([1.0, -1.0, -1.0, 1.0])  # turned 180 degrees about +X


@pytest.mark.parametrize("which", [0, 1])
def test_much_less_face_from_behind_or_upside_down(face_models, face_heads, which):
    h = face_heads[which]
    T = np.linalg.inv(h.T_canonical_to_target)
    back = fp.face_prior(h.V, h.F, BEHIND @ T, face_models)
    assert back.score < 0.3 and back.detection_score < 0.5
    # Face Mesh alone may take an upside-down face for one; the detector does not
    # (bench/faceprior.py, 10 heads: score at most 0.64 in a wrong frame, at least 0.91
    # in the true one)
    upside = fp.face_prior(h.V, h.F, UPSIDE_DOWN @ T, face_models)
    assert upside.score < 0.7 and upside.detection_score < 0.75


@pytest.fixture
def tree_copy(sources_dir, tmp_path):
    tree = sources.acquire(fm.SOURCE, sources_dir)
    dest = tmp_path / tree.name
    shutil.copytree(tree, dest)
    return dest


def test_tampered_model_file_is_refused(tree_copy):
    fm.models_from_tree(tree_copy)  # the intact copy loads
    path = tree_copy / fm.LANDMARKER
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size: only the hash tells
    path.write_bytes(bytes(data))
    assert sources.verify_tree(tree_copy) and not sources.verify_tree(tree_copy, deep=True)
    with pytest.raises(SourceError, match="tampered or corrupt"):
        fm.models_from_tree(tree_copy)


def test_truncated_model_file_is_refused_and_refetched(tree_copy):
    path = tree_copy / fm.DETECTOR
    path.write_bytes(path.read_bytes()[:1000])
    assert not sources.verify_tree(tree_copy)  # acquire() unpacks such a tree again
    with pytest.raises(SourceError):
        fm.models_from_tree(tree_copy)


def test_tree_from_another_wheel_is_refused(tree_copy):
    mpath = tree_copy / sources.MANIFEST_NAME
    manifest = json.loads(mpath.read_text())
    manifest["source"]["wheel_sha256"] = "0" * 64
    mpath.write_text(json.dumps(manifest))
    with pytest.raises(SourceError, match="another wheel"):
        fm.models_from_tree(tree_copy)


def test_models_come_through_the_sources_step():
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.store import Store
    from anatomorph.tasks.sources.task import pin_params, sources_root
    from anatomorph.tasks.sources.task import sources as sources_step

    store = Store()  # the session store, whose sources/ is the shared sources folder
    with run_context(store, "faceprior-sources", mode="direct"):
        ref = sources_step(**pin_params(fm.SOURCE))["manifest"]
    info = store.load_json(ref)
    assert info["sha256"] == sources.PINS[fm.SOURCE].sha256
    assert {fm.DETECTOR, fm.LANDMARKER} <= set(info["manifest"]["files"])
    m = fm.models_from_tree(sources_root(store) / info["tree"])
    assert m.label == "mediapipe==0.10.14"
