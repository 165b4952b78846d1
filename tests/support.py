"""What every room of the suite shares: the shipped scenarios, the `fleet` command as tests start
it, cached in-process reference runs, and the bit-identical comparison of two runs."""

from __future__ import annotations

import functools
import json
import os
import sys
import time
from pathlib import Path

from launch.analysis.runner import run_in_process
from launch.analysis.summary import build_summary
from protocol.scenario import load

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "launch" / "scenarios"
FLEET = [sys.executable, "-m", "launch.cli"]  # `fleet ...`, from this checkout


def scenario_path(name: str) -> Path:
    return SCENARIOS / f"{name}.toml"


def run_summarised(scenario):
    """(scenario, record, summary) of an in-process run."""
    record = run_in_process(scenario)
    return scenario, record, build_summary(scenario, record, mode="in-process")


@functools.lru_cache(maxsize=None)
def reference_run(name: str, overrides: tuple[str, ...] = ()):
    """(scenario, record, summary) of the in-process reference run of a shipped scenario (once per session)."""
    return run_summarised(load(scenario_path(name), list(overrides)))


def two_robot_raw(*, follower: dict, script=((20.0, 0.0, 30.0),), dt=0.05, duration=30.0, defaults=None) -> dict:
    """Raw scenario tables for a scripted leader "i" at the origin and one follower "j"."""
    return {
        "scenario": {"name": "test", "dt": dt, "duration": duration},
        "defaults": defaults or {},
        "robots": [
            {"id": "i", "pose": [0.0, 0.0, 0.0], "controller": "script", "script": [list(s) for s in script]},
            {"id": "j", "leader": "i", **follower},
        ],
    }


def assert_bit_identical(summary: dict, reference: dict, *, poses: bool = True) -> None:
    """Every robot's commands (cmd_sha256) and, with poses, its final pose equal the reference's."""
    assert summary["robots"].keys() == reference["robots"].keys()
    for rid, robot in reference["robots"].items():
        assert summary["robots"][rid]["cmd_sha256"] == robot["cmd_sha256"], rid
        if poses:
            assert summary["robots"][rid]["final_pose"] == robot["final_pose"], rid


def summary_of(run_dir: Path) -> dict:
    """A run's summary. A piece of the infrastructure that hung at close after a good run does
    not fail the run (a warning in its summary), but it fails the test that reads it."""
    summary = json.loads((run_dir / "summary.json").read_text())
    assert not summary.get("teardown_warnings"), f"a hang at close: {summary['teardown_warnings']}"
    return summary


def wait_run_info(run_dir: Path, launcher, timeout: float = 60.0) -> dict:
    """run.json of a launcher started into run_dir (written once its router listens)."""
    deadline = time.monotonic() + timeout
    while not (run_dir / "run.json").exists():
        assert launcher.poll() is None, launcher.communicate()
        assert time.monotonic() < deadline, "no run.json"
        time.sleep(0.05)
    return json.loads((run_dir / "run.json").read_text())


def alive(pid: int) -> bool:
    """True if pid runs (a zombie, waiting to be reaped, counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[-1][0] != "Z"
    except OSError:
        return False
