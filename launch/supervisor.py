"""Child processes of a fleet run: started with subprocess (never fork), logged to files,
stopped by PID (SIGTERM, a bounded wait, then SIGKILL), reaped with their resource usage.
SIGTERM rather than SIGINT: a child still in interpreter start-up, before any handler of ours,
then ends quietly (SIGTERM's default action) instead of printing a KeyboardInterrupt traceback."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from protocol.process import PARENT_ENV, STOP_EXIT_CODES


# One thread per numeric library: a fleet runs dozens of processes on a few cores, so BLAS and
# OpenMP thread pools only add threads that compete for them (the problems are tiny). The
# caller's own settings win.
CHILD_ENV = {k: os.environ.get(k, "1") for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}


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
    args: list[str] = field(default_factory=list)
    cpu_s: float | None = None  # user + system, known once reaped
    maxrss_mb: float | None = None
    killed: bool = False  # SIGKILLed after the grace period
    stop_requested: bool = False  # the supervisor asked it to stop
    replaced: bool = False  # restarted: a new instance took its place

    @property
    def failed(self) -> bool:
        """Ended badly: a non-zero exit that the supervisor did not ask for, or ignoring a stop."""
        code = self.returncode
        if code is None or code == 0 or self.replaced:
            return False
        return self.killed or not (self.stop_requested and code in STOP_EXIT_CODES)

    @property
    def pid(self) -> int:
        return self.process.pid

    @property
    def returncode(self) -> int | None:
        return self.process.returncode

    def describe_exit(self) -> str:
        code = self.returncode
        if code is None:
            return "running"
        if code == -signal.SIGALRM:
            return "killed by SIGALRM (its stop watchdog: unwinding hung)"
        if code < 0:
            return f"killed by {signal.Signals(-code).name}"
        return f"exit code {code}"


class Supervisor:
    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self.children: list[Child] = []

    def start(self, name: str, args: list[str]) -> Child:
        log_path = self.run_dir / f"{name}.log"
        with open(log_path, "wb") as log:
            env = {**os.environ, **CHILD_ENV, PARENT_ENV: str(os.getpid()), "PYTHONUNBUFFERED": "1"}
            process = subprocess.Popen(
                [sys.executable, "-m", "launch.cli", *args], stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                env=env, start_new_session=True,  # our own signals only: the launcher decides the order
            )
        child = Child(name, process, log_path, args=list(args))
        self.children.append(child)
        pids, partial = self.run_dir / "pids.json", self.run_dir / "pids.tmp"  # replaced whole: never read half-written
        partial.write_text(json.dumps({c.name: c.pid for c in self.children}, indent=1) + "\n")
        partial.replace(pids)
        return child

    def poll(self, child: Child) -> int | None:
        """Reap the child if it has exited (keeping its rusage); its return code or None."""
        if child.returncode is not None:
            return child.returncode
        try:
            pid, status, usage = os.wait4(child.pid, os.WNOHANG)
        except ChildProcessError:
            return child.process.poll()
        if pid == 0:
            return None
        child.process.returncode = os.waitstatus_to_exitcode(status)
        child.cpu_s = usage.ru_utime + usage.ru_stime
        child.maxrss_mb = usage.ru_maxrss / 1024.0
        return child.returncode

    def wait(self, children: list[Child], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while any(self.poll(c) is None for c in children):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def failed(self) -> list[Child]:
        for child in self.children:
            self.poll(child)
        return [c for c in self.children if c.failed]

    def stop(self, children: list[Child], *, grace: float = 1.5) -> None:
        """SIGTERM each running child, wait up to `grace` seconds, then SIGKILL the rest."""
        for child in children:
            if self.poll(child) is None:
                child.stop_requested = True
                try:
                    os.kill(child.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        if not self.wait(children, grace):
            for child in children:
                if self.poll(child) is None:
                    child.killed = True
                    os.kill(child.pid, signal.SIGKILL)
            self.wait(children, 5.0)

    def resources(self) -> dict[str, dict]:
        return {c.name: {"pid": c.pid, "exit": c.describe_exit(), "cpu_s": c.cpu_s, "maxrss_mb": c.maxrss_mb,
                         "killed_after_grace": c.killed, "restarted": c.replaced,
                         "stopped_by_launcher": c.stop_requested, "failed": c.failed} for c in self.children}
