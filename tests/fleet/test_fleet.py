"""The fleet over Zenoh, started through the launcher on loopback: real processes, hard timeouts,
and a check after each run that none of them is left."""

from __future__ import annotations

import math
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from launch.local.supervisor import free_port
from tests.criteria import CRITERIA
from tests.fleet.support import (
    FLEET,
    assert_no_late_commands,
    assert_none_left,
    assert_recording_closed,
    child_pids,
    read_events,
    read_recording,
    run_fleet,
    summary_of,
    verify_recording,
)
from tests.support import assert_bit_identical, reference_run, scenario_path


def assert_same_as_reference(name: str, summary: dict) -> None:
    assert_bit_identical(summary, reference_run(name)[2])


def test_lockstep_chain_is_bit_identical_to_the_in_process_run(chain_run):
    summary = summary_of(chain_run)
    assert summary["mode"] == "lockstep" and summary["complete"] and summary["outcome"] == "done"
    assert_same_as_reference("paper-c-chain5", summary)
    scenario, _, _ = reference_run("paper-c-chain5")
    CRITERIA["paper-c-chain5"](scenario, summary)


def test_the_recording_verifies_and_holds_every_step(chain_run):
    path = chain_run / "run.rrd"
    result = verify_recording(path)
    assert result.returncode == 0, result.stdout + result.stderr
    frame = read_recording(path, free_port())
    scenario, _, _ = reference_run("paper-c-chain5")
    K, N = scenario.steps, len(scenario.robots)
    poses = frame["/map/robots:Arrows2D:origins"].dropna()
    assert len(poses) == K + 1  # q(0) .. q(K)
    assert all(len(row) == N for row in poses)
    # the final poses in the recording are the world's
    final = np.array(list(poses.iloc[-1]))
    expected = np.array([r["final_pose"][:2] for r in summary_of(chain_run)["robots"].values()])
    np.testing.assert_allclose(final, expected, rtol=0, atol=1e-4)  # stored as float32 by rerun
    plans = frame["/map/predicted:LineStrips2D:strips"].dropna()
    assert len(plans) == K and all(len(row) == N for row in plans)  # every robot's plan at every step
    for name in ("errors/position", "errors/heading", "formation/l", "formation/eta"):
        errors = frame[f"/{name}:Scalars:scalars"].dropna()
        assert len(errors) == K + 1 and all(len(row) == N - 1 for row in errors), name
    frame_poses = frame["/frame/robots:Arrows2D:origins"].dropna()  # the root's frame: the root at the origin
    assert len(frame_poses) == K + 1 and np.allclose(np.array(list(frame_poses.iloc[-1]))[0], 0.0, atol=1e-4)
    texts = read_events(path)
    assert any("enters X_f" in t for t in texts) and any(t.startswith("done at step") for t in texts)
    switches = read_events(path, "/modes")  # each robot's mode switches, beside the milestones
    assert any(t in ("mpc -> terminal", "relaxed -> terminal") for t in switches), switches[:10]
    assert not any("->" in t for t in texts)
    assert not any(" lost" in t for t in texts), [t for t in texts if " lost" in t]  # the robots leave on the final poses: no loss
    solve = frame["/mpc/solve_ms:Scalars:scalars"].dropna()
    assert len(solve) == K + 1


@pytest.mark.parametrize("name", ["paper-a-track-stop-reverse", "paper-b-reverse-robust", "paper-b-reverse-sbc"])
def test_every_paper_scenario_distributed_meets_its_criteria(name, tmp_path):
    result = run_fleet(tmp_path, name)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = summary_of(tmp_path)
    scenario, _, _ = reference_run(name)
    CRITERIA[name](scenario, summary)
    assert_same_as_reference(name, summary)


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("realtime")
    result = run_fleet(run_dir, "paper-c-chain5", "--mode", "realtime", "--set", "scenario.dt=0.1", "--set", "scenario.duration=8.0")
    assert result.returncode == 0, result.stderr[-3000:]
    return {**summary_of(run_dir), "run_dir": str(run_dir)}


def test_realtime_chain_at_dt_0_1_runs_at_wall_clock_rate(realtime_run):
    summary = realtime_run
    assert summary["mode"] == "realtime" and summary["complete"] and summary["outcome"] == "done"
    assert summary["steps"] == 80
    assert 7.5 < summary["wall_time"] < 12.0  # it really ran at wall-clock rate
    assert set(summary["late_commands"]) == {"1", "2", "3", "4", "5"}
    assert all(n == 0 for n in summary["missing_commands"].values()), summary["missing_commands"]


def test_realtime_chain_at_dt_0_1_has_no_late_commands(realtime_run):
    assert_no_late_commands(realtime_run, Path(realtime_run["run_dir"]))


def ctrl_c_realtime_chain(run_dir, ready, poll: float) -> tuple[int, str]:
    """Start paper-c-chain5 in real time, SIGINT the launcher once ready() holds (checked every
    `poll` s), and return its (exit code, stderr); checks by PID that nothing is left."""
    command = [*FLEET, "run", str(scenario_path("paper-c-chain5")), "--run-dir", str(run_dir), "--quiet", "--mode", "realtime"]
    launcher = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        start = time.monotonic()
        while not ready(time.monotonic() - start):
            assert launcher.poll() is None, launcher.communicate()
            assert time.monotonic() - start < 60
            time.sleep(poll)
        launcher.send_signal(signal.SIGINT)
        _, err = launcher.communicate(timeout=30)
    finally:
        if launcher.poll() is None:
            launcher.kill()
        assert_none_left(run_dir)
    return launcher.returncode, err


@pytest.mark.parametrize("started", ["router", "agent-5", "world"])
def test_ctrl_c_while_the_fleet_starts_stops_it_cleanly(tmp_path, started):
    # the stop lands while children are still importing or in the start-up handshake (just
    # after the launcher started `started`): the launcher ends without a traceback anywhere
    # and leaves no process behind
    rc, err = ctrl_c_realtime_chain(tmp_path, lambda elapsed: started in child_pids(tmp_path), poll=0.01)
    assert rc == 130, err[-2000:]
    logs = [err] + [log.read_text() for log in tmp_path.glob("*.log")]
    assert not any("Traceback" in text for text in logs), [t[-1500:] for t in logs if "Traceback" in t]
    assert "stopped by SIGINT" in err


def test_ctrl_c_stops_everything_and_keeps_the_recording(tmp_path):
    def mid_run(elapsed: float) -> bool:  # ~6 s in, the recording under way
        return (tmp_path / "run.rrd").exists() and elapsed >= 6.0

    rc, err = ctrl_c_realtime_chain(tmp_path, mid_run, poll=0.2)
    assert rc == 130, err[-2000:]  # stopped by SIGINT
    assert_recording_closed(tmp_path)
    frame = read_recording(tmp_path / "run.rrd", free_port())
    assert len(frame["/map/robots:Arrows2D:origins"].dropna()) > 5
    summary = summary_of(tmp_path)
    assert summary["outcome"] == "stopped by SIGINT" and not summary["complete"]
    # the summary covers the steps that were run, with finite errors at the last one
    assert 0 < summary["steps"] < summary["steps_planned"] == 300
    assert all(math.isfinite(v) for v in summary["robots"]["5"]["final_error"].values())


class _Child:
    def __init__(self, name: str, returncode: int | None):
        self.name, self.pid, self.returncode = name, {"world": 101, "agent-2": 102}[name], returncode
        self.replaced = self.stop_requested = False
        self.log_path = f"{name}.log"

    def describe_exit(self) -> str:
        return f"exit code {self.returncode}"


class _Supervisor:
    def __init__(self, children):
        self.children = children

    def poll(self, child):
        return child.returncode

    def wait(self, children, timeout):
        return True

    def sample_memory(self):
        pass


class _LateBus:
    """A launcher's view of the bus that is `lag` seconds behind: "done" comes that late."""

    def __init__(self, lag: float | None):
        self.lag, self.started, self.clock, self.progress = lag, time.monotonic(), None, 0

    @property
    def done(self) -> bool:
        return self.clock is not None

    def pump(self, timeout: float) -> None:
        time.sleep(timeout)
        if self.lag is not None and time.monotonic() - self.started >= self.lag:
            self.clock = type("Clock", (), {"phase": "done", "detail": ""})()


@pytest.mark.parametrize("lag", [0.0, 1.0])
def test_a_world_that_exited_0_is_not_a_failure_while_its_done_is_on_the_way(lag):
    from launch.local.watch import Watch
    from protocol.scenario import load

    world = _Child("world", 0)
    watch = Watch(load(scenario_path("paper-c-chain5"), []), _Supervisor([world, _Child("agent-2", 0)]), _LateBus(lag),
                  mode="lockstep", quiet=True)
    assert watch.run(world) == "done"


def test_a_world_that_exited_0_without_done_is_a_failure_after_the_grace(monkeypatch):
    from launch.local.watch import Watch
    from protocol.scenario import load

    monkeypatch.setattr(Watch, "WORLD_DONE_GRACE", 0.3)
    world = _Child("world", 0)
    watch = Watch(load(scenario_path("paper-c-chain5"), []), _Supervisor([world]), _LateBus(None), mode="lockstep", quiet=True)
    assert watch.run(world) == "failed: world (pid 101) exit code 0"
