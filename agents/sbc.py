"""Separation-bearing controller (SBC), eq. (10)-(11), input-output feedback linearisation [17].

The law is exact for the follower's offset point p_j = a_j + d (cos theta_j, sin theta_j)
(Desai et al.): with l_ij, eta_ij measured from the leader to p_j,

    l'             = v_j cos(gamma) + d w_j sin(gamma) - v_i cos(eta)
    l (eta' + w_i) = -v_j sin(gamma) + d w_j cos(gamma) + v_i sin(eta),   gamma = eta + theta_i - theta_j,

and imposing l' = s_ij = k1 (l^d - l), eta' = b_ij = k2 (eta^d - eta) gives (10):

    v_j = s cos(gamma) - l (b + w_i) sin(gamma) + v_i cos(theta_i - theta_j)
    w_j = (s sin(gamma) + l (b + w_i) cos(gamma) + v_i sin(theta_i - theta_j)) / d

Choice (the paper is silent): the offset point's set point is the follower's slot shifted by
d along the leader's heading, [dx^d + d, dy^d] in the leader's frame, so that in formation
(theta_j = theta_i) the axle point a_j sits exactly on the slot [dx^d, dy^d].
The law needs the leader's velocity (v_i, w_i): it takes u_hat_i(k; k), the first input of
the plan the leader transmitted. It is memoryless, and written once on CasADi symbols
(agents/terminal.py compiles it).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from agents.formation import SetPoint
from agents.geometry import cartesian_to_polar, ops, separation_bearing, wrap
from agents.terminal import TerminalLaw


@dataclass(frozen=True)
class SBCParams:
    k1: float
    k2: float
    d: float


def offset_point(q_j, d: float):
    """p_j = a_j + d (cos theta_j, sin theta_j), on numbers or symbols."""
    m = ops(q_j[2])
    return q_j[0] + d * m.cos(q_j[2]), q_j[1] + d * m.sin(q_j[2])


class SeparationBearingLaw(TerminalLaw):
    """u_j = SBC(q_i, q_j, u_i); memoryless."""

    name = "sbc"
    needs_leader_input = True
    MEMORY = 0

    def __init__(self, params: SBCParams, setpoint: SetPoint, *, dt: float):
        self.params = params
        self.l_d, self.eta_d = cartesian_to_polar(setpoint.dx + params.d, setpoint.dy)
        self.setpoint = np.array([self.l_d, self.eta_d])  # of the offset point
        self.dt = dt

    def symbolic(self, q_i, q_j, memory, u_i, setpoint):
        """(u = [v_j, w_j], singular = 0) on CasADi symbols."""
        k1, k2, d = self.params.k1, self.params.k2, self.params.d
        v_i, w_i = u_i[0], u_i[1]
        l_ij, eta_ij = separation_bearing(q_i, offset_point(q_j, d))
        gamma = eta_ij + q_i[2] - q_j[2]
        s = k1 * (setpoint[0] - l_ij)
        b = k2 * wrap(setpoint[1] - eta_ij)
        dtheta = q_i[2] - q_j[2]
        turn = l_ij * (b + w_i)
        v_j = s * ca.cos(gamma) - turn * ca.sin(gamma) + v_i * ca.cos(dtheta)
        w_j = (s * ca.sin(gamma) + turn * ca.cos(gamma) + v_i * ca.sin(dtheta)) / d
        return ca.vertcat(v_j, w_j), ca.SX(0)
