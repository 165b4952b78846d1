"""One [[robots]] table into a RobotConfig: its controller, set point, script or route, and the
defaults' limits / mpc / robust / sbc / tracking / safety tables merged key by key with the robot's own."""

from __future__ import annotations

import dataclasses
import math
import sys
from typing import Any

from agents.avoidance import AvoidParams
from agents.formation import FormationError, SetPoint
from agents.invariance import terminal_set
from agents.mpc import MPCParams
from agents.robust import RobustParams
from agents.sbc import SBCParams
from agents.script import Segment
from agents.tracking import SlotTrackingLaw, TrackingParams
from agents.types import InputBounds
from agents.waypoints import Route
from protocol.keys import NAME
from protocol.scenario.fields import (
    MISSING,
    ScenarioError,
    as_integer,
    as_interval,
    as_number,
    as_string,
    as_table,
    as_vector,
    check_keys,
    describe,
    positive,
    require,
)
from protocol.scenario.model import SAFETY_RADIUS, RobotConfig

CONTROLLERS = ("script", "waypoints", "mpc", "dual-mode", "robust", "sbc", "tracking")
ROOT_CONTROLLERS = ("script", "waypoints")
TERMINAL_LAWS = ("robust", "sbc", "tracking")
LIMITS_KEYS = ("v", "w", "dv", "dw")
INVARIANCE_STEPS = 10  # default M of [mpc] invariance_steps (agents/mpc.py)
MPC_KEYS = ("H", "Q", "R", "r", "band", "penalty", "max_iter", "terminal", "invariance_steps")
ROBUST_KEYS = ("k1", "k2", "beta1", "boundary_layer", "v0")
SBC_KEYS = ("k1", "k2", "d")
TRACKING_KEYS = ("k", "d", "leader_v", "leader_w")
SAFETY_KEYS = ("radius", "avoid", "range", "margin", "penalty", "accept_short_range", "prioritised", "first_plans", "route_clearance",
               "brake", "compatible")
FIRST_PLANS = ("scripts", "estimated", "zeros")  # agents/first_plans.py
SECTION_KEYS = {"limits": LIMITS_KEYS, "mpc": MPC_KEYS, "robust": ROBUST_KEYS, "sbc": SBC_KEYS, "tracking": TRACKING_KEYS, "safety": SAFETY_KEYS}
ROBOT_KEYS = ("id", "pose", "controller", "leader", "setpoint", "polar_setpoint", "script", "waypoints", "speed", "gap",
               "limits", "mpc", "robust", "sbc", "tracking", "safety", "spare")
ROUTE_GAP = 10.0  # default gap of a waypoint root behind its virtual target


def merged(defaults: dict, robot: dict, section: str, rid_field: str) -> tuple[dict, dict[str, str]]:
    """defaults.<section> overridden key by key by robots[i].<section>; with each key's field name."""
    base = as_table(defaults.get(section, {}), f"defaults.{section}")
    own = as_table(robot.get(section, {}), f"{rid_field}.{section}")
    check_keys(base, SECTION_KEYS[section], f"defaults.{section}")
    check_keys(own, SECTION_KEYS[section], f"{rid_field}.{section}")
    merged = {**base, **own}
    names = {k: (f"{rid_field}.{section}.{k}" if k in own else f"defaults.{section}.{k}") for k in merged}
    return merged, names


def lookup(table: dict, names: dict[str, str], key: str, section_field: str, default: Any = MISSING) -> tuple[Any, str]:
    if key in table:
        return table[key], names[key]
    if default is MISSING:
        raise ScenarioError(f"{section_field}.{key}", "missing")
    return default, f"{section_field}.{key}"


def _limits(defaults: dict, robot: dict, where: str) -> InputBounds | None:
    table, names = merged(defaults, robot, "limits", where)
    if not table:
        return None
    v = as_interval(*lookup(table, names, "v", f"{where}.limits"))
    w = as_interval(*lookup(table, names, "w", f"{where}.limits"))
    rates = {}
    for key in ("dv", "dw"):
        value, name = lookup(table, names, key, f"{where}.limits", None)
        if value == float("inf"):  # no limit, as if the key were not there
            value = None
        rates[key] = None if value is None else positive(as_number(value, name), name)
    return InputBounds(v_min=v[0], v_max=v[1], w_min=w[0], w_max=w[1], **rates)


def _mpc(defaults: dict, robot: dict, where: str, *, dual: bool, limits: InputBounds | None) -> tuple[MPCParams, str | None]:
    table, names = merged(defaults, robot, "mpc", where)
    field = f"{where}.mpc"
    if limits is None:
        raise ScenarioError(f"{where}.limits", "an MPC robot needs the input set U (limits.v and limits.w)")
    value, name = lookup(table, names, "H", field)
    horizon = as_integer(value, name)
    if horizon < 1:
        raise ScenarioError(name, f"must be >= 1, got {horizon}")
    weights = {}
    for key, n in (("Q", 3), ("R", 2)):
        value, name = lookup(table, names, key, field)
        weights[key] = as_vector(value, name, n)
        if any(x <= 0 for x in weights[key]):
            raise ScenarioError(name, f"must be positive (a positive definite diagonal), got {list(weights[key])}")
    value, name = lookup(table, names, "max_iter", field, 30)
    max_iter = as_integer(value, name)
    if max_iter < 1:
        raise ScenarioError(name, f"must be >= 1, got {max_iter}")
    radius = band = penalty = None
    terminal = None
    invariance = 0
    if dual:
        value, name = lookup(table, names, "invariance_steps", field, INVARIANCE_STEPS)
        invariance = as_integer(value, name)
        if invariance < 0:
            raise ScenarioError(name, f"must be >= 0, got {invariance}")
        radius = positive(as_number(*lookup(table, names, "r", field)), names.get("r", f"{field}.r"))
        band = positive(as_number(*lookup(table, names, "band", field, 1.0)), names.get("band", f"{field}.band"))
        penalty = positive(as_number(*lookup(table, names, "penalty", field, 1e4)), names.get("penalty", f"{field}.penalty"))
        value, name = lookup(table, names, "terminal", field)
        terminal = as_string(value, name)
        if terminal not in TERMINAL_LAWS:
            raise ScenarioError(name, f"must be one of {', '.join(TERMINAL_LAWS)}, got {terminal!r}")
    params = MPCParams(
        horizon=horizon, Q=weights["Q"], R=weights["R"], bounds=limits, terminal_radius=radius,
        terminal_band=band if band is not None else 1.0,
        terminal_penalty=penalty if penalty is not None else 1e4, max_iter=max_iter, invariance_steps=invariance,
    )
    return params, terminal


def _robust(defaults: dict, robot: dict, where: str) -> RobustParams:
    table, names = merged(defaults, robot, "robust", where)
    field = f"{where}.robust"
    gains = {k: positive(as_number(*lookup(table, names, k, field)), names.get(k, f"{field}.{k}")) for k in ("k1", "k2", "beta1")}
    value, name = lookup(table, names, "boundary_layer", field)
    layer = as_vector(value, name, 2)
    if any(x <= 0 for x in layer):
        raise ScenarioError(name, f"must be positive, got {list(layer)}")
    v0 = as_number(*lookup(table, names, "v0", field, 0.0))
    return RobustParams(k1=gains["k1"], k2=gains["k2"], beta1=gains["beta1"], boundary_layer=layer, v0=v0)


def _sbc(defaults: dict, robot: dict, where: str) -> SBCParams:
    table, names = merged(defaults, robot, "sbc", where)
    field = f"{where}.sbc"
    values = {k: positive(as_number(*lookup(table, names, k, field)), names.get(k, f"{field}.{k}")) for k in SBC_KEYS}
    return SBCParams(**values)


def _tracking(defaults: dict, robot: dict, where: str, limits: InputBounds | None, setpoint: SetPoint | None) -> TrackingParams:
    table, names = merged(defaults, robot, "tracking", where)
    field = f"{where}.tracking"
    k = positive(as_number(*lookup(table, names, "k", field)), names.get("k", f"{field}.k"))
    d = lookup(table, names, "d", field, None)
    leader_v = lookup(table, names, "leader_v", field, None)
    leader_w = lookup(table, names, "leader_w", field, None)
    if leader_v[0] is not None:
        interval = as_interval(*leader_v)
        if limits is not None and not (limits.v_min <= interval[0] and interval[1] <= limits.v_max):
            raise ScenarioError(leader_v[1], f"{list(interval)} must lie inside limits.v")
        leader_v = (interval, leader_v[1])
    if d[0] is None and setpoint is not None and math.hypot(*setpoint.cartesian) == 0.0:
        raise ScenarioError(d[1], "missing: the slot is on its leader (l^d = 0), so the lever cannot default to l^d")
    return TrackingParams(k=k, d=None if d[0] is None else positive(as_number(*d), d[1]),
                          leader_v=leader_v[0], leader_w=None if leader_w[0] is None else positive(as_number(*leader_w), leader_w[1]))


def _terminal_set(mpc: MPCParams, tracking: TrackingParams, setpoint: SetPoint, dt: float, field: str) -> MPCParams:
    """The tracking law's X_f, computed (agents/invariance.py) into the MPC's terminal radius and shape."""
    law = SlotTrackingLaw(tracking, setpoint, dt=dt)
    found = terminal_set(law, mpc.bounds, tracking.leader_motion(mpc.bounds))
    if found.radius is None:
        raise ScenarioError(field, "no terminal set X_f is invariant under the tracking law with inputs in U "
                            + ("changing within limits.dv, dw " if mpc.bounds.rates is not None else "")
                            + "for this leader motion: narrow tracking.leader_v or leader_w, or lower tracking.k"
                            + (", or widen limits.dv, dw" if mpc.bounds.rates is not None else ""))
    # with rate limits X_f meets them too (agents/invariance.py (d)), and the MPC's last input meets them from the law's
    return dataclasses.replace(mpc, terminal_radius=found.radius, terminal_shape=found.shape,
                               terminal_rates=mpc.bounds.rates is not None)


def _script(value: Any, field: str, limits: InputBounds | None) -> tuple[Segment, ...]:
    if not isinstance(value, list) or not value:
        raise ScenarioError(field, f"must be a non-empty list of [v, w, duration], got {describe(value)}")
    segments = []
    for i, item in enumerate(value):
        v, w, duration = as_vector(item, f"{field}[{i}]", 3)
        positive(duration, f"{field}[{i}].duration")
        if limits is not None and not limits.contains([v, w]):
            raise ScenarioError(f"{field}[{i}]", f"(v, w) = ({v}, {w}) is outside the robot's limits")
        if segments and limits is not None and limits.rate_violations([[segments[-1].v, segments[-1].w], [v, w]]):
            raise ScenarioError(f"{field}[{i}]", f"(v, w) = ({v}, {w}) changes from the segment before by more than "
                                f"the robot's limits.dv / limits.dw allow in one step")
        segments.append(Segment(v=v, w=w, duration=duration))
    return tuple(segments)


def robot_config(raw: Any, index: int, defaults: dict, dt: float) -> RobotConfig:
    table = as_table(raw, f"robots[{index}]")
    # interned: msgpack interns every map key it decodes (the messages' maps are keyed by robot id);
    # with no interned id alive, each decoded key enters CPython's interned-string table and leaves
    # it when the message dies, and the table, which never shrinks, fills with the dead entries
    # until it resizes: a one-off +3.75 MB step ~5 min into an N = 32 recorder (docs/performance.md)
    rid = sys.intern(as_string(require(table, "id", f"robots[{index}].id"), f"robots[{index}].id"))
    if not NAME.match(rid):
        raise ScenarioError(f"robots[{index}].id", f"{rid!r} must be 1-64 characters of A-Z a-z 0-9 _ - (it names Zenoh keys)")
    where = f"robots.{rid}"
    check_keys(table, ROBOT_KEYS, where)
    pose = as_vector(require(table, "pose", f"{where}.pose"), f"{where}.pose", 3)
    controller = as_string(require(table, "controller", f"{where}.controller"), f"{where}.controller")
    if controller not in CONTROLLERS:
        raise ScenarioError(f"{where}.controller", f"must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    limits = _limits(defaults, table, where)
    leader = sys.intern(as_string(table["leader"], f"{where}.leader")) if "leader" in table else None

    setpoint = _setpoint(table, where)
    script, route = _script_or_route(table, where, controller=controller, leader=leader, setpoint=setpoint, limits=limits)

    mpc = terminal = None
    if controller in ("mpc", "dual-mode", "waypoints"):
        mpc, terminal = _mpc(defaults, table, where, dual=controller == "dual-mode", limits=limits)
    law = terminal if controller == "dual-mode" else controller
    robust = _robust(defaults, table, where) if law == "robust" else None
    sbc = _sbc(defaults, table, where) if law == "sbc" else None
    tracking = _tracking(defaults, table, where, limits, setpoint) if law == "tracking" else None
    if tracking is not None and controller == "dual-mode":
        field = merged(defaults, table, "tracking", where)[1].get("leader_w", f"{where}.tracking.leader_w")
        mpc = _terminal_set(mpc, tracking, setpoint, dt, field)
    safety, names = merged(defaults, table, "safety", where)
    radius, field = lookup(safety, names, "radius", f"{where}.safety", SAFETY_RADIUS)
    radius = positive(as_number(radius, field), field)
    avoid = _avoid(safety, names, f"{where}.safety", limits)
    if avoid is not None and mpc is not None:  # only an MPC can avoid; the others are avoided
        mpc = dataclasses.replace(mpc, avoid=avoid)
    if route is not None:
        route = dataclasses.replace(route, clearance=_route_clearance(safety, names, f"{where}.safety", radius, avoid))
    return RobotConfig(
        id=rid, pose=pose, controller=controller, leader=leader, setpoint=setpoint, script=script,
        limits=limits, mpc=mpc, terminal=terminal, robust=robust, sbc=sbc, tracking=tracking, safety_radius=radius, route=route,
        spare=_spare(table, where, leader),
    )


def _spare(table: dict, where: str, leader: str | None) -> bool:
    """spare = true: a follower outside the formation, which takes a lost robot's slot (on_lost = "reparent")."""
    spare = table.get("spare", False)
    if not isinstance(spare, bool):
        raise ScenarioError(f"{where}.spare", f"must be true or false, got {describe(spare)}")
    if spare and leader is None:
        raise ScenarioError(f"{where}.spare", "a root cannot be a spare (a spare follows, trailing, until it takes a slot)")
    return spare


def _setpoint(table: dict, where: str) -> SetPoint | None:
    """setpoint [dx, dy] or polar_setpoint [l, eta] (Definition 2.2), or None."""
    if "setpoint" in table and "polar_setpoint" in table:
        raise ScenarioError(f"{where}.polar_setpoint", "give either setpoint [dx, dy] or polar_setpoint [l, eta], not both")
    try:
        if "setpoint" in table:
            return SetPoint.from_cartesian(*as_vector(table["setpoint"], f"{where}.setpoint", 2), where=f"{where}.setpoint")
        if "polar_setpoint" in table:
            return SetPoint.from_polar(*as_vector(table["polar_setpoint"], f"{where}.polar_setpoint", 2), where=f"{where}.polar_setpoint")
    except FormationError as error:
        field, _, message = str(error).partition(": ")
        raise ScenarioError(field, message) from None
    return None


def _script_or_route(table: dict, where: str, *, controller: str, leader: str | None, setpoint: SetPoint | None,
                     limits: InputBounds | None) -> tuple[tuple[Segment, ...], Route | None]:
    """A root's script or route, after checking that roots have no leader and followers have a
    leader and a set point; ((), None) for a follower."""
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
    return script, route


def _avoid(safety: dict, names: dict[str, str], field: str, limits: InputBounds | None = None) -> AvoidParams | None:
    on, name = lookup(safety, names, "avoid", field, False)
    if not isinstance(on, bool):
        raise ScenarioError(name, f"must be true or false, got {describe(on)}")
    if not on:
        return None
    reach = positive(as_number(*lookup(safety, names, "range", field)), names.get("range", f"{field}.range"))
    margin = as_number(*lookup(safety, names, "margin", field, 1.0))
    if margin < 0:
        raise ScenarioError(names.get("margin", f"{field}.margin"), f"must be >= 0, got {margin}")
    penalty = positive(as_number(*lookup(safety, names, "penalty", field, 1e5)), names.get("penalty", f"{field}.penalty"))
    flags = {}
    for key, default in (("accept_short_range", False), ("prioritised", False), ("brake", True)):
        flags[key], flag_name = lookup(safety, names, key, field, default)
        if not isinstance(flags[key], bool):
            raise ScenarioError(flag_name, f"must be true or false, got {describe(flags[key])}")
    first_plans, first_name = lookup(safety, names, "first_plans", field, "scripts")
    if first_plans not in FIRST_PLANS:
        raise ScenarioError(first_name, f"must be one of {', '.join(map(repr, FIRST_PLANS))}, got {describe(first_plans)}")
    compatible, compatible_name = lookup(safety, names, "compatible", field, None)
    if compatible is None and limits is not None:  # a quarter of U's widths (docs/avoidance.md)
        compatible = [(limits.v_max - limits.v_min) / 4.0, (limits.w_max - limits.w_min) / 4.0]
    if compatible is False:  # off: a robot may depart from the plan it sent as far as U allows
        compatible = None
    elif compatible is not None:
        compatible = as_vector(compatible, compatible_name, 2)
        if any(not x > 0 for x in compatible):
            raise ScenarioError(compatible_name, f"must be positive, got {list(compatible)}")
        compatible = tuple(float(x) for x in compatible)
    return AvoidParams(range=reach, margin=margin, penalty=penalty, first_plans=first_plans, compatible=compatible, **flags)


def _route_clearance(safety: dict, names: dict[str, str], field: str, radius: float, avoid: AvoidParams | None) -> float:
    """How far a waypoint root's planned path keeps from the obstacles' edges (agents/routes.py);
    0: the waypoints as given. Default: with avoidance, twice what the distance constraints keep
    (the safety radius plus the margin), so that the constraints are not pinned along the way
    and a follower cutting a corner behind the root has room; without, 0."""
    default = 2.0 * (radius + avoid.margin) if avoid is not None else 0.0
    value, name = lookup(safety, names, "route_clearance", field, default)
    value = as_number(value, name)
    if value < 0:
        raise ScenarioError(name, f"must be >= 0, got {value}")
    return value


def _route(table: dict, where: str, limits: InputBounds | None) -> Route:
    raw = require(table, "waypoints", f"{where}.waypoints")
    if not isinstance(raw, list) or not raw:
        raise ScenarioError(f"{where}.waypoints", f"must be a non-empty list of [x, y], got {describe(raw)}")
    points = tuple(tuple(as_vector(p, f"{where}.waypoints[{i}]", 2)) for i, p in enumerate(raw))
    speed = positive(as_number(require(table, "speed", f"{where}.speed"), f"{where}.speed"), f"{where}.speed")
    if limits is not None and not limits.v_min <= speed <= limits.v_max:
        raise ScenarioError(f"{where}.speed", f"{speed} is outside the robot's limits.v [{limits.v_min}, {limits.v_max}]")
    gap = positive(as_number(table.get("gap", ROUTE_GAP), f"{where}.gap"), f"{where}.gap")
    return Route(waypoints=points, speed=speed, gap=gap)


