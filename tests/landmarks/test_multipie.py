"""Multi-PIE-68 definitions of nose_bridge (27), subnasale (33) and the alar points (31/35),
and the inner eye corner of a hole-filled eye opening: analytic oracles on tiny shapes,
plus the template table (templates/hm08_landmarks.json) meaning the same points."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from anatomorph.tasks.target.landmarks import core, features, profile

ROOT = Path(__file__).resolve().parents[2]


def _profile(points, closed=True):
    P = np.asarray(points, dtype=np.float64)
    return profile._Profile(np.c_[P, np.zeros(len(P))], closed)


def _nose_polygon(lip_slope):
    """A closed (x, y) profile polygon of a face-like outline: forehead, a dip (sellion) at
    y = 0.02, the nose tip at (0.10, -0.01), the columella back to the junction J =
    (0.085, -0.025), then the upper lip going down with ``lip_slope`` (dx/dy, > 0: sloping
    back) to y = -0.045, rounding into a lip bulge, and the chin; the back of the head
    closes the loop."""
    xb = 0.085 - lip_slope * 0.02  # the lip's lower end, rounded into the lip bulge
    pts = [(0.08, 0.10), (0.085, 0.05), (0.082, 0.02), (0.09, 0.0), (0.10, -0.01),
           (0.085, -0.025), (xb + 0.25 * lip_slope * 0.02, -0.04), (xb + 0.001, -0.046),
           (xb + 0.004, -0.05), (0.09, -0.055),
           (0.08, -0.065), (0.085, -0.09), (0.05, -0.11), (-0.08, -0.10), (-0.09, 0.10)]
    # densify the edges (the profile resamples at 0.5 mm anyway)
    out = []
    for a, b in zip(pts, pts[1:] + pts[:1]):
        for t in np.linspace(0.0, 1.0, 20, endpoint=False):
            out.append((1 - t) * np.array(a) + t * np.array(b))
    return out


@pytest.mark.parametrize("lip_slope", [0.0, 0.15, 0.3])
def test_subnasale_is_the_columella_lip_junction(lip_slope):
    # a lip sloping back has its X minimum at its lower end, 2 cm below the junction;
    # the subnasale (Multi-PIE 33) is the junction itself
    prof = _profile(_nose_polygon(lip_slope))
    it, ib, isub, up = profile._nose_on_profile(prof, 0.2)
    assert np.linalg.norm(prof.P[it] - [0.10, -0.01]) < 0.002
    assert np.linalg.norm(prof.P[isub] - [0.085, -0.025]) < 0.0015, prof.P[isub]


def test_nose_bridge_below_the_sellion():
    V, F = _extrude(_nose_polygon(0.3))
    L = core.detect_landmarks(V, F)
    prof = _profile(_nose_polygon(0.3))
    _, ib, _, _ = profile._nose_on_profile(prof, 0.2)
    sel = prof.P[ib]
    assert np.linalg.norm(sel - [0.082, 0.02]) < 0.0015
    p = L["nose_bridge"].position
    # on the dorsum below the sellion, BRIDGE_BELOW_SELLION along the profile
    d = np.linalg.norm(p[:2] - sel)
    assert abs(d - profile.BRIDGE_BELOW_SELLION) < 0.0008
    assert p[1] < sel[1] and abs(p[2]) < 1e-9


def _extrude(poly, half_width=0.08, n=33):
    """The closed polygon extruded along Z (a prism, capped): every Z = const section is
    the polygon, so the Z = 0 profile is exact."""
    P = np.asarray(poly, dtype=np.float64)
    k = len(P)
    zs = np.linspace(-half_width, half_width, n)
    V = np.concatenate([np.c_[P, np.full(k, z)] for z in zs])
    F = []
    for j in range(n - 1):
        for i in range(k):
            a, b = j * k + i, j * k + (i + 1) % k
            c, d = a + k, b + k
            F += [(a, b, d), (a, d, c)]
    c0 = len(V)
    V = np.vstack([V, [P.mean(0).tolist() + [zs[0]], P.mean(0).tolist() + [zs[-1]]]])
    for i in range(k):
        F.append((c0, (i + 1) % k, i))
        F.append((c0 + 1, (n - 1) * k + i, (n - 1) * k + (i + 1) % k))
    return V, np.asarray(F, dtype=np.int64)


def test_lid_lines_meet_beyond_a_short_opening():
    # upper lid u = 0.25 t, lower lid u = -0.15 t meet at the canthus t = 0; the opening
    # (the rim points) stops 3 mm short of it, at t = 0.003 ... 0.025, its end vertex at
    # t = 0.0025 between the lids
    t = np.linspace(0.003, 0.025, 12)
    Q = np.concatenate([np.c_[t, 0.25 * t], np.c_[t, -0.15 * t], [[0.0025, 0.0001]]])
    m = Q.mean(0)
    Qc = Q - m
    a = np.array([1.0, 0.0])  # the rim's principal direction, inner end at small t
    q = features._lid_lines_meet(Qc, a, Qc @ a, "inner")
    assert q is not None
    np.testing.assert_allclose(q + m, [0.0, 0.0], atol=2e-4)
    # an opening that reaches its corner (lines meet at the end): no extension
    Q2 = np.concatenate([np.c_[t, 0.25 * (t - 0.003)], np.c_[t, -0.15 * (t - 0.003)]])
    Qc2 = Q2 - Q2.mean(0)
    assert features._lid_lines_meet(Qc2, a, Qc2 @ a, "inner") is None


def test_alar_points_at_the_subnasale_height():
    # on the prism every section is the polygon: the alar points sit at the subnasale's
    # height, ALAR_Z_EYE_OUTER x the outer eye corners' |z|, on the front surface
    V, F = _extrude(_nose_polygon(0.3))
    L = core.detect_landmarks(V, F)
    zo = 0.5 * (abs(L["eye_outer_left"].position[2]) + abs(L["eye_outer_right"].position[2]))
    sub = L["subnasale"].position
    for side, sg in (("left", -1.0), ("right", 1.0)):
        p = L[f"alar_{side}"].position
        assert abs(p[1] - (sub[1] + features.ALAR_ABOVE_SUBNASALE)) < 1e-9
        assert abs(p[2] - sg * features.ALAR_Z_EYE_OUTER * zo) < 1e-9
        assert abs(p[0] - sub[0]) < 0.002  # the prism's surface at that height
    np.testing.assert_allclose(L["alar_left"].position * [1, 1, -1], L["alar_right"].position,
                               atol=1e-9)


def test_template_table_uses_multipie_points():
    d = json.loads((ROOT / "templates" / "hm08_landmarks.json").read_text())["landmarks"]
    for k in ("nose_bridge", "subnasale", "alar_left", "alar_right"):
        assert "Multi-PIE" in d[k]["description"], k
    assert d["alar_left"]["mirror"] == "alar_right" and d["alar_right"]["mirror"] == "alar_left"


@pytest.mark.sources
def test_template_vertices_follow_the_rules_on_hm08_heads():
    # the fixed HM08 vertices of the Multi-PIE landmarks and the detection rules mean the
    # same points: a few varied unremeshed heads (not the bench's seeds)
    from anatomorph.tasks.target.clean.core import clean_mesh
    from anatomorph.tasks.heads.core import load_head_data, make_head, random_spec
    from anatomorph.tasks.sources.core import acquire
    data = load_head_data(acquire("anny", "cache/sources"))
    hv = {k: data.landmark_hm08[k] for k in ("alar_left", "alar_right")}
    assert int(data.mirror[hv["alar_left"]]) == hv["alar_right"]
    # (+ the chin: the template's gnathion, HM08 5225, and the submental-turn rule)
    err = {k: [] for k in ("nose_bridge", "subnasale", "alar_left", "alar_right", "chin")}
    for i in range(3):
        h = make_head(data, random_spec(7000 + i, remesh=False, pose="random",
                                        modifiers=data.modifiers))
        T = h.T_canonical_to_target
        A, t = T[:3, :3], T[:3, 3]
        Vc = np.linalg.solve(A, (h.V - t).T).T
        c = clean_mesh(Vc, h.F)
        L = core.detect_landmarks(c.V, c.F, filled=c.orig_fid < 0)
        for k in err:
            err[k].append(1000 * np.linalg.norm(L[k].position - np.linalg.solve(A, h.landmarks[k] - t)))
    med = {k: float(np.median(v)) for k, v in err.items()}
    assert all(m < 3.5 for m in med.values()), med


def _lip_profile(dip):
    """An open (x, y) profile from the nose tip down to the chin, top to bottom: the
    subnasale S = (0.0899, -0.0318), then (with ``dip``) a 0.5 mm concavity 1.7 mm below
    it, the upper lip's front at y = -0.039, the stomion at (0.0858, -0.046), the lower lip
    at y = -0.051, the labiomental fold and the chin at y = -0.076 (the full-resolution
    statue's profile, rounded)."""
    pts = [(0.0999, -0.0148), (0.0930, -0.0290), (0.0899, -0.0318)]
    if dip:
        pts += [(0.0894, -0.0335)]
    pts += [(0.0902, -0.0390), (0.0898, -0.0420), (0.0858, -0.0460), (0.0873, -0.0510),
            (0.0843, -0.0580), (0.0857, -0.0660), (0.0800, -0.0760)]
    out = []
    for a, b in zip(pts[:-1], pts[1:]):
        for t in np.linspace(0.0, 1.0, 20, endpoint=False):
            out.append((1 - t) * np.array(a) + t * np.array(b))
    out.append(pts[-1])
    return _profile(out, closed=False)


@pytest.mark.parametrize("dip", [False, True])
def test_stomion_is_between_the_lips_not_below_the_nose(dip):
    # the profile walked down from the subnasale (index step +1 on this open profile):
    # the stomion is the X minimum between the lips, also when the profile dips just below
    # the subnasale (a scan's nose-lip concavity: its X maximum is the walk's start)
    prof = _lip_profile(dip)
    isub = int(np.argmin(np.linalg.norm(prof.P - [0.0899, -0.0318], axis=1)))
    chin = np.array([0.08, -0.076, 0.0])
    ist = profile._stomion(prof, isub, -1, chin)
    assert ist >= 0
    assert np.linalg.norm(prof.P[ist] - [0.0858, -0.046]) < 0.0015, prof.P[ist]
    if dip:  # without the height rule the dip is taken for the stomion
        bad = profile._stomion(prof, isub, -1, chin, min_below=0.0)
        assert prof.P[bad, 1] > -0.036, prof.P[bad]
