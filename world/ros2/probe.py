"""A probe for the benchmarks (bench/bench_ros2.py): an rclpy subscriber of every robot's
velocity command (TwistStamped), keeping each one's delivery time, its header stamp (the
bridge's clock at publish) to its receipt here (the same machine's clock), in ms."""

from __future__ import annotations

import time

from geometry_msgs.msg import TwistStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy

from world.ros2.node import Ros


class CommandProbe:
    def __init__(self, topics: list[str]):
        self.ros = Ros()
        node = self.ros.node("fleet_probe")
        self.ms: list[float] = []
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        for topic in topics:
            node.create_subscription(TwistStamped, topic, self._on, qos)
        self.ros.spin()

    def _on(self, message) -> None:
        stamp = message.header.stamp.sec + message.header.stamp.nanosec * 1e-9
        self.ms.append((time.time() - stamp) * 1e3)

    def close(self) -> None:
        self.ros.close()
