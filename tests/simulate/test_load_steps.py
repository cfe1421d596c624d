"""The jaw's load steps: a solve that must halve many of its steps once each still
finishes; the limit is on the halvings of one step (tasks/simulation/simulate/core.py)."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.simulation.simulate import core
from tests.simulate._block import block

SIDE = 0.03


def _hinge(monkeypatch, max_ok_deg):
    """A cube whose top face turns about its top edge at x = 0 (the jaw), bottom held.
    Every start of a load step further than ``max_ok_deg`` from the last accepted one is
    taken as inverting tets (the geometry alone would accept them all)."""
    TV, TT = block(3, 3, 3, size=(SIDE, SIDE, SIDE))
    bottom = np.flatnonzero(np.isclose(TV[:, 1], 0.0))
    top = np.flatnonzero(np.isclose(TV[:, 1], SIDE))
    far = top[np.argmax(TV[top, 0])]  # a jaw node far from the axis: its angle is the jaw's
    real = core.tet_volumes
    state = {"ok": 0.0}

    def angle(X):
        d = X[far] - np.array([0.0, SIDE, 0.0])
        return abs(float(np.degrees(np.arctan2(d[1], d[0]))))

    def volumes(X, T):
        v = real(X, T)
        a = angle(X) if X.shape == TV.shape else 0.0
        if a - state["ok"] > max_ok_deg + 1e-9:
            return -np.abs(v)
        state["ok"] = max(state["ok"], a)
        return v

    monkeypatch.setattr(core, "tet_volumes", volumes)
    return TV, TT, bottom, top


def _open(TV, TT, bottom, top, deg):
    return core.solve(TV, TT, fixed_nodes=bottom, jaw_nodes=top, jaw_point=[0.0, SIDE, 0.0],
                      jaw_axis=[0.0, 0.0, 1.0], jaw_deg=deg, max_step_deg=1.0, tol=1e-6)


def test_many_steps_halved_once_each_still_finish(monkeypatch):
    TV, TT, bottom, top = _hinge(monkeypatch, max_ok_deg=0.6)
    res = _open(TV, TT, bottom, top, 10.0)
    assert res.report["converged"] and res.report["n_inverted"] == 0
    # every 1-degree step was halved once: far more halvings than the limit of one step
    assert res.report["load_step_halvings"] > 8


def test_a_step_that_never_fits_stops_with_the_angle_reached(monkeypatch):
    TV, TT, bottom, top = _hinge(monkeypatch, max_ok_deg=1e-4)
    with pytest.raises(MeshError, match=r"inverts tets even in steps of .* \(from 0 degrees\)"):
        _open(TV, TT, bottom, top, 10.0)
