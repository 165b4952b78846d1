"""Ros2Plant: the world's plant for ROS 2 robots ([plant] kind = "ros2").

Each robot's odometry (nav_msgs/Odometry on <namespace>/odom) passes the gate of
world/ros2/odometry.py into the fleet's frame; the world publishes every step's Poses from the
latest accepted odometry (no Pose of a robot whose odometry is stale). Each robot's decision
is sent as its velocity command (geometry_msgs/Twist or TwistStamped on <namespace>/cmd_vel)
the moment the world receives it; at each step's end the robots whose command did not come
get their held command, or zero once their agent has been silent for plant.cmd_timeout (the
world decides: world/process.py), or zero when lost or stale. close() (the world ends, fails or
is stopped) commands every robot zero, three times, before the middleware goes down. A bridge
killed outright sends nothing: the robot's own command time-out must stop it (a base
controller's, e.g. diff_drive_controller's cmd_vel_timeout; `fleet ros2-sim` has one).

RViz: each robot's plan (its decision's u_hat(.; k+1) rolled out from its predicted next pose)
as a Path on <fleet>/plan/robot<id>, the robots, their slots and safety rings as one
MarkerArray on <fleet>/markers, and each step's modes and errors as JSON on <fleet>/status,
all in plant.frame, in metres. Events (time-outs, bad odometry) also go to <fleet>/events.

Why real time only: a ROS 2 robot moves on its own clock, and the world cannot hold it still
while it waits for the slowest agent (lockstep). A simulator that ran on ROS 2's /clock could be
stepped, but then nothing of the boundary (latency, stale odometry) would be exercised.
"""

from __future__ import annotations

import collections
import json
import math
import time

import numpy as np
from geometry_msgs.msg import Twist, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from std_msgs.msg import String

from protocol.scenario.ranges import top_speed
from world.model import rollout_poses
from world.ros2 import rviz
from world.ros2.node import Ros, take_all
from world.ros2.odometry import REASONS, Frames, OdomGate

ODOM_DEPTH = 50  # odometry messages kept per robot between two reads (one step): 500 Hz at dt = 0.1
ZERO_REPEATS = 3  # zero commands sent at close, 20 ms apart (a reliable publisher; one could be lost on a best-effort link)
FIRST_EVENTS = 3  # of each reason and robot, said as an event; the rest are counted


def _unused(message) -> None:
    """The subscriptions are read by polling (world/ros2/node.py: take_all), never by callback."""


class Ros2Plant:
    realtime_only = True
    forwards = True  # a decision goes out as a velocity command when it arrives

    def __init__(self, scenario, log):
        self.scenario, self.log = scenario, log
        self.plant = plant = scenario.plant
        self.hold_s = plant.cmd_timeout
        self.ids = [r.id for r in scenario.robots]
        self.dt = scenario.dt
        self._events: collections.deque[str] = collections.deque()
        self._rejected = {reason: 0 for reason in REASONS}
        self._said: dict[tuple[str, str], int] = {}
        self.stale_steps = {rid: 0 for rid in self.ids}
        self._stale: set[str] = set()
        self.gates = {}
        for r in scenario.robots:
            turns = [abs(s.w) for s in r.script] + ([abs(r.limits.w_min), abs(r.limits.w_max)] if r.limits else [])
            own = plant.robot(r.id)
            self.gates[r.id] = OdomGate(frame=own.odom_frame, frames=Frames(own.origin, plant.scale), top_speed=top_speed(r),
                                        top_turn=max(turns, default=0.0), jump=plant.jump, slack=plant.jump_slack,
                                        timeout=plant.odom_timeout)
        # for RViz, per robot: its leader's index and its set point, or None (a root)
        self._slots = [None if r.leader is None else (self.ids.index(r.leader), r.setpoint.cartesian) for r in scenario.robots]
        self._radii = [r.safety_radius * plant.scale for r in scenario.robots]
        self.poses = np.array([r.pose for r in scenario.robots], dtype=np.float64)  # the last accepted, fleet frame
        self.decisions: dict[str, object] = {}
        self._sent = np.zeros(len(self.ids), dtype=bool)  # a command went out during the current step
        self.latency_ns: list[int] = []  # Zenoh receipt of a decision -> its velocity command published
        self.commands = 0
        self.closed = False
        self._open_ros()

    # ------------------------------------------------------------ ROS 2
    def _open_ros(self) -> None:
        plant, names = self.plant, self.plant.names
        self.ros = Ros()
        self.node = self.ros.node("fleet_bridge")
        self.stamped = plant.twist == "TwistStamped"
        kind = TwistStamped if self.stamped else Twist
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._cmd_pub, self._plan_pub, self._odom_sub = [], [], []
        odometry = QoSProfile(depth=ODOM_DEPTH, reliability=qos_profile_sensor_data.reliability)  # best effort: takes either
        for rid in self.ids:
            namespace = plant.robot(rid).namespace
            self._cmd_pub.append(self.node.create_publisher(kind, names.cmd_topic(namespace), reliable))
            self._odom_sub.append(self.node.create_subscription(Odometry, names.odom_topic(namespace), _unused, odometry))
            self._plan_pub.append(self.node.create_publisher(rviz.Path, names.plan_topic(rid), reliable))
        self._markers_pub = self.node.create_publisher(rviz.MarkerArray, names.markers_topic, reliable)
        self._status_pub = self.node.create_publisher(String, names.status_topic, reliable)
        self._events_pub = self.node.create_publisher(String, names.events_topic, QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))

    def _read_odometry(self) -> None:
        """Every odometry message that came in since the last call, through each robot's gate, in order."""
        mono_minus_wall = time.monotonic() - time.time()
        for rid, subscription in zip(self.ids, self._odom_sub):
            gate = self.gates[rid]
            for message, received_ns in take_all(subscription):
                wall = received_ns * 1e-9
                p, q = message.pose.pose.position, message.pose.pose.orientation
                stamp = message.header.stamp.sec + message.header.stamp.nanosec * 1e-9
                reason = gate.offer(frame_id=message.header.frame_id, stamp=stamp, x=p.x, y=p.y, orientation=(q.x, q.y, q.z, q.w),
                                    received=wall + mono_minus_wall, received_wall=wall,
                                    twist=(message.twist.twist.linear.x, message.twist.twist.angular.z))
                if reason is not None:
                    self._reject(rid, reason, message.header.frame_id)

    def _reject(self, rid: str, reason: str, frame_id: str) -> None:
        """A bad odometry message: counted; the first few per robot and reason said."""
        self._rejected[reason] += 1
        said = self._said[(rid, reason)] = self._said.get((rid, reason), 0) + 1
        if said <= FIRST_EVENTS:
            detail = {"odom_frame": f" (frame {frame_id!r}, expected {self.gates[rid].frame!r})"}.get(reason, "")
            self._events.append(f"robot {rid}: odometry rejected, {reason}{detail}" + (" (further ones counted)" if said == FIRST_EVENTS else ""))

    def _twist(self, v: float, w: float):
        message = TwistStamped() if self.stamped else Twist()
        twist = message.twist if self.stamped else message
        if self.stamped:
            message.header.stamp = self.node.get_clock().now().to_msg()
            message.header.frame_id = "base_link"
        twist.linear.x, twist.angular.z = float(v) * self.plant.scale, float(w)
        return message

    def _send(self, n: int, u) -> None:
        self._cmd_pub[n].publish(self._twist(u[0], u[1]))
        self.commands += 1

    # ------------------------------------------------------------ the plant's interface (world/plant.py)
    def wait_ready(self, timeout: float) -> None:
        """Until every robot's odometry is in and fresh; meanwhile every robot is commanded zero."""
        deadline = time.monotonic() + timeout
        while True:
            self._read_odometry()
            now = time.monotonic()
            waiting = [rid for rid in self.ids if not self.gates[rid].fresh(now)]
            if not waiting:
                break
            if now > deadline:
                topics = ", ".join(self.plant.names.odom_topic(self.plant.robot(rid).namespace) for rid in waiting)
                raise TimeoutError(f"no odometry within {timeout:.0f} s from robots {waiting} ({topics})")
            for n in range(len(self.ids)):
                self._send(n, (0.0, 0.0))
            time.sleep(0.1)
        self.log.info("odometry of all %d robots is in", len(self.ids))

    def measure(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        self._read_odometry()
        now = time.monotonic()
        fresh = np.zeros(len(self.ids), dtype=bool)
        for n, rid in enumerate(self.ids):
            gate = self.gates[rid]
            if gate.pose is not None:
                self.poses[n] = gate.pose
            fresh[n] = gate.fresh(now)
        for n, rid in enumerate(self.ids):
            if not fresh[n]:
                self.stale_steps[rid] += 1
                if rid not in self._stale:
                    self._stale.add(rid)
                    age = "none yet" if self.gates[rid].received is None else f"the last {now - self.gates[rid].received:.2f} s ago"
                    self._events.append(f"robot {rid}: odometry stale ({age}): no pose sent, commanded zero")
            elif rid in self._stale:
                self._stale.discard(rid)
                self._events.append(f"robot {rid}: odometry fresh again")
        self._sent[:] = False
        return self.poses.copy(), fresh

    def command(self, n: int, u: np.ndarray, received_ns: int) -> None:
        self._send(n, u)
        self._sent[n] = True
        self.latency_ns.append(time.time_ns() - received_ns)

    def apply(self, k: int, inputs: np.ndarray) -> None:
        """The step's end: robots whose command did not come get what the world decided (held or zero)."""
        for n in np.flatnonzero(~self._sent):
            self._send(int(n), inputs[n])
        self._show(k, inputs)

    def observe(self, k: int, decision) -> None:
        self.decisions[decision.sender] = decision

    def drain_events(self) -> list[str]:
        out = []
        while self._events:
            out.append(self._events.popleft())
        return out

    def say(self, detail: str) -> None:
        self._events_pub.publish(String(data=json.dumps({"event": detail})))

    def counts(self) -> dict[str, int]:
        counts = {reason: n for reason, n in self._rejected.items() if n}
        if stale := sum(self.stale_steps.values()):
            counts["stale_steps"] = stale
        return counts

    def report(self) -> dict:
        latency = np.array(self.latency_ns, dtype=np.float64) / 1e6
        return {"kind": "ros2", "commands": self.commands, "events": self.counts(), "stale_steps": self.stale_steps,
                "forward_ms": None if not len(latency) else {"median": float(np.median(latency)), "p99": float(np.percentile(latency, 99)),
                                                             "max": float(latency.max()), "n": int(len(latency))}}

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            for _ in range(ZERO_REPEATS):
                for n in range(len(self.ids)):
                    self._send(n, (0.0, 0.0))
                time.sleep(0.02)
            self.log.info("every robot commanded zero")
        finally:
            self.ros.close()

    # ------------------------------------------------------------ RViz and status
    def _show(self, k: int, inputs: np.ndarray) -> None:
        frame, scale, stamp = self.plant.frame, self.plant.scale, self.node.get_clock().now().to_msg()
        poses = self.poses
        robots, status = [], {}
        for n, rid in enumerate(self.ids):
            decision = self.decisions.get(rid)
            if decision is not None and decision.k == k:
                rolled = rollout_poses(poses[n], np.vstack([inputs[n], decision.plan]), self.dt)
                self._plan_pub[n].publish(rviz.path(frame, stamp, [(x * scale, y * scale, t) for x, y, t in rolled]))
            slot = None
            if self._slots[n] is not None:
                leader, (dx, dy) = self._slots[n]
                lx, ly, lt = poses[leader]
                slot = ((lx + math.cos(lt) * dx - math.sin(lt) * dy) * scale, (ly + math.sin(lt) * dx + math.cos(lt) * dy) * scale)
            x, y, theta = poses[n]
            robots.append((n, rid, (x * scale, y * scale, theta), self._radii[n], slot))
            status[rid] = {"mode": None if decision is None else decision.mode,
                           "leader": None if self._slots[n] is None else self.ids[self._slots[n][0]],
                           "errors": None if decision is None else decision.errors, "cmd": [float(inputs[n, 0]) * scale, float(inputs[n, 1])],
                           "fresh": rid not in self._stale}
        self._markers_pub.publish(rviz.markers(frame, stamp, robots))
        self._status_pub.publish(String(data=json.dumps({"k": k, "t": k * self.dt, "robots": status})))
