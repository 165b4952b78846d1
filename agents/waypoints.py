"""A root robot that follows waypoints with the MPC machinery (the paper's V-A remark: "some
algorithms are implemented for the reference robot 1 to avoid obstacles").

The root is a follower of a virtual leader: a target that moves along the path (the root's start,
then the waypoints, straight segments) at `speed`, heading along its segment. The root tracks the
slot `gap` behind it with the conventional MPC (7)-(8) (agents/dualmode.py, no terminal region),
so the same problem, solver and avoidance constraints serve the root and the followers: with
avoidance on, the root bends its path round obstacles and robots in range, and the formation
follows it. With route.clearance > 0 the path is first planned round the scenario's obstacles
(agents/routes.py): the MPC's short horizon cannot find its way round an obstacle on the route.
The target's plan is its own motion: `speed` straight on (it knows no corners ahead),
none at the end of the path.

The target waits for the root: it moves on only while the root is within two gaps of it, so a
root held up by an obstacle or a robot is not left chasing a target far ahead. Everything here is
arithmetic on the root's own poses, so the in-process and distributed runs agree bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents.dualmode import MPCController
from agents.formation import SetPoint
from agents.mpc import MPCParams
from agents.routes import RouteError, route_path
from agents.types import Decision, Observation


@dataclass(frozen=True)
class Route:
    waypoints: tuple[tuple[float, float], ...]
    speed: float  # the target's speed along the path
    gap: float  # the root's slot: this far behind the target
    clearance: float = 0.0  # > 0: the path planned round the obstacles this far from their edges (agents/routes.py)


class VirtualTarget:
    """A point moving along a polyline, s its arc length: the route from start, planned round
    the obstacles when route.clearance > 0."""

    def __init__(self, start, route: Route, dt: float, obstacles=()):
        try:
            path = route_path(start, route, obstacles)
        except RouteError:  # only from a start mid-run (a route change): the scenario's own start was checked at parse
            path = [tuple(map(float, start[:2])), *route.waypoints]
        points = [tuple(map(float, path[0]))]
        for p in path[1:]:
            if math.dist(points[-1], p) > 0:
                points.append((float(p[0]), float(p[1])))
        self.points = np.array(points)
        self.lengths = [math.dist(a, b) for a, b in zip(points, points[1:])]
        self.total = sum(self.lengths)
        self.route, self.dt = route, dt
        self.s = min(route.gap, self.total)

    def pose(self) -> np.ndarray:
        if not self.lengths:
            return np.array([*self.points[0], 0.0])
        s, last = self.s, len(self.lengths) - 1
        for n, length in enumerate(self.lengths):
            if s <= length or n == last:
                (ax, ay), (bx, by) = self.points[n], self.points[n + 1]
                f = min(s / length, 1.0)
                return np.array([ax + f * (bx - ax), ay + f * (by - ay), math.atan2(by - ay, bx - ax)])
            s -= length
        raise AssertionError("unreachable")

    def plan(self, horizon: int) -> np.ndarray:
        """The target's inputs over the horizon: `speed` straight on while path is left, then 0."""
        plan = np.zeros((horizon, 2))
        left = self.total - self.s
        for m in range(horizon):
            v = min(self.route.speed, max(left, 0.0) / self.dt)
            plan[m, 0] = v
            left -= v * self.dt
        return plan

    def advance(self, position) -> None:
        target = self.pose()
        if math.hypot(target[0] - position[0], target[1] - position[1]) <= 2 * self.route.gap:
            self.s = min(self.s + self.route.speed * self.dt, self.total)


class WaypointController:
    """The root's controller: MPC on the slot behind the virtual target (mode "mpc")."""

    def __init__(self, route: Route, *, start, dt: float, params: MPCParams, radius: float = 0.0, obstacles=(), ahead=None):
        self.target = VirtualTarget(start, route, dt, obstacles)
        self.horizon = params.horizon
        self.mpc = MPCController(dt=dt, setpoint=SetPoint.from_cartesian(-route.gap, 0.0), params=params,
                                 radius=radius, obstacles=obstacles, ahead=ahead)

    def step(self, obs: Observation) -> Decision:
        target = self.target.pose()
        decision = self.mpc.step(Observation(k=obs.k, pose=obs.pose, leader_pose=target,
                                             leader_plan=self.target.plan(self.horizon), neighbours=obs.neighbours,
                                             relied_on=obs.relied_on))
        self.target.advance(obs.pose)
        return decision
