"""The unicycle model (1) under zero-order hold: world/model.py."""

import math

import numpy as np
import pytest

from world.model import rollout_poses, step_poses, unicycle_step


def arc(q, v, w, dt):
    """The closed-form arc of (1) with constant (v, w), w != 0."""
    x, y, th = q
    return np.array([
        x + v / w * (math.sin(th + w * dt) - math.sin(th)),
        y - v / w * (math.cos(th + w * dt) - math.cos(th)),
        th + w * dt,
    ])


def step(q, u, dt):
    return np.array(unicycle_step(dt)(q, u)).ravel()


@pytest.mark.parametrize("w", [0.3, -0.3, 1.0, -2.5, 1e-2, 7.0])
@pytest.mark.parametrize("v", [15.0, -17.5, 50.0])
def test_step_is_the_analytic_arc(v, w):
    q = np.array([3.0, -4.0, 0.7])
    for dt in (0.05, 0.2, 1.0):
        np.testing.assert_allclose(step(q, [v, w], dt), arc(q, v, w, dt), rtol=0, atol=1e-11)


def test_small_w_limit_is_finite_and_continuous():
    q = np.array([1.0, 2.0, -0.4])
    dt = 0.2
    straight = q + np.array([30.0 * dt * math.cos(q[2]), 30.0 * dt * math.sin(q[2]), 0.0])
    np.testing.assert_array_equal(step(q, [30.0, 0.0], dt), straight)
    for w in (1e-12, -1e-9, 1e-6, -1e-5, 1e-4, 2e-4):
        got = step(q, [30.0, w], dt)
        assert np.all(np.isfinite(got))
        # near the switch of the Taylor branch both formulas must agree with the exact arc
        np.testing.assert_allclose(got, arc(q, 30.0, w, dt) if abs(w) > 1e-7 else straight, atol=1e-9)


def test_derivative_is_finite_at_w_zero():
    import casadi as ca

    f = unicycle_step(0.2)
    q, u = ca.SX.sym("q", 3), ca.SX.sym("u", 2)
    jac = ca.Function("step_jacobian", [q, u], [ca.jacobian(f(q, u), u)])
    value = np.array(jac([0.0, 0.0, 0.3], [20.0, 0.0]))
    assert np.all(np.isfinite(value))
    # d x+/dw at w = 0 is -v dt^2/2 sin(theta): the arc bends left
    assert value[0, 1] == pytest.approx(-20.0 * 0.2 ** 2 / 2 * math.sin(0.3), rel=1e-9)


def test_steps_compose():
    """Two half steps with the same input are one full step (ZOH arcs compose)."""
    q = np.array([0.0, 0.0, 1.2])
    for u in ([20.0, 0.4], [-10.0, -1.0], [35.0, 0.0]):
        full = step(q, u, 0.4)
        half = step(step(q, u, 0.2), u, 0.2)
        np.testing.assert_allclose(full, half, atol=1e-12)


def test_rollout_and_fleet_step_agree_with_single_steps():
    rng = np.random.default_rng(1)
    poses = rng.normal(size=(5, 3)) * 10
    inputs = rng.normal(size=(5, 2)) * [20, 0.3]
    fleet = step_poses(poses, inputs, 0.1)
    for n in range(5):
        np.testing.assert_array_equal(fleet[n], step(poses[n], inputs[n], 0.1))
    plan = rng.normal(size=(6, 2)) * [20, 0.3]
    q = poses[0]
    expected = []
    for u in plan:
        q = step(q, u, 0.1)
        expected.append(q)
    np.testing.assert_allclose(rollout_poses(poses[0], plan, 0.1), expected, atol=1e-12)
