"""The chin rule (tasks/target/landmarks/profile.py ``_chin_refine``) on an analytic profile: a
vertical face front, a circular chin arc and a straight underside at a known angle."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.target.landmarks import profile


def _profile(theta_deg, r=0.012, x_front=0.08, y_arc=-0.08):
    """Closed profile loop (k, 3), ordered from the forehead down the face front, round
    the chin arc (normal 0 -> theta), along the underside, then back up behind."""
    th = np.radians(theta_deg)
    c = np.array([x_front - r, y_arc])
    front = np.stack([np.full(40, x_front), np.linspace(-0.02, y_arc, 40, endpoint=False)], 1)
    a = np.linspace(0.0, th, 60)
    arc = c + r * np.stack([np.cos(a), np.sin(a)], 1)
    d = np.array([np.sin(th), -np.cos(th)])  # tangent going back along the underside
    if d[0] > 0:
        d = -d
    under = arc[-1] + np.linspace(0.0, 0.09, 90)[1:, None] * d
    end = under[-1]
    back = np.array([[end[0] - 0.05, end[1]], [end[0] - 0.05, -0.02]])
    P = np.vstack([front, arc, under, back])
    return np.c_[P, np.zeros(len(P))], c, r


@pytest.mark.parametrize("theta", [-60.0, -75.0, -88.0])
def test_chin_at_two_thirds_of_the_turn(theta):
    Q, c, r = _profile(theta)
    prof = profile._Profile(Q, True)
    a0 = np.radians(-50.0)
    # first estimate: the -50 deg support point; the loop runs down (toward the neck)
    # with growing index
    ic = int(np.argmax(prof.P @ np.array([np.cos(a0), np.sin(a0)])))
    j, th = profile._chin_refine(prof, np.arange(prof.n), ic, 1)
    assert th is not None
    assert abs(np.degrees(th) - theta) < 2.0
    a = profile.CHIN_TURN * np.radians(theta)
    expect = c + r * np.array([np.cos(a), np.sin(a)])
    assert np.linalg.norm(prof.P[j] - expect) < 0.001


def test_underside_steeper_than_down_is_clipped():
    Q, c, r = _profile(-100.0)
    prof = profile._Profile(Q, True)
    a0 = np.radians(-50.0)
    ic = int(np.argmax(prof.P @ np.array([np.cos(a0), np.sin(a0)])))
    th = profile._submental_angle(prof, ic, 1)
    assert th == pytest.approx(-np.radians(profile.CHIN_SUB_MAX))


def test_no_underside_keeps_the_estimate():
    Q, _, _ = _profile(-75.0)
    prof = profile._Profile(Q, False)  # an open profile ending at the chin estimate
    ic = prof.n - 3
    j, th = profile._chin_refine(prof, np.arange(prof.n), ic, 1)
    assert th is None and j == ic
