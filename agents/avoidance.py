"""Collision avoidance for the MPC: who is in range, and the distance constraints on the horizon.

Robot j avoids every robot n and every obstacle o within its sensing range R at step k:

    |p_j(k+m) - p_n(k+m)| >= r_j + r_n + margin      m = 1 .. H
    |p_j(k+m) - c_o|      >= r_j + r_o + margin

where p is a robot's position (the axle point of model (1)), r its safety radius, p_n(k+m)
rolled out on the model from n's pose q_n(k) under n's transmitted plan u_hat_n(.; k) (exactly
as a follower rolls out its leader), and c_o, r_o an obstacle's centre and radius. The leader
is a neighbour like any other. The constraints are written on the distance itself (not its
square), so the one slack s that softens all of them is in units of length, and the exact L1
penalty rho s (agents/mpc.py) is the price of one unit of intrusion.

The problem has a fixed number of slots (`neighbours`, `obstacles`): the nearest ones in range
fill them, nearest first (ties by id, so every process fills them in the same order), the rest
are parked far away with a zero distance, where their constraints cannot bind. One compiled
problem serves every robot with the same H, Q, R, U and slot counts.

A gap between two obstacles narrower than 2 (r_j + margin) at their edges is closed to robot
j's constraints though a robot fits through it; its MPC, drawn towards it, drives in and stands
at the required distance from both for good (random field 119 of seed 3, docs/avoidance.md). So
each such gap is filled with a disc touching both edges (closed_gaps), among the obstacles robot
j avoids (Slots); the world and the safety figures know only the scenario's obstacles.

Only positions at the sampling instants are constrained, as the summary checks them: at v = 50
and dt = 0.2 a robot moves 10 per step, more than a safety distance of 6, so `margin` is what
keeps the path between samples clear too (chosen: 1.0 by default; the paper gives no units).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from world.model import step_poses

PARKED = 1e6  # where an empty slot's robot or obstacle sits: its constraint cannot bind


@dataclass(frozen=True)
class AvoidParams:
    range: float  # sensing range R: robots and obstacles (their edge) nearer than this are avoided
    neighbours: int = 4  # neighbour slots of the problem
    obstacles: int = 4  # obstacle slots of the problem
    penalty: float = 1e5  # rho of the exact L1 penalty on the one slack of all distance constraints
    margin: float = 1.0  # added to the sum of the safety radii
    accept_short_range: bool = False  # run even where `range` is shorter than needed_range says (the risk taken knowingly)
    prioritised: bool = False  # avoid only the robots ranked before it and those that do not avoid (Scenario.ignored_by)
    first_plans: str = "scripts"  # how the others are predicted at k = 0: "scripts", "estimated" or "zeros" (agents/first_plans.py)
    compatible: tuple[float, float] | None = None  # (dv, dw): u(k) within them of what the plan sent at k-1 promised, where a robot relies on it
    brake: bool = True  # the emergency manoeuvres: braking or escaping where a plan intrudes, braking before a robot as it stands (agents/dualmode.py)


@dataclass(frozen=True)
class Neighbour:
    """A robot in range: its pose q_n(k), its plan u_hat_n(.; k) (H_n, 2) and safety radius."""

    id: str
    pose: np.ndarray
    plan: np.ndarray
    radius: float


def in_range(position, others: dict[str, tuple], reach: float, exclude: str = "") -> list[str]:
    """Ids of the robots (id -> pose) within `reach` of `position`, nearest first, ties by id."""
    x, y = float(position[0]), float(position[1])
    found = []
    for rid, q in others.items():
        if rid == exclude:
            continue
        d = math.hypot(float(q[0]) - x, float(q[1]) - y)
        if d <= reach:
            found.append((d, rid))
    return [rid for _, rid in sorted(found)]


def obstacles_in_range(position, obstacles, reach: float) -> list[int]:
    """Indices of the obstacles whose edge is within `reach` of `position`, nearest first."""
    x, y = float(position[0]), float(position[1])
    found = sorted((math.hypot(o.center[0] - x, o.center[1] - y) - o.radius, i) for i, o in enumerate(obstacles))
    return [i for d, i in found if d <= reach]


def fitted(plan: np.ndarray, horizon: int) -> np.ndarray:
    """A plan cut or extended (its last input held) to `horizon` rows."""
    plan = np.asarray(plan, dtype=np.float64).reshape(-1, 2)
    if len(plan) >= horizon:
        return plan[:horizon]
    return np.vstack([plan, np.repeat(plan[-1:], horizon - len(plan), axis=0)])


def by_approach(pose, plan: np.ndarray, neighbours: tuple[Neighbour, ...], dt: float) -> tuple[Neighbour, ...]:
    """The neighbours ordered by how near their predicted paths (pose rolled out under the plan,
    `fitted` to j's) come to j's own (from `pose` under `plan`) at k .. k+H: the smallest
    distance over the horizon less their safety radius, ties by id. Where more robots are in
    range than the problem has slots, the ones j is heading for take them, not the nearest now
    (crossing encounter 116, seed 1: with four slots filled nearest first, the last of a chain
    crossing at 88 degrees planned between the other chain's second and third robots while the
    third, 28 away, had no slot, and came 5.54 from the second)."""
    horizon = len(plan)
    poses = np.array([pose] + [n.pose for n in neighbours], dtype=np.float64)
    inputs = np.stack([np.asarray(plan, dtype=np.float64)] + [fitted(n.plan, horizon) for n in neighbours])
    nearest = np.hypot(*(poses[1:, :2] - poses[0, :2]).T)
    for m in range(horizon):  # all of them at once, on the plant's own step (world/model.py)
        poses = step_poses(poses, inputs[:, m], dt)
        nearest = np.minimum(nearest, np.hypot(*(poses[1:, :2] - poses[0, :2]).T))
    order = sorted(range(len(neighbours)), key=lambda i: (float(nearest[i]) - neighbours[i].radius, neighbours[i].id))
    return tuple(neighbours[i] for i in order)


@dataclass(frozen=True)
class Disc:
    center: tuple[float, float]
    radius: float


def closed_gaps(obstacles, width: float) -> tuple[Disc, ...]:
    """A disc filling each gap narrower than `width` between two obstacles' edges (centred in it
    on the line between their centres, touching both): a gap a robot's distance constraints
    cannot pass, made solid, so that a robot drawn towards it does not drive in and stand."""
    discs = []
    for i, a in enumerate(obstacles):
        for b in obstacles[i + 1:]:
            centres = math.hypot(b.center[0] - a.center[0], b.center[1] - a.center[1])
            gap = centres - a.radius - b.radius
            if 0.0 < gap < width:
                f = (a.radius + gap / 2.0) / centres
                discs.append(Disc((a.center[0] + f * (b.center[0] - a.center[0]), a.center[1] + f * (b.center[1] - a.center[1])), gap / 2.0))
    return tuple(discs)


class Slots:
    """The avoidance part of the problem's parameter vector, filled per step."""

    def __init__(self, params: AvoidParams, horizon: int, radius: float, obstacles=()):
        obstacles = tuple(obstacles)
        obstacles += closed_gaps(obstacles, 2.0 * (radius + params.margin))
        self.params, self.horizon, self.radius, self.obstacles = params, horizon, radius, obstacles
        self.size = self.size_for(params, horizon)
        self._empty = np.zeros(self.size)
        nb = self._neighbour_view(self._empty)
        nb[:, 0:2] = PARKED
        ob = self._obstacle_view(self._empty)
        ob[:, 0:2] = PARKED

    @staticmethod
    def size_for(params: AvoidParams, horizon: int) -> int:
        """Entries of the parameter block: per neighbour slot pose, plan and required distance,
        per obstacle slot centre and required distance."""
        return params.neighbours * (4 + 2 * horizon) + params.obstacles * 3

    def _neighbour_view(self, p):
        S = self.params.neighbours
        return p[: S * (4 + 2 * self.horizon)].reshape(S, 4 + 2 * self.horizon)

    def _obstacle_view(self, p):
        S = self.params.neighbours
        return p[S * (4 + 2 * self.horizon):].reshape(self.params.obstacles, 3)

    def robots(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions (n, 2), required distances (n,)) of the robots that `fill` put in the slots of p."""
        rows = self._neighbour_view(p)
        used = rows[rows[:, 0] != PARKED]
        return used[:, 0:2].copy(), used[:, -1].copy()

    def next_positions(self, p: np.ndarray, neighbours: tuple[Neighbour, ...], margins: dict[str, float], dt: float):
        """(positions after the first input of their plans (n, 2), required distances plus their
        margins (n,)) of the robots of `margins` among `neighbours` as fill put them in p's slots."""
        rows = self._neighbour_view(p)
        pick = [(i, margins[n.id]) for i, n in enumerate(neighbours[: self.params.neighbours]) if n.id in margins]
        if not pick:
            return np.zeros((0, 2)), np.zeros(0)
        used = rows[[i for i, _ in pick]]
        return step_poses(used[:, 0:3], used[:, 3:5], dt)[:, 0:2], used[:, -1] + np.array([m for _, m in pick])

    def fill(self, position, neighbours: tuple[Neighbour, ...]) -> tuple[np.ndarray, int]:
        """(parameters, how many robots and obstacles are in them) for robot j at `position`."""
        p = self._empty.copy()
        nb, ob = self._neighbour_view(p), self._obstacle_view(p)
        used = neighbours[: self.params.neighbours]
        for row, n in zip(nb, used):
            row[0:3] = n.pose
            row[3:3 + 2 * self.horizon] = fitted(n.plan, self.horizon).ravel()
            row[-1] = self.radius + n.radius + self.params.margin
        near = obstacles_in_range(position, self.obstacles, self.params.range)[: self.params.obstacles]
        for row, i in zip(ob, near):
            o = self.obstacles[i]
            row[:] = (o.center[0], o.center[1], self.radius + o.radius + self.params.margin)
        return p, len(used) + len(near)


def gaps(Q_j, params: AvoidParams, horizon: int, slots, roll):
    """Symbolic distance minus required distance for every slot and step m = 1 .. H (>= 0: clear).
    Q_j: j's predicted poses (3 x H) at k+1 .. k+H; slots: the SX parameter block of `Slots`;
    roll: the model's rollout function (world/model.py)."""
    H, S = horizon, params.neighbours
    width = 4 + 2 * H
    out = []
    for s in range(S):
        row = slots[s * width:(s + 1) * width]
        Q_n = roll(row[0:3], ca.reshape(row[3:3 + 2 * H], 2, H))
        for m in range(H):
            out.append(_distance(Q_j[0:2, m] - Q_n[0:2, m]) - row[-1])
    base = S * width
    for o in range(params.obstacles):
        row = slots[base + 3 * o: base + 3 * o + 3]
        for m in range(H):
            out.append(_distance(Q_j[0:2, m] - row[0:2]) - row[2])
    return out


def _distance(d):
    return ca.sqrt(d[0] ** 2 + d[1] ** 2 + 1e-9)


# ---------------------------------------------------------------- the sensing range a robot needs
@dataclass(frozen=True)
class Escape:
    """How far ahead robot j must sense another to get out of its way (`needed_range`)."""

    range: float  # the sensing range needed
    speed: float  # j's speed at which that is the most (the worst case over j's speeds)
    manoeuvre: str  # "turn" (at U's largest |w|, at the best speed within U) or "stop"
    time: float  # the manoeuvre's duration


REACTION_STEPS = 2  # a robot entering range just after a sample is seen one step late, and acted on one step after


def needed_range(*, v_min: float, v_max: float, w_max: float, dt: float, clearance: float, other_speed: float,
                 dv: float | None = None, dw: float | None = None) -> Escape:
    """The sensing range robot j needs to clear another robot coming straight at it at
    `other_speed` that does nothing to avoid j (or a static obstacle: other_speed 0), by a
    lateral distance `clearance` (the sum of the safety radii and the margin): over every speed j
    may be travelling at when it senses the other, the shortest of its escapes, each simulated on
    the model's arcs at dt: turning at |w| = w_max (w ramped up at dw per step when rate-limited)
    at the best speed within U it can reach (at dv per step), or, against a static obstacle,
    stopping where U allows (v_min <= 0). Plus REACTION_STEPS steps of closing at both speeds."""
    speeds = np.linspace(max(v_min, 0.0), v_max, 11)
    worst = None
    for v_now in speeds:
        best = None
        for v_turn in speeds:
            t, x, y, theta, v, w = 0.0, 0.0, 0.0, 0.0, float(v_now), 0.0
            while abs(y) < clearance and abs(theta) < math.pi and t < 120.0:
                v = v_turn if dv is None else v + max(-dv, min(dv, v_turn - v))
                w = w_max if dw is None else min(w_max, w + dw)
                half = w * dt / 2.0
                chord = v * dt * (math.sin(half) / half if half else 1.0)
                x, y, theta, t = x + chord * math.cos(theta + half), y + chord * math.sin(theta + half), theta + 2 * half, t + dt
            if abs(y) >= clearance:
                reach = x + other_speed * t
                if best is None or reach < best[0]:
                    best = (reach, "turn", t)
        if other_speed == 0.0 and v_min <= 0.0:  # stopping short of an obstacle
            t, x, v = 0.0, 0.0, float(v_now)
            while v > 0.0:
                v = 0.0 if dv is None else max(0.0, v - dv)
                x, t = x + v * dt, t + dt
            if best is None or x + clearance < best[0]:
                best = (x + clearance, "stop", t)
        if best is None:
            return Escape(range=math.inf, speed=float(v_now), manoeuvre="none", time=math.inf)
        total = best[0] + REACTION_STEPS * (v_now + other_speed) * dt
        if worst is None or total > worst.range:
            worst = Escape(range=float(total), speed=float(v_now), manoeuvre=best[1], time=float(best[2]))
    return worst
