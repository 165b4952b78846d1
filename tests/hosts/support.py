"""A fleet over simulated hosts (launch/hosts/simulated.py): daemons on the robot hosts, the launcher
on host A, everything stopped by PID and every namespace removed, also when a test fails."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest

from launch.hosts.simulated import SimulatedHosts, available
from tests.support import FLEET, ROOT, summary_of, wait_run_info


def need_namespaces() -> None:
    why = available()
    if why is not None:
        pytest.skip(f"simulated hosts cannot be made here: {why}")


class HostedFleet:
    """`fleet run` on host A with the given placement; `fleet host` daemons on the other hosts."""

    def __init__(self, tmp: Path, scenario: str, placement: dict[str, str], *args: str, hosts=("A", "B", "C"), tls: bool = False):
        self.tmp, self.scenario, self.placement, self.args, self.tls = tmp, scenario, placement, list(args), tls
        self.net = SimulatedHosts(list(hosts), prefix=f"fl{abs(hash(str(tmp))) % 10**6}")
        self.keys = tmp / "keys"
        self.run_dir = tmp / "run"
        self.daemons: dict[str, subprocess.Popen] = {}
        self.launcher: subprocess.Popen | None = None
        self.out = self.err = ""

    @property
    def listen(self) -> str:
        return f"{'tls' if self.tls else 'tcp'}/{self.net.address('A')}:7447"

    def __enter__(self) -> "HostedFleet":
        subprocess.run([*FLEET, "keys", *self.placement, "--dir", str(self.keys)], check=True, capture_output=True, cwd=ROOT)
        self.net.__enter__()
        try:
            for host in self.placement:
                log = open(self.tmp / f"daemon-{host}.log", "w")
                self.daemons[host] = self.net.popen(host, [*FLEET, "host", "--name", host, "--key", str(self.keys / f"{host}.host"),
                                                           "--connect", self.listen, "--work", str(self.work(host))],
                                                    stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
            place = [a for host, ids in self.placement.items() for a in ("--place", f"{host}={ids}")]
            self.launcher = self.net.popen("A", [*FLEET, "run", self.scenario, "--run-dir", str(self.run_dir), "--quiet", *place,
                                                 "--listen", self.listen, "--keys", str(self.keys), *(["--tls"] if self.tls else []),
                                                 *self.args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def work(self, host: str) -> Path:
        return self.tmp / f"work-{host}"

    def run_info(self, timeout: float = 60.0) -> dict:
        return wait_run_info(self.run_dir, self.launcher, timeout)

    def wait_started(self, timeout: float = 90.0) -> float:
        """Wait for the world's step 0 (its log says all robots are up); returns time.time()."""
        deadline = time.monotonic() + timeout
        log = self.run_dir / "world.log"
        while not (log.exists() and "are up" in log.read_text()):
            assert self.launcher.poll() is None, self.launcher.communicate()
            assert time.monotonic() < deadline, "the world did not start"
            time.sleep(0.05)
        return time.time()

    def host_router(self, host: str) -> str:
        """The endpoint of host's router for the current run (from its daemon's output)."""
        text = (self.tmp / f"daemon-{host}.log").read_text()
        return re.findall(r"router (tcp/127\.0\.0\.1:\d+|tls/127\.0\.0\.1:\d+)", text)[-1]

    def finish(self, timeout: float = 240.0) -> int:
        self.out, self.err = self.launcher.communicate(timeout=timeout)
        return self.launcher.returncode

    @property
    def summary(self) -> dict:
        return summary_of(self.run_dir)

    @property
    def timing(self) -> dict:
        return json.loads((self.run_dir / "timing.json").read_text())

    def __exit__(self, *exc) -> bool:
        if self.launcher is not None and self.launcher.poll() is None:
            self.launcher.send_signal(signal.SIGTERM)
            try:
                self.out, self.err = self.launcher.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                self.launcher.kill()
        for daemon in self.daemons.values():  # a daemon closes its run (if any) and exits on SIGTERM
            if daemon.poll() is None:
                daemon.send_signal(signal.SIGTERM)
        for daemon in self.daemons.values():
            try:
                daemon.wait(timeout=15)
            except subprocess.TimeoutExpired:
                pass
        self.net.__exit__(*exc)
        return False

    def assert_clean(self) -> None:
        """After exit: nothing was left running in any namespace and every namespace is gone."""
        assert not self.net.left_running, f"processes left running: {self.net.left_running}"
        assert not self.net.remaining(), self.net.remaining()
