"""An rclpy context of the process's own, its nodes, and how they read: by polling.

rclpy.init normally installs its own SIGINT handler; the fleet's processes have theirs
(protocol/lifecycle.py: a stop winds the process down in order, and the bridge's last act is to
command every robot zero), so it is told not to. The middleware is whatever the environment
selects (RMW_IMPLEMENTATION, ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE): docs/ros2.md.

Why polling: rclpy's SingleThreadedExecutor costs about 210 us of CPU per message received
(measured: 20 odometry topics at 50 Hz, 0.23 of a core in one process; docs/ros2.md), nearly all
of it in rebuilding its wait set on every wake-up, and Kilted's experimental EventsExecutor
deadlocked publish() here. The bridge needs only each step's odometry, so it takes what waits in
each subscription's queue once per step (`take_all`: the middleware's own receipt time comes
with each message), and the simulated robots do the same once per tick. An executor thread is
kept for observers that want callbacks (the tests).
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
        self.executor: SingleThreadedExecutor | None = None
        self.nodes = []
        self._thread: threading.Thread | None = None

    def node(self, name: str, namespace: str | None = None):
        node = rclpy.create_node(name, namespace=namespace, context=self.context, start_parameter_services=False)
        self.nodes.append(node)
        return node

    def spin(self) -> None:
        """Callbacks, on a thread of their own from here on (for observers; the bridge polls)."""
        self.executor = SingleThreadedExecutor(context=self.context)
        for node in self.nodes:
            self.executor.add_node(node)
        self._thread = threading.Thread(target=self._spin, name="rclpy", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass

    def close(self) -> None:
        if self.executor is not None:
            self.executor.shutdown(timeout_sec=1.0)
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for node in self.nodes:
            node.destroy_node()
        if self.context.ok():
            rclpy.shutdown(context=self.context)


def take_all(subscription) -> list[tuple[object, int]]:
    """Every message waiting in a subscription's queue, oldest first, each with the middleware's
    receipt time (ns, wall clock). (rclpy's executors take messages with this same call.)"""
    out = []
    with subscription.handle:
        while (taken := subscription.handle.take_message(subscription.msg_type, subscription.raw)) is not None:
            message, info = taken
            out.append((message, info["received_timestamp"]))
    return out
