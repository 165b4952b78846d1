"""Changes to a running formation, each taking effect at one announced step for every robot.

A change names robots and, for each, the fields of its [[robots]] table that change, in the
scenario's own form:

    [robots.4]                  # reshape: a new leader and/or set point
    leader = "2"
    setpoint = [-20.0, 0.0]     # (or polar_setpoint = [l, eta]); spare = true | false

    [robots.1]                  # route: a root's script or waypoints from the change's step on
    script = [[30.0, 0.1, 5.0], [30.0, 0.0, 30.0]]

The changed scenario is the old one's tables with these fields replaced, parsed again: so a
change is validated exactly like a scenario (a cycle, an unknown robot, a set point or a
script outside U: the error names the field), and every process that applies the same change
to the same scenario gets the same scenario. A script given in a change counts its time from
the change's step; a waypoint route starts from where the robot is at that step.

What a change cannot do (refused, naming the field): change anything else of a robot (its
controller, limits, gains), or the length of the plans a robot transmits (the messages of the
run are sized by it: a robot without an MPC of its own transmits its followers' horizon).

Who applies it: the in-process runner at its step, and in a fleet every process, as the world
announces it in the poses (world/process.py): a run given the same changes at the same steps is
the same run either way. The robots named in a change, and for a reshape those whose leader is
one of them, start their controllers anew at the change's step (the dual-mode logic restarts
from the MPC); the others keep theirs (`restarted`).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from protocol.scenario.fields import ScenarioError, as_integer, as_string, as_table, check_keys, describe
from protocol.scenario.model import Scenario

KINDS = ("reshape", "route", "repair")  # a repair: the supervision's reshape after a loss (on_lost = "reparent")
RESHAPE_KEYS = ("leader", "setpoint", "polar_setpoint", "spare")
ROUTE_KEYS = ("script", "waypoints", "speed", "gap")
LEAD_STEPS = 5  # a change is announced at least this many steps before it takes effect (the robots subscribe to new leaders)
LEAD_S = 1.5  # s of wall time, in real time: and at least this long before (a robot parses the changed scenario, ~0.5 s
# for a set point not seen before, and builds its controller: a problem not compiled yet on the machine takes seconds more)
MAX_CHANGES = 32  # per run: every pose carries every change of the run (a robot restarted mid-run needs them all)


@dataclass(frozen=True)
class Change:
    at: int  # the step it takes effect
    robots: dict[str, dict[str, Any]]  # robot id -> the fields of its table that change
    kind: str = "reshape"
    origin: str = "operator"  # "operator", "scenario" (given at launch), "supervision"
    note: str = ""  # why, in one line (a repair: which robot was lost)

    def wire(self) -> dict:
        return {"at": self.at, "robots": self.robots, "kind": self.kind, "origin": self.origin, "note": self.note}

    @classmethod
    def from_wire(cls, value: Any, where: str = "change") -> "Change":
        table = as_table(value, where)
        check_keys(table, ("at", "robots", "kind", "origin", "note"), where)
        at = as_integer(table.get("at"), f"{where}.at")
        kind = table.get("kind", "reshape")
        if kind not in KINDS:
            raise ScenarioError(f"{where}.kind", f"must be one of {', '.join(KINDS)}, got {describe(kind)}")
        robots = as_table(table.get("robots"), f"{where}.robots")
        for rid, fields in robots.items():
            check_keys(as_table(fields, f"{where}.robots.{rid}"), RESHAPE_KEYS + ROUTE_KEYS, f"robots.{rid}")
        return cls(at=at, robots=robots, kind=kind, origin=as_string(table.get("origin", "operator"), f"{where}.origin"),
                   note=str(table.get("note", "")))

    def describe(self) -> str:
        parts = []
        for rid, fields in self.robots.items():
            said = ", ".join(f"{key} {value}" if key != "script" else f"script of {len(value)} segments" for key, value in fields.items())
            parts.append(f"{rid}: {said}")
        return f"{self.kind} at step {self.at} ({self.origin}{': ' + self.note if self.note else ''}): " + "; ".join(parts)


def apply(scenario: Scenario, change: Change) -> Scenario:
    """The scenario with the change made; raises ScenarioError (the field named) if it cannot be."""
    if scenario.raw is None:
        raise ValueError("a scenario built without its tables cannot be changed")
    from protocol.scenario.parse import parse

    raw = copy.deepcopy(scenario.raw)
    raw.pop("change", None)  # the changes to come are the run's, not the changed scenario's
    tables = {table.get("id"): table for table in raw["robots"]}
    allowed = ROUTE_KEYS if change.kind == "route" else RESHAPE_KEYS
    for rid, fields in change.robots.items():
        if rid not in tables:
            raise ScenarioError(f"robots.{rid}", f"no robot {rid!r} in the scenario")
        check_keys(as_table(fields, f"robots.{rid}"), allowed, f"robots.{rid}")
        if not fields:
            raise ScenarioError(f"robots.{rid}", f"nothing to change (give {' or '.join(allowed)})")
        table = tables[rid]
        if {"setpoint", "polar_setpoint"} & set(fields):
            table.pop("setpoint", None)
            table.pop("polar_setpoint", None)
        if {"script", "waypoints"} & set(fields) and table.get("controller") not in ("script", "waypoints"):
            raise ScenarioError(f"robots.{rid}", f"a follower has no route of its own (controller {table.get('controller')!r})")
        table.update(copy.deepcopy(fields))
    changed = parse(raw)
    for robot in scenario.robots:
        before, after = scenario.plan_length(robot.id), changed.plan_length(robot.id)
        if before != after:
            field = next((f"robots.{f}.leader" for f in changed.graph.followers_of(robot.id) if f in change.robots), f"robots.{robot.id}")
            raise ScenarioError(field, f"robot {robot.id} transmits plans of {before} steps and would need {after}: "
                                "a change cannot change a robot's plan length")
    routed = {rid for rid, fields in change.robots.items() if set(fields) & set(ROUTE_KEYS)}
    previous = {r.id: r.start_step for r in scenario.robots}
    robots = tuple(dataclasses.replace(r, start_step=change.at if r.id in routed else previous[r.id]) for r in changed.robots)
    return dataclasses.replace(changed, robots=robots, changes=scenario.changes)


def epochs(scenario: Scenario, changes) -> list[tuple[int, Scenario]]:
    """(first step, scenario in effect) for the start and after each of `changes` (in order)."""
    out = [(0, scenario)]
    for change in changes:
        out.append((change.at, apply(out[-1][1], change)))
    return out


def in_effect(epochs_: list[tuple[int, Scenario]], k: int) -> Scenario:
    """The scenario in effect at step k, of an `epochs` list."""
    return next(s for start, s in reversed(epochs_) if start <= k)


def restarted(before: Scenario, after: Scenario, change: Change) -> tuple[str, ...]:
    """The robots whose controllers start anew at the change: those named in it, and, for a
    reshape, the followers whose leader is named in it (it moves to a new slot: their errors jump).
    A route changes only where the root goes, so its followers keep theirs."""
    named = set(change.robots)
    moved = named if change.kind != "route" else set()
    out = []
    for robot in after.robots:
        old = before.robot(robot.id)
        if robot.id in named or robot.leader != old.leader or robot.setpoint != old.setpoint or robot.leader in moved:
            out.append(robot.id)
    return tuple(out)


def lead_steps(scenario: Scenario, mode: str, rtf: float) -> int:
    """How many steps ahead a change must be announced: LEAD_STEPS, and in real time LEAD_S."""
    return LEAD_STEPS if mode != "realtime" else max(LEAD_STEPS, math.ceil(LEAD_S * rtf / scenario.dt))


def check_step(change: Change, scenario: Scenario, now: int, lead: int = LEAD_STEPS) -> None:
    """A change for a step the run can still announce it for: at least `lead` steps after `now`
    (the step the world is at) and before the end."""
    if change.at < now + lead:
        raise ScenarioError("at", f"step {change.at} is too soon: the run is at step {now}, the earliest a change can take "
                            f"effect is step {now + lead}")
    if change.at >= scenario.steps:
        raise ScenarioError("at", f"step {change.at} is after the run's last step {scenario.steps - 1}")


def read_change(raw: dict, *, at: int, kind: str, origin: str = "operator", where: str = "") -> Change:
    """A change from the tables of a change file ([robots.<id>] with the fields that change)."""
    check_keys(raw, ("robots",), where)
    robots = as_table(raw.get("robots"), f"{where}robots" if where else "robots")
    if not robots:
        raise ScenarioError("robots", "no robot to change")
    for rid, fields in robots.items():
        as_table(fields, f"robots.{rid}")
    if kind is None:
        fields = {key for table in robots.values() for key in table}
        kind = "route" if fields and fields <= set(ROUTE_KEYS) else "reshape"
    return Change(at=at, robots=robots, kind=kind, origin=origin)


def parse_changes(items: Any, scenario: Scenario) -> tuple[Change, ...]:
    """A scenario's timed changes, [[change]] tables, each with `step` (when it takes effect),
    optionally `kind` ("reshape" or "route"; by default what its fields are) and
    [change.robots.<id>] tables; each checked on the scenario the ones before it made, so a
    scenario with a bad change is refused before anything starts."""
    if not isinstance(items, list) or not items:
        raise ScenarioError("change", f"must be a non-empty array of tables [[change]], got {describe(items)}")
    if len(items) > MAX_CHANGES:
        raise ScenarioError("change", f"at most {MAX_CHANGES} changes in a run, got {len(items)}")
    changes, current, last = [], scenario, 0
    for n, item in enumerate(items):
        table = as_table(item, f"change[{n}]")
        check_keys(table, ("step", "kind", "robots"), f"change[{n}]")
        step = as_integer(table.get("step"), f"change[{n}].step")
        if step <= last:
            raise ScenarioError(f"change[{n}].step", f"must come after step {last} (the start or the change before it), got {step}")
        if step >= scenario.steps:
            raise ScenarioError(f"change[{n}].step", f"must be before the run's end (step {scenario.steps}), got {step}")
        kind = table.get("kind")
        if kind is not None and kind not in ("reshape", "route"):
            raise ScenarioError(f"change[{n}].kind", f"must be \"reshape\" or \"route\", got {describe(kind)}")
        try:
            change = read_change({"robots": table.get("robots")}, at=step, kind=kind, origin="scenario")
            current = apply(current, change)
        except ScenarioError as error:
            raise ScenarioError(f"change[{n}].{error.field}", str(error).partition(": ")[2]) from None
        changes.append(change)
        last = step
    return tuple(changes)
