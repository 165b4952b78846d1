"""What a scenario is, once read: frozen dataclasses and the questions the fleet asks of them
(protocol/scenario/parse.py reads and validates the TOML into them)."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

from agents.avoidance import AvoidParams, in_range
from agents.formation import FormationGraph, SetPoint
from agents.mpc import MPCParams
from agents.robust import RobustParams
from agents.sbc import SBCParams
from agents.script import Segment
from agents.tracking import TrackingParams
from agents.types import InputBounds
from agents.waypoints import Route
from protocol.keys import Ros2Names


@dataclass(frozen=True)
class RobotConfig:
    id: str
    pose: tuple[float, float, float]
    controller: str
    leader: str | None
    setpoint: SetPoint | None
    script: tuple[Segment, ...]
    limits: InputBounds | None
    mpc: MPCParams | None
    terminal: str | None  # terminal law of a dual-mode robot
    robust: RobustParams | None
    sbc: SBCParams | None
    tracking: TrackingParams | None = None
    safety_radius: float = 3.0  # the robot's safety circle (two robots keep the sum of theirs apart)
    route: Route | None = None  # a waypoint root's path (controller "waypoints")
    spare: bool = False  # outside the formation, trailing its leader, until it takes a lost robot's slot
    start_step: int = 0  # the step its script's time 0 is, or its route starts from its pose at (a route changed mid-run)

    @property
    def avoid(self) -> AvoidParams | None:
        """Collision avoidance of this robot's MPC ([safety] avoid = true); None: it avoids nothing."""
        return None if self.mpc is None else self.mpc.avoid


SAFETY_RADIUS = 3.0  # default: the size robots are drawn at (world/recording/writer.py); the paper gives no units


@dataclass(frozen=True)
class Obstacle:
    """A static circular obstacle: robots keep their safety radius plus `radius` from `center`."""

    center: tuple[float, float]
    radius: float


# the links of the control loop a fault can be injected on: "pose" (world -> robot), "plan" (a
# leader's decisions as its followers receive them), "cmd" (decisions as the world receives them)
LINK_FAMILIES = ("pose", "plan", "cmd")
RESTART_POLICIES = ("never", "on-failure")
ON_LOST = ("hold", "reparent")


@dataclass(frozen=True)
class Link:
    """Fault injection on one link family: each message is dropped with probability `drop`,
    else delivered `delay` seconds late (applied by the receiver, seeded)."""

    drop: float = 0.0
    delay: float = 0.0


@dataclass(frozen=True)
class Stall:
    """A test double: robot `robot` sleeps `seconds` inside its step `step`."""

    robot: str
    step: int
    seconds: float


@dataclass(frozen=True)
class Faults:
    seed: int = 0
    links: tuple[tuple[str, Link], ...] = ()  # (family, Link)
    stalls: tuple[Stall, ...] = ()
    ignore_stop: tuple[str, ...] = ()  # test double: these robots' processes (or "router") ignore SIGINT and SIGTERM and never exit
    clock_offsets: tuple[tuple[str, float], ...] = ()  # test double: (piece, s) this piece's stamps are off by (a host's clock)

    def clock_offset(self, piece: str) -> float:
        return dict(self.clock_offsets).get(piece, 0.0)

    def link(self, family: str) -> Link | None:
        return dict(self.links).get(family)


@dataclass(frozen=True)
class Supervision:
    restart: str = "never"  # or "on-failure": relaunch an agent that dies
    max_restarts: int = 3  # at most this many restarts ...
    window: float = 60.0  # ... within this many seconds, then give up and report
    rejoin_within: float = 5.0  # s: real time, how long an agent that lost sight of the world waits for it to come back
    # a robot gone for rejoin_within (real time): "hold" (its followers hold its last plans, degraded) or
    # "reparent" (the world repairs the formation round it: world/repair.py)
    on_lost: str = "hold"


@dataclass(frozen=True)
class RecordingConfig:
    """[recording]: the run's Rerun recording. part_minutes: a new file every this many minutes of
    sim time (run.rrd, then run.part1.rrd, ...; 0: one file). Each part opens on its own and all
    of them open as one recording (one recording id). Why: the rerun SDK keeps an index of every
    chunk written to a file until the file is closed (for its footer), so a recorder's memory
    grows with the length of its file, and only a new file returns it (docs/recording.md)."""

    part_minutes: float = 30.0

    def part_steps(self, dt: float) -> int | None:
        """Steps per part, or None for one file."""
        return None if self.part_minutes == 0 else max(1, round(self.part_minutes * 60.0 / dt))


PLANT_KINDS = ("simulated", "ros2")
TWISTS = ("Twist", "TwistStamped")


@dataclass(frozen=True)
class PlantRobot:
    """One robot of a ROS 2 plant: its namespace, the frame its odometry is in (header.frame_id),
    and that frame's pose in the fleet's frame (x, y in m, theta in rad; (0, 0, 0): the same
    frame, as for simulated robots or robots localised in one map; a robot whose odometry
    starts at zero where it stands has its start pose here)."""

    namespace: str
    odom_frame: str
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SimulatedRobot:
    """What `fleet ros2-sim` adds to the unicycle (1) of each robot it simulates: Gaussian noise
    on the odometry's position (std, m) and heading (rad), the odometry's latency (s), a
    first-order actuator lag (time constant, s; 0: none), its odometry rate (Hz), and its own
    command time-out (s, as a robot's base controller has: no cmd_vel for that long, it stops)."""

    noise: float = 0.0
    heading_noise: float = 0.0
    latency: float = 0.0
    lag: float = 0.0
    rate: float = 50.0
    cmd_timeout: float = 0.5
    seed: int = 0


@dataclass(frozen=True)
class Plant:
    """What the robots are. "simulated" (default): the world process integrates (1). "ros2": the
    world process is a bridge to ROS 2 robots (world/ros2/): their poses from odometry, their
    inputs as velocity commands; real time only.
    scale: metres per scenario unit of length (speeds are scaled alike, angles and w are not);
    cmd_timeout: s a robot's agent may be silent before the bridge commands it zero;
    odom_timeout: s after which a robot's odometry is stale; jump: odometry that moved further
    than `jump` times the robot's top speed times the time since the last accepted one (plus
    jump_slack, scenario units) is rejected."""

    kind: str = "simulated"
    frame: str = "odom"
    scale: float = 1.0
    twist: str = "Twist"
    cmd_timeout: float = 0.5
    odom_timeout: float = 0.5
    jump: float = 2.0
    jump_slack: float = 0.05
    names: Ros2Names = Ros2Names()
    robots: tuple[tuple[str, PlantRobot], ...] = ()
    sim: SimulatedRobot = SimulatedRobot()

    @property
    def ros2(self) -> bool:
        return self.kind == "ros2"

    def robot(self, robot_id: str) -> PlantRobot:
        return dict(self.robots).get(robot_id) or PlantRobot(namespace=self.names.robot_namespace(robot_id), odom_frame=self.frame)


LEAD_STEPS = 3  # see Scenario.sensing_reach
PIECES = ("world", "recorder")  # what a placement may name besides robot ids


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    dt: float
    duration: float
    robots: tuple[RobotConfig, ...]
    graph: FormationGraph
    faults: Faults = Faults()
    supervision: Supervision = Supervision()
    recording: RecordingConfig = RecordingConfig()
    placement: tuple[tuple[str, tuple[str, ...]], ...] = ()  # (host, pieces): where `fleet run` starts them
    obstacles: tuple[Obstacle, ...] = ()
    plant: Plant = Plant()
    changes: tuple = ()  # [[change]]: timed changes (protocol/scenario/changes.py), in the order of their steps
    raw: dict | None = field(default=None, compare=False, repr=False)  # the tables it was parsed from (a change edits them)

    def host_of(self, piece: str) -> str | None:
        """The host a piece (a robot id, "world" or "recorder") is placed on; None: the launcher's."""
        return next((host for host, pieces in self.placement if piece in pieces), None)

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))

    def robot(self, robot_id: str) -> RobotConfig:
        return next(r for r in self.robots if r.id == robot_id)

    def plan_length(self, robot_id: str) -> int:
        """H of the plans robot_id transmits: its own H for an MPC robot, else the longest H among
        its followers (1 if it has none)."""
        robot = self.robot(robot_id)
        if robot.mpc is not None:
            return robot.mpc.horizon
        needs = [self.robot(f).mpc.horizon for f in self.graph.followers_of(robot_id) if self.robot(f).mpc]
        return max(needs, default=1)

    def gives_way_to(self, robot_id: str) -> tuple[str, ...]:
        """The robots ranked before robot_id: it avoids their predicted paths (their transmitted
        plans rolled out); the robots ranked after it it avoids only as they stand (their
        measured pose, no plan), because they give way to it (or not at all: ignored_by). Rank:
        formation by formation in the order of their roots in [[robots]], within one by depth
        in the formation graph (root first), then the order of [[robots]]; with one formation,
        depth then order. So when formations meet, the later one gives way to the whole earlier
        one: ranked by depth across formations, the earlier formation's followers gave way to
        the later one's root, which swerved round the earlier root into their path (fleet
        encounters, crossing-formations with prioritised: 8 of 200 encounters with a pair under
        the safety distance by depth, 3 by formation). Why a rank: when two robots avoid each other's
        last plans, both swerve at once and neither prediction holds (two leaders reaching a
        crossing together swerve alike and still meet: measured 4.50 apart with a safety
        distance of 6); when only the later-ranked one plans round the other's path, the path
        it avoids is the one that robot drives (prioritised planning), and the earlier-ranked
        one still does not run into a robot in its way."""
        return self._ranked[: self._ranked.index(robot_id)]

    def ignored_by(self, robot_id: str) -> frozenset[str]:
        """The robots robot_id does not avoid at all: with [safety] prioritised = true, the robots
        ranked after it that avoid (they give way to it: prioritised planning, pure); otherwise
        none (it avoids them as they stand). Why a choice: when formations meet at speed, the
        earlier-ranked robot swerving round a later-ranked one that it sees standing still
        spoils the path the later one planned round it (fleet encounters on crossing-formations,
        200 encounters at 0-180 degrees, ranked by formation: a pair under the safety distance
        in 133 trials with "as they stand", 3 with prioritised); forming up from scattered starts at low speed,
        the mutual caution helps (wedge7-scattered: 0 pairs under it as they stand, 2 with
        prioritised). docs/avoidance.md."""
        return self._ignored[robot_id]

    @functools.cached_property
    def _ignored(self) -> dict[str, frozenset[str]]:
        """ignored_by, once per scenario (the in-process runner asks every step for every robot)."""
        out = {}
        for n, rid in enumerate(self._ranked):
            avoid = self.robot(rid).avoid
            out[rid] = frozenset() if avoid is None or not avoid.prioritised else frozenset(
                other for other in self._ranked[n + 1:] if self.robot(other).avoid is not None)
        return out

    def relying_on(self, robot_id: str) -> frozenset[str]:
        """The robots that avoid robot_id's predicted path (robot_id ranks before them), of its own
        formation or another: they predict it by the plan it sent, one step old. Its own
        formation's count as much as the others' (random obstacle fields, seed 2, field 69: robot
        3 sent a plan that stood and drove at 32, and robot 5, planning round it, came 2.19 from it)."""
        return self._relying[robot_id]

    def relied_on(self, robot_id: str, position, poses: dict) -> bool:
        """Whether one of `relying_on(robot_id)` is within robot_id's sensing range of `position`
        (poses: id -> pose of the robots measured; the in-process runner and the agent alike)."""
        avoid, relying = self.robot(robot_id).avoid, self._relying[robot_id]
        if avoid is None or not relying:
            return False
        return bool(in_range(position, {n: q for n, q in poses.items() if n in relying}, avoid.range))

    @functools.cached_property
    def _relying(self) -> dict[str, frozenset[str]]:
        out = {r.id: set() for r in self.robots}
        for r in self.robots:
            if r.avoid is not None:
                for ahead in self.gives_way_to(r.id):
                    out[ahead].add(r.id)
        return {rid: frozenset(v) for rid, v in out.items()}

    def depth(self, robot_id: str) -> int:
        """robot_id's depth in its formation: a root 0, its followers 1, ..."""
        leader = self.robot(robot_id).leader
        return 0 if leader is None else 1 + self.depth(leader)

    def root_of(self, robot_id: str) -> str:
        """The root of robot_id's formation."""
        leader = self.robot(robot_id).leader
        return robot_id if leader is None else self.root_of(leader)

    @functools.cached_property
    def _ranked(self) -> tuple[str, ...]:
        order = {r.id: n for n, r in enumerate(self.robots)}
        return tuple(sorted(order, key=lambda rid: (order[self.root_of(rid)], self.depth(rid), order[rid])))

    def sensing_reach(self, robot_id: str) -> float | None:
        """How far the world measures other robots for robot_id (its Pose's `measured`): the
        sensing range plus LEAD_STEPS steps of two robots closing at the fleet's top speed, so
        that its agent subscribes to a robot's plans before that robot comes within range.
        None: the robot avoids nothing (it is sent its leader's pose only)."""
        avoid = self.robot(robot_id).avoid
        if avoid is None:
            return None
        speeds = [max(abs(r.limits.v_min), abs(r.limits.v_max)) for r in self.robots if r.limits is not None]
        speeds += [abs(seg.v) for r in self.robots for seg in r.script] + [r.route.speed for r in self.robots if r.route]
        return avoid.range + LEAD_STEPS * 2 * max(speeds, default=0.0) * self.dt

    def slot_poses(self) -> dict[str, tuple[float, float, float]]:
        """Each robot's pose on the nominal start: roots as given, each follower at its set point
        F_ij^d behind its leader's slot, with its leader's heading (leaders first)."""
        poses: dict[str, tuple[float, float, float]] = {}
        order = list(self.graph.roots)
        for rid in order:
            order.extend(self.graph.followers_of(rid))
        for rid in order:
            robot = self.robot(rid)
            if robot.leader is None:
                poses[rid] = tuple(robot.pose)
                continue
            x, y, theta = poses[robot.leader]
            dx, dy = robot.setpoint.cartesian
            c, s = math.cos(theta), math.sin(theta)
            poses[rid] = (x + c * dx - s * dy, y + s * dx + c * dy, theta)
        return poses
