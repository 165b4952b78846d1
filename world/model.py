"""Unicycle kinematics, eq. (1), discretised once and shared by plant and predictor.

Under a zero-order hold of (v, w) over one step dt the unicycle moves along a circular
arc. Written with the chord of that arc,

    x+ = x + v dt sinc(w dt / 2) cos(theta + w dt / 2)
    y+ = y + v dt sinc(w dt / 2) sin(theta + w dt / 2)
    theta+ = theta + w dt

which is exact for every w and has no division by w: sinc is evaluated through its Taylor
series near 0, where sin(a)/a would lose precision (and its derivative would be 0/0).
theta is not wrapped here, so a prediction never jumps; angles are wrapped where errors are
formed (agents/geometry.py).

The same `casadi.Function` integrates the world (numerically, `.map(N)` over all robots),
is the MPC's prediction model (symbolically) and rolls plans out (`.mapaccum(H)`).
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

from world.buffered import Buffered

# Below this |a| the 4th-order Taylor series of sin(a)/a is exact to double precision
# (the first neglected term is a^6/5040 < 1e-27).
_SINC_TAYLOR_BELOW = 1e-4


def _sinc(a):
    """sin(a)/a for a CasADi scalar, smooth and finite at a = 0 (both branches finite)."""
    small = ca.fabs(a) < _SINC_TAYLOR_BELOW
    a_safe = ca.if_else(small, 1.0, a)
    a2 = a * a
    return ca.if_else(small, 1.0 - a2 / 6.0 + a2 * a2 / 120.0, ca.sin(a_safe) / a_safe)


@functools.lru_cache(maxsize=None)
def unicycle_step(dt: float) -> ca.Function:
    """`q_next = f(q, u)` for one ZOH step of length dt; q = [x, y, theta], u = [v, w]."""
    if not dt > 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    q = ca.SX.sym("q", 3)
    u = ca.SX.sym("u", 2)
    v, w = u[0], u[1]
    half_turn = 0.5 * w * dt
    chord = v * dt * _sinc(half_turn)
    heading = q[2] + half_turn
    q_next = ca.vertcat(q[0] + chord * ca.cos(heading), q[1] + chord * ca.sin(heading), q[2] + w * dt)
    return ca.Function("unicycle_step", [q, u], [q_next], ["q", "u"], ["q_next"])


@functools.lru_cache(maxsize=None)
def rollout(dt: float, horizon: int) -> ca.Function:
    """`Q = rollout(q0, U)`: poses q(1..H) (3 x H) from q0 under inputs U (2 x H)."""
    return unicycle_step(dt).mapaccum("rollout", horizon)


@functools.lru_cache(maxsize=None)
def _step_all(dt: float, n: int) -> ca.Function:
    return unicycle_step(dt).map(n)


class FleetStep:
    """`unicycle_step(dt).map(n)` on numbers, through a buffer: (poses (n, 3), inputs (n, 2)) ->
    new poses (n, 3). Row-major (n, 3) is the column-major (3, n) CasADi expects."""

    def __init__(self, dt: float, n: int):
        self._f = Buffered(_step_all(dt, n))
        self.n = n

    def __call__(self, poses, inputs) -> np.ndarray:
        out = self._f(np.asarray(poses, dtype=np.float64).ravel(), np.asarray(inputs, dtype=np.float64).ravel())[0]
        return out.reshape(self.n, 3).copy()


@functools.lru_cache(maxsize=None)
def fleet_step(dt: float, n: int) -> FleetStep:
    return FleetStep(dt, n)


def step_poses(poses: np.ndarray, inputs: np.ndarray, dt: float) -> np.ndarray:
    """Integrate N robots one step: poses (N, 3), inputs (N, 2) -> (N, 3) float64.

    The plant of every runner (in-process reference and world process) calls this one
    function, so the same inputs give the same bits.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    return fleet_step(float(dt), poses.shape[0])(poses, np.asarray(inputs, dtype=np.float64).reshape(-1, 2))


def rollout_poses(q0: np.ndarray, plan: np.ndarray, dt: float) -> np.ndarray:
    """Poses after each input of `plan` (H, 2) from q0 (3,): returns (H, 3)."""
    plan = np.asarray(plan, dtype=np.float64).reshape(-1, 2)
    out = rollout(float(dt), plan.shape[0])(np.asarray(q0, dtype=np.float64), plan.T)
    return np.array(out, dtype=np.float64).T.reshape(-1, 3)


class FleetRollout:
    """`rollout(dt, H).map(n)` on numbers, through a buffer: (q0 (n, 3), plans (n, H, 2)) ->
    poses (n, H, 3): every robot's predicted path in one call (the recorder draws them)."""

    def __init__(self, dt: float, horizon: int, n: int):
        self._f = Buffered(rollout(dt, horizon).map(n))
        self.shape = (n, horizon, 3)

    def __call__(self, q0, plans) -> np.ndarray:
        out = self._f(np.asarray(q0, dtype=np.float64).ravel(), np.asarray(plans, dtype=np.float64).ravel())[0]
        return out.reshape(self.shape).copy()


@functools.lru_cache(maxsize=None)
def fleet_rollout(dt: float, horizon: int, n: int) -> FleetRollout:
    return FleetRollout(dt, horizon, n)
