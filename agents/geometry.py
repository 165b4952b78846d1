"""Formation geometry of Section III: relative pose, set points and formation errors.

Symbols follow the paper. For a pair (R_i, R_j), leader i and follower j, poses q = [x, y, theta]:

- Cartesian formation F_ij = [dx_ij, dy_ij]: the follower's position in a frame attached to
  the leader (x forward), so "behind" means dx < 0.
- Polar formation [l_ij, eta_ij]: l_ij = |a_i - a_j|, eta_ij = pi + zeta - theta_i with
  zeta = atan2(y_i - y_j, x_i - x_j); then dx = l cos(eta), dy = l sin(eta). eta is returned
  in (0, 2 pi], continuous around pi ("directly behind").
- Cartesian error, eq. (3): x_e = [dx^d - dx, dy^d - dy, wrap(theta_i - theta_j)].
- Polar error: e_ij = [l^d - l, wrap(eta^d - eta)].

Every function is written once for numbers and CasADi symbols alike: `ops` picks `math` for
numbers (fast) and `casadi` for symbols, so the same lines build the MPC's prediction and
compute the numbers a controller or a summary uses.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

_NUMBERS = (float, int, np.floating, np.integer)


def ops(*values):
    """math for plain numbers, casadi for anything symbolic."""
    return math if all(isinstance(v, _NUMBERS) for v in values) else ca


def wrap(angle):
    """Angle wrapped to (-pi, pi] (symbolically atan2(sin, cos), which is -pi at -pi exactly)."""
    if ops(angle) is ca:
        return ca.atan2(ca.sin(angle), ca.cos(angle))
    wrapped = math.atan2(math.sin(angle), math.cos(angle))
    return wrapped + 2.0 * math.pi if wrapped <= -math.pi else wrapped


def leader_frame_offset(q_i, q_j):
    """(dx, dy): the follower's position a_j in the leader's frame attached to a_i, theta_i."""
    ddx = q_j[0] - q_i[0]
    ddy = q_j[1] - q_i[1]
    m = ops(q_i[2])
    c, s = m.cos(q_i[2]), m.sin(q_i[2])
    return c * ddx + s * ddy, -s * ddx + c * ddy


def cartesian_error(q_i, q_j, setpoint):
    """Eq. (3): x_e = [dx^d - dx, dy^d - dy, wrap(theta_i - theta_j)] for setpoint [dx^d, dy^d]."""
    dx, dy = leader_frame_offset(q_i, q_j)
    return setpoint[0] - dx, setpoint[1] - dy, wrap(q_i[2] - q_j[2])


def separation_bearing(q_i, point_j):
    """(l_ij, eta_ij) of a follower point [x, y] seen from the leader q_i; eta in (0, 2 pi]."""
    ddx, ddy = q_i[0] - point_j[0], q_i[1] - point_j[1]
    m = ops(ddx, ddy)
    zeta = m.atan2(ddy, ddx)
    l_ij = m.sqrt(ddx * ddx + ddy * ddy)
    return l_ij, math.pi + wrap(zeta - q_i[2])


def polar_error(q_i, point_j, polar_setpoint):
    """e_ij = [l^d - l, wrap(eta^d - eta)] for polar_setpoint [l^d, eta^d]."""
    l_ij, eta_ij = separation_bearing(q_i, point_j)
    return polar_setpoint[0] - l_ij, wrap(polar_setpoint[1] - eta_ij)


def polar_to_cartesian(l_d: float, eta_d: float) -> tuple[float, float]:
    """[l, eta] -> [dx, dy] in the leader's frame."""
    return l_d * math.cos(eta_d), l_d * math.sin(eta_d)


def cartesian_to_polar(dx_d: float, dy_d: float) -> tuple[float, float]:
    """[dx, dy] -> [l, eta] with eta in [0, 2 pi)."""
    return math.hypot(dx_d, dy_d), math.atan2(dy_d, dx_d) % (2.0 * math.pi)


def formation_errors(q_i, q_j, cartesian_setpoint, polar_setpoint) -> dict[str, float]:
    """The five reported errors {dx, dy, dtheta, l, eta}, signs as in (3) and e_ij."""
    ex, ey, eth = cartesian_error(q_i, q_j, cartesian_setpoint)
    el, eeta = polar_error(q_i, q_j, polar_setpoint)
    return {"dx": float(ex), "dy": float(ey), "dtheta": float(eth), "l": float(el), "eta": float(eeta)}
