"""`fleet encounters`: two formations meeting at random angles, or one formation through random
obstacle fields, in-process, on every core.

The scenario is crossing-formations' kind: two chains behind waypoint roots ("a..." and
"b..."), whose roots meet at the origin at the same moment. Trial t draws the encounter: chain
b's whole layout (poses, headings, route) turned about the origin so that the angle between the
two courses is `angle` (0: b runs alongside a, in the same direction; 90: the shipped crossing;
180: head-on), shifted across its course by `offset`, and its root's speed `speed` (its start
moved along its course so that it still reaches the origin when a's root does; by default within
10% of its shipped 30: the shipped chain's robust terminal law does not hold a chain behind a
root much faster, encounter or not: at 34-42, 92 of 92 trials left b2 and b3 2.5-4.6 behind,
with avoidance off too). Per trial: the
smallest distance between any two robots against their safety distance, the steps under it,
and whether each chain re-formed (every follower's final error within the chain criteria of
paper-c: |dx|, |dy| <= 0.5, |dtheta| <= 0.05); when it did (`reformed_at`: the time from which
every follower stays within them to the end), and of the followers that did not, those that
stand (`standing`: that drove less than their safety radius over the last STANDING_S seconds,
held for good, against those still on their way). Trial t's generator is the t-th child of
SeedSequence(seed): results do not depend on the workers.

An obstacle-field kind of scenario (one waypoint root, obstacles) gets random obstacle fields
instead: as many obstacles as it has, each centred on a point of the root's route (uniform in
arc length between 15% and 65% of it, where the shipped field lies, which leaves the chain
about 10 s to re-form) shifted across it by up to `lateral`, of a radius uniform
between the scenario's smallest and largest, none closer to another than a robot's width (so
that a robot can pass between), the route itself unchanged (the root plans its path round them, agents/routes.py; a field that
leaves no way through at its route_clearance is counted, not run). Each field runs as long after
its root's target reaches the end of its path as the scenario does after its own (timed_as_shipped):
a path round the obstacles up to 2.8 s longer at the target's speed (seed 1) would otherwise be
judged before its target has arrived.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.geometry import cartesian_error
from agents.waypoints import VirtualTarget
from launch.analysis.montecarlo import CHAIN_CRITERIA, run_trials
from launch.analysis.runner import run_in_process
from launch.analysis.summary import separation
from protocol.scenario import ScenarioError, parse


@dataclass(frozen=True)
class EncounterDraw:
    angles: tuple[float, float] = (0.0, 180.0)  # degrees between the two courses
    offset: float = 10.0  # lateral offsets uniform in [-offset, offset]
    speeds: tuple[float, float] | None = None  # b's root speed; None: its shipped speed +-10% (within U)
    lone: str | None = None  # "a" or "b": that chain's root alone, without its followers (a formation meeting a single robot)


STANDING_S = 5.0  # a follower not re-formed that drove less than its safety radius in this long at the end stands
FIELD_FROM, FIELD_UNTIL = 0.15, 0.65  # the share of the route's length obstacles are drawn along (the shipped field's)


@dataclass(frozen=True)
class FieldDraw:
    lateral: float = 20.0  # obstacle centres at most this far across the route


def kind(raw: dict) -> str | None:
    """"formations" (two waypoint roots), "field" (one waypoint root and obstacles), else None."""
    roots = [r for r in raw["robots"] if r.get("controller") == "waypoints"]
    if len(roots) == 2:
        return "formations"
    if len(roots) == 1 and raw.get("obstacles"):
        return "field"
    return None


def obstacle_field(raw: dict, rng: np.random.Generator, draw: FieldDraw) -> dict:
    """The tables with their obstacles drawn anew along the waypoint root's route."""
    tables = copy.deepcopy(raw)
    root = next(r for r in tables["robots"] if r.get("controller") == "waypoints")
    route = np.array([root["pose"][:2], *root["waypoints"]], dtype=np.float64)
    legs = np.diff(route, axis=0)
    lengths = np.hypot(*legs.T)
    ends = np.cumsum(lengths)
    radii = [float(o["radius"]) for o in raw["obstacles"]]
    gap = 2.0 * max(robot.safety_radius for robot in parse(raw).robots)
    placed: list[dict] = []
    while len(placed) < len(radii):
        s = rng.uniform(FIELD_FROM, FIELD_UNTIL) * ends[-1]
        leg = int(np.searchsorted(ends, s))
        along = (s - (ends[leg] - lengths[leg])) / lengths[leg]
        normal = np.array([-legs[leg][1], legs[leg][0]]) / lengths[leg]
        centre = route[leg] + along * legs[leg] + rng.uniform(-draw.lateral, draw.lateral) * normal
        radius = float(rng.uniform(min(radii), max(radii)))
        if all(math.hypot(*(centre - np.array(o["center"]))) >= radius + o["radius"] + gap for o in placed):
            placed.append({"center": [float(centre[0]), float(centre[1])], "radius": radius})
    tables["obstacles"] = placed
    return tables


def _arrival(scenario) -> float:
    """When the waypoint root's target reaches the end of its path, never waiting for the root."""
    root = next(r for r in scenario.robots if r.route is not None)
    target = VirtualTarget(root.pose, root.route, scenario.dt, scenario.obstacles)
    return (target.total - target.s) / root.route.speed


def after_arrival(raw: dict) -> float:
    """How long the scenario runs after its waypoint root's target reaches the end of its path."""
    scenario = parse(raw)
    return scenario.duration - _arrival(scenario)


def timed_as_shipped(raw: dict, tables: dict, after: float | None = None) -> dict:
    """The drawn field's tables run for as long after its root's target reaches the end of its
    path as the scenario runs after its own (`after`, after_arrival(raw) if not given): a field
    whose path round the obstacles is longer (up to 2.8 s at speed 25 on seed 1) gets that much
    more time, one that is shorter less. Raises ScenarioError where the field walls the route off."""
    after = after_arrival(raw) if after is None else after
    drawn = parse(tables)
    timed = copy.deepcopy(tables)
    steps = math.ceil(round((_arrival(drawn) + after) / drawn.dt, 6))
    timed["scenario"]["duration"] = round(steps * drawn.dt, 9)
    return timed


def _chains(raw: dict) -> tuple[dict, dict]:
    roots = [r for r in raw["robots"] if r.get("controller") == "waypoints"]
    if len(roots) != 2:
        raise ValueError("an encounter needs two waypoint roots (crossing-formations' kind)")
    return roots[0], roots[1]


def encounter(raw: dict, *, angle: float, offset: float = 0.0, speed: float | None = None, lone: str | None = None) -> dict:
    """The tables with chain b turned so that its course makes `angle` degrees with a's, shifted by
    `offset` across its course, its root at `speed`, both roots reaching the origin together;
    lone "a" or "b": that chain's root alone, its followers left out (a ranks first: b's robots
    give way to a's)."""
    tables = copy.deepcopy(raw)
    a, b = _chains(tables)
    heading_a, heading_b = float(a["pose"][2]), float(b["pose"][2])
    time_a = math.hypot(*a["pose"][:2]) / float(a["speed"])
    speed = float(b["speed"]) if speed is None else float(speed)
    turn = heading_a - math.radians(angle) - heading_b  # rotation of b's layout about the origin (90: the shipped crossing)
    c, s = math.cos(turn), math.sin(turn)
    course = heading_b + turn
    across = (-math.sin(course) * offset, math.cos(course) * offset)
    along = time_a * speed - math.hypot(*b["pose"][:2])  # move b's start back (or forward) along its course

    def moved(x: float, y: float) -> list[float]:
        x, y = c * x - s * y, s * x + c * y
        return [x - math.cos(course) * along + across[0], y - math.sin(course) * along + across[1]]

    a_ids, b_ids = _chain_ids(tables, a["id"]), _chain_ids(tables, b["id"])
    for robot in tables["robots"]:
        if robot["id"] in b_ids:
            robot["pose"] = [*moved(*robot["pose"][:2]), float(robot["pose"][2] + turn)]
    b["speed"] = speed
    b["waypoints"] = [moved(*w) for w in b["waypoints"]]
    if lone is not None:
        root, chain = (a["id"], a_ids) if lone == "a" else (b["id"], b_ids)
        tables["robots"] = [r for r in tables["robots"] if r["id"] == root or r["id"] not in chain]
    return tables


def _chain_ids(tables: dict, root: str) -> set[str]:
    """The root's id and those of every robot below it ([[robots]] lists leaders before followers)."""
    ids = {root}
    for robot in tables["robots"]:
        if robot.get("leader") in ids:
            ids.add(robot["id"])
    return ids


def draw_encounter(raw: dict, rng: np.random.Generator, draw: EncounterDraw) -> dict:
    _, b = _chains(raw)
    lo, hi = draw.speeds or (0.9 * float(b["speed"]), 1.1 * float(b["speed"]))
    return {"angle": float(rng.uniform(*draw.angles)), "offset": float(rng.uniform(-draw.offset, draw.offset)),
            "speed": float(rng.uniform(lo, hi))}


def run_encounter(tables: dict) -> dict:
    scenario = parse(tables)
    record = run_in_process(scenario)
    per_robot, unsafe = separation(scenario, record)
    robots = [r.id for r in scenario.robots]
    ratio = min(min(d / (scenario.robot(rid).safety_radius + scenario.robot(other.split(" ", 1)[1]).safety_radius)
                    for other, d in per_robot[rid]["min_distance"].items() if other.startswith("robot "))
                for rid in robots)
    closest = min(((d, rid, other) for rid in robots for other, d in per_robot[rid]["min_distance"].items() if other.startswith("robot ")))
    within = {robot.id: reformed_steps(scenario, record, robot.id) for robot in scenario.robots if robot.leader is not None}
    reformed = {rid: bool(ok[-1]) for rid, ok in within.items()}
    xy = record.poses[0, :, :2]
    start = min(float(np.hypot(*(xy[m] - xy[n]))) - scenario.robots[m].safety_radius - scenario.robots[n].safety_radius
                for m in range(len(robots)) for n in range(m))
    if scenario.obstacles:  # the nearest approach to an obstacle's edge, against the robot's safety radius
        ratio = min(ratio, min((d - scenario.obstacles[int(name.split()[1])].radius) / scenario.robot(rid).safety_radius
                               for rid in robots for name, d in per_robot[rid]["min_distance"].items() if name.startswith("obstacle")))
    return {"min_distance": closest[0], "closest": [closest[1], closest[2].split(" ", 1)[1]], "min_ratio": ratio,
            "unsafe_at_start": start < 0.0,
            "unsafe_pairs": len(unsafe), "unsafe_steps": sum(p["steps_unsafe"] for p in unsafe),
            "unsafe_with": sorted({p["between"][1].split(" ", 1)[0] for p in unsafe}),  # "robot", "obstacle"
            "reformed": all(reformed.values()), "not_reformed": sorted(r for r, ok in reformed.items() if not ok),
            "reformed_at": reformed_at(within, scenario.dt),
            "standing": sorted(r for r, ok in reformed.items() if not ok and standing_at_end(scenario, record, r))}


def reformed_steps(scenario, record, robot_id: str) -> np.ndarray:
    """(K+1,) booleans: the follower within CHAIN_CRITERIA of its slot at each step."""
    robot = scenario.robot(robot_id)
    i, j = record.robot_ids.index(robot.leader), record.robot_ids.index(robot_id)
    errors = np.array([cartesian_error(q_i, q_j, robot.setpoint.cartesian) for q_i, q_j in zip(record.poses[:, i], record.poses[:, j])])
    return np.all(np.abs(errors) <= np.array(CHAIN_CRITERIA), axis=1)


def reformed_at(within: dict[str, np.ndarray], dt: float) -> float | None:
    """The time from which every follower stays within the criteria to the end; None if one is not at the end."""
    together = np.all(np.array(list(within.values())), axis=0) if within else np.ones(1, bool)
    if not together[-1]:
        return None
    outside = np.flatnonzero(~together)
    return float((outside[-1] + 1 if len(outside) else 0) * dt)


def standing_at_end(scenario, record, robot_id: str) -> bool:
    """Whether the robot drove less than its safety radius over the last STANDING_S seconds."""
    j = record.robot_ids.index(robot_id)
    tail = record.poses[-(int(round(STANDING_S / scenario.dt)) + 1):, j, :2]
    return float(np.hypot(*np.diff(tail, axis=0).T).sum()) < scenario.robot(robot_id).safety_radius


def _one(job: tuple) -> dict:
    raw, t, seed, draw, after = job
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(t + 1)[t])
    if isinstance(draw, FieldDraw):
        tables = obstacle_field(raw, rng, draw)
        try:
            timed = timed_as_shipped(raw, tables, after)
            return {"trial": t, "obstacles": tables["obstacles"], "duration": timed["scenario"]["duration"], **run_encounter(timed)}
        except ScenarioError as error:  # the field walls the route off at the root's route_clearance
            return {"trial": t, "obstacles": tables["obstacles"], "no_route": str(error)}
    drawn = draw_encounter(raw, rng, draw)
    return {"trial": t, **drawn, **run_encounter(encounter(raw, **drawn, lone=draw.lone))}


def run_encounters(raw: dict, *, trials: int, seed: int, draw, workers: int, progress=None) -> list[dict]:
    """draw: EncounterDraw (two formations) or FieldDraw (obstacle fields)."""
    after = after_arrival(raw) if isinstance(draw, FieldDraw) else None  # the scenario's, once for every field
    return run_trials(_one, [(raw, t, seed, draw, after) for t in range(trials)], workers=workers, progress=progress)


def encounter_table(results: list[dict]) -> dict:
    """The study's figures over the trials that ran (a field with no way through at the root's
    route_clearance is counted in "no_route", not run)."""
    blocked = sum("no_route" in r for r in results)
    results = [r for r in results if "no_route" not in r]
    unsafe = [r for r in results if r["unsafe_pairs"] and not r["unsafe_at_start"]]
    times = [r["reformed_at"] for r in results if r["reformed_at"] is not None]
    return {"trials": len(results), "no_route": blocked, "unsafe_trials": len(unsafe), "unsafe_at_start": sum(r["unsafe_at_start"] for r in results),
            "not_reformed": sum(not r["reformed"] for r in results),
            "not_reformed_standing": sum(bool(r["standing"]) for r in results),  # of those, with a follower held for good
            "reformed_at_median": float(np.median(times)) if times else None,
            "reformed_by": max(times, default=None),
            "smallest_ratio": min(r["min_ratio"] for r in results),
            "unsafe_angles": sorted(round(r["angle"], 1) for r in unsafe if "angle" in r),
            "unsafe_with_obstacles": sum("obstacle" in r["unsafe_with"] for r in unsafe),
            "unsafe_trial_ids": [r["trial"] for r in unsafe]}


def encounter_picture(results: list[dict], path: Path, title: str, safety: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = [r for r in results if "no_route" not in r]
    figure, ax = plt.subplots(figsize=(8, 4.5))
    colours = ["tab:red" if r["unsafe_pairs"] else "tab:blue" for r in results]
    if "angle" in results[0]:
        ax.scatter([r["angle"] for r in results], [r["min_distance"] for r in results], c=colours, s=14)
        ax.axhline(safety, color="black", linewidth=0.8, linestyle="--", label=f"safety distance {safety:g}")
        ax.set_xlabel("angle between the courses (degrees; 180: head-on)")
        ax.set_ylabel("smallest distance between two robots")
    else:  # obstacle fields
        ax.scatter([r["trial"] for r in results], [r["min_ratio"] for r in results], c=colours, s=14)
        ax.axhline(1.0, color="black", linewidth=0.8, linestyle="--", label="the safety distance")
        ax.set_xlabel("trial (a random obstacle field each)")
        ax.set_ylabel("smallest distance / safety distance")
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
