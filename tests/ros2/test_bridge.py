"""The fleet drives ROS 2 robots through the bridge (world/ros2/): real rclpy nodes on both sides
(`fleet ros2-sim`'s simulated robots, and an observer node of the test's own), real time.

Two runs: turtlebot-chain5 with its root driving straight for 25 s (convergence from the
scenario's starts, rates, zero at the end, access control; the whole route's convergence is the
controller's, tested in process in tests/unit/test_ros2_gate.py), and a short one with faults (an
agent that hangs, an agent killed, bad odometry)."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from nav_msgs.msg import Odometry

from protocol.keys import Keys
from protocol.scenario import load
from tests.fleet.support import FleetUnderTest, assert_no_late_commands, read_events, session_as
from tests.ros2.support import Observer, fleet_topics
from tests.support import scenario_path
from world.ros2.odometry import quaternion

ROBOTS = ["1", "2", "3", "4", "5"]


@pytest.fixture
def observer():
    watching = Observer(fleet_topics(ROBOTS))
    yield watching
    watching.close()


def _wait_status(observer: Observer, k: int, fleet: FleetUnderTest, timeout: float = 60.0) -> None:
    """Until the bridge's status topic says step k (the fleet's own step clock, seen over ROS 2)."""
    deadline = time.monotonic() + timeout
    while (last := observer.last("/fleet/status")) is None or json.loads(last.data)["k"] < k:
        assert fleet.launcher.poll() is None, f"the launcher ended: {fleet.launcher.communicate()}"
        assert time.monotonic() < deadline, f"step {k} not reached"
        time.sleep(0.02)


STRAIGHT = ("--set", "robots.1.script=[[0.12, 0.0, 25.0]]", "--set", "scenario.duration=25.0")  # in process: 0.0009 m off at the end


def test_the_chain_converges_through_the_bridge_with_every_topic_at_its_rate(tmp_path, observer):
    scenario = load(scenario_path("turtlebot-chain5"), [a for a in STRAIGHT if a != "--set"])
    with FleetUnderTest(tmp_path, "turtlebot-chain5", "--ros2-sim", *STRAIGHT) as fleet:
        _wait_status(observer, 100, fleet)
        start = time.monotonic()
        time.sleep(5.0)
        end = time.monotonic()
        rates = {topic: observer.rate(topic, start, end) for topic in observer.seen if topic != "/fleet/events"}
        keys, endpoint = Keys(fleet.info["run"]), fleet.info["router"]
        # the bridge is the world piece, with the world's credential: it may put poses, not decisions
        with session_as(tmp_path, "world", endpoint) as bridge_user, session_as(tmp_path, "robot-4", endpoint) as robot4:
            got = []
            robot4.declare_subscriber(keys.prefix + "/**", lambda s: got.append(s.payload.to_bytes()))
            time.sleep(0.3)
            bridge_user.put(keys.decision("3"), b"a decision put by the world's user")
            bridge_user.put(keys.pose("4"), b"a pose put by the world's user")  # positive control
            time.sleep(1.0)
            assert b"a pose put by the world's user" in got
            assert b"a decision put by the world's user" not in got
        rc, err = fleet.finish(timeout=120.0)
        summary = fleet.summary
    assert rc == 0, err[-3000:]
    for rid in ROBOTS:  # 10 Hz commands, the paths and markers every step, odometry at the simulated 50 Hz
        assert 9.0 <= rates[f"/robot{rid}/cmd_vel"] <= 11.0, rates
        assert 9.0 <= rates[f"/fleet/plan/robot{rid}"] <= 11.0 or rid == "1", rates
        assert 40.0 <= rates[f"/robot{rid}/odom"] <= 55.0, rates
    assert 9.0 <= rates["/fleet/markers"] <= 11.0 and 9.0 <= rates["/fleet/status"] <= 11.0, rates
    markers = observer.last("/fleet/markers").markers
    assert {m.ns for m in markers} == {"robots", "ids", "safety", "slots", "slot_links"}
    assert all(m.header.frame_id == "odom" for m in markers)
    assert summary["complete"] and summary["outcome"] == "done"
    assert_no_late_commands(summary, tmp_path, stolen_ms=100.0)  # a step's worth at 10 Hz
    assert summary["plant"]["events"] == {}
    for rid in ROBOTS[1:]:  # the chain criteria of paper-c (tests/criteria.py), scaled from its 20-unit slots to 0.5 m
        robot = summary["robots"][rid]
        err = robot["final_error"]
        assert abs(err["dx"]) <= 0.0125 and abs(err["dy"]) <= 0.0125 and abs(err["dtheta"]) <= 0.05, (rid, err)
        assert robot["input_bound_violations"] == 0 and robot["mode_steps"].get("fallback", 0) == 0, rid
    time.sleep(0.3)
    for rid in ROBOTS:  # the bridge's last word to every robot: zero
        last = observer.last(f"/robot{rid}/cmd_vel")
        assert last.linear.x == 0.0 and last.angular.z == 0.0, rid
    assert summary["steps"] == scenario.steps


def _speed_zero_after(observer: Observer, rid: str, since: float, timeout: float) -> float | None:
    """Seconds from `since` until robot rid's odometry reports |v|, |w| < 1e-3 (None: not within timeout)."""
    deadline = since + timeout
    while time.monotonic() < deadline:
        for t, message in list(observer.seen[f"/robot{rid}/odom"]):
            twist = message.twist.twist
            if t >= since and abs(twist.linear.x) < 1e-3 and abs(twist.angular.z) < 1e-3:
                return t - since
        time.sleep(0.02)
    return None


def _bad_odometry(observer: Observer, rid: str, good: Odometry) -> None:
    """Three bad messages on robot rid's odometry topic, beside its simulator's good ones."""
    publisher = observer.publisher(Odometry, f"/robot{rid}/odom")
    time.sleep(0.5)  # discovery
    for bad in ("nan", "jump", "frame"):
        message = Odometry()
        message.header.stamp = observer.node.get_clock().now().to_msg()
        message.header.frame_id = "map" if bad == "frame" else "odom"
        p = good.pose.pose.position
        message.pose.pose.position.x = math.nan if bad == "nan" else p.x + (10.0 if bad == "jump" else 0.0)
        message.pose.pose.position.y = p.y
        (message.pose.pose.orientation.x, message.pose.pose.orientation.y,
         message.pose.pose.orientation.z, message.pose.pose.orientation.w) = quaternion(0.0)
        publisher.publish(message)
        time.sleep(0.05)


def test_time_out_loss_and_bad_odometry_stop_robots_and_never_reach_an_agent(tmp_path, observer):
    # robot 4's agent hangs for 2 s at step 40 (its liveliness stays: the command time-out acts);
    # robot 5's agent is killed later (its token vanishes: it is lost, commanded zero at once)
    with FleetUnderTest(tmp_path, "turtlebot-chain5", "--ros2-sim", "--set", "scenario.duration=14.0",
                        "--set", 'faults.stall=[["4", 40, 2.0]]') as fleet:
        _wait_status(observer, 40, fleet)
        hung = time.monotonic()
        stopped_4 = _speed_zero_after(observer, "4", hung, 4.0)
        _wait_status(observer, 70, fleet)
        _bad_odometry(observer, "3", observer.last("/robot3/odom"))
        _wait_status(observer, 80, fleet)
        killed = time.monotonic()
        fleet.kill("agent-5")
        stopped_5 = _speed_zero_after(observer, "5", killed, 3.0)
        rc, err = fleet.finish(timeout=60.0)
        summary = fleet.summary
        trace = np.load(tmp_path / "trace.npz")
    assert rc == 1 and "agent-5" in err  # the run reports the killed agent ...
    assert summary["complete"] and summary["outcome"] == "done"  # ... and goes on to its end
    # the time-out: zero within cmd_timeout (0.5 s) + a step + the simulated actuator's lag, counted and said
    assert stopped_4 is not None and stopped_4 <= 0.5 + 0.1 + 0.5, stopped_4
    events = summary["plant"]["events"]
    assert events.get("cmd_timeout") == 1, summary["plant"]
    log = [e["what"] for e in summary["plant"]["event_log"]]
    assert any("robot 4: no command" in e for e in log) and any("robot 4 commands again" in e for e in log), log
    said = [json.loads(m.data)["event"] for _, m in observer.seen["/fleet/events"]]
    assert any("robot 4: no command" in e for e in said), said
    recorded = read_events(tmp_path / "run.rrd")  # and in the recording
    assert any("robot 4: no command" in e for e in recorded) and any("odometry rejected" in e for e in recorded), recorded
    # the loss: zero at the next step, well within the time-out
    assert stopped_5 is not None and stopped_5 <= 0.5 + 0.1 + 0.5, stopped_5
    assert summary["lost_robots"].get("5") is not None
    # bad odometry: each rejected and counted, and robot 3's pose never jumped
    assert events.get("odom_nonfinite", 0) >= 1 and events.get("odom_jump", 0) >= 1 and events.get("odom_frame", 0) >= 1, events
    poses = trace["poses"][:, 2]  # robot 3
    assert np.all(np.isfinite(poses))
    # the injected jump is 10 m. A real step of the recorded pose is at most what the robot drives
    # (0.22 m/s) in a step plus the odometry timeout (0.5 s): the world holds the latest accepted
    # odometry, which may be that old, and the next may bring all of the motion since (a stalled
    # simulator or bridge: 0.070 m in one step at t = 1.9 s of a run, where 0.044 was allowed by a
    # step's motion alone, with the world on time)
    assert np.max(np.hypot(*np.diff(poses[:, :2], axis=0).T)) <= 0.22 * (0.1 + 0.5)


def test_stale_odometry_and_a_stopped_bridge_leave_robots_at_zero(tmp_path, observer):
    """The robots as a user's are: their own processes, started before the fleet (two of them);
    robot 5's is frozen for 1.5 s (its odometry goes stale), then the fleet is stopped with Ctrl-C."""
    import signal
    import subprocess

    from tests.support import FLEET

    path = str(scenario_path("turtlebot-chain5"))
    robots = [subprocess.Popen([*FLEET, "ros2-sim", path, *(a for r in ROBOTS[:4] for a in ("--robot", r))]),
              subprocess.Popen([*FLEET, "ros2-sim", path, "--robot", "5"])]
    try:
        with FleetUnderTest(tmp_path, "turtlebot-chain5", "--set", "scenario.duration=30.0") as fleet:
            _wait_status(observer, 30, fleet)
            robots[1].send_signal(signal.SIGSTOP)
            frozen = time.monotonic()
            time.sleep(1.5)
            zero_5 = [json.loads(m.data)["robots"]["5"] for m in observer.between("/fleet/status", frozen + 0.8, frozen + 1.5)]
            robots[1].send_signal(signal.SIGCONT)
            _wait_status(observer, int(json.loads(observer.last("/fleet/status").data)["k"]) + 20, fleet)
            fleet.launcher.send_signal(signal.SIGINT)
            rc, err = fleet.finish(timeout=30.0)
            summary = fleet.summary
        time.sleep(0.3)
    finally:
        for robot in robots:
            robot.send_signal(signal.SIGCONT)
            robot.terminate()
            robot.wait(timeout=10)
    assert rc == 130, err[-2000:]
    # stale: no pose of robot 5 went out (so its agent could not decide), and it was commanded zero
    assert zero_5 and all(s["fresh"] is False and s["cmd"] == [0.0, 0.0] for s in zero_5), zero_5
    log = [e["what"] for e in summary["plant"]["event_log"]]
    assert any("robot 5: odometry stale" in e for e in log) and any("robot 5: odometry fresh again" in e for e in log), log
    assert summary["plant"]["events"].get("stale_steps", 0) >= 5
    for rid in ROBOTS:  # Ctrl-C: the bridge's last word to every robot is zero
        last = observer.last(f"/robot{rid}/cmd_vel")
        assert last.linear.x == 0.0 and last.angular.z == 0.0, rid
