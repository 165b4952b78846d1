"""Faults and bad input, over loopback with real processes (README "Failure behaviour and security")."""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pytest
import zenoh

from badinput import BIG, bad_payloads
from conftest import reference_run, scenario_path
from fleet_helpers import FLEET, assert_none_left, summary_of
from protocol.bus import client_session
from protocol.keys import Keys

pytestmark = pytest.mark.fleet


def start_fleet(run_dir, name, *args):
    command = [*FLEET, "run", str(scenario_path(name)), "--run-dir", str(run_dir), "--quiet", *args]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_run(run_dir, launcher, timeout=60.0) -> dict:
    deadline = time.monotonic() + timeout
    while not (run_dir / "run.json").exists():
        assert launcher.poll() is None, launcher.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    return json.loads((run_dir / "run.json").read_text())


def test_bad_input_on_every_key_reaches_no_controller(tmp_path):
    overrides = ["--set", "scenario.duration=120.0"]  # 600 steps: the flood lands mid-run
    launcher = start_fleet(tmp_path, "paper-c-chain5", *overrides)
    sent: dict[str, int] = {}
    try:
        info = wait_for_run(tmp_path, launcher)
        keys = Keys(info["run"])
        scenario, _, _ = reference_run("paper-c-chain5", ("scenario.duration=120.0",))
        ids = [r.id for r in scenario.robots]
        with client_session(info["router"]) as session:
            seen, replay = [], []
            session.declare_subscriber(keys.all_poses, lambda s: seen.append(1))
            session.declare_subscriber(keys.all_robots("plan"), lambda s: replay.append((str(s.key_expr), s.payload.to_bytes())))
            deadline = time.monotonic() + 60
            while len(seen) < 10 * len(ids):  # the run is under way (step 10)
                assert launcher.poll() is None and time.monotonic() < deadline
                time.sleep(0.01)
            targets = [(keys.pose(r), "pose", r) for r in ids] + [(keys.clock, "clock", "world")]
            targets += [(keys.robot(r, f), f, r) for r in ids for f in ("state", "plan", "cmd", "telemetry")]
            publishers = {key: session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK) for key, _, _ in targets}
            rng = np.random.default_rng(2024)
            while min(sent.get(key, 0) for key, _, _ in targets) < 1000:
                for key, family, subject in targets:
                    payloads = bad_payloads(rng, family, subject, horizon=6)
                    if sent.get(key, 0) < 40:
                        payloads += BIG
                    if family == "plan" and replay:
                        payloads += [p for k, p in replay[:20] if k == key]  # replayed old messages
                    for payload in payloads:
                        publishers[key].put(payload)
                    sent[key] = sent.get(key, 0) + len(payloads)
            flood_done_while_running = launcher.poll() is None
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
    _, _, reference = reference_run("paper-c-chain5", ("scenario.duration=120.0",))
    for rid, robot in reference["robots"].items():
        assert summary["robots"][rid]["cmd_sha256"] == robot["cmd_sha256"], rid  # nothing bad reached a controller
    rejected = summary["rejected_messages"]
    totals: dict[str, int] = {}
    for counts in rejected.values():
        for reason, n in counts.items():
            totals[reason] = totals.get(reason, 0) + n
    for reason in ("size", "msgpack", "structure", "schema", "fields", "value", "finite", "shape", "sender", "step"):
        assert totals.get(reason, 0) > 0, (reason, totals)
    assert sum(rejected["world"].values()) >= 5 * 1000  # every cmd key's flood reached the world, rejected
    for rid in ids[1:]:
        assert sum(rejected[rid].values()) >= 2 * 1000  # its pose, its leader's state and plan
    for log in tmp_path.glob("*.log"):  # rate-limited: thousands rejected, a few lines logged
        assert len(log.read_text().splitlines()) < 100, log.name
