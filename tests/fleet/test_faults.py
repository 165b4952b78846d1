"""Faults and bad input, over loopback with real processes (docs/failures.md)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from launch.local.supervisor import free_port
from protocol.keys import Keys
from tests.badinput import BIG, bad_payloads
from tests.fleet.support import (
    FleetUnderTest,
    assert_none_left,
    assert_recording_closed,
    read_recording,
    run_fleet,
    session_as,
    start_fleet,
    summary_of,
    verify_recording,
)
from tests.support import assert_bit_identical, reference_run, wait_run_info
from world.recording.writer import BATCH, FLUSH_S


def test_bad_input_on_every_key_reaches_no_controller(tmp_path):
    # 800 steps (~9 s in lockstep here, under the flood; the flood takes ~2 s of it): the whole
    # flood lands mid-run, with a margin for a slow machine; the reference is computed first, so
    # it does not compete with the fleet
    overrides = ["--set", "scenario.duration=160.0"]
    scenario, _, reference = reference_run("paper-c-chain5", ("scenario.duration=160.0",))
    ids = [r.id for r in scenario.robots]
    launcher = start_fleet(tmp_path, "paper-c-chain5", *overrides)
    sent: dict[str, int] = {}
    try:
        info = wait_run_info(tmp_path, launcher)
        keys = Keys(info["run"])
        # a faulty or compromised peer: each key flooded with the credentials allowed to put on it
        sessions = {user: session_as(tmp_path, user, info["router"]) for user in ["world", "observer", *(f"robot-{r}" for r in ids)]}
        try:
            session = sessions["observer"]
            seen, replay = [], []
            session.declare_subscriber(keys.poses, lambda s: seen.append(1))
            session.declare_subscriber(keys.all_decisions, lambda s: replay.append((str(s.key_expr), s.payload.to_bytes())))
            deadline = time.monotonic() + 60
            while len(seen) < 10:  # the run is under way (step 10)
                assert launcher.poll() is None and time.monotonic() < deadline
                time.sleep(0.01)
            _flood(keys, ids, sessions, replay, sent)
            flood_done_while_running = launcher.poll() is None
        finally:
            for s in sessions.values():
                s.close()
        _, err = launcher.communicate(timeout=300)
    finally:
        if launcher.poll() is None:
            launcher.kill()
        assert_none_left(tmp_path)
    assert launcher.returncode == 0, err[-3000:]
    assert flood_done_while_running, "the run ended before the flood did"
    summary = summary_of(tmp_path)
    assert summary["complete"] and not any(p["failed"] for p in summary["processes"].values())
    assert all(p["exit"] == "exit code 0" for name, p in summary["processes"].items() if name != "router")
    assert_bit_identical(summary, reference)  # nothing bad reached a controller
    rejected = summary["rejected_messages"]
    totals: dict[str, int] = {}
    for counts in rejected.values():
        for reason, n in counts.items():
            totals[reason] = totals.get(reason, 0) + n
    for reason in ("size", "msgpack", "structure", "schema", "fields", "value", "finite", "shape", "sender", "step"):
        assert totals.get(reason, 0) > 0, (reason, totals)
    assert sum(rejected["world"].values()) >= 5 * 1000  # every decision key's flood reached the world, rejected
    assert sum(rejected["launcher"].values()) >= 5 * 1000  # and the launcher (poses, clock, decisions)
    for rid in ids[1:]:
        assert sum(rejected[rid].values()) >= 2 * 1000  # its pose and its leader's decisions
    for log in tmp_path.glob("*.log"):  # rate-limited: thousands rejected, a few lines logged
        assert len(log.read_text().splitlines()) < 100, log.name


REALTIME = ("--mode", "realtime", "--set", "scenario.dt=0.1")
FASTER = (*REALTIME, "--rtf", "2")  # 50 ms a step, where a test's figures are not about the wall clock's step


def _flood(keys: Keys, ids: list[str], sessions: dict, replay: list, sent: dict[str, int]) -> None:
    """At least 1000 bad payloads of every kind on each key, each put with the credentials
    allowed to put there (a faulty or compromised peer), replayed old decisions among them."""
    targets = [(keys.pose(r), "pose", r, "world") for r in ids]
    targets += [(keys.poses, "poses", "world", "world"), (keys.clock, "clock", "world", "world")]
    targets += [(keys.decision(r), "decision", r, f"robot-{r}") for r in ids]
    publishers = {key: sessions[user].declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                  for key, _, _, user in targets}
    rng = np.random.default_rng(2024)
    while min(sent.get(key, 0) for key, _, _, _ in targets) < 1000:
        for key, family, subject, _ in targets:
            payloads = bad_payloads(rng, family, subject, rows=len(ids) if family == "poses" else 6)
            if sent.get(key, 0) < 40:
                payloads += BIG
            if family == "decision" and replay:
                payloads += [p for k, p in replay[:20] if k == key]  # replayed old messages
            for payload in payloads:
                publishers[key].put(payload)
            sent[key] = sent.get(key, 0) + len(payloads)


def test_a_killed_follower_is_noticed_and_the_run_goes_on(tmp_path):
    with FleetUnderTest(tmp_path, "paper-c-chain5", *FASTER, "--set", "scenario.duration=12.0") as fleet:
        fleet.wait_step(40)
        killed_at = fleet.kill("agent-3")
        rc, err = fleet.finish()
    assert rc != 0 and "agent-3" in err and "SIGKILL" in err, err[-2000:]
    summary = fleet.summary
    assert summary["outcome"] == "done" and summary["complete"]
    assert "3" in summary["lost_robots"]
    timing = json.loads((tmp_path / "timing.json").read_text())
    noticed_ms = (timing["lost"]["3"]["noticed_ns"] - killed_at) / 1e6
    assert 0 <= noticed_ms <= 500, noticed_ms
    follower = summary["robots"]["4"]["leader_inputs"]
    assert follower.get("shifted", 0) >= 1 and follower.get("lost", 0) >= 1, follower  # H shifted steps, then degraded
    assert abs(summary["robots"]["2"]["final_error"]["dx"]) < 0.5  # everyone else carries on
    assert summary["robots"]["3"]["missing_telemetry"] > 0
    assert summary["processes"]["agent-3"]["exit"] == "killed by SIGKILL"


def test_a_stalled_robot_is_caught_by_the_deadline_and_its_stale_messages_rejected(tmp_path):
    stall = "faults.stall=[['2', 40, 2.0]]"
    with FleetUnderTest(tmp_path, "paper-c-chain5", *FASTER, "--set", "scenario.duration=10.0", "--set", stall) as fleet:
        rc, err = fleet.finish()
    assert rc == 0, err[-2000:]
    summary = fleet.summary
    assert summary["lost_robots"] == {}  # it kept its liveliness token
    runs = summary["robots"]["3"]["leader_input_runs"]
    fallback = [r for r in runs if r[2] in ("shifted", "lost") and r[0] >= 40]
    assert fallback, runs  # its follower fell back while it hung
    assert runs[-1][2] == "received", runs  # and went back to normal once it resumed
    assert summary["rejected_messages"]["2"].get("stale", 0) > 0  # what queued up meanwhile was not applied


def test_a_restarted_agent_rejoins_and_its_follower_returns_to_normal(tmp_path):
    with FleetUnderTest(tmp_path, "paper-c-chain5", *FASTER, "--set", "scenario.duration=12.0",
                        "--set", "supervision.restart='on-failure'") as fleet:
        fleet.wait_step(40)
        fleet.kill("agent-3")
        rc, err = fleet.finish()
    assert rc == 0, err[-2000:]
    summary = fleet.summary
    assert summary["restarts"] == {"agent-3": 1}
    assert "3" in summary["lost_robots"] and summary["processes"]["agent-3.1"]["exit"] == "exit code 0"
    # the new instance took over: robot 3 decided again (a fork from the spawner is back within
    # a step or two, so its follower may not even have had to shift its plan) ...
    telemetry_gap = summary["robots"]["3"]["missing_telemetry"]
    assert telemetry_gap <= 20, telemetry_gap  # steps without a decision from robot 3: within a second (20 steps at --rtf 2)
    # ... and its follower ended on received plans
    runs = summary["robots"]["4"]["leader_input_runs"]
    assert runs[-1][2] == "received", runs
    assert summary["robots"]["3"]["final_error"] is not None


@pytest.mark.parametrize("victim", ["world", "router"])
def test_losing_the_world_or_the_router_stops_every_agent(tmp_path, victim):
    # rejoin_within = 0: an agent gives up on the world at once (by default it waits 5 s for a cut
    # network to return, and the launcher stops it first: tests/hosts/test_hosts.py shows the rejoin)
    with FleetUnderTest(tmp_path, "paper-c-chain5", *FASTER, "--set", "scenario.duration=30.0",
                        "--set", "supervision.rejoin_within=0.0") as fleet:
        fleet.wait_step(30)
        killed_at = fleet.kill(victim)
        rc, err = fleet.finish()
    assert rc != 0 and victim in err
    for log in tmp_path.glob("agent-*.log"):
        lines = [l for l in log.read_text().splitlines() if "liveliness token vanished" in l]
        assert lines, log.name
        stamp = time.mktime(time.strptime(lines[0][:19], "%Y-%m-%d %H:%M:%S")) + int(lines[0][20:23]) / 1000
        assert stamp - killed_at / 1e9 <= 1.0, (log.name, stamp - killed_at / 1e9)
    summary = fleet.summary
    for name, process in summary["processes"].items():
        if name.startswith("agent-"):
            assert process["exit"] == "exit code 1", (name, process)  # it stopped by itself, with an error
    assert_recording_closed(tmp_path)  # the recorder was stopped, and closed its file


def test_a_killed_recorder_leaves_a_file_that_optimize_repairs(tmp_path):
    # killed at step 140 (7 s of the wall clock): the recorder has sent at least one batch (every
    # BATCH steps or FLUSH_S seconds) and holds the next
    with FleetUnderTest(tmp_path, "paper-c-chain5", *FASTER, "--set", "scenario.duration=16.0") as fleet:
        fleet.wait_step(140)
        at_kill = fleet.step
        fleet.kill("recorder")
        rc, err = fleet.finish()
    assert rc != 0 and "recorder" in err
    assert fleet.summary["outcome"] == "done"  # the run itself went on
    broken = tmp_path / "run.rrd"
    assert verify_recording(broken).returncode != 0
    repaired = tmp_path / "repaired.rrd"
    rerun = str(Path(sys.executable).parent / "rerun")
    with open(repaired, "wb") as out:
        assert subprocess.run([rerun, "rrd", "optimize", str(broken)], stdout=out, timeout=120).returncode == 0
    assert verify_recording(repaired).returncode == 0
    frame = read_recording(repaired, free_port())
    steps = len(frame["/map/robots:Arrows2D:origins"].dropna())
    # logged up to the kill, less the rows of the batch not yet sent (at most BATCH steps, or
    # FLUSH_S seconds: 200 steps of 50 ms here) and what rerun had not flushed (~200 ms: 4 steps)
    lost_at_most = min(BATCH, round(FLUSH_S / 0.05)) + 4
    assert at_kill - lost_at_most <= steps <= at_kill + 2, (steps, at_kill)


@pytest.mark.parametrize("target", ["launcher", "agent-3", "world", "recorder"])
def test_sigterm_or_sigint_to_any_process_stops_everything_within_2_s(tmp_path, target):
    with FleetUnderTest(tmp_path, "paper-c-chain5", *FASTER, "--set", "scenario.duration=30.0") as fleet:
        fleet.wait_step(20)
        sig = signal.SIGTERM if target in ("launcher", "world") else signal.SIGINT
        if target == "launcher":
            fleet.launcher.send_signal(sig)
        else:
            fleet.kill(target, sig)
        assert fleet.gone_within(2.0), target
        rc, err = fleet.finish()
    assert rc != 0
    assert_recording_closed(tmp_path)


def test_a_child_that_ignores_sigterm_is_killed_after_the_grace_period(tmp_path):
    with FleetUnderTest(tmp_path, "paper-c-chain5", *FASTER, "--set", "scenario.duration=30.0",
                        "--set", "faults.ignore_stop=['3']") as fleet:
        fleet.wait_step(20)
        fleet.launcher.send_signal(signal.SIGTERM)
        assert fleet.gone_within(3.0)
        rc, err = fleet.finish()
    assert rc == 143
    processes = fleet.summary["processes"]
    assert processes["agent-3"]["killed_after_grace"] and processes["agent-3"]["exit"] == "killed by SIGKILL"
    assert not processes["agent-2"]["killed_after_grace"]
    assert processes["agent-2"]["stop_s"] < 1.5 <= processes["agent-3"]["stop_s"]
    log = (tmp_path / "agent-3.log").read_text()  # where it was when it was killed
    assert "still running" in log and "its threads" in log and "_agent (launch/pieces.py" in log
    assert_recording_closed(tmp_path)


def test_a_router_that_hangs_at_close_after_a_good_run_is_a_warning_not_a_failure(tmp_path):
    result = run_fleet(tmp_path, "paper-c-chain5", "--set", "scenario.duration=4.0", "--set", "faults.ignore_stop=['router']")
    assert result.returncode == 0, result.stderr[-2000:]  # the run was good: its outcome is the run's
    assert "warning: router (pid" in result.stderr and "did not close within" in result.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    router = summary["processes"]["router"]
    assert router["killed_after_grace"] and router["exit"] == "killed by SIGKILL" and router["failed"]
    assert len(summary["teardown_warnings"]) == 1 and summary["teardown_warnings"][0].startswith("router (pid")
    assert "its threads ===" in (tmp_path / "router.log").read_text()  # where it hung, for whoever looks
    with pytest.raises(AssertionError, match="a hang at close"):  # ... and still fails a test that reads the summary
        summary_of(tmp_path)


def test_ten_percent_of_plans_dropped_in_real_time_still_converges(tmp_path):
    # the whole scenario (it ends on a long straight), at four times wall-clock speed (50 ms a step)
    with FleetUnderTest(tmp_path, "paper-c-chain5", "--mode", "realtime", "--rtf", "4",
                        "--set", "faults.links.plan={drop=0.1}", "--set", "faults.seed=7") as fleet:
        rc, err = fleet.finish(timeout=180)
    assert rc == 0, err[-2000:]
    summary = fleet.summary
    scenario, _, _ = reference_run("paper-c-chain5")
    for rid in ("2", "3", "4", "5"):
        robot = summary["robots"][rid]
        assert robot["first_terminal_step"] is not None, rid
        err = robot["final_error"]
        assert abs(err["dx"]) <= 0.5 and abs(err["dy"]) <= 0.5 and abs(err["dtheta"]) <= 0.05, (rid, err)
        assert robot["input_bound_violations"] == 0
    shifted = sum(summary["robots"][rid]["leader_inputs"].get("shifted", 0) for rid in ("2", "3", "4", "5"))
    steps = 4 * scenario.steps
    assert 0.05 * steps <= shifted <= 0.15 * steps, shifted  # ~10% of the plans: counted as fallbacks
