"""Formation errors (3) and e_ij, set point conversion: agents/geometry.py."""

import math

import numpy as np
import pytest

from agents.geometry import (
    cartesian_error,
    cartesian_to_polar,
    formation_errors,
    polar_error,
    polar_to_cartesian,
    separation_bearing,
    wrap,
)


def test_wrap_range():
    assert wrap(math.pi) == pytest.approx(math.pi)
    assert wrap(-math.pi) == pytest.approx(math.pi)  # (-pi, pi]
    assert wrap(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap(0.25 + 4 * math.pi) == pytest.approx(0.25)


def test_cartesian_error_hand_computed():
    leader = (0.0, 0.0, 0.0)
    assert cartesian_error(leader, (-20.0, -10.0, 0.0), (-20.0, -10.0)) == pytest.approx((0.0, 0.0, 0.0))
    # follower 2 further back, 1 to the left, heading 0.1 rad to the left of the leader
    assert cartesian_error(leader, (-22.0, -9.0, 0.1), (-20.0, -10.0)) == pytest.approx((2.0, -1.0, -0.1))
    # leader heading +y: its frame's x axis is the world's y axis
    north = (5.0, 5.0, math.pi / 2)
    assert cartesian_error(north, (15.0, -15.0, math.pi / 2), (-20.0, -10.0)) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    # dtheta is wrapped: leader at 179 deg, follower at -179 deg differ by -2 deg
    e = cartesian_error((0, 0, math.radians(179)), (0, 0, math.radians(-179)), (0, 0))
    assert e[2] == pytest.approx(math.radians(-2))


def test_polar_hand_computed():
    l, eta = separation_bearing((0.0, 0.0, 0.0), (-100.0, 0.0))
    assert (l, eta) == pytest.approx((100.0, math.pi))
    # 5 pi / 4: behind and to the right of a leader heading +x
    l, eta = separation_bearing((0.0, 0.0, 0.0), (-math.sqrt(50), -math.sqrt(50)))
    assert (l, eta) == pytest.approx((10.0, 5 * math.pi / 4))
    assert polar_error((0.0, 0.0, 0.0), (-90.0, 0.0), (100.0, math.pi)) == pytest.approx((10.0, 0.0))


def test_conversion_round_trip():
    for l, eta in ((100.0, 5 * math.pi / 4), (20.0, math.pi), (5.0, math.pi / 2), (7.0, 3 * math.pi / 2)):
        dx, dy = polar_to_cartesian(l, eta)
        assert cartesian_to_polar(dx, dy) == pytest.approx((l, eta))
    assert polar_to_cartesian(20.0, math.pi) == pytest.approx((-20.0, 0.0))


def _rigid(q, angle, shift):
    c, s = math.cos(angle), math.sin(angle)
    return (c * q[0] - s * q[1] + shift[0], s * q[0] + c * q[1] + shift[1], q[2] + angle)


def test_errors_invariant_under_moving_the_fleet():
    rng = np.random.default_rng(7)
    for _ in range(200):
        q_i = tuple(rng.normal(size=3) * [50, 50, 3])
        q_j = tuple(np.array(q_i) + rng.normal(size=3) * [30, 30, 1])
        angle, shift = rng.uniform(-10, 10), rng.normal(size=2) * 1000
        before = formation_errors(q_i, q_j, (-20.0, -10.0), (100.0, 5 * math.pi / 4))
        after = formation_errors(_rigid(q_i, angle, shift), _rigid(q_j, angle, shift), (-20.0, -10.0), (100.0, 5 * math.pi / 4))
        for key in before:
            if key in ("dtheta", "eta"):
                assert wrap(after[key] - before[key]) == pytest.approx(0.0, abs=1e-9), key
            else:
                assert after[key] == pytest.approx(before[key], abs=1e-8), key


def test_symbolic_and_numeric_agree():
    import casadi as ca

    qi, qj = ca.SX.sym("qi", 3), ca.SX.sym("qj", 3)
    f = ca.Function("e", [qi, qj], [ca.vertcat(*cartesian_error(qi, qj, (-20.0, -10.0)))])
    a, b = (1.0, 2.0, 0.3), (-15.0, -9.0, -0.2)
    np.testing.assert_allclose(np.array(f(a, b)).ravel(), cartesian_error(a, b, (-20.0, -10.0)), atol=1e-12)
