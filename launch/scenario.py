"""Scenario files: TOML read strictly into the frozen dataclasses of launch/scenario_model.py.

Layout (README "Scenario format" has the full reference):

    [scenario]         name, description, dt, duration
    [defaults.limits]  v = [min, max], w = [min, max]        the input set U
    [defaults.mpc]     H, Q, R, r, band, penalty, max_iter, terminal, invariance_steps
    [defaults.robust]  k1, k2, beta1, boundary_layer, v0
    [defaults.sbc]     k1, k2, d
    [defaults.safety]  radius, avoid, range, margin, penalty
    [[robots]]         id, pose, controller, leader, setpoint | polar_setpoint, script | waypoints, speed, gap,
                       and optional limits / mpc / robust / sbc / safety tables overriding the defaults
    [[obstacles]]      center, radius

Unknown keys, wrong types and out-of-range values raise `ScenarioError`, whose message
starts with the dotted name of the offending field. `--set path=value` overrides are applied
to the raw tables before validation; `robots.<id>.<key>` addresses a robot by its id.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

import dataclasses

from agents.avoidance import AvoidParams
from agents.formation import Edge, FormationError, FormationGraph, SetPoint
from agents.mpc import MPCParams
from agents.robust import RobustParams
from agents.sbc import SBCParams
from agents.script import Segment
from agents.types import InputBounds
from agents.waypoints import Route
from launch.scenario_model import (LINK_FAMILIES, PIECES, RESTART_POLICIES, SAFETY_RADIUS, Faults, Link, Obstacle,
                                   RobotConfig, Scenario, Stall, Supervision)
from protocol.keys import NAME

CONTROLLERS = ("script", "waypoints", "mpc", "dual-mode", "robust", "sbc")
ROOT_CONTROLLERS = ("script", "waypoints")
TERMINAL_LAWS = ("robust", "sbc")


class ScenarioError(ValueError):
    """A bad scenario; str(error) is one line that starts with the field's name."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


# ---------------------------------------------------------------- typed access to raw tables
_MISSING = object()


def _describe(value: Any) -> str:
    return f"{type(value).__name__} {value!r}"


def _require(table: dict, key: str, field: str) -> Any:
    if key not in table:
        raise ScenarioError(field, "missing")
    return table[key]


def _number(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(field, f"must be a number, got {_describe(value)}")
    if not math.isfinite(value):
        raise ScenarioError(field, f"must be finite, got {value}")
    return float(value)


def _integer(value: Any, field: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(field, f"must be an integer, got {_describe(value)}")
    return value


def _string(value: Any, field: str) -> str:
    if not isinstance(value, str) or not value:
        raise ScenarioError(field, f"must be a non-empty string, got {_describe(value)}")
    return value


def _vector(value: Any, field: str, length: int) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != length:
        raise ScenarioError(field, f"must be a list of {length} numbers, got {_describe(value)}")
    return tuple(_number(x, f"{field}[{i}]") for i, x in enumerate(value))


def _table(value: Any, field: str) -> dict:
    if not isinstance(value, dict):
        raise ScenarioError(field, f"must be a table, got {_describe(value)}")
    return value


def _check_keys(table: dict, allowed: tuple[str, ...], where: str) -> None:
    for key in table:
        if key not in allowed:
            prefix = f"{where}." if where else ""
            raise ScenarioError(f"{prefix}{key}", f"unknown key (expected one of: {', '.join(allowed)})")


def _positive(x: float, field: str) -> float:
    if not x > 0:
        raise ScenarioError(field, f"must be > 0, got {x}")
    return x


def _merged(defaults: dict, robot: dict, section: str, rid_field: str) -> tuple[dict, dict[str, str]]:
    """defaults.<section> overridden key by key by robots[i].<section>; with each key's field name."""
    base = _table(defaults.get(section, {}), f"defaults.{section}")
    own = _table(robot.get(section, {}), f"{rid_field}.{section}")
    _check_keys(base, _SECTION_KEYS[section], f"defaults.{section}")
    _check_keys(own, _SECTION_KEYS[section], f"{rid_field}.{section}")
    merged = {**base, **own}
    names = {k: (f"{rid_field}.{section}.{k}" if k in own else f"defaults.{section}.{k}") for k in merged}
    return merged, names


def _get(table: dict, names: dict[str, str], key: str, section_field: str, default: Any = _MISSING) -> tuple[Any, str]:
    if key in table:
        return table[key], names[key]
    if default is _MISSING:
        raise ScenarioError(f"{section_field}.{key}", "missing")
    return default, f"{section_field}.{key}"


# ---------------------------------------------------------------- sections
_LIMITS_KEYS = ("v", "w")
INVARIANCE_STEPS = 10  # default M of [mpc] invariance_steps (agents/mpc.py)
_MPC_KEYS = ("H", "Q", "R", "r", "band", "penalty", "max_iter", "terminal", "invariance_steps")
_ROBUST_KEYS = ("k1", "k2", "beta1", "boundary_layer", "v0")
_SBC_KEYS = ("k1", "k2", "d")
_SAFETY_KEYS = ("radius", "avoid", "range", "margin", "penalty")
_SECTION_KEYS = {"limits": _LIMITS_KEYS, "mpc": _MPC_KEYS, "robust": _ROBUST_KEYS, "sbc": _SBC_KEYS, "safety": _SAFETY_KEYS}
_ROBOT_KEYS = ("id", "pose", "controller", "leader", "setpoint", "polar_setpoint", "script", "waypoints", "speed", "gap",
               "limits", "mpc", "robust", "sbc", "safety")
ROUTE_GAP = 10.0  # default gap of a waypoint root behind its virtual target


def _interval(value: Any, field: str) -> tuple[float, float]:
    lo, hi = _vector(value, field, 2)
    if lo > hi:
        raise ScenarioError(field, f"lower bound {lo} exceeds upper bound {hi}")
    return lo, hi


def _limits(defaults: dict, robot: dict, where: str) -> InputBounds | None:
    table, names = _merged(defaults, robot, "limits", where)
    if not table:
        return None
    v = _interval(*_get(table, names, "v", f"{where}.limits"))
    w = _interval(*_get(table, names, "w", f"{where}.limits"))
    return InputBounds(v_min=v[0], v_max=v[1], w_min=w[0], w_max=w[1])


def _mpc(defaults: dict, robot: dict, where: str, *, dual: bool, limits: InputBounds | None) -> tuple[MPCParams, str | None]:
    table, names = _merged(defaults, robot, "mpc", where)
    field = f"{where}.mpc"
    if limits is None:
        raise ScenarioError(f"{where}.limits", "an MPC robot needs the input set U (limits.v and limits.w)")
    value, name = _get(table, names, "H", field)
    horizon = _integer(value, name)
    if horizon < 1:
        raise ScenarioError(name, f"must be >= 1, got {horizon}")
    weights = {}
    for key, n in (("Q", 3), ("R", 2)):
        value, name = _get(table, names, key, field)
        weights[key] = _vector(value, name, n)
        if any(x <= 0 for x in weights[key]):
            raise ScenarioError(name, f"must be positive (a positive definite diagonal), got {list(weights[key])}")
    value, name = _get(table, names, "max_iter", field, 30)
    max_iter = _integer(value, name)
    if max_iter < 1:
        raise ScenarioError(name, f"must be >= 1, got {max_iter}")
    radius = band = penalty = None
    terminal = None
    invariance = 0
    if dual:
        value, name = _get(table, names, "invariance_steps", field, INVARIANCE_STEPS)
        invariance = _integer(value, name)
        if invariance < 0:
            raise ScenarioError(name, f"must be >= 0, got {invariance}")
        radius = _positive(_number(*_get(table, names, "r", field)), names.get("r", f"{field}.r"))
        band = _positive(_number(*_get(table, names, "band", field, 1.0)), names.get("band", f"{field}.band"))
        penalty = _positive(_number(*_get(table, names, "penalty", field, 1e4)), names.get("penalty", f"{field}.penalty"))
        value, name = _get(table, names, "terminal", field)
        terminal = _string(value, name)
        if terminal not in TERMINAL_LAWS:
            raise ScenarioError(name, f"must be one of {', '.join(TERMINAL_LAWS)}, got {terminal!r}")
    params = MPCParams(
        horizon=horizon, Q=weights["Q"], R=weights["R"], bounds=limits, terminal_radius=radius,
        terminal_band=band if band is not None else 1.0,
        terminal_penalty=penalty if penalty is not None else 1e4, max_iter=max_iter, invariance_steps=invariance,
    )
    return params, terminal


def _robust(defaults: dict, robot: dict, where: str) -> RobustParams:
    table, names = _merged(defaults, robot, "robust", where)
    field = f"{where}.robust"
    gains = {k: _positive(_number(*_get(table, names, k, field)), names.get(k, f"{field}.{k}")) for k in ("k1", "k2", "beta1")}
    value, name = _get(table, names, "boundary_layer", field)
    layer = _vector(value, name, 2)
    if any(x <= 0 for x in layer):
        raise ScenarioError(name, f"must be positive, got {list(layer)}")
    v0 = _number(*_get(table, names, "v0", field, 0.0))
    return RobustParams(k1=gains["k1"], k2=gains["k2"], beta1=gains["beta1"], boundary_layer=layer, v0=v0)


def _sbc(defaults: dict, robot: dict, where: str) -> SBCParams:
    table, names = _merged(defaults, robot, "sbc", where)
    field = f"{where}.sbc"
    values = {k: _positive(_number(*_get(table, names, k, field)), names.get(k, f"{field}.{k}")) for k in _SBC_KEYS}
    return SBCParams(**values)


def _script(value: Any, field: str, limits: InputBounds | None) -> tuple[Segment, ...]:
    if not isinstance(value, list) or not value:
        raise ScenarioError(field, f"must be a non-empty list of [v, w, duration], got {_describe(value)}")
    segments = []
    for i, item in enumerate(value):
        v, w, duration = _vector(item, f"{field}[{i}]", 3)
        _positive(duration, f"{field}[{i}].duration")
        if limits is not None and not limits.contains([v, w]):
            raise ScenarioError(f"{field}[{i}]", f"(v, w) = ({v}, {w}) is outside the robot's limits")
        segments.append(Segment(v=v, w=w, duration=duration))
    return tuple(segments)


def _robot(raw: Any, index: int, defaults: dict) -> RobotConfig:
    table = _table(raw, f"robots[{index}]")
    rid = _string(_require(table, "id", f"robots[{index}].id"), f"robots[{index}].id")
    if not NAME.match(rid):
        raise ScenarioError(f"robots[{index}].id", f"{rid!r} must be 1-64 characters of A-Z a-z 0-9 _ - (it names Zenoh keys)")
    where = f"robots.{rid}"
    _check_keys(table, _ROBOT_KEYS, where)
    pose = _vector(_require(table, "pose", f"{where}.pose"), f"{where}.pose", 3)
    controller = _string(_require(table, "controller", f"{where}.controller"), f"{where}.controller")
    if controller not in CONTROLLERS:
        raise ScenarioError(f"{where}.controller", f"must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    limits = _limits(defaults, table, where)
    leader = _string(table["leader"], f"{where}.leader") if "leader" in table else None

    setpoint = None
    if "setpoint" in table and "polar_setpoint" in table:
        raise ScenarioError(f"{where}.polar_setpoint", "give either setpoint [dx, dy] or polar_setpoint [l, eta], not both")
    try:
        if "setpoint" in table:
            setpoint = SetPoint.from_cartesian(*_vector(table["setpoint"], f"{where}.setpoint", 2), where=f"{where}.setpoint")
        elif "polar_setpoint" in table:
            setpoint = SetPoint.from_polar(*_vector(table["polar_setpoint"], f"{where}.polar_setpoint", 2), where=f"{where}.polar_setpoint")
    except FormationError as error:
        field, _, message = str(error).partition(": ")
        raise ScenarioError(field, message) from None

    for key in ("waypoints", "speed", "gap"):
        if key in table and controller != "waypoints":
            raise ScenarioError(f"{where}.{key}", f"only a waypoint root has {key} (controller is {controller!r})")
    route = None
    if controller in ROOT_CONTROLLERS:
        if leader is not None:
            raise ScenarioError(f"{where}.leader", f"a {controller} robot is a root: it has no leader")
        script = ()
    if controller == "script":
        if "script" not in table:
            raise ScenarioError(f"{where}.script", "missing (controller = \"script\" needs segments [v, w, duration])")
        script = _script(table["script"], f"{where}.script", limits)
    elif controller == "waypoints":
        if "script" in table:
            raise ScenarioError(f"{where}.script", "a waypoint root has waypoints, not a script")
        route = _route(table, where, limits)
    else:
        if "script" in table:
            raise ScenarioError(f"{where}.script", f"only a scripted robot has a script (controller is {controller!r})")
        if leader is None:
            raise ScenarioError(f"{where}.leader", f"missing (controller {controller!r} follows a leader)")
        if setpoint is None:
            raise ScenarioError(f"{where}.setpoint", "missing (a follower needs setpoint [dx, dy] or polar_setpoint [l, eta])")
        script = ()

    mpc = terminal = None
    if controller in ("mpc", "dual-mode", "waypoints"):
        mpc, terminal = _mpc(defaults, table, where, dual=controller == "dual-mode", limits=limits)
    law = terminal if controller == "dual-mode" else controller
    robust = _robust(defaults, table, where) if law == "robust" else None
    sbc = _sbc(defaults, table, where) if law == "sbc" else None
    safety, names = _merged(defaults, table, "safety", where)
    radius, field = _get(safety, names, "radius", f"{where}.safety", SAFETY_RADIUS)
    radius = _positive(_number(radius, field), field)
    avoid = _avoid(safety, names, f"{where}.safety")
    if avoid is not None and mpc is not None:  # only an MPC can avoid; the others are avoided
        mpc = dataclasses.replace(mpc, avoid=avoid)
    return RobotConfig(
        id=rid, pose=pose, controller=controller, leader=leader, setpoint=setpoint, script=script,
        limits=limits, mpc=mpc, terminal=terminal, robust=robust, sbc=sbc, safety_radius=radius, route=route,
    )


def _avoid(safety: dict, names: dict[str, str], field: str) -> AvoidParams | None:
    on, name = _get(safety, names, "avoid", field, False)
    if not isinstance(on, bool):
        raise ScenarioError(name, f"must be true or false, got {_describe(on)}")
    if not on:
        return None
    reach = _positive(_number(*_get(safety, names, "range", field)), names.get("range", f"{field}.range"))
    margin = _number(*_get(safety, names, "margin", field, 1.0))
    if margin < 0:
        raise ScenarioError(names.get("margin", f"{field}.margin"), f"must be >= 0, got {margin}")
    penalty = _positive(_number(*_get(safety, names, "penalty", field, 1e5)), names.get("penalty", f"{field}.penalty"))
    return AvoidParams(range=reach, margin=margin, penalty=penalty)


def _route(table: dict, where: str, limits: InputBounds | None) -> Route:
    raw = _require(table, "waypoints", f"{where}.waypoints")
    if not isinstance(raw, list) or not raw:
        raise ScenarioError(f"{where}.waypoints", f"must be a non-empty list of [x, y], got {_describe(raw)}")
    points = tuple(tuple(_vector(p, f"{where}.waypoints[{i}]", 2)) for i, p in enumerate(raw))
    speed = _positive(_number(_require(table, "speed", f"{where}.speed"), f"{where}.speed"), f"{where}.speed")
    if limits is not None and not limits.v_min <= speed <= limits.v_max:
        raise ScenarioError(f"{where}.speed", f"{speed} is outside the robot's limits.v [{limits.v_min}, {limits.v_max}]")
    gap = _positive(_number(table.get("gap", ROUTE_GAP), f"{where}.gap"), f"{where}.gap")
    return Route(waypoints=points, speed=speed, gap=gap)


def parse(raw: dict) -> Scenario:
    """Validate raw TOML tables into a Scenario."""
    _check_keys(raw, ("scenario", "defaults", "robots", "faults", "supervision", "placement", "obstacles"), "")
    head = _table(_require(raw, "scenario", "scenario"), "scenario")
    _check_keys(head, ("name", "description", "dt", "duration"), "scenario")
    name = _string(_require(head, "name", "scenario.name"), "scenario.name")
    description = head.get("description", "")
    if not isinstance(description, str):
        raise ScenarioError("scenario.description", f"must be a string, got {_describe(description)}")
    dt = _positive(_number(_require(head, "dt", "scenario.dt"), "scenario.dt"), "scenario.dt")
    duration = _positive(_number(_require(head, "duration", "scenario.duration"), "scenario.duration"), "scenario.duration")

    defaults = _table(raw.get("defaults", {}), "defaults")
    _check_keys(defaults, tuple(_SECTION_KEYS), "defaults")
    for section, allowed in _SECTION_KEYS.items():
        _check_keys(_table(defaults.get(section, {}), f"defaults.{section}"), allowed, f"defaults.{section}")
    robots_raw = _require(raw, "robots", "robots")
    if not isinstance(robots_raw, list) or not robots_raw:
        raise ScenarioError("robots", f"must be a non-empty array of tables, got {_describe(robots_raw)}")
    robots = tuple(_robot(r, i, defaults) for i, r in enumerate(robots_raw))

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
                        placement=parse_placement(raw.get("placement", {}), ids), obstacles=_obstacles(raw.get("obstacles", [])))
    for r in robots:
        if r.leader is not None and r.mpc is not None:
            available = scenario.plan_length(r.leader)
            if r.mpc.horizon > available:
                raise ScenarioError(f"robots.{r.id}.mpc.H", f"{r.mpc.horizon} exceeds the plan length {available} of its leader {r.leader!r}")
    return scenario


def _faults(raw: Any, ids: set[str]) -> Faults:
    table = _table(raw, "faults")
    _check_keys(table, ("seed", "links", "stall", "ignore_stop", "clock_offset"), "faults")
    seed = _integer(table.get("seed", 0), "faults.seed")
    links = []
    for family, spec in _table(table.get("links", {}), "faults.links").items():
        where = f"faults.links.{family}"
        if family not in LINK_FAMILIES:
            raise ScenarioError(where, f"unknown link (expected one of: {', '.join(LINK_FAMILIES)})")
        spec = _table(spec, where)
        _check_keys(spec, ("drop", "delay"), where)
        drop = _number(spec.get("drop", 0.0), f"{where}.drop")
        delay = _number(spec.get("delay", 0.0), f"{where}.delay")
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
        stalls.append(Stall(robot=robot, step=_integer(step, f"{where}[1]"), seconds=_positive(_number(seconds, f"{where}[2]"), f"{where}[2]")))
    ignore = table.get("ignore_stop", [])
    if not isinstance(ignore, list) or any(r not in ids for r in ignore):
        raise ScenarioError("faults.ignore_stop", f"must be a list of robot ids, got {ignore!r}")
    offsets = []
    for piece, seconds in _table(table.get("clock_offset", {}), "faults.clock_offset").items():
        if piece not in ids and piece != "world":
            raise ScenarioError(f"faults.clock_offset.{piece}", "must name a robot or the world")
        offsets.append((piece, _number(seconds, f"faults.clock_offset.{piece}")))
    return Faults(seed=seed, links=tuple(links), stalls=tuple(stalls), ignore_stop=tuple(ignore), clock_offsets=tuple(offsets))


def _obstacles(raw: Any) -> tuple[Obstacle, ...]:
    if not isinstance(raw, list):
        raise ScenarioError("obstacles", f"must be an array of tables ([[obstacles]]), got {_describe(raw)}")
    out = []
    for i, item in enumerate(raw):
        where = f"obstacles[{i}]"
        table = _table(item, where)
        _check_keys(table, ("center", "radius"), where)
        center = _vector(_require(table, "center", f"{where}.center"), f"{where}.center", 2)
        radius = _positive(_number(_require(table, "radius", f"{where}.radius"), f"{where}.radius"), f"{where}.radius")
        out.append(Obstacle(center=(center[0], center[1]), radius=radius))
    return tuple(out)


def parse_placement(raw: Any, ids: set[str], where: str = "placement") -> tuple[tuple[str, tuple[str, ...]], ...]:
    """[placement] HOST = ["3", "4", "world"]: host names are key chunks; each robot id, "world"
    or "recorder" on one host at most (the rest run on the launcher's host)."""
    table = _table(raw, where)
    placed: dict[str, str] = {}
    hosts = []
    for host, pieces in table.items():
        field = f"{where}.{host}"
        if not NAME.match(host):
            raise ScenarioError(field, "a host name is 1-64 characters of A-Z a-z 0-9 _ -")
        if not isinstance(pieces, list) or not pieces or not all(isinstance(p, str) for p in pieces):
            raise ScenarioError(field, f"must be a non-empty list of robot ids (or \"world\", \"recorder\"), got {_describe(pieces)}")
        for piece in pieces:
            if piece not in ids and piece not in PIECES:
                raise ScenarioError(field, f"unknown robot {piece!r}")
            if piece in placed:
                raise ScenarioError(field, f"{piece!r} is placed on {placed[piece]!r} already")
            placed[piece] = host
        hosts.append((host, tuple(pieces)))
    return tuple(hosts)


def _supervision(raw: Any) -> Supervision:
    table = _table(raw, "supervision")
    _check_keys(table, ("restart", "max_restarts", "window", "rejoin_within"), "supervision")
    restart = _string(table.get("restart", "never"), "supervision.restart")
    if restart not in RESTART_POLICIES:
        raise ScenarioError("supervision.restart", f"must be one of {', '.join(RESTART_POLICIES)}, got {restart!r}")
    max_restarts = _integer(table.get("max_restarts", 3), "supervision.max_restarts")
    if max_restarts < 0:
        raise ScenarioError("supervision.max_restarts", f"must be >= 0, got {max_restarts}")
    window = _positive(_number(table.get("window", 60.0), "supervision.window"), "supervision.window")
    rejoin = _number(table.get("rejoin_within", 5.0), "supervision.rejoin_within")
    if rejoin < 0:
        raise ScenarioError("supervision.rejoin_within", f"must be >= 0 seconds, got {rejoin}")
    return Supervision(restart=restart, max_restarts=max_restarts, window=window, rejoin_within=rejoin)


def robot_by_id(robots, rid: str) -> RobotConfig:
    return next(r for r in robots if r.id == rid)


# ---------------------------------------------------------------- files and overrides
def parse_override(text: str) -> tuple[list[str], Any]:
    """'section.key=value' -> (['section', 'key'], value); value is TOML (a bare word is a string)."""
    path, sep, value_text = text.partition("=")
    if not sep or not path.strip():
        raise ScenarioError(text, "an override reads section.key=value")
    try:
        value = tomllib.loads(f"v = {value_text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = value_text.strip()
    return [p for p in path.strip().split(".")], value


def apply_override(raw: dict, path: list[str], value: Any) -> None:
    field = ".".join(path)
    node: Any = raw
    parts = list(path)
    while len(parts) > 1:
        part = parts.pop(0)
        if node is raw and part == "robots":
            rid = parts.pop(0)
            matches = [r for r in raw.get("robots", []) if isinstance(r, dict) and r.get("id") == rid]
            if not matches:
                raise ScenarioError(field, f"no robot with id {rid!r}")
            node = matches[0]
            continue
        if not isinstance(node, dict):
            raise ScenarioError(field, "does not name a table")
        node = node.setdefault(part, {})
    if not isinstance(node, dict) or not parts:
        raise ScenarioError(field, "does not name a table key")
    node[parts[0]] = value


def dumps(raw: dict) -> str:
    """Raw scenario tables back to TOML (numbers, strings, lists and tables of them)."""
    def key(k):
        return k if NAME.match(str(k)) else json.dumps(str(k))

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{key(k)} = {value(x)}" for k, x in v.items()) + "}"
        return repr(v)

    lines = []
    sections = ("scenario", "defaults", "faults", "supervision", "placement")
    for section in sections:
        table = raw.get(section)
        if not isinstance(table, dict):
            continue
        plain = {k: v for k, v in table.items() if not isinstance(v, dict)}
        lines += [f"[{section}]", *(f"{key(k)} = {value(v)}" for k, v in plain.items()), ""]
        for name, sub in table.items():
            if isinstance(sub, dict):
                lines += [f"[{section}.{key(name)}]", *(f"{key(k)} = {value(v)}" for k, v in sub.items()), ""]
    for table_name in ("robots", "obstacles"):
        items = raw.get(table_name, [])
        for item in items if isinstance(items, list) else []:
            if isinstance(item, dict):
                lines += [f"[[{table_name}]]", *(f"{key(k)} = {value(v)}" for k, v in item.items()), ""]
    for name, v in raw.items():  # anything else (invalid, but kept so validation can name it)
        if name not in (*sections, "robots", "obstacles") or not isinstance(v, (dict, list)):
            lines.insert(0, f"{key(name)} = {value(v)}")
    return "\n".join(lines) + "\n"


SHIPPED = Path(__file__).resolve().parent / "scenarios"


def resolve(name_or_path: str | Path) -> Path:
    """A scenario file: the path itself if it exists, else the shipped scenario of that name
    (`fleet run paper-c-chain5`); raises ScenarioError."""
    path = Path(name_or_path)
    if path.exists():
        return path
    shipped = SHIPPED / f"{name_or_path}.toml"
    if shipped.exists():
        return shipped
    raise ScenarioError(str(name_or_path), "no such file, nor a shipped scenario of that name (see `fleet list`)")


def shipped() -> list[tuple[str, str]]:
    """(name, description) of every shipped scenario."""
    out = []
    for path in sorted(SHIPPED.glob("*.toml")):
        head = tomllib.loads(path.read_text()).get("scenario", {})
        out.append((path.stem, head.get("description", "")))
    return out


def load(path: str | Path, overrides: list[str] = ()) -> Scenario:
    """Read, override and validate a scenario file; raises ScenarioError."""
    return parse(load_raw(path, overrides))


def load_raw(path: str | Path, overrides: list[str] = ()) -> dict:
    """A scenario file's tables with the overrides applied, not yet validated; raises ScenarioError."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ScenarioError(str(path), "no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ScenarioError(str(path), f"not valid TOML: {error}") from None
    for text in overrides:
        apply_override(raw, *parse_override(text))
    return raw
