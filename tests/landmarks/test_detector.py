"""The face detector beside the landmark rules (tasks/target/landmarks/detector.py): mirror
averaging, agreement, replacement and its guards on made-up points; the nose seeds on a
profile; and on generated HM08 heads (the pinned anny and mediapipe wheels) a rule
landmark moved onto another feature is put back by the detector."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from anatomorph.tasks.faceprior.core import AGREE_MM, MEDIAPIPE_INDEX
from anatomorph.tasks.target.landmarks import detector, profile
from anatomorph.tasks.target.landmarks.core import Landmark


def _sphere(subdivisions=4):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.1)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _on_sphere(p):
    p = np.asarray(p, np.float64)
    return 0.1 * p / np.linalg.norm(p)


#: made-up detector points on the front of a 0.1 m sphere (canonical: +X forward, +Z right)
_DIRS = {"eye_outer_right": (1, 0.35, 0.45), "eye_inner_right": (1, 0.35, 0.15),
         "eye_inner_left": (1, 0.35, -0.15), "eye_outer_left": (1, 0.35, -0.45),
         "nose_bridge": (1, 0.3, 0), "nose_tip": (1, 0, 0), "subnasale": (1, -0.1, 0),
         "alar_right": (1, -0.05, 0.15), "alar_left": (1, -0.05, -0.15),
         "mouth_corner_right": (1, -0.35, 0.25), "mouth_corner_left": (1, -0.35, -0.25),
         "upper_lip": (1, -0.28, 0), "lower_lip": (1, -0.4, 0), "chin": (1, -0.6, 0)}


def _points(shift=None):
    P = np.full((468, 3), np.nan)
    for k, d in _DIRS.items():
        P[MEDIAPIPE_INDEX[k]] = _on_sphere(d)
    for k, dv in (shift or {}).items():
        P[MEDIAPIPE_INDEX[k]] = _on_sphere(np.asarray(_DIRS[k], float)) + dv
    return P


def _rules(offsets=None):
    out = {}
    for k, d in _DIRS.items():
        p = _on_sphere(d) + np.asarray((offsets or {}).get(k, 0.0))
        out[k] = Landmark(position=p, vertex=-1, confidence=0.9, rule="made up")
    out["head_top"] = Landmark(position=np.array([0, 0.1, 0.0]), vertex=-1, confidence=0.9, rule="made up")
    return out


def test_detector_points_are_mirror_averaged_and_on_the_surface():
    V, F = _sphere()
    # the right outer eye corner 6 mm too far out, the nose tip 4 mm to the right
    P = _points({"eye_outer_right": [0, 0, 0.006], "nose_tip": [0, 0, 0.004]})
    det = detector.detector_points(P, V, F)
    assert set(det) == set(MEDIAPIPE_INDEX)
    r, left = det["eye_outer_right"], det["eye_outer_left"]
    # the pair is one mirror image of the other, and each is half-way (3 mm) off
    assert np.allclose(r.position * [1, 1, -1], left.position, atol=1e-9)
    assert r.asymmetry_mm == pytest.approx(6.0, abs=0.5) and left.asymmetry_mm == pytest.approx(6.0, abs=0.5)
    assert det["nose_tip"].position[2] == pytest.approx(0.0, abs=2e-4)  # put on the plane
    assert det["nose_tip"].asymmetry_mm == pytest.approx(8.0, abs=0.5)
    for d in det.values():  # on the (faceted) sphere
        assert abs(np.linalg.norm(d.position) - 0.1) < 5e-4
    P[MEDIAPIPE_INDEX["eye_inner_left"]] = np.nan  # off the mesh: its pair has none either
    det = detector.detector_points(P, V, F)
    assert np.isnan(det["eye_inner_right"].position).all() and det["eye_inner_right"].asymmetry_mm == np.inf


def test_reconcile_keeps_agreeing_rules_and_replaces_one_on_another_feature():
    V, F = _sphere()
    det = detector.detector_points(_points(), V, F)
    # the right mouth corner 20 mm up (on the cheek), the chin 4 mm off: within AGREE_MM;
    # the lower lip 15 mm down: a midline landmark, checked but never replaced
    rules = _rules({"mouth_corner_right": [0, 0.02, 0], "chin": [0, 0.004, 0], "lower_lip": [0, -0.015, 0]})
    out, agr = detector.reconcile(rules, det, face_evidence=0.9)
    assert agr["lower_lip"]["source"] == "rule" and not agr["lower_lip"]["agrees"]
    assert np.array_equal(out["lower_lip"].position, rules["lower_lip"].position)
    assert out["lower_lip"].confidence == detector.DISAGREE_CONFIDENCE
    assert list(out) == list(rules)
    assert agr["mouth_corner_right"]["source"] == "detector" and not agr["mouth_corner_right"]["agrees"]
    assert agr["mouth_corner_right"]["distance_mm"] == pytest.approx(20.0, abs=1.5)
    assert np.allclose(out["mouth_corner_right"].position, det["mouth_corner_right"].position)
    assert out["mouth_corner_right"].confidence == detector.DETECTOR_CONFIDENCE
    assert "face detector" in out["mouth_corner_right"].rule
    for k in set(MEDIAPIPE_INDEX) - {"mouth_corner_right", "lower_lip"}:
        # (no mesh given: nothing fused; see the next tests)
        assert agr[k]["agrees"] and agr[k]["source"] == "rule", k
        assert out[k] is rules[k]
    assert out["head_top"] is rules["head_top"] and "head_top" not in agr


def test_local_edge_length_is_the_meshs():
    for sub in (3, 5):
        V, F = _sphere(sub)
        E = np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2).mean()
        h = detector.local_edge_mm(V, F, np.array([[0.1, 0.0, 0.0], [0.0, -0.1, 0.0]]))
        assert h == pytest.approx(1000 * E, rel=0.15)


def test_an_agreeing_corner_is_fused_with_the_calibrated_detector_point(monkeypatch):
    V, F = _sphere()
    assert detector.local_edge_mm(V, F, [0.1, 0, 0])[0] > detector.FUSE_MIN_EDGE_MM  # coarse
    # the detector's inner eye corners 3 mm outward of the template's (its convention),
    # fused at weight 0.25; the alar corners are not in the table: the rule's point stays
    monkeypatch.setattr(detector, "DETECTOR_OFFSET_MM", {"eye_inner_left": (0.0, 0.0, -3.0)})
    monkeypatch.setattr(detector, "DETECTOR_WEIGHT", {"eye_inner_left": 0.25})
    det = detector.detector_points(_points(), V, F)
    for k, sgn in (("eye_inner_left", -1.0), ("eye_inner_right", 1.0)):
        d = det[k]
        want = d.position - np.array([0.0, 0.0, sgn * 0.003])  # right: the mirror image
        assert np.linalg.norm(d.calibrated - want) < 5e-4  # less the offset, on the sphere
        assert abs(np.linalg.norm(d.calibrated) - 0.1) < 5e-4
    assert det["alar_left"].calibrated is None
    rules = _rules({"eye_inner_left": [0, 0.004, 0], "eye_inner_right": [0, 0.004, 0]})
    out, agr = detector.reconcile(rules, det, face_evidence=0.9, mesh=(V, F))
    for k in ("eye_inner_left", "eye_inner_right"):
        assert agr[k]["source"] == "fused" and agr[k]["detector_weight"] == 0.25
        # the distance is the detector's own point's, not the calibrated one's
        assert agr[k]["distance_mm"] == pytest.approx(
            1000 * np.linalg.norm(rules[k].position - det[k].position), abs=0.01)
        mean = 0.75 * rules[k].position + 0.25 * det[k].calibrated
        assert np.linalg.norm(out[k].position - _on_sphere(mean)) < 5e-4  # its closest point
        assert abs(np.linalg.norm(out[k].position) - 0.1) < 5e-4  # on the surface
        assert out[k].confidence == rules[k].confidence and "fused" in out[k].rule
    assert out["alar_left"] is rules["alar_left"] and agr["alar_left"]["source"] == "rule"
    # unsure (no clear face): nothing fused
    out, agr = detector.reconcile(rules, det, face_evidence=detector.FACE_MIN - 0.01, mesh=(V, F))
    assert agr["eye_inner_left"]["source"] == "rule" and out["eye_inner_left"] is rules["eye_inner_left"]
    # a replaced corner takes the calibrated point
    far = _rules({"eye_inner_left": [0, 0.02, 0]})
    out, agr = detector.reconcile(far, det, face_evidence=0.9, mesh=(V, F))
    assert agr["eye_inner_left"]["source"] == "detector"
    assert np.allclose(out["eye_inner_left"].position, det["eye_inner_left"].calibrated)
    # a fine mesh (edges under FUSE_MIN_EDGE_MM): the rule's point stays, a replaced
    # corner takes the detector's own point
    Vf, Ff = _sphere(6)
    assert detector.local_edge_mm(Vf, Ff, [0.1, 0, 0])[0] < detector.FUSE_MIN_EDGE_MM
    detf = detector.detector_points(_points(), Vf, Ff)
    out, agr = detector.reconcile(rules, detf, face_evidence=0.9, mesh=(Vf, Ff))
    assert agr["eye_inner_left"]["source"] == "rule" and out["eye_inner_left"] is rules["eye_inner_left"]
    out, agr = detector.reconcile(far, detf, face_evidence=0.9, mesh=(Vf, Ff))
    assert agr["eye_inner_left"]["source"] == "detector"
    assert np.allclose(out["eye_inner_left"].position, detf["eye_inner_left"].position)


def test_reconcile_replaces_nothing_when_unsure():
    V, F = _sphere()
    det = detector.detector_points(_points(), V, F)
    one_off = _rules({"mouth_corner_right": [0, 0.02, 0]})
    # no clear face in the frame
    out, agr = detector.reconcile(one_off, det, face_evidence=detector.FACE_MIN - 0.01)
    assert agr["mouth_corner_right"]["source"] == "rule"
    assert np.array_equal(out["mouth_corner_right"].position, one_off["mouth_corner_right"].position)
    assert out["mouth_corner_right"].confidence == detector.DISAGREE_CONFIDENCE
    # the detector's own point is not mirror-consistent (its pair 15 mm apart)
    det2 = detector.detector_points(_points({"mouth_corner_left": [0, -0.03, 0]}), V, F)
    assert det2["mouth_corner_right"].asymmetry_mm > AGREE_MM["mouth_corner_right"]
    _, agr = detector.reconcile(one_off, det2, face_evidence=0.9)
    assert agr["mouth_corner_right"]["source"] == "rule"
    # most landmarks disagree (everything slid up by one feature): the whole face is in
    # question, nothing is papered over
    slid = _rules({k: [0, 0.025, 0] for k in _DIRS})
    out, agr = detector.reconcile(slid, det, face_evidence=0.95)
    assert all(a["source"] == "rule" for a in agr.values())
    assert sum(not a["agrees"] for a in agr.values()) > detector.MAX_REPLACED * len(agr)
    assert all(out[k].confidence <= detector.DISAGREE_CONFIDENCE for k, a in agr.items() if not a["agrees"])


def _profile_mesh():
    """A closed profile in Z = 0 with a nose bump on the front, as a _Profile."""
    t = np.linspace(0, 2 * np.pi, 800, endpoint=False)
    x, y = 0.08 * np.cos(t), 0.11 * np.sin(t)
    bump = 0.02 * np.exp(-((t - 0.0) / 0.08) ** 2)  # the nose at t = 0 (front, mid height)
    Q = np.stack([x + bump, y, np.zeros_like(t)], 1)
    return profile._Profile(Q, True)


def test_nose_from_seeds_takes_the_nearest_profile_points_in_a_nose_order():
    prof = _profile_mesh()
    tip = prof.P[np.argmax(prof.P[:, 0])]
    seeds = {"nose_tip": [tip[0], tip[1], 0.003], "nose_bridge": [0.08, 0.03, 0.0],
             "subnasale": [0.085, -0.012, 0.0]}
    it, ib, isub, up = profile._nose_from_seeds(prof, seeds)
    assert np.linalg.norm(prof.P[it] - tip[:2]) < 0.002
    assert prof.P[ib, 1] > prof.P[it, 1] > prof.P[isub, 1]
    # walking "up" from the tip goes up the profile
    assert prof.P[prof.idx(it + 5 * up), 1] > prof.P[it, 1]
    # upside down (sellion below the tip), far from the profile, or missing: no seeds
    assert profile._nose_from_seeds(prof, dict(seeds, nose_bridge=[0.08, -0.05, 0.0])) is None
    assert profile._nose_from_seeds(prof, dict(seeds, nose_tip=[0.2, 0.0, 0.0])) is None
    assert profile._nose_from_seeds(prof, dict(seeds, subnasale=[np.nan] * 3)) is None
    assert profile._nose_from_seeds(prof, None) is None


@pytest.mark.sources
def test_a_rule_landmark_on_another_feature_is_put_back_by_the_detector(face_models, face_heads):
    from anatomorph.tasks.target.curvature.task import to_canonical
    from anatomorph.tasks.faceprior.core import face_prior

    for h in face_heads:
        T = np.linalg.inv(h.T_canonical_to_target)
        pr = face_prior(h.V, h.F, T, face_models)
        assert pr.score >= detector.FACE_MIN
        Vc = to_canonical(h.V, T)
        det = detector.detector_points(pr.points_canonical, Vc, h.F)
        truth = {k: T[:3, :3] @ np.asarray(p, np.float64) + T[:3, 3] for k, p in h.landmarks.items()}
        # the true landmarks as the rules' answer, with the left mouth corner moved onto
        # the cheek (25 mm up) and the right outer eye corner onto the temple (20 mm back)
        moved = {"mouth_corner_left": [0, 0.025, 0], "eye_outer_right": [-0.02, 0, 0]}
        rules = {k: Landmark(position=truth[k] + np.asarray(moved.get(k, 0.0)), vertex=-1,
                             confidence=0.9, rule="truth") for k in truth}
        out, agr = detector.reconcile(rules, det, pr.score)
        assert {k for k, a in agr.items() if a["source"] == "detector"} == set(moved), agr
        for k in moved:  # back within the detector's precision
            assert np.linalg.norm(out[k].position - truth[k]) * 1000 < 6.0, (k, agr[k])
        for k, a in agr.items():
            if k not in moved:
                assert a["agrees"], (k, a)


def test_front_depth_sees_a_point_through_an_opening():
    V, F = _sphere()
    assert detector.front_depth_mm(V, F, np.array([0.1, 0.0, 0.0])) < 1.0
    # the back of the sphere seen through the front (as through an open eye): 200 mm deep
    assert detector.front_depth_mm(V, F, np.array([-0.1, 0.0, 0.0])) == pytest.approx(200.0, abs=1.0)
    # such a point is checked but never used
    P = _points()
    P[MEDIAPIPE_INDEX["eye_outer_right"]] = [-0.09, 0.035, 0.045]
    P[MEDIAPIPE_INDEX["eye_outer_left"]] = [-0.09, 0.035, -0.045]
    det = detector.detector_points(P, V, F)
    assert det["eye_outer_right"].depth_mm > detector.MAX_DEPTH_MM
    _, agr = detector.reconcile(_rules(), det, face_evidence=0.95)
    assert agr["eye_outer_right"]["source"] == "rule" and not agr["eye_outer_right"]["agrees"]
