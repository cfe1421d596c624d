"""bench/devset.py: the development set's truth is right, and its files read back."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from anatomorph.tasks.geometry import boundary_loops
from anatomorph.tasks.heads import core as heads
from anatomorph.tasks.target.ingest.core import parse_mesh


@pytest.fixture(scope="module")
def body():
    from bench import devset
    from anatomorph.tasks.sources.core import acquire

    cache = os.environ.get("ANATOMORPH_CACHE")
    root = Path(cache) / "sources" if cache else Path(__file__).resolve().parents[2] / "cache" / "sources"
    return devset.Body(heads.load_head_data(acquire("anny", root)))


@pytest.mark.sources
def test_whole_body_blend_matches_make_head(body):
    """The whole-body deformation restricted to the head is make_head's, and so are the
    truth landmarks (identity pose, in-range weights)."""
    from bench import devset

    data = body.data
    spec = heads.random_spec(5, pose="identity", modifiers=data.modifiers)
    Vc = devset.canonical_body(data, devset.deform_body(body, devset.blend_weights(data, spec)))
    h = heads.make_head(data, spec)
    assert np.abs(Vc[data.hm08_vid] - h.V).max() < 1e-9
    lm = devset.truth_landmarks(data, Vc)
    assert max(np.abs(lm[k] - h.landmarks[k]).max() for k in heads.LANDMARK_NAMES) < 1e-9


CASES = (("head_extreme", 2), ("bust", 0), ("bust_plinth", 0), ("full_body", 1), ("cartoon_body", 0),
         ("multipart", 1), ("hair_volume", 0), ("caricature", 0), ("holes", 0), ("neck", 1))


@pytest.mark.sources
@pytest.mark.parametrize("kind,i", CASES)
def test_truth_frame_maps_the_nose_tip_forward_on_the_midplane(body, tmp_path, kind, i):
    from bench import devset

    seed = 1000 * (1 + [k for k, *_ in devset.PLAN].index(kind)) + i
    name, parts, fmt, truth = devset.make_kind(body, kind, i, seed)
    t = devset.write_case(tmp_path, name, parts, fmt, truth)
    assert json.loads((tmp_path / name / "truth.json").read_text())["name"] == name
    V, F = parse_mesh((tmp_path / name / t["file"]).read_bytes(), fmt)  # what ingest reads
    assert len(F) == t["n_faces"] and len(t["parts"]) == len(parts)
    T = np.asarray(t["T_canonical_to_target"])
    s = np.cbrt(np.linalg.det(T[:3, :3]))
    tip_t = np.asarray(t["landmarks"]["nose_tip"])
    # the HM08 nose-tip vertex is a vertex of the file, where the truth says
    assert np.linalg.norm(V - tip_t, axis=1).min() < 1e-6 * s
    Ti = np.linalg.inv(T)
    Vc = devset.apply(Ti, V)
    L = {k: devset.apply(Ti, p) for k, p in t["landmarks"].items()}
    tip = L["nose_tip"]
    # on Z = 0 (HM08's x = 0; the targets, some slightly asymmetric, move it < 1 mm), forward
    assert abs(tip[2]) < 1e-3 and tip[0] > 0.05
    near = np.abs(Vc[:, 1] - tip[1]) < 0.02
    if kind != "caricature":  # a caricature may flatten the nose behind the lips (caricature_0)
        assert tip[0] >= Vc[near, 0].max() - 1e-3  # the most forward point at its height (1 mm)
    assert L["head_top"][1] > L["nose_tip"][1] > L["chin"][1]  # +Y up
    assert L["eye_outer_right"][2] > 0 > L["eye_outer_left"][2]  # +Z = the subject's right
    assert abs(np.linalg.norm(L["eye_outer_right"] - L["eye_outer_left"]) - 0.09) < 0.03  # template size


@pytest.mark.sources
def test_multipart_files_hold_their_parts(body, tmp_path):
    """A multi-part GLB keeps its parts as separate geometries; ingest concatenates them."""
    import trimesh

    from bench import devset

    name, parts, fmt, truth = devset.make_kind(body, "multipart", 0, 9000)
    t = devset.write_case(tmp_path, name, parts, fmt, truth)
    sc = trimesh.load(tmp_path / name / t["file"], process=False)
    assert isinstance(sc, trimesh.Scene) and len(sc.geometry) == len(parts) >= 3
    V, F = parse_mesh((tmp_path / name / t["file"]).read_bytes(), fmt)
    assert len(V) == sum(len(p[1]) for p in parts)


def test_negatives_have_no_frame(tmp_path):
    from bench import devset

    seed = 1000 * (1 + [k for k, *_ in devset.PLAN].index("negative_animal"))
    name, parts, fmt, truth = devset.make_kind(None, "negative_animal", 0, seed)
    t = devset.write_case(tmp_path, name, parts, fmt, truth)
    assert t["expect"] == "refuse" and t["T_canonical_to_target"] is None
    V, F = parse_mesh((tmp_path / name / t["file"]).read_bytes(), fmt)
    assert len(F) > 1000 and len(boundary_loops(F)) == 0  # one closed surface
