"""The ROS 2 plant's pure parts: the gate on odometry, the frames, the [plant] section, and
turtlebot-chain5's controllers over its whole route (in process: no ROS 2 needed)."""

from __future__ import annotations

import math

import pytest

from protocol.scenario import ScenarioError, load
from tests.support import reference_run, scenario_path
from world.ros2.odometry import Frames, OdomGate, quaternion, yaw


def _gate(**kw) -> OdomGate:
    args = dict(frame="odom", frames=Frames((0.0, 0.0, 0.0), 1.0), top_speed=0.22, top_turn=2.84, jump=2.0, slack=0.05, timeout=0.5)
    return OdomGate(**{**args, **kw})


def _offer(gate, *, t, x=0.0, y=0.0, theta=0.0, frame="odom", stamp=None, transit=0.001):
    stamp = t if stamp is None else stamp
    return gate.offer(frame_id=frame, stamp=stamp, x=x, y=y, orientation=quaternion(theta), received=t, received_wall=stamp + transit)


def test_quaternion_and_yaw_are_inverse():
    for theta in (-3.0, -1.0, 0.0, 0.5, 3.1):
        assert yaw(*quaternion(theta)) == pytest.approx(theta, abs=1e-12)


def test_good_odometry_passes_and_its_heading_is_unwrapped():
    gate = _gate()
    assert _offer(gate, t=100.0, theta=3.1) is None
    assert _offer(gate, t=100.1, x=0.02, theta=-3.1) is None  # across +-pi: 0.083 rad of turn, not 6.2
    assert gate.pose[2] == pytest.approx(3.1 + (2 * math.pi - 6.2))
    assert gate.fresh(100.5) and not gate.fresh(100.7)


@pytest.mark.parametrize("bad, reason", [
    (dict(x=math.nan), "odom_nonfinite"),
    (dict(frame="map"), "odom_frame"),
    (dict(x=10.0), "odom_jump"),  # 10 m in 0.1 s; a TurtleBot moves 0.022
    (dict(theta=1.0), "odom_jump"),  # 1 rad in 0.1 s; at most 2 x 2.84 x 0.1 + 0.05 = 0.62
    (dict(stamp=99.0), "odom_old"),  # older than the last accepted
    (dict(transit=0.8), "odom_stale"),  # waited 0.8 s in transit (the clocks' offset cancels)
])
def test_bad_odometry_is_rejected_by_reason_and_changes_nothing(bad, reason):
    gate = _gate()
    assert _offer(gate, t=100.0) is None
    before = gate.pose
    assert _offer(gate, t=100.1, **bad) == reason
    assert gate.pose == before
    assert _offer(gate, t=100.2, x=0.02) is None  # good odometry after it still passes


def test_a_zero_quaternion_is_not_an_orientation():
    gate = _gate()
    assert gate.offer(frame_id="odom", stamp=1.0, x=0.0, y=0.0, orientation=(0.0, 0.0, 0.0, 0.0), received=1.0,
                      received_wall=1.0) == "odom_nonfinite"


def test_a_clock_offset_between_robot_and_bridge_is_not_staleness():
    gate = _gate()
    for n in range(10):  # the robot's clock 30 s behind the bridge's: every transit looks 30 s long
        assert _offer(gate, t=100.0 + 0.1 * n, stamp=70.0 + 0.1 * n, transit=30.001, x=0.01 * n) is None


def test_frames_map_odometry_into_the_fleet_frame_and_back():
    frames = Frames((1.0, 2.0, math.pi / 2), scale=0.5)  # the odometry frame at (1, 2) m, turned 90 degrees; 0.5 m per unit
    fleet = frames.to_fleet(1.0, 0.0, 0.0)  # 1 m ahead in odometry: (1, 3) m in the fleet's frame = (2, 6) units
    assert fleet == pytest.approx((2.0, 6.0, math.pi / 2))
    assert frames.to_odom(*fleet) == pytest.approx((1.0, 0.0, 0.0))


def test_plant_section_is_checked_field_by_field():
    path = scenario_path("turtlebot-chain5")
    plant = load(path).plant
    assert plant.ros2 and plant.robot("3").namespace == "/robot3" and plant.names.cmd_topic("/robot3") == "/robot3/cmd_vel"
    for override, field in [('plant.kind="gazebo"', "plant.kind"), ('plant.twist="Twist2"', "plant.twist"),
                            ('plant.namespace="/r"', "plant.namespace"), ('plant.namespace="/{robot}"', "plant.namespace"),
                            ("plant.cmd_timeout=0", "plant.cmd_timeout"), ('plant.robots.9.origin=[0, 0, 0]', "plant.robots.9"),
                            ('plant.robots.2.namespace="/robot1"', "plant.namespace"), ("plant.sim.latency=-1", "plant.sim.latency"),
                            ('plant.frame="a b"', "plant.frame"), ("plant.bogus=1", "plant.bogus")]:
        with pytest.raises(ScenarioError) as error:
            load(path, [override])
        assert error.value.field == field, (override, str(error.value))
    with pytest.raises(ScenarioError, match="plant.frame: only a ROS 2 plant"):
        load(scenario_path("paper-c-chain5"), ['plant.frame="odom"'])


def test_turtlebot_chain5_meets_the_chain_criteria_over_its_whole_route_in_process():
    """The shipped route (two turns, then 40 s straight) with the controllers alone: paper-c's chain
    criteria scaled from its 20-unit slots to 0.5 m. Through the bridge, in real time against the
    simulated robots, tests/ros2 drives a straight route (its figures are the bridge's)."""
    _, _, summary = reference_run("turtlebot-chain5")
    assert summary["steps"] == 700
    for rid in "2345":
        robot = summary["robots"][rid]
        err = robot["final_error"]
        assert abs(err["dx"]) <= 0.0125 and abs(err["dy"]) <= 0.0125 and abs(err["dtheta"]) <= 0.05, (rid, err)
        assert robot["first_terminal_step"] is not None and robot["input_bound_violations"] == 0, rid
        assert robot["input_rate_violations"] == 0 and robot["mode_steps"].get("fallback", 0) == 0, rid
