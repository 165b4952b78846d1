"""[plant]: what the robots are (model.Plant). Left out: the world simulates them.

    [plant]
    kind = "ros2"                  # or "simulated" (the default)
    frame = "odom"                 # the fleet's fixed frame (RViz's), and every robot's odometry frame unless given
    scale = 1.0                    # metres per scenario unit of length
    twist = "Twist"                # or "TwistStamped"
    cmd_timeout = 0.5              # s
    odom_timeout = 0.5             # s
    jump = 2.0                     # x top speed x time since the last accepted odometry ...
    jump_slack = 0.05              # ... + this (scenario units)
    namespace = "/robot{robot}"    # each robot's namespace; cmd_vel, odom: its topics
    fleet_namespace = "/fleet"     # the bridge's own topics (RViz, status, events)
    [plant.robots.<id>]            # per robot: namespace, odom_frame, origin = [x, y, theta]
    [plant.sim]                    # fleet ros2-sim: noise, heading_noise, latency, lag, rate, cmd_timeout, seed
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any

from protocol.keys import Ros2Names
from protocol.scenario.fields import ScenarioError, as_integer, as_number, as_string, as_table, as_vector, check_keys, positive
from protocol.scenario.model import PLANT_KINDS, TWISTS, Plant, PlantRobot, SimulatedRobot

KEYS = ("kind", "frame", "scale", "twist", "cmd_timeout", "odom_timeout", "jump", "jump_slack", "namespace", "cmd_vel", "odom",
        "fleet_namespace", "robots", "sim")
ROBOT_KEYS = ("namespace", "odom_frame", "origin")
SIM_KEYS = tuple(f.name for f in dataclasses.fields(SimulatedRobot))
# a ROS 2 name: tokens of letters, digits and underscores, not starting with a digit
_NAME = re.compile(r"^/?([A-Za-z_][A-Za-z0-9_]*)(/[A-Za-z_][A-Za-z0-9_]*)*$")
_FRAME = re.compile(r"^[A-Za-z0-9_/.-]{1,128}$")


def ros_name(value: Any, field: str, *, absolute: bool = False) -> str:
    name = as_string(value, field)
    if not _NAME.match(name) or (absolute and not name.startswith("/")):
        raise ScenarioError(field, f"{name!r} is not a ROS 2 name{' starting with /' if absolute else ''} "
                                   "(tokens of A-Z a-z 0-9 _ joined by /, none starting with a digit)")
    return name


def frame_id(value: Any, field: str) -> str:
    frame = as_string(value, field)
    if not _FRAME.match(frame):
        raise ScenarioError(field, f"{frame!r} is not a frame id (1-128 of A-Z a-z 0-9 _ / . -)")
    return frame


def parse_plant(raw: Any, ids: list[str]) -> Plant:
    table = as_table(raw, "plant")
    check_keys(table, KEYS, "plant")
    kind = as_string(table.get("kind", "simulated"), "plant.kind")
    if kind not in PLANT_KINDS:
        raise ScenarioError("plant.kind", f"must be one of {', '.join(PLANT_KINDS)}, got {kind!r}")
    if kind == "simulated":
        if extra := sorted(set(table) - {"kind"}):
            raise ScenarioError(f"plant.{extra[0]}", 'only a ROS 2 plant (kind = "ros2") takes this key')
        return Plant()
    twist = as_string(table.get("twist", "Twist"), "plant.twist")
    if twist not in TWISTS:
        raise ScenarioError("plant.twist", f"must be one of {', '.join(TWISTS)}, got {twist!r}")
    template = as_string(table.get("namespace", Ros2Names.namespace), "plant.namespace")
    if "{robot}" not in template:
        raise ScenarioError("plant.namespace", f'must contain "{{robot}}" (each robot needs its own), got {template!r}')
    names = Ros2Names(namespace=template, cmd_vel=ros_name(table.get("cmd_vel", Ros2Names.cmd_vel), "plant.cmd_vel"),
                      odom=ros_name(table.get("odom", Ros2Names.odom), "plant.odom"),
                      fleet_namespace=ros_name(table.get("fleet_namespace", Ros2Names.fleet_namespace), "plant.fleet_namespace",
                                               absolute=True))
    frame = frame_id(table.get("frame", "odom"), "plant.frame")
    own = as_table(table.get("robots", {}), "plant.robots")
    robots = []
    for rid in ids:  # every robot's namespace, checked as a ROS 2 name
        spec = as_table(own.get(rid, {}), f"plant.robots.{rid}")
        check_keys(spec, ROBOT_KEYS, f"plant.robots.{rid}")
        where = f"plant.robots.{rid}.namespace" if "namespace" in spec else "plant.namespace"
        namespace = ros_name(spec.get("namespace", names.robot_namespace(rid)), where, absolute=True)
        origin = as_vector(spec.get("origin", [0.0, 0.0, 0.0]), f"plant.robots.{rid}.origin", 3)
        robots.append((rid, PlantRobot(namespace=namespace, odom_frame=frame_id(spec.get("odom_frame", frame), f"plant.robots.{rid}.odom_frame"),
                                       origin=origin)))
    if unknown := sorted(set(own) - set(ids)):
        raise ScenarioError(f"plant.robots.{unknown[0]}", "unknown robot")
    spaces = [p.namespace for _, p in robots]
    if len(set(spaces)) != len(spaces):
        raise ScenarioError("plant.namespace", f"two robots share a namespace: {sorted(s for s in spaces if spaces.count(s) > 1)[0]}")

    def number(key: str, default: float) -> float:
        return positive(as_number(table.get(key, default), f"plant.{key}"), f"plant.{key}")

    return Plant(kind=kind, frame=frame, scale=number("scale", 1.0), twist=twist, cmd_timeout=number("cmd_timeout", 0.5),
                 odom_timeout=number("odom_timeout", 0.5), jump=number("jump", 2.0), jump_slack=number("jump_slack", 0.05),
                 names=names, robots=tuple(robots), sim=_sim(table.get("sim", {})))


def _sim(raw: Any) -> SimulatedRobot:
    table = as_table(raw, "plant.sim")
    check_keys(table, SIM_KEYS, "plant.sim")
    values: dict[str, Any] = {}
    for key in SIM_KEYS:
        if key not in table:
            continue
        field = f"plant.sim.{key}"
        if key == "seed":
            values[key] = as_integer(table[key], field)
            continue
        value = as_number(table[key], field)
        if key in ("rate", "cmd_timeout"):
            positive(value, field)
        elif value < 0:
            raise ScenarioError(field, f"must be >= 0, got {value}")
        values[key] = value
    return SimulatedRobot(**values)
