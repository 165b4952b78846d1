"""The terminal laws against the kinematics: finite differences of the model (1).

SBC (10)-(11) is an exact feedback linearisation of the offset point: applying it must give
l' = k1 (l^d - l) and eta' = k2 (eta^d - eta). The robust law (12) rests on the error
dynamics e'' = g u - h v_j^2 (leader at rest), with u = [dv_j/dt, w_j]; both are checked
against finite differences of trajectories of the model, integrated finely with RK4.
"""

import math

import numpy as np
import pytest

from agents.formation import SetPoint
from agents.geometry import polar_error, separation_bearing, wrap
from agents.robust import RobustFormationLaw, RobustParams, error_dynamics
from agents.sbc import SBCParams, SeparationBearingLaw, offset_point


def unicycle(q, v, w):
    return np.array([v * math.cos(q[2]), v * math.sin(q[2]), w])


def integrate(q, v, w, t, *, a=0.0, steps=200):
    """RK4 of (1), with v' = a (the dynamic extension) when a != 0; returns (q, v)."""
    state = np.array([*q, v], dtype=float)

    def rhs(s):
        return np.r_[unicycle(s[:3], s[3], w), a]

    h = t / steps
    for _ in range(steps):
        k1 = rhs(state)
        k2 = rhs(state + h / 2 * k1)
        k3 = rhs(state + h / 2 * k2)
        k4 = rhs(state + h * k3)
        state = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return state[:3], state[3]


SETPOINT = SetPoint.from_polar(100.0, 5 * math.pi / 4)


def test_sbc_linearises_l_and_eta_exactly():
    params = SBCParams(k1=0.7, k2=1.3, d=10.0)
    law = SeparationBearingLaw(params, SETPOINT, dt=0.05)
    q_i, u_i = np.array([3.0, 1.0, 0.4]), np.array([20.0, 0.1])
    q_j = np.array([-60.0, -80.0, 0.9])
    u_j, status = law.control(q_i, q_j, law.initial_memory(), leader_input=u_i)
    assert status == "ok"
    h = 1e-5  # central differences: the truncation error shrinks as h^2 (1e-8 here)

    def measured(t):
        qi, _ = integrate(q_i, *u_i, t)
        qj, _ = integrate(q_j, *u_j, t)
        return separation_bearing(qi, offset_point(qj, params.d))

    (l_m, eta_m), (l_0, eta_0), (l_p, eta_p) = measured(-h), measured(0.0), measured(h)
    l_dot, eta_dot = (l_p - l_m) / (2 * h), wrap(eta_p - eta_m) / (2 * h)
    assert l_dot == pytest.approx(params.k1 * (law.l_d - l_0), rel=1e-6)
    assert eta_dot == pytest.approx(params.k2 * wrap(law.eta_d - eta_0), rel=1e-6)


def error_at(q_i, q_j, v, a, w, t):
    qj, _ = integrate(q_j, v, w, t, a=a)
    return np.array(polar_error(q_i, qj, SETPOINT.polar))


@pytest.mark.parametrize("q_j, v, a, w", [
    ((150.0, 200.0, 0.0), -17.5, 3.0, 0.2),
    ((-60.0, -80.0, 0.7), 25.0, -1.0, -0.3),
    ((-90.0, 10.0, 2.5), 8.0, 0.5, 0.05),
])
def test_robust_error_dynamics_match_finite_differences(q_j, v, a, w):
    q_i = np.array([0.0, 0.0, 0.3])  # leader at rest
    q_j = np.array(q_j)
    h = 1e-3
    e_m, e_0, e_p = (error_at(q_i, q_j, v, a, w, t) for t in (-h, 0.0, h))
    e_ddot = (e_p - 2 * e_0 + e_m) / h ** 2
    e_ddot[1] = (wrap(e_p[1] - e_0[1]) - wrap(e_0[1] - e_m[1])) / h ** 2
    l_ij, eta_ij = separation_bearing(q_i, q_j)
    g, hv = error_dynamics(eta_ij + q_i[2] - q_j[2], l_ij, v)
    predicted = g @ [a, w] - hv * v * v
    np.testing.assert_allclose(e_ddot, predicted, rtol=1e-4, atol=1e-7)
    # the extracted text's h, without the factor 2 in its second entry, does not fit
    text_h = np.array([hv[0], hv[1] / 2])
    assert abs((g @ [a, w] - text_h * v * v)[1] - e_ddot[1]) > 100 * abs(predicted[1] - e_ddot[1])


def test_robust_law_imposes_the_closed_loop_of_12():
    """With e' measured exactly, the law's (a, w) make e'' = -2 K e' - K^2 e - beta1 tanh(e / eps)."""
    params = RobustParams(k1=0.8, k2=1.2, beta1=0.5, boundary_layer=(0.5, 0.05), v0=0.0)
    dt = 0.05
    law = RobustFormationLaw(params, SETPOINT, dt=dt)
    q_i = np.array([0.0, 0.0, 0.3])  # leader at rest: no disturbance terms
    q_j, v = np.array([-60.0, -80.0, 0.7]), 25.0
    l_ij, eta_ij = separation_bearing(q_i, q_j)
    gamma = eta_ij + q_i[2] - q_j[2]
    e = np.array(polar_error(q_i, q_j, SETPOINT.polar))
    e_dot = np.array([-v * math.cos(gamma), v * math.sin(gamma) / l_ij])  # kinematics, leader at rest
    memory = law.memory(v=v, e_prev=tuple(e - dt * e_dot))  # so the backward difference is exact
    u, status = law.control(q_i, q_j, memory)
    assert status == "ok"
    a, w = (u[0] - v) / dt, u[1]
    h = 1e-3
    e_m, e_0, e_p = (error_at(q_i, q_j, v, a, w, t) for t in (-h, 0.0, h))
    e_ddot = (e_p - 2 * e_0 + e_m) / h ** 2
    k = np.array([params.k1, params.k2])
    target = -2 * k * e_dot - k * k * e - params.beta1 * np.tanh(e / np.array(params.boundary_layer))
    np.testing.assert_allclose(e_ddot, target, rtol=1e-4, atol=1e-7)


def test_robust_law_reports_singular_g():
    law = RobustFormationLaw(RobustParams(1.0, 1.0, 0.5, (0.5, 0.05), 0.0), SETPOINT, dt=0.05)
    u, status = law.control(np.zeros(3), np.array([-70.0, -70.0, 0.0]), law.initial_memory())
    assert status == "singular"
    assert np.all(np.isfinite(u))
