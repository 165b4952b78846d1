"""The bridge's gate on odometry, and the conversions between a robot's odometry frame (SI) and
the fleet's frame (scenario units). Pure code, no rclpy: the bridge calls it from its
odometry callback, the tests call it directly.

An odometry message reaches the fleet only if it is
  finite:    position and orientation finite, the quaternion not zero   (else "odom_nonfinite")
  in frame:  header.frame_id is the robot's odometry frame               (else "odom_frame")
  newer:     its header stamp is later than the last accepted one's      (else "odom_old": a replay, out of order)
  fresh:     it did not wait in transit: its (receipt - stamp) exceeds the smallest seen by at most
             odom_timeout (the two clocks' offset cancels: only a change of it counts) (else "odom_stale")
  possible:  it moved at most jump x (top speed, top |w|) x the time since the last accepted one,
             plus jump_slack (length) and ANGLE_SLACK (heading)                  (else "odom_jump")
A robot's latest accepted odometry older than odom_timeout at a step is stale too: the world
then sends no Pose of it and commands it zero (world/process.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

REASONS = ("odom_nonfinite", "odom_frame", "odom_old", "odom_stale", "odom_jump")
ANGLE_SLACK = 0.05  # rad, the heading's slack beside jump_slack


def yaw(qx: float, qy: float, qz: float, qw: float) -> float:
    """The heading of a quaternion (rotation about z of its projection)."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def quaternion(theta: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by theta about z."""
    return 0.0, 0.0, math.sin(theta / 2.0), math.cos(theta / 2.0)


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class Frames:
    """A robot's odometry frame in the fleet's frame: origin (x, y in m, theta) in `frame`, and
    `scale` metres per scenario unit of length."""

    origin: tuple[float, float, float]
    scale: float

    def to_fleet(self, x: float, y: float, theta: float) -> tuple[float, float, float]:
        ox, oy, ot = self.origin
        c, s = math.cos(ot), math.sin(ot)
        return (ox + c * x - s * y) / self.scale, (oy + s * x + c * y) / self.scale, ot + theta

    def to_odom(self, x: float, y: float, theta: float) -> tuple[float, float, float]:
        """A fleet pose (scenario units) in the odometry frame (m)."""
        ox, oy, ot = self.origin
        dx, dy = x * self.scale - ox, y * self.scale - oy
        c, s = math.cos(ot), math.sin(ot)
        return c * dx + s * dy, -s * dx + c * dy, theta - ot


class OdomGate:
    """One robot's odometry: offer() each message; `pose` is the last accepted one in the fleet's
    frame, its heading unwrapped (continuous across +-pi, as the simulated world's), and
    `received` its receipt time (s, the bridge's monotonic clock)."""

    def __init__(self, *, frame: str, frames: Frames, top_speed: float, top_turn: float, jump: float, slack: float,
                 timeout: float):
        self.frame, self.frames = frame, frames
        self.top_speed, self.top_turn, self.jump, self.slack, self.timeout = top_speed, top_turn, jump, slack, timeout
        self.pose: tuple[float, float, float] | None = None
        self.received: float | None = None
        self.stamp: float | None = None
        self.velocity: tuple[float, float] = (0.0, 0.0)  # the odometry's twist (m/s, rad/s), as reported
        self._floor: float | None = None  # the smallest receipt - stamp seen

    def offer(self, *, frame_id: str, stamp: float, x: float, y: float, orientation: tuple[float, float, float, float],
              received: float, received_wall: float, twist: tuple[float, float] = (0.0, 0.0)) -> str | None:
        """None if accepted, else the reason of REASONS. `stamp`: the header's, s (0: unstamped);
        `received_wall`: receipt on the wall clock (to compare with the stamp), `received`: monotonic."""
        if not all(math.isfinite(v) for v in (x, y, *orientation, stamp, *twist)) or not any(orientation):
            return "odom_nonfinite"
        if frame_id != self.frame:
            return "odom_frame"
        if stamp > 0.0:
            if self.stamp is not None and stamp <= self.stamp:
                return "odom_old"
            transit = received_wall - stamp
            self._floor = transit if self._floor is None else min(self._floor, transit)
            if transit - self._floor > self.timeout:
                return "odom_stale"
        heading = yaw(*orientation)
        pose = self.frames.to_fleet(x, y, heading)
        if self.pose is not None:
            elapsed = received - self.received
            reach = self.jump * self.top_speed * elapsed + self.slack
            turn = self.jump * self.top_turn * elapsed + ANGLE_SLACK
            if math.hypot(pose[0] - self.pose[0], pose[1] - self.pose[1]) > reach or abs(wrap(pose[2] - self.pose[2])) > turn:
                return "odom_jump"
            pose = (pose[0], pose[1], self.pose[2] + wrap(pose[2] - self.pose[2]))  # unwrapped
        self.pose, self.received, self.stamp, self.velocity = pose, received, (stamp if stamp > 0.0 else self.stamp), twist
        return None

    def fresh(self, now: float) -> bool:
        return self.received is not None and now - self.received <= self.timeout
