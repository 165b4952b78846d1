"""A fleet under test: started through the launcher, watched over the bus, poked by PID."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

from conftest import scenario_path
from fleet_helpers import FLEET, alive, assert_none_left, child_pids, summary_of
import zenoh

from protocol.bus import client_session
from protocol.keys import Keys
from launch.security import read_credentials


def session_as(run_dir: Path, user: str, endpoint: str):
    """A client session with one of the run's credentials (security/<user>.json)."""
    return client_session(endpoint, read_credentials(run_dir / "security" / f"{user}.json"))


class FleetUnderTest:
    def __init__(self, run_dir: Path, name: str, *args: str):
        self.run_dir = run_dir
        command = [*FLEET, "run", str(scenario_path(name)), "--run-dir", str(run_dir), "--quiet", *args]
        self.launcher = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.step = -1
        self.session = None
        self.err = ""

    def __enter__(self):
        deadline = time.monotonic() + 60
        while not (self.run_dir / "run.json").exists():
            assert self.launcher.poll() is None, self.launcher.communicate()
            assert time.monotonic() < deadline, "no run.json"
            time.sleep(0.05)
        info = json.loads((self.run_dir / "run.json").read_text())
        self.info = info
        self.session = zenoh.open(zenoh.Config.from_file(info["observer"]))  # what observer.json5 is for
        keys = Keys(info["run"])
        self.session.declare_subscriber(keys.poses, self._on_pose)
        return self

    def _on_pose(self, sample) -> None:
        import msgpack

        self.step = max(self.step, msgpack.unpackb(sample.payload.to_bytes())["k"])

    def wait_step(self, k: int, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while self.step < k:
            assert self.launcher.poll() is None, f"the launcher ended: {self.launcher.communicate()}"
            assert time.monotonic() < deadline, f"step {k} not reached"
            time.sleep(0.01)

    def pid(self, name: str) -> int:
        return child_pids(self.run_dir)[name]

    def kill(self, name: str, sig=signal.SIGKILL) -> int:
        """Send `sig` to a child; returns the time (ns) just before."""
        at = time.time_ns()
        os.kill(self.pid(name), sig)
        return at

    def finish(self, timeout: float = 120.0) -> tuple[int, str]:
        _, self.err = self.launcher.communicate(timeout=timeout)
        return self.launcher.returncode, self.err

    def __exit__(self, *exc):
        if self.session is not None:
            self.session.close()
        if self.launcher.poll() is None:
            self.launcher.kill()
            self.launcher.wait()
        assert_none_left(self.run_dir)
        return False

    @property
    def summary(self) -> dict:
        return summary_of(self.run_dir)

    def gone_within(self, seconds: float) -> bool:
        deadline = time.monotonic() + seconds
        pids = list(child_pids(self.run_dir).values()) + [self.launcher.pid]
        while time.monotonic() < deadline:
            self.launcher.poll()
            if not any(alive(p) for p in pids):
                return True
            time.sleep(0.02)
        return False
