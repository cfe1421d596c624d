"""The visible eyeball fraction (tasks/simulation/metrics.py) against analytic oracles: a
sphere behind an opaque plane with a round hole shows (hole radius / sphere radius)^2 of
its outline; no hole shows nothing; nothing in front shows everything."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.simulation.metrics import front_basis, visible_eyeball_fraction
from tests.conftest import make_icosphere


def _plane_with_hole(x, hole, half, n_ring=96, n_rings=12):
    """Annulus in the plane ``X = x`` (normal +X) from radius ``hole`` (0: a disc with a
    centre vertex) out to ``half``, as rings of ``n_ring`` vertices."""
    th = 2 * np.pi * np.arange(n_ring) / n_ring
    radii = np.linspace(hole, half, n_rings) if hole > 0 else np.linspace(half / n_rings, half, n_rings)
    V = [np.column_stack([np.full(n_ring, x), r * np.cos(th), r * np.sin(th)]) for r in radii]
    F = []
    for k in range(n_rings - 1):
        a, b = k * n_ring, (k + 1) * n_ring
        for i in range(n_ring):
            j = (i + 1) % n_ring
            F += [[a + i, b + i, b + j], [a + i, b + j, a + j]]
    V = np.vstack(V)
    if hole == 0:
        c = len(V)
        V = np.vstack([V, [[x, 0.0, 0.0]]])
        F += [[c, i, (i + 1) % n_ring] for i in range(n_ring)]
    return V, np.asarray(F, np.int64)


@pytest.mark.parametrize("hole", [0.3, 0.5, 0.8])
def test_hole_in_plane_shows_hole_over_outline_area(hole):
    R = 1.0
    EV, EF = make_icosphere(4, radius=R)
    SV, SF = _plane_with_hole(1.5, hole, 3.0)
    r = visible_eyeball_fraction(EV, EF, SV, SF, [1, 0, 0], n_across=96)
    # the icosphere's outline is a polygon a little inside the circle: its area is the
    # oracle's denominator up to ~0.5 %; the grid resolves the hole to about a cell
    assert r["fraction"] == pytest.approx((hole / R) ** 2, abs=0.02)
    assert r["rays_on_eye"] == pytest.approx(np.pi / 4 * 96 ** 2, rel=0.02)


def test_plane_without_hole_hides_everything_and_no_skin_shows_everything():
    EV, EF = make_icosphere(3)
    SV, SF = _plane_with_hole(1.5, 0.0, 3.0)
    assert visible_eyeball_fraction(EV, EF, SV, SF, [1, 0, 0])["fraction"] == 0.0
    assert visible_eyeball_fraction(EV, EF, np.zeros((0, 3)), np.zeros((0, 3), np.int64),
                                    [1, 0, 0])["fraction"] == 1.0


def test_skin_behind_the_eye_does_not_hide_it_and_front_is_any_direction():
    EV, EF = make_icosphere(3)
    SV, SF = _plane_with_hole(-1.5, 0.0, 3.0)       # behind: hides nothing
    assert visible_eyeball_fraction(EV, EF, SV, SF, [1, 0, 0])["fraction"] == 1.0
    # the same scene turned: the plane with a hole in front along a tilted direction
    f = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    B = front_basis(f)                              # rows: f, u, v (orthonormal)
    assert np.allclose(B @ B.T, np.eye(3))
    PV, PF = _plane_with_hole(1.5, 0.5, 3.0)
    SV2 = PV @ B                                    # the +X plane carried onto f
    r = visible_eyeball_fraction(EV, EF, SV2, PF, f, n_across=96)
    assert r["fraction"] == pytest.approx(0.25, abs=0.02)


def test_bad_front_raises():
    EV, EF = make_icosphere(2)
    with pytest.raises(MeshError):
        visible_eyeball_fraction(EV, EF, EV, EF, [0, 0, 0])
