"""The jaw joint's motion (tasks/joint.py) against closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.joint import jaw_pivot, jaw_positions, rotation_about_axis, slide_offset

JOINT = {"condyle_left": [0.0, 0.0, -0.05], "condyle_right": [0.0, 0.0, 0.05], "axis": [0.0, 0.0, 1.0],
         "range_deg": [0.0, 30.0],
         "slide": {"start_deg": 10.0, "direction": [3.0, -4.0, 0.0], "length": 0.01}}


def test_slide_is_zero_until_its_start_then_linear_to_the_range_end():
    d = np.array([0.6, -0.8, 0.0])
    for deg in (-5.0, 0.0, 5.0, 10.0):
        np.testing.assert_array_equal(slide_offset(JOINT, deg), 0.0)
    np.testing.assert_allclose(slide_offset(JOINT, 15.0), 0.25 * 0.01 * d, atol=1e-15)
    np.testing.assert_allclose(slide_offset(JOINT, 20.0), 0.5 * 0.01 * d, atol=1e-15)
    np.testing.assert_allclose(slide_offset(JOINT, 30.0), 0.01 * d, atol=1e-15)
    np.testing.assert_allclose(slide_offset(JOINT, 45.0), 0.01 * d, atol=1e-15)  # held beyond


def test_a_joint_without_slide_is_the_hinge():
    J = {k: v for k, v in JOINT.items() if k != "slide"}
    P = np.array([[0.08, -0.05, 0.0], [0.05, -0.07, 0.02]])
    R = rotation_about_axis([0, 0, 1], -np.radians(20.0))
    np.testing.assert_allclose(jaw_positions(P, J, 20.0), P @ R.T, atol=1e-15)
    np.testing.assert_array_equal(slide_offset(J, 20.0), 0.0)


def test_jaw_positions_rotate_about_the_pivot_then_slide():
    P = np.array([[0.09, -0.06, 0.01]])
    R = rotation_about_axis([0, 0, 1], -np.radians(25.0))
    want = (P - jaw_pivot(JOINT)) @ R.T + jaw_pivot(JOINT) + slide_offset(JOINT, 25.0)
    np.testing.assert_allclose(jaw_positions(P, JOINT, 25.0), want, atol=1e-15)
    # a positive opening moves a chin point (in front of and below the pivot) down
    assert jaw_positions(P, JOINT, 25.0)[0, 1] < P[0, 1]
    # the pivot itself only slides
    np.testing.assert_allclose(jaw_positions(jaw_pivot(JOINT)[None], JOINT, 25.0)[0],
                               jaw_pivot(JOINT) + slide_offset(JOINT, 25.0), atol=1e-15)


def test_rotation_about_axis_is_right_handed():
    R = rotation_about_axis([0, 0, 2.0], np.radians(90.0))
    np.testing.assert_allclose(R @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-15)


@pytest.mark.parametrize("bad, msg", [({"start_deg": 30.0}, "past the end"),
                                      ({"direction": [0.0, 0.0, 0.0]}, "zero")])
def test_a_bad_slide_is_refused(bad, msg):
    J = dict(JOINT, slide=dict(JOINT["slide"], **bad))
    with pytest.raises(ValueError, match=msg):
        slide_offset(J, 20.0)
