"""An independent ROS 2 observer for the tests: a node of the test process's own that counts and
keeps what it receives on the fleet's topics, and can publish odometry of its own."""

from __future__ import annotations

import threading
import time

from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry, Path
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from world.ros2.node import Ros


class Observer:
    """topics: {topic: message type}; `seen[topic]` holds (monotonic s, message) of each one received."""

    def __init__(self, topics: dict[str, type]):
        self.ros = Ros()
        self.node = self.ros.node("test_observer")
        self.seen: dict[str, list] = {topic: [] for topic in topics}
        self._lock = threading.Lock()
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        for topic, kind in topics.items():
            self.node.create_subscription(kind, topic, self._keep(topic), qos)
        self.ros.spin()

    def _keep(self, topic: str):
        def keep(message) -> None:
            with self._lock:
                self.seen[topic].append((time.monotonic(), message))
        return keep

    def between(self, topic: str, start: float, end: float) -> list:
        with self._lock:
            return [m for t, m in self.seen[topic] if start <= t <= end]

    def last(self, topic: str):
        with self._lock:
            return self.seen[topic][-1][1] if self.seen[topic] else None

    def rate(self, topic: str, start: float, end: float) -> float:
        return len(self.between(topic, start, end)) / (end - start)

    def publisher(self, kind: type, topic: str):
        return self.node.create_publisher(kind, topic, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))

    def close(self) -> None:
        self.ros.close()


def fleet_topics(robots: list[str]) -> dict[str, type]:
    topics: dict[str, type] = {"/fleet/markers": MarkerArray, "/fleet/status": String, "/fleet/events": String}
    for rid in robots:
        topics |= {f"/robot{rid}/cmd_vel": Twist, f"/robot{rid}/odom": Odometry, f"/fleet/plan/robot{rid}": Path}
    return topics
