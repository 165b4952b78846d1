"""Build robot j's controller from the scenario: the one place that maps configuration to code."""

from __future__ import annotations

from agents.dualmode import MPCController
from agents.robust import RobustFormationLaw
from agents.sbc import SeparationBearingLaw
from agents.script import ScriptController
from agents.terminal import FeedbackController
from agents.tracking import SlotTrackingLaw
from agents.waypoints import WaypointController
from protocol.scenario import RobotConfig, Scenario


def terminal_law(robot: RobotConfig, dt: float):
    """The robot's terminal (or stand-alone feedback) law, or None."""
    law = robot.terminal if robot.controller == "dual-mode" else robot.controller
    if law == "robust":
        return RobustFormationLaw(robot.robust, robot.setpoint, dt=dt)
    if law == "sbc":
        return SeparationBearingLaw(robot.sbc, robot.setpoint, dt=dt)
    if law == "tracking":
        return SlotTrackingLaw(robot.tracking, robot.setpoint, dt=dt)
    return None


def ahead_of(scenario: Scenario, robot_id: str) -> dict[str, float]:
    """The robots robot_id gives way to, each with how far it may be from where the plan it sent
    puts it a step on (agents/dualmode.py, the one-step rule): 0 for a script, which drives its
    plan; compatible's dv x dt for an avoiding robot, whose MPC keeps within it of its plan (its
    emergency manoeuvres do not); none for a robot that may depart from its plan as far as U
    allows (compatible = false, or no avoidance)."""
    if scenario.robot(robot_id).avoid is None:
        return {}
    ahead = {}
    for rid in scenario.gives_way_to(robot_id):
        robot = scenario.robot(rid)
        if robot.controller == "script":
            ahead[rid] = 0.0
        elif robot.avoid is not None and robot.avoid.compatible is not None:
            ahead[rid] = robot.avoid.compatible[0] * scenario.dt
    return ahead


def build_controller(scenario: Scenario, robot_id: str, pose=None):
    """A controller with `step(Observation) -> Decision` for robot_id; pose: where the robot is
    when the controller takes over (a waypoint route starts there; default its start pose)."""
    robot = scenario.robot(robot_id)
    dt = scenario.dt
    if robot.controller == "script":
        return ScriptController(robot.script, dt=dt, horizon=scenario.plan_length(robot_id), start=robot.start_step)
    avoidance = {"radius": robot.safety_radius, "obstacles": scenario.obstacles, "ahead": ahead_of(scenario, robot_id)}
    if robot.controller == "waypoints":
        return WaypointController(robot.route, start=robot.pose if pose is None else pose, dt=dt, params=robot.mpc, **avoidance)
    if robot.controller in ("mpc", "dual-mode"):
        return MPCController(dt=dt, setpoint=robot.setpoint, params=robot.mpc, terminal_law=terminal_law(robot, dt), **avoidance)
    return FeedbackController(terminal_law(robot, dt), bounds=robot.limits, dt=dt, horizon=scenario.plan_length(robot_id),
                              leader_horizon=scenario.plan_length(robot.leader))
