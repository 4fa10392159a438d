"""Box geometry: overlap and clearance against brute force."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pfr_mujoco.geometry import box_clearance, box_corners, boxes_overlap


def brute_clearance(a, b, n=400):
    """Distance between densely sampled outlines (an upper bound within the sampling step)."""
    def outline(c):
        t = np.linspace(0, 1, n, endpoint=False)[:, None]
        return np.concatenate([c[i] + t * (c[(i + 1) % 4] - c[i]) for i in range(4)])
    pa, pb = outline(a), outline(b)
    return float(np.min(np.linalg.norm(pa[:, None] - pb[None], axis=-1)))


@settings(max_examples=40, deadline=None)
@given(st.floats(-12, 12), st.floats(-6, 6), st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi))
def test_clearance_matches_brute_force(dx, dy, yaw_a, yaw_b):
    a = box_corners(0.0, 0.0, yaw_a, 4.8, 1.85)
    b = box_corners(dx, dy, yaw_b, 4.8, 1.85)
    c = box_clearance(a, b)
    if boxes_overlap(a, b):
        assert c == 0.0
    else:
        brute = brute_clearance(a, b)
        assert c <= brute + 1e-9
        assert c >= brute - 0.02  # sampling step of the brute force


def test_side_by_side_and_end_to_end():
    a = box_corners(0.0, 0.0, 0.0, 4.8, 1.85)
    assert box_clearance(a, box_corners(0.0, 3.5, 0.0, 4.8, 1.85)) == np.float64(3.5 - 1.85)
    assert math.isclose(box_clearance(a, box_corners(10.0, 0.0, math.pi, 4.8, 1.85)), 5.2)
    assert box_clearance(a, box_corners(4.0, 1.0, 0.3, 4.8, 1.85)) == 0.0


@settings(max_examples=200, deadline=None)
@given(st.floats(-12, 12), st.floats(-6, 6), st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi),
       st.floats(1.0, 6.0), st.floats(0.5, 2.5))
def test_float_fast_path_equals_the_numpy_one(dx, dy, yaw_a, yaw_b, length, width):
    from pfr_mujoco.geometry import rect_clearance

    a = (0.3, -0.2, yaw_a, 4.8, 1.85)
    b = (dx, dy, yaw_b, length, width)
    exact = box_clearance(box_corners(*a), box_corners(*b))
    assert rect_clearance(a, b) == pytest.approx(exact, abs=1e-9)
