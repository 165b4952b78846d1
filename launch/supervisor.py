"""Child processes of a fleet run: started with subprocess (never fork), logged to files,
stopped by PID (SIGINT, a bounded wait, then SIGKILL)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from protocol.process import PARENT_ENV


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


@dataclass
class Child:
    name: str
    process: subprocess.Popen
    log_path: Path

    @property
    def pid(self) -> int:
        return self.process.pid

    def describe_exit(self) -> str:
        code = self.process.returncode
        if code is None:
            return "running"
        if code < 0:
            return f"killed by {signal.Signals(-code).name}"
        return f"exit code {code}"


class Supervisor:
    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self.children: list[Child] = []

    def start(self, name: str, args: list[str]) -> Child:
        log_path = self.run_dir / f"{name}.log"
        log = open(log_path, "wb")
        env = {**os.environ, PARENT_ENV: str(os.getpid()), "PYTHONUNBUFFERED": "1"}
        process = subprocess.Popen(
            [sys.executable, "-m", "launch.cli", *args], stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env=env, start_new_session=True,  # our own signals only: the launcher decides the order
        )
        log.close()
        child = Child(name, process, log_path)
        self.children.append(child)
        (self.run_dir / "pids.json").write_text(json.dumps({c.name: c.pid for c in self.children}, indent=1) + "\n")
        return child

    def failed(self) -> list[Child]:
        return [c for c in self.children if c.process.poll() not in (None, 0)]

    def stop(self, children: list[Child], *, grace: float = 3.0) -> None:
        """SIGINT each running child, wait up to `grace` seconds, then SIGKILL the rest."""
        for child in children:
            if child.process.poll() is None:
                try:
                    child.process.send_signal(signal.SIGINT)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + grace
        for child in children:
            try:
                child.process.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.process.kill()
                child.process.wait()

    def wait(self, children: list[Child], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        for child in children:
            try:
                child.process.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                return False
        return True

    def stop_all(self, grace: float = 3.0) -> None:
        self.stop(self.children, grace=grace)
