"""An rclpy context of the process's own, its nodes spun by one executor thread.

rclpy.init normally installs its own SIGINT handler; the fleet's processes have theirs
(protocol/lifecycle.py: a stop winds the process down in order, and the bridge's last act is to
command every robot zero), so it is told not to. The middleware is whatever the environment
selects (RMW_IMPLEMENTATION, ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE): docs/ros2.md.
"""

from __future__ import annotations

import threading

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions


class Ros:
    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes = []
        self._thread: threading.Thread | None = None

    def node(self, name: str, namespace: str | None = None):
        node = rclpy.create_node(name, namespace=namespace, context=self.context)
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin(self) -> None:
        """Callbacks on a thread of their own from here on."""
        self._thread = threading.Thread(target=self._spin, name="rclpy", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for node in self.nodes:
            node.destroy_node()
        if self.context.ok():
            rclpy.shutdown(context=self.context)
