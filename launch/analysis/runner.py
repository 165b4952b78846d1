"""The single-process reference runner: the whole fleet, step by step, in one process.

At every step k, in this order, exactly as the distributed agents do it:
1. every robot j observes q_j(k), its leader's q_i(k), and the plan u_hat_i(.; k) its leader
   decided during step k-1 (the Algorithm's zeros at k = 0);
2. every controller decides u_j(k) and u_hat_j(.; k+1) from that observation alone (so the
   order among robots does not matter: nobody sees a neighbour's step-k decision);
3. the plant integrates all robots one step with world.model.step_poses.
Timed changes (protocol/scenario/changes.py) take effect before step 1 of the step they name:
the scenario in effect is the changed one, and the robots the change restarts get new
controllers built at their pose of that step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from agents.avoidance import Neighbour, in_range
from agents.factory import build_controller
from agents.first_plans import predicted
from agents.plans import initial_plan
from agents.types import Decision, Observation
from protocol.scenario import Scenario
from protocol.scenario.changes import Change, apply, epochs, restarted
from world.model import step_poses


@dataclass
class RunRecord:
    """Everything a summary needs, per step and robot (index order = scenario.robots)."""

    robot_ids: tuple[str, ...]
    poses: np.ndarray  # (K+1, N, 3): q(k) for k = 0..K
    inputs: np.ndarray  # (K, N, 2): u(k)
    modes: list[list[str]] = field(default_factory=list)  # [k][n]
    costs: list[list[float | None]] = field(default_factory=list)
    solve_ms: list[list[float | None]] = field(default_factory=list)
    plans: list[list[np.ndarray | None]] = field(default_factory=list)  # [k][n]: u_hat(.; k+1), transmitted at k
    avoid: list[list[str]] = field(default_factory=list)  # [k][n]: Decision.avoid
    clearance: list[list[float | None]] = field(default_factory=list)  # [k][n]: Decision.clearance
    wall_time: float = 0.0
    changes: list[Change] = field(default_factory=list)  # the changes that took effect, in order

    def scenarios(self, initial: Scenario) -> list[tuple[int, Scenario]]:
        """(first step, scenario in effect) for the run's start and after each change."""
        return epochs(initial, self.changes)

    @property
    def steps(self) -> int:
        return self.inputs.shape[0]

    def append(self, k: int, decisions: list[Decision]) -> None:
        self.inputs[k] = [d.u for d in decisions]
        self.modes.append([d.mode for d in decisions])
        self.costs.append([d.cost for d in decisions])
        self.solve_ms.append([d.solve_ms for d in decisions])
        self.plans.append([d.plan for d in decisions])
        self.avoid.append([d.avoid for d in decisions])
        self.clearance.append([d.clearance for d in decisions])


def observe(scenario: Scenario, robot_id: str, k: int, poses: dict, plans: dict) -> Observation:
    """Robot robot_id's observation at step k, from step-k poses and the plans sent at k-1."""
    leader = scenario.graph.leader_of(robot_id)
    near = neighbours(scenario, robot_id, k, poses, plans)
    relied = scenario.relied_on(robot_id, poses[robot_id], poses)
    if leader is None:
        return Observation(k=k, pose=poses[robot_id], neighbours=near, relied_on=relied)
    return Observation(k=k, pose=poses[robot_id], leader_pose=poses[leader], leader_plan=sent_plan(scenario, leader, k, plans),
                       neighbours=near, relied_on=relied)


def sent_plan(scenario: Scenario, robot_id: str, k: int, plans: dict):
    """u_hat(.; k) of robot_id: the plan it sent during k-1, the Algorithm's zeros at k = 0."""
    return plans[robot_id] if k > 0 else initial_plan(scenario.plan_length(robot_id))


def neighbours(scenario: Scenario, robot_id: str, k: int, poses: dict, plans: dict) -> tuple[Neighbour, ...]:
    """With avoidance: every robot within robot_id's sensing range at step k, nearest first, with
    the plan it sent at k-1 if robot_id gives way to it, else standing (Scenario.gives_way_to)."""
    avoid = scenario.robot(robot_id).avoid
    if avoid is None:
        return ()
    ahead, ignored = set(scenario.gives_way_to(robot_id)), scenario.ignored_by(robot_id)
    return tuple(Neighbour(n, poses[n], (plans[n] if k > 0 else predicted(scenario, avoid, n)) if n in ahead else standing(scenario, n),
                           scenario.robot(n).safety_radius)
                 for n in in_range(poses[robot_id], poses, avoid.range, exclude=robot_id) if n not in ignored)


def standing(scenario: Scenario, robot_id: str):
    """The plan a robot ranked after the avoiding one is given: none (zeros: it stands where it is measured)."""
    return initial_plan(scenario.plan_length(robot_id))


def run_in_process(scenario: Scenario, *, progress=None, inspect=None, started=None, changes: tuple[Change, ...] | None = None) -> RunRecord:
    """progress(k + 1, K) after each step; inspect(k, controllers, decisions) after the decisions of
    step k; started(record) once, before step 0, with the record being filled; changes: timed
    changes, each at its step (default the scenario's [[change]])."""
    pending = sorted(scenario.changes if changes is None else changes, key=lambda c: c.at)
    ids = tuple(r.id for r in scenario.robots)
    controllers = {rid: build_controller(scenario, rid) for rid in ids}
    K, N = scenario.steps, len(ids)
    record = RunRecord(robot_ids=ids, poses=np.empty((K + 1, N, 3)), inputs=np.empty((K, N, 2)))
    record.poses[0] = [r.pose for r in scenario.robots]
    if started is not None:
        started(record)
    plans: dict[str, np.ndarray] = {}
    start = time.perf_counter()
    for k in range(K):
        poses = dict(zip(ids, record.poses[k]))
        while pending and pending[0].at == k:
            change = pending.pop(0)
            changed = apply(scenario, change)
            for rid in restarted(scenario, changed, change):
                controllers[rid] = build_controller(changed, rid, pose=poses[rid])
            scenario = changed
            record.changes.append(change)
        decisions = [controllers[rid].step(observe(scenario, rid, k, poses, plans)) for rid in ids]
        plans = {rid: d.plan for rid, d in zip(ids, decisions)}
        record.append(k, decisions)
        if inspect is not None:
            inspect(k, controllers, decisions)
        record.poses[k + 1] = step_poses(record.poses[k], record.inputs[k], scenario.dt)
        if progress is not None:
            progress(k + 1, K)
    record.wall_time = time.perf_counter() - start
    return record
