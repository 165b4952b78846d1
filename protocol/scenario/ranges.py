"""Is each avoiding robot's sensing range long enough? (agents/avoidance.py: needed_range)

For every robot that avoids: against the fastest other robot of the scenario coming straight at
it (at that robot's top speed: U's largest |v|, a script's fastest segment, a waypoint root's U)
and doing nothing to avoid it, and against a static obstacle, the range it needs to get out of
the way with its own U (and rate limits). A shorter range is refused, naming the field, unless
`[safety] accept_short_range = true` says the risk is taken knowingly (`fleet check` prints the
figures either way)."""

from __future__ import annotations

import math

from agents.avoidance import Escape, needed_range
from protocol.scenario.fields import ScenarioError


def top_speed(robot) -> float:
    speeds = [abs(s.v) for s in robot.script]
    if robot.limits is not None:
        speeds += [abs(robot.limits.v_min), abs(robot.limits.v_max)]
    return max(speeds, default=0.0)


def escapes(scenario, robot) -> tuple[Escape, Escape | None, str]:
    """(against the fastest other robot, against an obstacle or None, that robot's id)."""
    avoid, bounds = robot.avoid, robot.limits
    others = [r for r in scenario.robots if r.id != robot.id]
    fastest = max(others, key=top_speed)
    common = dict(v_min=bounds.v_min, v_max=bounds.v_max, w_max=min(-bounds.w_min, bounds.w_max), dt=scenario.dt, dv=bounds.dv, dw=bounds.dw)
    robot_escape = needed_range(**common, clearance=robot.safety_radius + max(r.safety_radius for r in others) + avoid.margin,
                                other_speed=top_speed(fastest))
    obstacle_escape = None
    if scenario.obstacles:
        obstacle_escape = needed_range(**common, clearance=robot.safety_radius + max(o.radius for o in scenario.obstacles) + avoid.margin,
                                       other_speed=0.0)
    return robot_escape, obstacle_escape, fastest.id


def check_ranges(scenario, robots_raw: list[dict]) -> None:
    for robot, raw in zip(scenario.robots, robots_raw):
        if robot.avoid is None or robot.avoid.accept_short_range:
            continue
        against, obstacle, fastest = escapes(scenario, robot)
        needed = max(against.range, obstacle.range if obstacle else 0.0)
        if robot.avoid.range < needed:
            field = f"robots.{robot.id}.safety.range" if "range" in raw.get("safety", {}) else "defaults.safety.range"
            raise ScenarioError(field, f"{robot.avoid.range:g} is shorter than the {needed:.1f} robot {robot.id} needs to get out of "
                                       f"the way of a robot coming straight at it at {top_speed(scenario.robot(fastest)):g} "
                                       f"(robot {fastest}; {describe(against)}): set range >= {math.ceil(needed)}, "
                                       "or safety.accept_short_range = true to take the risk")


def describe(escape: Escape) -> str:
    return f"at speed {escape.speed:g}, {escape.manoeuvre} for {escape.time:.1f} s"
