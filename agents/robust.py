"""Robust formation controller, eq. (12), with the dynamic extension of [13].

Error e = [l^d - l, eta^d - eta] (axle point, no offset), gamma = eta + theta_i - theta_j.
With the follower's input taken as u = [a_j, w_j], a_j = dv_j/dt (v_j becomes a state), the
kinematics (1) give, with the leader's motion collected in the disturbance terms of (23),

    e'' = g(gamma, l, v_j) u - h(gamma, l) v_j^2 + (leader terms)
    g = [[-cos(gamma),      -v_j sin(gamma)],
         [ sin(gamma) / l,  -v_j cos(gamma) / l]],        det g = v_j / l
    h = [ sin(gamma)^2 / l,  2 sin(gamma) cos(gamma) / l^2 ].

Eq. (12) sets e'' = -2 K e' - K^2 e - beta1 sgn(e), K = diag(k1, k2):

    u = g^-1 ( h v_j^2 - 2 K e' - K^2 e - beta1 sgn(e) ).

Corrections to the extracted text (checked by tests/unit/test_controllers_math.py against finite
differences of the model): the damping term is -2 K e' (the text reads -2 K e), and the
second entry of h carries a factor 2 that the text drops.

Choices where the paper is silent:
- e' comes from measurements only: the backward difference (e(k) - e(k-1)) / dt of the
  measured errors (0 at the first step, when there is no previous measurement). The law
  never receives the leader's velocity.
- sgn(e) is replaced by the boundary layer tanh(e / eps), eps = boundary_layer per component,
  which removes the discrete-time chattering of a pure sign function at the cost of a
  residual error of order eps under persistent leader motion.
- The extension is integrated once per step: v_j(k) = v_j(k-1) + a_j(k) dt, with g evaluated
  at v_j(k-1). The caller saturates the result to U; the saturated v_j is the state carried on.
- g is singular at v_j = 0 (Remark 4.11): then the law reports "singular" and holds v_j with
  w_j = 0, rather than dividing by zero.

The law is written once, on CasADi symbols (`symbolic`); agents/terminal.py compiles it, alone
and inside the closed-loop rollouts of the Algorithm's steps 2b-2c. Its memory is a vector
[v_j(k-1), e(k-1), has e(k-1)].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from agents.formation import SetPoint
from agents.geometry import ops, polar_error, separation_bearing, wrap
from agents.terminal import TerminalLaw

# |v_j| below this makes g numerically singular (det g = v_j / l).
SINGULAR_SPEED = 1e-6


@dataclass(frozen=True)
class RobustParams:
    k1: float
    k2: float
    beta1: float
    boundary_layer: tuple[float, float]
    v0: float


def error_dynamics(gamma, l_ij, v_j):
    """(g, h) of e'' = g [a_j, w_j] - h v_j^2 with the leader at rest; numbers give numpy
    arrays, CasADi symbols nested lists."""
    m = ops(gamma, l_ij, v_j)
    c, s = m.cos(gamma), m.sin(gamma)
    g = [[-c, -v_j * s], [s / l_ij, -v_j * c / l_ij]]
    h = [s * s / l_ij, 2.0 * s * c / (l_ij * l_ij)]
    return (np.array(g), np.array(h)) if m is math else (g, h)


class RobustFormationLaw(TerminalLaw):
    """u_j = robust(q_i, q_j; memory): measured poses only, no leader velocity."""

    name = "robust"
    needs_leader_input = False
    MEMORY = 4  # [v_j(k-1), e_l(k-1), e_eta(k-1), 1 if e(k-1) was measured]

    def __init__(self, params: RobustParams, setpoint: SetPoint, *, dt: float):
        self.params = params
        self.setpoint = np.array(setpoint.polar, dtype=np.float64)  # [l^d, eta^d]
        self.dt = dt

    def initial_memory(self) -> np.ndarray:
        return np.array([self.params.v0, 0.0, 0.0, 0.0])

    def memory(self, *, v: float, e_prev: tuple[float, float] | None) -> np.ndarray:
        return np.array([v, 0.0, 0.0, 0.0] if e_prev is None else [v, e_prev[0], e_prev[1], 1.0])

    def memory_symbolic(self, q_i, q_j, u_applied, setpoint):
        e = polar_error(q_i, q_j, (setpoint[0], setpoint[1]))
        return ca.vertcat(u_applied[0], e[0], e[1], 1.0)

    def symbolic(self, q_i, q_j, memory, u_i, setpoint):
        """(u = [v_j(k), w_j(k)], singular) on CasADi symbols; u_i is not used."""
        p, dt = self.params, self.dt
        v_j = memory[0]
        l_ij, eta_ij = separation_bearing(q_i, q_j)
        e = ca.vertcat(*polar_error(q_i, q_j, (setpoint[0], setpoint[1])))
        de = e - memory[1:3]
        e_dot = ca.if_else(memory[3] > 0.5, ca.vertcat(de[0], wrap(de[1])) / dt, ca.DM.zeros(2))  # eta's error is an angle
        g, h = error_dynamics(eta_ij + q_i[2] - q_j[2], l_ij, v_j)
        k = ca.DM([p.k1, p.k2])
        rhs = ca.vertcat(*h) * v_j * v_j - 2.0 * k * e_dot - k * k * e - p.beta1 * ca.tanh(e / ca.DM(p.boundary_layer))
        det = g[0][0] * g[1][1] - g[0][1] * g[1][0]  # = v_j / l_ij
        a_j = (g[1][1] * rhs[0] - g[0][1] * rhs[1]) / det
        w_j = (g[0][0] * rhs[1] - g[1][0] * rhs[0]) / det
        singular = ca.logic_or(ca.fabs(v_j) < SINGULAR_SPEED, l_ij < SINGULAR_SPEED)
        u = ca.if_else(singular, ca.vertcat(v_j, 0.0), ca.vertcat(v_j + a_j * dt, w_j))
        return u, singular
