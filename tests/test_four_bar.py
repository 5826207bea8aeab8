"""The Ability Hand finger four-bar: vitadrake.geometry.four_bar."""

import math

import numpy as np
import pytest

from vitadrake.geometry import four_bar as fb


def _firmware_q2(q1_fw):
    """PSYONIC's get_4bar_driven_angle transcribed literally (firmware convention), scalar."""
    p3 = np.array([9.47966, -0.62133])
    l1, l2, l3 = 38.6104, 36.875, 9.1241
    p1 = np.array([l1 * math.cos(q1_fw), l1 * math.sin(q1_fw)])
    o0, r0, o1, r1 = p3, l2, p1, l3
    d = float(np.linalg.norm(o1 - o0))
    a = (r0 * r0 - r1 * r1 + d * d) / (2 * d)
    h = math.sqrt(r0 * r0 - a * a)
    p = o0 + a * (o1 - o0) / d
    t1 = h * (o1[1] - o0[1]) / d
    t2 = h * (o1[0] - o0[0]) / d
    p2 = np.array([p[0] - t1, p[1] + t2])  # solutions[1]
    q2 = math.atan2(p2[1] - l1 * math.sin(q1_fw), p2[0] - l1 * math.cos(q1_fw)) - q1_fw
    return math.fmod(q2 + math.pi + 4 * math.pi, 2 * math.pi) - math.pi


JOINT_RANGE = np.linspace(fb.Q1_JOINT_LOWER_RAD, fb.Q1_JOINT_UPPER_RAD, 2001)


def test_zero_at_open_finger_and_scalar_in_scalar_out():
    q2 = fb.distal_angle(0.0)
    assert isinstance(q2, float)
    assert abs(q2) < 1e-14
    assert isinstance(fb.distal_angle_derivative(0.3), float)
    assert isinstance(fb.proximal_angle(0.3), float)


def test_offsets_are_the_documented_ones():
    assert fb.Q1_OFFSET_RAD == pytest.approx(math.radians(4.84), abs=1e-6)
    assert fb.Q2_OFFSET_RAD == pytest.approx(_firmware_q2(fb.Q1_OFFSET_RAD), abs=1e-12)
    assert fb.Q1_MIN_RAD < fb.Q1_JOINT_LOWER_RAD < fb.Q1_JOINT_UPPER_RAD < fb.Q1_MAX_RAD


def test_matches_firmware_formula_with_offsets():
    for q1 in np.linspace(fb.Q1_MIN_RAD, fb.Q1_MAX_RAD - 1e-6, 57):
        expected = _firmware_q2(q1 + fb.Q1_OFFSET_RAD) - fb.Q2_OFFSET_RAD
        expected = math.fmod(expected + 5 * math.pi, 2 * math.pi) - math.pi
        assert fb.distal_angle(q1) == pytest.approx(expected, abs=1e-12)


def test_vectorized_shapes():
    q = np.linspace(0.0, 1.7, 12).reshape(3, 4)
    q2 = fb.distal_angle(q)
    assert q2.shape == (3, 4)
    assert fb.distal_angle_derivative(q).shape == (3, 4)
    assert fb.proximal_angle(q2).shape == (3, 4)
    for i in range(3):
        for j in range(4):
            assert q2[i, j] == pytest.approx(fb.distal_angle(float(q[i, j])), abs=1e-15)


def test_monotone_over_the_whole_valid_range():
    q = np.linspace(fb.Q1_MIN_RAD, fb.Q1_MAX_RAD, 20001)
    q2 = fb.distal_angle(q)
    assert np.all(np.diff(q2) > 0)
    assert q2[0] == pytest.approx(fb.Q2_MIN_RAD, abs=1e-12)
    assert q2[-1] == pytest.approx(fb.Q2_MAX_RAD, abs=1e-12)
    d = fb.distal_angle_derivative(q[1:-1])
    assert np.all(d > 0)


def test_derivative_matches_finite_differences():
    q = np.linspace(fb.Q1_MIN_RAD + 0.01, fb.Q1_MAX_RAD - 0.01, 301)
    h = 1e-6
    fd = (fb.distal_angle(q + h) - fb.distal_angle(q - h)) / (2 * h)
    analytic = fb.distal_angle_derivative(q)
    np.testing.assert_allclose(analytic, fd, rtol=1e-6, atol=1e-7)


def test_derivative_at_the_ends():
    assert fb.distal_angle_derivative(fb.Q1_MIN_RAD) == pytest.approx(0.0, abs=1e-9)
    assert fb.distal_angle_derivative(fb.Q1_MAX_RAD) == math.inf


def test_inverse_round_trips():
    q1 = np.concatenate([JOINT_RANGE, np.linspace(fb.Q1_MIN_RAD + 1e-3, fb.Q1_MAX_RAD, 500)])
    back = fb.proximal_angle(fb.distal_angle(q1))
    np.testing.assert_allclose(back, q1, atol=1e-10)
    q2 = np.linspace(0.0, 1.8, 101)
    np.testing.assert_allclose(fb.distal_angle(fb.proximal_angle(q2)), q2, atol=1e-12)
    assert fb.proximal_angle(fb.Q2_MIN_RAD) == pytest.approx(fb.Q1_MIN_RAD, abs=1e-6)
    assert fb.proximal_angle(fb.Q2_MAX_RAD) == pytest.approx(fb.Q1_MAX_RAD, abs=1e-6)


def test_close_to_but_not_the_linear_stand_in():
    q2 = fb.distal_angle(JOINT_RANGE)
    deviation = q2 - fb.LINEAR_STANDIN_MULTIPLIER * JOINT_RANGE
    worst = float(np.max(np.abs(deviation)))
    assert worst <= fb.MAX_DEVIATION_FROM_LINEAR_RAD
    assert worst > 0.03  # a real linkage, not the linear stand-in
    # Not linear at all: the slope varies along the range.
    slope = fb.distal_angle_derivative(JOINT_RANGE)
    assert slope.max() - slope.min() > 0.3
    # Ends near the stand-in's end value.
    assert fb.distal_angle(fb.Q1_JOINT_UPPER_RAD) == pytest.approx(1.05851325 * 1.74, abs=0.02)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_is_rejected(bad):
    with pytest.raises(ValueError, match="finite"):
        fb.distal_angle(bad)
    with pytest.raises(ValueError, match="finite"):
        fb.distal_angle_derivative(np.array([0.1, bad]))
    with pytest.raises(ValueError, match="finite"):
        fb.proximal_angle(bad)


@pytest.mark.parametrize("bad", [fb.Q1_MIN_RAD - 1e-6, fb.Q1_MAX_RAD + 1e-6, -1.0, 3.0])
def test_out_of_range_proximal_angle_is_rejected(bad):
    with pytest.raises(ValueError, match="valid range"):
        fb.distal_angle(bad)
    with pytest.raises(ValueError, match="valid range"):
        fb.distal_angle_derivative([0.5, bad])


@pytest.mark.parametrize("bad", [fb.Q2_MIN_RAD - 1e-6, fb.Q2_MAX_RAD + 1e-6, 3.0])
def test_out_of_range_distal_angle_is_rejected(bad):
    with pytest.raises(ValueError, match="valid range"):
        fb.proximal_angle(bad)
