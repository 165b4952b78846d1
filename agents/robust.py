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

Corrections to the extracted text (checked by `tests/test_robust.py` against finite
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
- g is singular at v_j = 0 (Remark 4.11): then the law returns status "singular" and holds
  v_j with w_j = 0, rather than dividing by zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents.formation import SetPoint
from agents.geometry import polar_error, separation_bearing

# |v_j| below this makes g numerically singular (det g = v_j / l).
SINGULAR_SPEED = 1e-6


@dataclass(frozen=True)
class RobustParams:
    k1: float
    k2: float
    beta1: float
    boundary_layer: tuple[float, float]
    v0: float


@dataclass(frozen=True)
class RobustMemory:
    """What the law carries between steps: the extension's state v_j and the last measured e."""

    v: float
    e_prev: tuple[float, float] | None


def error_dynamics(gamma: float, l_ij: float, v_j: float) -> tuple[np.ndarray, np.ndarray]:
    """(g, h) of e'' = g [a_j, w_j] - h v_j^2 with the leader at rest."""
    c, s = math.cos(gamma), math.sin(gamma)
    g = np.array([[-c, -v_j * s], [s / l_ij, -v_j * c / l_ij]])
    h = np.array([s * s / l_ij, 2.0 * s * c / (l_ij * l_ij)])
    return g, h


class RobustFormationLaw:
    """u_j = robust(q_i, q_j; memory): measured poses only, no leader velocity."""

    name = "robust"
    needs_leader_input = False

    def __init__(self, params: RobustParams, setpoint: SetPoint, *, dt: float):
        self.params = params
        self.polar_setpoint = setpoint.polar
        self.dt = dt
        self._gain = np.array([params.k1, params.k2])
        self._eps = np.array(params.boundary_layer, dtype=np.float64)

    def initial_memory(self) -> RobustMemory:
        return RobustMemory(v=self.params.v0, e_prev=None)

    def memory_after(self, q_i, q_j, u_applied) -> RobustMemory:
        e = polar_error(q_i, q_j, self.polar_setpoint)
        return RobustMemory(v=float(u_applied[0]), e_prev=(float(e[0]), float(e[1])))

    def control(self, q_i, q_j, memory: RobustMemory) -> tuple[np.ndarray, str]:
        v_j = memory.v
        l_ij, eta_ij = separation_bearing(q_i, q_j)
        if abs(v_j) < SINGULAR_SPEED or l_ij < SINGULAR_SPEED:
            return np.array([v_j, 0.0]), "singular"
        e = np.array(polar_error(q_i, q_j, self.polar_setpoint), dtype=np.float64)
        if memory.e_prev is None:
            e_dot = np.zeros(2)
        else:
            de = e - np.array(memory.e_prev)
            de[1] = math.remainder(de[1], 2.0 * math.pi)  # eta error is an angle
            e_dot = de / self.dt
        g, h = error_dynamics(float(eta_ij + q_i[2] - q_j[2]), float(l_ij), v_j)
        k = self._gain
        rhs = h * v_j * v_j - 2.0 * k * e_dot - k * k * e - self.params.beta1 * np.tanh(e / self._eps)
        det = g[0, 0] * g[1, 1] - g[0, 1] * g[1, 0]  # = v_j / l_ij
        a_j = (g[1, 1] * rhs[0] - g[0, 1] * rhs[1]) / det
        w_j = (g[0, 0] * rhs[1] - g[1, 0] * rhs[0]) / det
        return np.array([v_j + a_j * self.dt, w_j]), "ok"
