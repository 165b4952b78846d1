"""Slot tracking: a terminal law designed for the sampled, saturated chain (not in the paper).

Why (docs/paper.md, "Inputs a robot can drive"): the paper's laws chatter at dt = 0.2 and
amplify their leader's motion down a chain. The robust law (12) never sees its leader's input
and differentiates its leader's swings (e' backward-differenced); the SBC (10) feeds the
leader's w forward with the gain (dx^d + d) / d of the offset point's lever, -3 at the chain's
slot [-20, 0] and d = 5, so each follower turns three times harder than its leader, and the
other way. This law is discrete-time from the start and has both faults removed by design.

The follower steers its offset point P_j = a_j + d (cos theta_j, sin theta_j) to the slot's
offset point S(q_i) = a_i + R(theta_i) (F^d + [d, 0]) (in formation, theta_j = theta_i, the axle
sits on the slot, as for the SBC), one step at a time, with the error E = S - P_j decaying by a
factor a = exp(-k dt) per step:

    P_j(k+1) = S(q_i(k+1)) - a (S(q_i(k)) - P_j(k)),   q_i(k+1) = f(q_i(k), u_hat_i(k; k))

The leader's next pose comes from its transmitted plan (its first input) through the model, so
the leader's motion is fed forward exactly whenever the leader applies what it planned, and
nothing is differenced. The step of P_j is turned into inputs through the offset point's
kinematics to first order in dt, P_j(k+1) - P_j(k) = dt B(theta_j) [v_j, w_j]
(B = [[cos, -d sin], [sin, d cos]], det B = d), so

    v_j = (cos theta_j dP_x + sin theta_j dP_y) / dt,   w_j = (-sin theta_j dP_x + cos theta_j dP_y) / (d dt).

The lever d is the law's design choice: d = l^d (the default, `d` unset) puts S on the
leader's axle for a slot straight behind (the follower steers at its leader, like a trailer
on a pole), and the leader's turn reaches the follower's w with the gain
(dx^d + d) / d = 1 + cos(eta^d) (0 for a slot straight behind, 1 beside, at most 2 ahead),
never the SBC's lever. In the chain's linearisation (slot [-l, 0], speed v, heading errors
small) the follower's heading answers its leader's as theta_j = theta_i / (1 + (l / v) s), a
low-pass of gain below 1 at every frequency: a chain of such followers does not amplify its
root's manoeuvres (string stability; measured in docs/paper.md). A smaller d answers faster and
amplifies; a larger one filters more and cuts corners more.

The heading is not controlled directly: with v_j > 0 (U's v_min > 0 in every shipped chain)
the axle trails the offset point like a trailer and theta_j settles to the slot's direction of
travel. The caller saturates the output to U (agents/terminal.py). The law is memoryless.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from agents.formation import SetPoint
from agents.invariance import LeaderMotion
from agents.terminal import TerminalLaw
from agents.types import InputBounds
from world.model import unicycle_step


@dataclass(frozen=True)
class TrackingParams:
    k: float  # rate of the offset point's error: E(k+1) = exp(-k dt) E(k)
    d: float | None = None  # lever of the offset point; None: the slot's distance l^d from its leader
    leader_v: tuple[float, float] | None = None  # the leader's speeds X_f is verified for (agents/invariance.py)
    leader_w: float | None = None  # and its largest |w|

    def leader_motion(self, bounds: InputBounds) -> LeaderMotion:
        """The assumption on the leader's motion; unset parts: v within 1/7 of U's v range of its
        middle, |w| up to a third of U's smaller w bound."""
        mid, half = (bounds.v_min + bounds.v_max) / 2.0, (bounds.v_max - bounds.v_min) / 7.0
        v = self.leader_v or (mid - half, mid + half)
        w = self.leader_w if self.leader_w is not None else min(-bounds.w_min, bounds.w_max) / 3.0
        return LeaderMotion(v_lo=v[0], v_hi=v[1], w_max=w)


def lever(params: TrackingParams, setpoint: SetPoint) -> float:
    """d: the given lever, or l^d (a slot on top of its leader has none: the scenario must give d,
    protocol/scenario/robots.py)."""
    return params.d if params.d is not None else math.hypot(*setpoint.cartesian)


class SlotTrackingLaw(TerminalLaw):
    """u_j = tracking(q_i, q_j, u_hat_i(k; k)); memoryless."""

    name = "tracking"
    needs_leader_input = True
    MEMORY = 0

    def __init__(self, params: TrackingParams, setpoint: SetPoint, *, dt: float):
        self.params = params
        self.d = lever(params, setpoint)
        self.setpoint = np.array(setpoint.cartesian, dtype=np.float64)  # [dx^d, dy^d]
        self.dt = dt
        self.decay = math.exp(-params.k * dt)

    @property
    def cache_key(self) -> tuple:
        return type(self), self.params, self.dt, self.d

    def slot_point(self, q_i, setpoint):
        """S(q_i): the slot's offset point in the world frame."""
        fx, fy = setpoint[0] + self.d, setpoint[1]
        c, s = ca.cos(q_i[2]), ca.sin(q_i[2])
        return ca.vertcat(q_i[0] + c * fx - s * fy, q_i[1] + s * fx + c * fy)

    def symbolic(self, q_i, q_j, memory, u_i, setpoint):
        """(u = [v_j, w_j], singular = 0) on CasADi symbols."""
        d, dt = self.d, self.dt
        c, s = ca.cos(q_j[2]), ca.sin(q_j[2])
        offset = ca.vertcat(q_j[0] + d * c, q_j[1] + d * s)  # offset_point (agents/sbc.py), reusing c and s
        target = self.slot_point(unicycle_step(dt)(q_i, u_i), setpoint) - self.decay * (self.slot_point(q_i, setpoint) - offset)
        step = target - offset
        v_j = (c * step[0] + s * step[1]) / dt
        w_j = (-s * step[0] + c * step[1]) / (d * dt)
        return ca.vertcat(v_j, w_j), ca.SX(0)
