"""Every key expression of a run, in one place.

    fleet/<run>/world/pose/<robot>        world -> that robot      Pose: q_j(k) and its leader's q_i(k), once per step
    fleet/<run>/world/poses               world -> observers       Poses: every robot's q(k), once per step
    fleet/<run>/world/clock               world -> all             Clock: start, done, abort
    fleet/<run>/robot/<robot>/decision    robot -> world, its followers, observers
                                                                   Decision: u(k), plan u_hat(.; k+1) (step 2d), telemetry
    fleet/<run>/recorder/report           recorder -> launcher     RecordReport: what the recording holds and misses, at its close
    fleet/<run>/operator/change           operator -> world        a query: a change to make (protocol/scenario/changes.py); the
                                                                   world's reply says at which step, or why not
    fleet/<run>/alive/<role>/<id>/<instance>   liveliness tokens (role: world, robot, recorder)

    fleet/_hosts/<host>/request           launcher -> host daemon    sealed requests (launch/hosts/keys.py)
    fleet/_hosts/<host>/report            host daemon -> launcher    sealed replies and exit reports
    fleet/_hosts/<host>/alive/<instance>  liveliness token of host <host>'s daemon
    fleet/_hosts/launcher/<instance>      liveliness token of the launcher (a daemon stops its pieces without it)

`<run>` keeps runs that share a router apart (a run id never starts with "_"); `<instance>`
(host, pid and a random part per process) keeps a duplicate process from masking a dead one.

Messages per robot and step: the world puts 1 (its Pose) and 1/N (Poses); the robot receives
its Pose and its leader's Decision and puts 1 Decision, which the router delivers to the
world, the robot's followers, the recorder and the launcher.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "fleet"
NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")  # run ids, robot ids and instance ids: one key chunk
ROBOT_FAMILIES = ("decision",)
WORLD = "world"
RECORDER = "recorder"


def check_name(name: str, what: str) -> str:
    if not isinstance(name, str) or not NAME.match(name):
        raise ValueError(f"{what} {name!r} must be 1-64 characters of A-Z a-z 0-9 _ -")
    return name


_PARSED: dict[tuple[str, str], tuple] = {}


@dataclass(frozen=True)
class Keys:
    run: str

    def __post_init__(self):
        check_name(self.run, "run id")
        if self.run.startswith("_"):
            raise ValueError(f"run id {self.run!r} must not start with '_' (fleet/_hosts is the hosts' channel)")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run}"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    @property
    def clock(self) -> str:
        return f"{self.prefix}/world/clock"

    def pose(self, robot: str) -> str:
        return f"{self.prefix}/world/pose/{robot}"

    @property
    def poses(self) -> str:
        return f"{self.prefix}/world/poses"

    @property
    def operator_change(self) -> str:
        return f"{self.prefix}/operator/change"

    @property
    def record_report(self) -> str:
        return f"{self.prefix}/recorder/report"

    def decision(self, robot: str) -> str:
        return f"{self.prefix}/robot/{robot}/decision"

    @property
    def all_decisions(self) -> str:
        return f"{self.prefix}/robot/*/decision"

    def alive(self, role: str, ident: str, instance: str) -> str:
        return f"{self.prefix}/alive/{role}/{ident}/{instance}"

    def alive_role(self, role: str) -> str:
        return f"{self.prefix}/alive/{role}/**"

    @property
    def all_alive(self) -> str:
        return f"{self.prefix}/alive/**"

    def parse(self, key: str) -> tuple[str, str] | None:
        """(family, subject) of a data key of this run: ("pose", robot), ("poses", "world"),
        ("clock", "world"), ("decision", robot); None for anything else. (A process meets the
        same few keys over and over: the answers are kept.)"""
        known = _PARSED.get((self.run, key))
        if known is None:
            if len(_PARSED) > 100_000:  # keys of a flood of garbage: do not keep them all
                _PARSED.clear()
            known = _PARSED[(self.run, key)] = (self._parse(key),)
        return known[0]

    def _parse(self, key: str) -> tuple[str, str] | None:
        parts = key.split("/")
        if len(parts) < 4 or parts[0] != ROOT or parts[1] != self.run:
            return None
        rest = parts[2:]
        if rest == ["world", "clock"]:
            return "clock", WORLD
        if rest == ["world", "poses"]:
            return "poses", WORLD
        if rest == ["recorder", "report"]:
            return "record", RECORDER
        if len(rest) == 3 and rest[:2] == ["world", "pose"] and NAME.match(rest[2]):
            return "pose", rest[2]
        if len(rest) == 3 and rest[0] == "robot" and rest[2] in ROBOT_FAMILIES and NAME.match(rest[1]):
            return rest[2], rest[1]
        return None

    def parse_alive(self, key: str) -> tuple[str, str, str] | None:
        """(role, id, instance) of a liveliness key of this run, or None."""
        parts = key.split("/")
        if len(parts) != 6 or parts[:3] != [ROOT, self.run, "alive"] or not all(NAME.match(p) for p in parts[3:]):
            return None
        return parts[3], parts[4], parts[5]


HOSTS = f"{ROOT}/_hosts"


@dataclass(frozen=True)
class HostKeys:
    """The channel between the launcher and one host's daemon."""

    host: str

    def __post_init__(self):
        check_name(self.host, "host name")

    @property
    def request(self) -> str:
        return f"{HOSTS}/{self.host}/request"

    @property
    def report(self) -> str:
        return f"{HOSTS}/{self.host}/report"

    def alive(self, instance: str) -> str:
        return f"{HOSTS}/{self.host}/alive/{instance}"

    @property
    def alive_any(self) -> str:
        return f"{HOSTS}/{self.host}/alive/*"

    @staticmethod
    def launcher(instance: str) -> str:
        return f"{HOSTS}/launcher/{instance}"

    LAUNCHER_ANY = f"{HOSTS}/launcher/*"


# ---------------------------------------------------------------- ROS 2 (world/ros2/: the ROS 2 plant)
@dataclass(frozen=True)
class Ros2Names:
    """The ROS 2 names of a ROS 2 plant ([plant] in a scenario): each robot's velocity command
    and odometry under its namespace (the robot's own topics, as TurtleBots, Clearpath robots and
    Gazebo's diff-drive plugin name them), and the fleet's own topics for RViz and monitoring,
    under `fleet_namespace`, in the fixed frame `frame`:

        <namespace>/cmd_vel               bridge -> robot     geometry_msgs/Twist or TwistStamped
        <namespace>/odom                  robot -> bridge     nav_msgs/Odometry
        <fleet>/plan/<robot>              bridge -> RViz      nav_msgs/Path: the robot's predicted plan
        <fleet>/markers                   bridge -> RViz      visualization_msgs/MarkerArray: robots, slots, safety rings
        <fleet>/status                    bridge -> monitors  std_msgs/String: JSON, each robot's mode and errors, per step
        <fleet>/events                    bridge -> monitors  std_msgs/String: JSON, one per event (time-out, bad odometry)
    """

    namespace: str = "/robot{robot}"  # "{robot}" becomes the robot's id (a ROS 2 name cannot start with a digit)
    cmd_vel: str = "cmd_vel"
    odom: str = "odom"
    fleet_namespace: str = "/fleet"

    def robot_namespace(self, robot: str, own: str | None = None) -> str:
        return own if own is not None else self.namespace.format(robot=robot)

    def cmd_topic(self, namespace: str) -> str:
        return f"{namespace.rstrip('/')}/{self.cmd_vel}"

    def odom_topic(self, namespace: str) -> str:
        return f"{namespace.rstrip('/')}/{self.odom}"

    def plan_topic(self, robot: str) -> str:
        return f"{self.fleet_namespace}/plan/robot{robot}"

    @property
    def markers_topic(self) -> str:
        return f"{self.fleet_namespace}/markers"

    @property
    def status_topic(self) -> str:
        return f"{self.fleet_namespace}/status"

    @property
    def events_topic(self) -> str:
        return f"{self.fleet_namespace}/events"
