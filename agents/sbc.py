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
the plan the leader transmitted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents.formation import SetPoint
from agents.geometry import cartesian_to_polar, separation_bearing, wrap


@dataclass(frozen=True)
class SBCParams:
    k1: float
    k2: float
    d: float


def offset_point(q_j, d: float) -> tuple[float, float]:
    """p_j = a_j + d (cos theta_j, sin theta_j)."""
    return q_j[0] + d * math.cos(q_j[2]), q_j[1] + d * math.sin(q_j[2])


class SeparationBearingLaw:
    """u_j = SBC(q_i, q_j, u_i); memoryless."""

    name = "sbc"
    needs_leader_input = True

    def __init__(self, params: SBCParams, setpoint: SetPoint, *, dt: float):
        self.params = params
        self.l_d, self.eta_d = cartesian_to_polar(setpoint.dx + params.d, setpoint.dy)

    def initial_memory(self):
        return None

    def memory_after(self, q_i, q_j, u_applied):
        return None

    def control(self, q_i, q_j, memory, *, leader_input) -> tuple[np.ndarray, str]:
        k1, k2, d = self.params.k1, self.params.k2, self.params.d
        v_i, w_i = float(leader_input[0]), float(leader_input[1])
        l_ij, eta_ij = separation_bearing(q_i, offset_point(q_j, d))
        gamma = eta_ij + q_i[2] - q_j[2]
        s = k1 * (self.l_d - l_ij)
        b = k2 * float(wrap(self.eta_d - eta_ij))
        dtheta = q_i[2] - q_j[2]
        turn = l_ij * (b + w_i)
        v_j = s * math.cos(gamma) - turn * math.sin(gamma) + v_i * math.cos(dtheta)
        w_j = (s * math.sin(gamma) + turn * math.cos(gamma) + v_i * math.sin(dtheta)) / d
        return np.array([v_j, w_j]), "ok"
