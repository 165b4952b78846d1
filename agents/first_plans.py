"""Plans at k = 0 as the robots that avoid one another predict them (not in the paper).

The Algorithm starts every plan at zeros (u_hat(.; 0) = 0), so at step 0 every robot would be
predicted standing still where it is. For the formation's own leader-follower terms that is the
paper's method and stays so. For collision avoidance it makes step 0 blind: a robot that cannot
stop (v >= v_min > 0) is predicted to stay put, and two robots that start close plan through
each other's real paths. Every process has the scenario, so each can predict every robot's first
inputs the same way, bit for bit, from what the scenario says:

- a scripted root: its script (exact);
- a waypoint root: the slot `gap` behind its virtual target, which moves along the route at
  `speed` (the target its controller chases, agents/waypoints.py);
- a follower: its slot behind its leader's predicted path; the leader's path is the leader's
  first plan rolled out from its start, so a tree is predicted root first.

A slot is tracked with the slot-tracking step (agents/tracking.py, in numbers): the offset
point's error to the slot's shrinks by exp(-k dt) a step, with the robot's tracking gain and
lever where it has them (else k = 1 and the slot's distance). Each input is saturated to U and
held within the rate limits of the one before. These are estimates: no robot sends them, and a
robot's own decision at step 0 may differ; from step 1 on the transmitted plans take over. They
serve the avoidance constraints only (launch/analysis/runner.py, agents/process.py), and only
where a scenario asks for them: `[safety] first_plans = "estimated"`. The default, "scripts",
predicts a scripted robot by its script and every other robot standing; "zeros" is the
Algorithm's zeros for every robot.

Why not the default (docs/avoidance.md, measured): the estimates change which encounters fail
more than how many. crossing-formations' 200 random encounters: 2 with a pair under the safety
distance instead of 3; wedge7-scattered's Monte Carlo: 9 of 200 instead of 7, and the shipped
wedge7-scattered itself gets a pair at 5.42 of 6 (a follower's first moves from a scattered start
are not the slot tracking the estimate assumes); obstacle fields: unchanged (63 of 200).
"""

from __future__ import annotations

import math

import numpy as np

from agents.plans import initial_plan, leader_input
from agents.script import ScriptController
from agents.waypoints import VirtualTarget
from world.model import unicycle_step

DEFAULT_GAIN = 1.0  # per unit time: the tracking gain of a robot that has none (robust or SBC terminal law)

_LAST: list = [None, {}]  # the scenario asked about last, and its plans so far (step 0 asks for many robots at once)


def first_plan(scenario, robot_id: str) -> np.ndarray:
    """u_hat(.; 0) of robot_id as predicted from the scenario (plan_length(robot_id) rows)."""
    if _LAST[0] is not scenario:
        _LAST[:] = [scenario, {}]
    plans = _LAST[1]
    if robot_id not in plans:
        _predict(scenario, robot_id, plans)
    return plans[robot_id]


def predicted(scenario, avoid, robot_id: str) -> np.ndarray:
    """u_hat(.; 0) of robot_id as a robot avoiding it (AvoidParams `avoid`) predicts it at step 0:
    "scripts" (the default) a scripted robot by its script and any other standing (the Algorithm's
    zeros), "estimated" every robot as first_plan says, "zeros" every robot standing."""
    if avoid.first_plans == "estimated" or (avoid.first_plans == "scripts" and scenario.robot(robot_id).controller == "script"):
        return first_plan(scenario, robot_id)
    return initial_plan(scenario.plan_length(robot_id))


def _predict(scenario, robot_id: str, plans: dict) -> None:
    robot, length, dt = scenario.robot(robot_id), scenario.plan_length(robot_id), scenario.dt
    if robot.controller == "script":
        script = ScriptController(robot.script, dt=dt, horizon=length)
        plans[robot_id] = np.array([script.input_at(m) for m in range(length)])
        return
    if robot.controller == "waypoints":
        target = VirtualTarget(robot.pose, robot.route, dt, scenario.obstacles)
        ahead = [target.pose()]
        for _ in range(length):
            target.s = min(target.s + robot.route.speed * dt, target.total)
            ahead.append(target.pose())
        slot, lever, gain = (-robot.route.gap, 0.0), robot.route.gap, DEFAULT_GAIN
    elif robot.leader is not None:
        leader = robot.leader
        if leader not in plans:
            _predict(scenario, leader, plans)
        ahead = _path(scenario, leader, plans[leader], length)
        slot = tuple(robot.setpoint.cartesian)
        tracking = robot.tracking
        lever = tracking.d if tracking is not None and tracking.d is not None else math.hypot(*slot)
        gain = tracking.k if tracking is not None else DEFAULT_GAIN
    else:
        plans[robot_id] = initial_plan(length)
        return
    plans[robot_id] = _track(np.array(robot.pose, dtype=np.float64), ahead, slot, lever or 1.0, gain, dt, robot.limits)


def _path(scenario, robot_id: str, plan: np.ndarray, steps: int) -> list[np.ndarray]:
    """Poses 0..steps of robot_id from its start under `plan` (its last input held beyond its end)."""
    f = unicycle_step(scenario.dt)
    q = np.array(scenario.robot(robot_id).pose, dtype=np.float64)
    poses = [q]
    for m in range(steps):
        q = np.asarray(f(q, leader_input(plan, m))).reshape(3)
        poses.append(q)
    return poses


def _track(start: np.ndarray, ahead: list[np.ndarray], slot, lever: float, gain: float, dt: float, bounds) -> np.ndarray:
    """Inputs that take the robot from `start` onto `slot` behind the poses `ahead` (len H + 1)."""
    f, decay = unicycle_step(dt), math.exp(-gain * dt)
    fx, fy = slot[0] + lever, slot[1]

    def slot_point(q):
        c, s = math.cos(q[2]), math.sin(q[2])
        return np.array([q[0] + c * fx - s * fy, q[1] + s * fx + c * fy])

    q, before, out = start, None, []
    for m in range(len(ahead) - 1):
        c, s = math.cos(q[2]), math.sin(q[2])
        offset = np.array([q[0] + lever * c, q[1] + lever * s])
        step = slot_point(ahead[m + 1]) - decay * (slot_point(ahead[m]) - offset) - offset
        u = np.array([(c * step[0] + s * step[1]) / dt, (-s * step[0] + c * step[1]) / (lever * dt)])
        if bounds is not None:
            u = bounds.rate_clip(u, before)
        out.append(u)
        q, before = np.asarray(f(q, u)).reshape(3), u
    return np.array(out)
