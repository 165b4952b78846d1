"""Scenario files: TOML read strictly into the frozen dataclasses of protocol/scenario/model.py.

Layout (docs/scenarios.md has the full reference):

    [scenario]         name, description, dt, duration
    [defaults.limits]  v = [min, max], w = [min, max]        the input set U
    [defaults.mpc]     H, Q, R, r, band, penalty, max_iter, terminal, invariance_steps
    [defaults.robust]  k1, k2, beta1, boundary_layer, v0
    [defaults.sbc]     k1, k2, d
    [defaults.tracking] k, d
    [defaults.safety]  radius, avoid, range, margin, penalty
    [[robots]]         id, pose, controller, leader, setpoint | polar_setpoint, script | waypoints, speed, gap,
                       and optional limits / mpc / robust / sbc / tracking / safety tables overriding the defaults
    [[obstacles]]      center, radius
    [plant]            kind = "simulated" | "ros2", and a ROS 2 plant's names, frames, scale, time-outs (plant.py)
    [recording]        part_minutes: a new recording file every so many minutes of sim time (0: one file)

Unknown keys, wrong types and out-of-range values raise `ScenarioError`, whose message
starts with the dotted name of the offending field. `--set path=value` overrides are applied
to the raw tables before validation; `robots.<id>.<key>` addresses a robot by its id.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

from agents.formation import Edge, FormationError, FormationGraph
from agents.routes import RouteError, route_path
from protocol.keys import NAME
from protocol.scenario.fields import (
    ScenarioError,
    as_integer,
    as_number,
    as_string,
    as_table,
    as_vector,
    check_keys,
    describe,
    positive,
    require,
)
from protocol.scenario.model import (
    LINK_FAMILIES,
    ON_LOST,
    PIECES,
    RESTART_POLICIES,
    Faults,
    Link,
    Obstacle,
    RecordingConfig,
    RobotConfig,
    Scenario,
    Stall,
    Supervision,
)
from protocol.scenario.plant import parse_plant
from protocol.scenario.ranges import check_ranges
from protocol.scenario.robots import ROOT_CONTROLLERS, SECTION_KEYS, robot_config


def parse(raw: dict) -> Scenario:
    """Validate raw TOML tables into a Scenario."""
    check_keys(raw, ("scenario", "defaults", "robots", "faults", "supervision", "placement", "obstacles", "plant", "recording",
                     "change"), "")
    head = as_table(require(raw, "scenario", "scenario"), "scenario")
    check_keys(head, ("name", "description", "dt", "duration"), "scenario")
    name = as_string(require(head, "name", "scenario.name"), "scenario.name")
    description = head.get("description", "")
    if not isinstance(description, str):
        raise ScenarioError("scenario.description", f"must be a string, got {describe(description)}")
    dt = positive(as_number(require(head, "dt", "scenario.dt"), "scenario.dt"), "scenario.dt")
    duration = positive(as_number(require(head, "duration", "scenario.duration"), "scenario.duration"), "scenario.duration")

    defaults = as_table(raw.get("defaults", {}), "defaults")
    check_keys(defaults, tuple(SECTION_KEYS), "defaults")
    for section, allowed in SECTION_KEYS.items():
        check_keys(as_table(defaults.get(section, {}), f"defaults.{section}"), allowed, f"defaults.{section}")
    robots_raw = require(raw, "robots", "robots")
    if not isinstance(robots_raw, list) or not robots_raw:
        raise ScenarioError("robots", f"must be a non-empty array of tables, got {describe(robots_raw)}")
    robots = tuple(robot_config(r, i, defaults, dt) for i, r in enumerate(robots_raw))

    edges = [Edge(leader=r.leader, follower=r.id, setpoint=r.setpoint) for r in robots if r.leader is not None]
    try:
        graph = FormationGraph.build([r.id for r in robots], edges)
    except FormationError as error:
        raise ScenarioError("robots", str(error)) from None
    for root in graph.roots:
        if robot_by_id(robots, root).controller not in ROOT_CONTROLLERS:
            raise ScenarioError(f"robots.{root}.controller",
                                f"the root robot {root!r} must be scripted or follow waypoints, got {robot_by_id(robots, root).controller!r}")
    ids = {r.id for r in robots}
    scenario = Scenario(name=name, description=description, dt=dt, duration=duration, robots=robots, graph=graph,
                        faults=_faults(raw.get("faults", {}), ids), supervision=_supervision(raw.get("supervision", {})),
                        placement=parse_placement(raw.get("placement", {}), ids), obstacles=_obstacles(raw.get("obstacles", [])),
                        plant=parse_plant(raw.get("plant", {}), [r.id for r in robots]), recording=_recording(raw.get("recording", {})),
                        raw=copy.deepcopy(raw))
    check_ranges(scenario, robots_raw)
    for r in robots:
        if r.route is not None and r.route.clearance > 0:
            try:
                route_path(r.pose, r.route, scenario.obstacles)
            except RouteError as error:
                raise ScenarioError(f"robots.{r.id}.waypoints", f"{error} (safety.route_clearance {r.route.clearance:g}; 0 drives them as given)") from None
        if r.leader is not None and robot_by_id(robots, r.leader).spare:
            raise ScenarioError(f"robots.{r.id}.leader", f"robot {r.leader} is a spare: no robot follows a spare until it takes a slot")
        if r.leader is not None and r.mpc is not None:
            available = scenario.plan_length(r.leader)
            if r.mpc.horizon > available:
                raise ScenarioError(f"robots.{r.id}.mpc.H", f"{r.mpc.horizon} exceeds the plan length {available} of its leader {r.leader!r}")
    if "change" in raw:
        from protocol.scenario.changes import parse_changes

        scenario = dataclasses.replace(scenario, changes=parse_changes(raw["change"], scenario))
    return _without_idle_compatibility(scenario)


def _faults(raw: Any, ids: set[str]) -> Faults:
    table = as_table(raw, "faults")
    check_keys(table, ("seed", "links", "stall", "ignore_stop", "clock_offset"), "faults")
    seed = as_integer(table.get("seed", 0), "faults.seed")
    links = []
    for family, spec in as_table(table.get("links", {}), "faults.links").items():
        where = f"faults.links.{family}"
        if family not in LINK_FAMILIES:
            raise ScenarioError(where, f"unknown link (expected one of: {', '.join(LINK_FAMILIES)})")
        spec = as_table(spec, where)
        check_keys(spec, ("drop", "delay"), where)
        drop = as_number(spec.get("drop", 0.0), f"{where}.drop")
        delay = as_number(spec.get("delay", 0.0), f"{where}.delay")
        if not 0.0 <= drop <= 1.0:
            raise ScenarioError(f"{where}.drop", f"must be a probability in [0, 1], got {drop}")
        if delay < 0:
            raise ScenarioError(f"{where}.delay", f"must be >= 0 seconds, got {delay}")
        links.append((family, Link(drop=drop, delay=delay)))
    stalls = []
    stall_raw = table.get("stall", [])
    if not isinstance(stall_raw, list):
        raise ScenarioError("faults.stall", "must be a list of [robot, step, seconds]")
    for i, item in enumerate(stall_raw):
        where = f"faults.stall[{i}]"
        if not isinstance(item, list) or len(item) != 3:
            raise ScenarioError(where, "must be [robot, step, seconds]")
        robot, step, seconds = item
        if robot not in ids:
            raise ScenarioError(where, f"unknown robot {robot!r}")
        stalls.append(Stall(robot=robot, step=as_integer(step, f"{where}[1]"), seconds=positive(as_number(seconds, f"{where}[2]"), f"{where}[2]")))
    ignore = table.get("ignore_stop", [])
    if not isinstance(ignore, list) or any(r not in ids and r != "router" for r in ignore):
        raise ScenarioError("faults.ignore_stop", f"must be a list of robot ids (or \"router\"), got {ignore!r}")
    offsets = []
    for piece, seconds in as_table(table.get("clock_offset", {}), "faults.clock_offset").items():
        if piece not in ids and piece != "world":
            raise ScenarioError(f"faults.clock_offset.{piece}", "must name a robot or the world")
        offsets.append((piece, as_number(seconds, f"faults.clock_offset.{piece}")))
    return Faults(seed=seed, links=tuple(links), stalls=tuple(stalls), ignore_stop=tuple(ignore), clock_offsets=tuple(offsets))


def _obstacles(raw: Any) -> tuple[Obstacle, ...]:
    if not isinstance(raw, list):
        raise ScenarioError("obstacles", f"must be an array of tables ([[obstacles]]), got {describe(raw)}")
    out = []
    for i, item in enumerate(raw):
        where = f"obstacles[{i}]"
        table = as_table(item, where)
        check_keys(table, ("center", "radius"), where)
        center = as_vector(require(table, "center", f"{where}.center"), f"{where}.center", 2)
        radius = positive(as_number(require(table, "radius", f"{where}.radius"), f"{where}.radius"), f"{where}.radius")
        out.append(Obstacle(center=(center[0], center[1]), radius=radius))
    return tuple(out)


def parse_placement(raw: Any, ids: set[str], where: str = "placement") -> tuple[tuple[str, tuple[str, ...]], ...]:
    """[placement] HOST = ["3", "4", "world"]: host names are key chunks; each robot id, "world"
    or "recorder" on one host at most (the rest run on the launcher's host)."""
    table = as_table(raw, where)
    placed: dict[str, str] = {}
    hosts = []
    for host, pieces in table.items():
        field = f"{where}.{host}"
        if not NAME.match(host):
            raise ScenarioError(field, "a host name is 1-64 characters of A-Z a-z 0-9 _ -")
        if not isinstance(pieces, list) or not pieces or not all(isinstance(p, str) for p in pieces):
            raise ScenarioError(field, f"must be a non-empty list of robot ids (or \"world\", \"recorder\"), got {describe(pieces)}")
        for piece in pieces:
            if piece not in ids and piece not in PIECES:
                raise ScenarioError(field, f"unknown robot {piece!r}")
            if piece in placed:
                raise ScenarioError(field, f"{piece!r} is placed on {placed[piece]!r} already")
            placed[piece] = host
        hosts.append((host, tuple(pieces)))
    return tuple(hosts)


def _supervision(raw: Any) -> Supervision:
    table = as_table(raw, "supervision")
    check_keys(table, ("restart", "max_restarts", "window", "rejoin_within", "on_lost"), "supervision")
    restart = as_string(table.get("restart", "never"), "supervision.restart")
    if restart not in RESTART_POLICIES:
        raise ScenarioError("supervision.restart", f"must be one of {', '.join(RESTART_POLICIES)}, got {restart!r}")
    max_restarts = as_integer(table.get("max_restarts", 3), "supervision.max_restarts")
    if max_restarts < 0:
        raise ScenarioError("supervision.max_restarts", f"must be >= 0, got {max_restarts}")
    window = positive(as_number(table.get("window", 60.0), "supervision.window"), "supervision.window")
    rejoin = as_number(table.get("rejoin_within", 5.0), "supervision.rejoin_within")
    if rejoin < 0:
        raise ScenarioError("supervision.rejoin_within", f"must be >= 0 seconds, got {rejoin}")
    on_lost = as_string(table.get("on_lost", "hold"), "supervision.on_lost")
    if on_lost not in ON_LOST:
        raise ScenarioError("supervision.on_lost", f"must be one of {', '.join(ON_LOST)}, got {on_lost!r}")
    return Supervision(restart=restart, max_restarts=max_restarts, window=window, rejoin_within=rejoin, on_lost=on_lost)


def _recording(raw: Any) -> RecordingConfig:
    table = as_table(raw, "recording")
    check_keys(table, ("part_minutes",), "recording")
    minutes = as_number(table.get("part_minutes", RecordingConfig.part_minutes), "recording.part_minutes")
    if minutes < 0:
        raise ScenarioError("recording.part_minutes", f"must be >= 0 (0: one file), got {minutes}")
    return RecordingConfig(part_minutes=minutes)


def robot_by_id(robots, rid: str) -> RobotConfig:
    return next(r for r in robots if r.id == rid)



def _without_idle_compatibility(scenario: Scenario) -> Scenario:
    """[safety] compatible left only where another robot avoids this one's predicted path
    (Scenario.relying_on): elsewhere (the last robot in rank) it could never bind, and its
    constraints would only cost solve time."""
    def pruned(r):
        if r.avoid is None or r.avoid.compatible is None or scenario.relying_on(r.id):
            return r
        return dataclasses.replace(r, mpc=dataclasses.replace(r.mpc, avoid=dataclasses.replace(r.avoid, compatible=None)))

    robots = tuple(pruned(r) for r in scenario.robots)
    return scenario if robots == scenario.robots else dataclasses.replace(scenario, robots=robots)
