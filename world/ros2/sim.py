"""`fleet ros2-sim SCENARIO [--robot ID ...]`: simulated ROS 2 robots, for tests and the demo.

One rclpy node per robot, in the robot's namespace of the scenario's [plant] (all of them in
one process, moved by one loop): it takes geometry_msgs/Twist (or TwistStamped) on cmd_vel,
integrates the unicycle (1) at [plant.sim] rate, exactly (an arc per step), and publishes nav_msgs/Odometry on odom in the robot's
odometry frame (metres), with what a real robot adds, from [plant.sim]:
  lag          a first-order actuator: the body's (v, w) approaches the command with this time constant
  latency      odometry published this many seconds after it was measured (its stamp: when measured)
  noise, heading_noise   Gaussian noise on the reported position (m) and heading (rad), seeded per robot
  cmd_timeout  no command for this long: the robot stops (a base controller's cmd_vel time-out)
It starts at the scenario's pose of the robot. Nothing else: no collisions, no wheel slip.
"""

from __future__ import annotations

import collections
import math
import time

import numpy as np
from geometry_msgs.msg import Twist, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.qos import QoSProfile, ReliabilityPolicy

from world.ros2.node import Ros, take_all
from world.ros2.odometry import Frames, quaternion


class SimulatedRobot:
    def __init__(self, ros: Ros, scenario, robot_id: str, index: int):
        plant, sim = scenario.plant, scenario.plant.sim
        own = plant.robot(robot_id)
        self.sim, self.frame = sim, own.odom_frame
        self.child_frame = f"{own.namespace.strip('/')}/base_footprint"
        self.x, self.y, self.theta = Frames(own.origin, plant.scale).to_odom(*scenario.robot(robot_id).pose)
        self.v = self.w = 0.0  # the body's velocity
        self.command = (0.0, 0.0)
        self.commanded_at = -math.inf  # monotonic s
        self.commands = 0
        self.rng = np.random.default_rng([sim.seed, index])
        self.queue: collections.deque = collections.deque()  # (publish at, message): the odometry's latency
        self.node = ros.node(f"sim_robot{robot_id}", own.namespace)
        kind = TwistStamped if plant.twist == "TwistStamped" else Twist
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.cmd_sub = self.node.create_subscription(kind, plant.names.cmd_vel, lambda message: None, reliable)
        self.publisher = self.node.create_publisher(Odometry, plant.names.odom, reliable)
        self.last = time.monotonic()

    def tick(self, now: float) -> None:
        """Read the commands that came in, move, publish what is due (every 1 / rate s)."""
        for message, _ in take_all(self.cmd_sub):
            twist = message.twist if isinstance(message, TwistStamped) else message
            v, w = twist.linear.x, twist.angular.z
            if math.isfinite(v) and math.isfinite(w):
                self.command, self.commanded_at = (v, w), now
                self.commands += 1
        dt, self.last = now - self.last, now
        target = self.command if now - self.commanded_at <= self.sim.cmd_timeout else (0.0, 0.0)
        gain = 1.0 if self.sim.lag == 0.0 else 1.0 - math.exp(-dt / self.sim.lag)
        self.v += gain * (target[0] - self.v)
        self.w += gain * (target[1] - self.w)
        half = self.w * dt / 2.0
        chord = self.v * dt * (math.sin(half) / half if abs(half) > 1e-9 else 1.0)
        self.x += chord * math.cos(self.theta + half)
        self.y += chord * math.sin(self.theta + half)
        self.theta += 2.0 * half
        self.queue.append((now + self.sim.latency, self._odometry()))
        while self.queue and self.queue[0][0] <= now:
            self.publisher.publish(self.queue.popleft()[1])

    def _odometry(self) -> Odometry:
        message = Odometry()
        message.header.stamp = self.node.get_clock().now().to_msg()
        message.header.frame_id, message.child_frame_id = self.frame, self.child_frame
        noise = self.rng.normal(size=3) * (self.sim.noise, self.sim.noise, self.sim.heading_noise)
        pose = message.pose.pose
        pose.position.x, pose.position.y = self.x + noise[0], self.y + noise[1]
        qx, qy, qz, qw = quaternion(math.remainder(self.theta + noise[2], 2.0 * math.pi))
        pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = qx, qy, qz, qw
        message.twist.twist.linear.x, message.twist.twist.angular.z = self.v, self.w
        return message


def run_sim(scenario, robot_ids: list[str], log) -> None:
    """Serve the robots until stopped (SIGINT / SIGTERM raise Stop: protocol/lifecycle.py) or the parent dies."""
    ros = Ros()
    robots = [SimulatedRobot(ros, scenario, rid, [r.id for r in scenario.robots].index(rid)) for rid in robot_ids]
    period = 1.0 / scenario.plant.sim.rate
    log.info("simulating robots %s (%s, odometry at %g Hz)", ", ".join(robot_ids), scenario.plant.twist, scenario.plant.sim.rate)
    try:
        next_tick = time.monotonic()
        while True:  # one loop for every robot: no executor (world/ros2/node.py says why)
            now = time.monotonic()
            for robot in robots:
                robot.tick(now)
            next_tick = max(next_tick + period, now)
            time.sleep(max(0.0, next_tick - time.monotonic()))
    finally:
        log.info("commands received: %s", {r.node.get_name(): r.commands for r in robots})
        ros.close()
