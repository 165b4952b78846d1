"""What the world process drives: the robots' bodies, behind one small interface.

The world (world/process.py) runs the Algorithm's clock: it publishes q(k), collects the
decisions u(k), and hands them to its plant. Two plants:

  SimulatedPlant       the unicycle (1) integrated by world.model.step_poses (the default; every
                       runner integrates with this one function, so lockstep is bit-identical)
  world/ros2/bridge.py Ros2Plant: ROS 2 robots, their poses from odometry, their inputs sent as
                       velocity commands (a scenario's [plant] kind = "ros2"; real time only)

An agent cannot tell which plant it drives: it receives the same Pose messages and sends the
same Decisions either way.
"""

from __future__ import annotations

import numpy as np

from world.model import step_poses


class SimulatedPlant:
    realtime_only = False
    forwards = False  # commands are applied at the step's end (integration), not as they arrive
    hold_s: float | None = None  # a robot whose command is missing keeps its last one for ever (zero-order hold)

    def __init__(self, scenario):
        self.dt = scenario.dt
        self.poses = np.array([r.pose for r in scenario.robots], dtype=np.float64)
        self.fresh = np.ones(len(scenario.robots), dtype=bool)

    def wait_ready(self, timeout: float) -> None:
        """Before step 0: every robot's pose is known (a simulated one from the start)."""

    def measure(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """q(k) of every robot (N, 3) and which of them are fresh (a stale one gets no Pose)."""
        return self.poses, self.fresh

    def command(self, n: int, u: np.ndarray, received_ns: int) -> None:
        """Robot n's decision u(k), as it arrives (a plant that forwards it at once)."""

    def apply(self, k: int, inputs: np.ndarray) -> None:
        """The inputs (N, 2) applied over step k: here, one step of (1)."""
        self.poses = step_poses(self.poses, inputs, self.dt)

    def observe(self, k: int, decision) -> None:
        """A robot's decision of step k, for a plant that shows them (RViz)."""

    def drain_events(self) -> list[str]:
        """What happened at the boundary since the last call (bad odometry, stale robots)."""
        return []

    def say(self, detail: str) -> None:
        """An event of the world's, for the plant's own monitors (a ROS 2 topic)."""

    def counts(self) -> dict[str, int]:
        """Events at the boundary (rejected odometry, time-outs), by reason."""
        return {}

    def report(self) -> dict:
        return {"kind": "simulated"}

    def close(self) -> None:
        """Leave every robot commanded to zero (a real plant); nothing to do here."""
