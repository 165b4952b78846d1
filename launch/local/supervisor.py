"""Child processes of a fleet run: started with subprocess, or forked by the spawner
(launch/local/spawner.py: a zygote that has imported everything and built the controllers, so a
robot's process starts in milliseconds), logged to files, stopped by PID (SIGTERM, a bounded
wait, then SIGKILL), reaped with their resource usage (by this process, or by the spawner,
which reports each exit). SIGTERM rather than SIGINT: a child still in interpreter start-up,
before any handler of ours, then ends quietly (SIGTERM's default action) instead of printing
a KeyboardInterrupt traceback."""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from protocol.lifecycle import PARENT_ENV, STOP_EXIT_CODES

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


class Forked:
    """A process the spawner forked: what `Child` needs of a Popen (pid, returncode)."""

    def __init__(self, pid: int):
        self.pid = pid
        self.returncode: int | None = None


class Spawner:
    """The zygote (launch/local/spawner.py) and its line protocol."""

    READY_TIMEOUT = 120.0

    def __init__(self, run_dir: Path, scenario_path: str, overrides: list[str]):
        env = {**os.environ, **CHILD_ENV, PARENT_ENV: str(os.getpid()), "PYTHONUNBUFFERED": "1"}
        args = [sys.executable, "-m", "launch.local.spawner", scenario_path, *[a for o in overrides for a in ("--set", o)]]
        with open(run_dir / "spawner.log", "wb") as log:
            self.process = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, env=env,
                                            start_new_session=True)
        self.exits: dict[int, dict] = {}
        self._pending = b""
        self._replies: list[dict] = []
        self.ready = False

    @property
    def pid(self) -> int:
        return self.process.pid

    def _read(self, timeout: float) -> None:
        """Take the spawner's answers that are in within `timeout` seconds."""
        out = self.process.stdout
        readable, _, _ = select.select([out], [], [], timeout)
        if not readable:
            return
        chunk = os.read(out.fileno(), 65536)
        if not chunk:
            raise RuntimeError("the spawner ended (see spawner.log)")
        self._pending += chunk
        while b"\n" in self._pending:
            line, self._pending = self._pending.split(b"\n", 1)
            message = json.loads(line)
            if "exit" in message:
                self.exits[message["exit"]] = message
            else:
                self._replies.append(message)

    def _reply(self, key: str, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            for message in self._replies:
                if key in message:
                    self._replies.remove(message)
                    return message
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the spawner did not answer ({key}); see spawner.log")
            self._read(min(0.1, max(0.0, deadline - time.monotonic())))

    def wait_ready(self) -> None:
        if not self.ready:
            self._reply("ready", self.READY_TIMEOUT)
            self.ready = True

    def fork(self, name: str, args: list[str], log_path: Path) -> Forked:
        self.wait_ready()
        self.process.stdin.write((json.dumps({"name": name, "args": args, "log": str(log_path)}) + "\n").encode())
        self.process.stdin.flush()
        return Forked(self._reply("started", 30.0)["pid"])

    def poll(self) -> None:
        if self.process.poll() is None:
            try:
                self._read(0.0)
            except RuntimeError:
                pass


@dataclass
class Child:
    name: str
    process: subprocess.Popen | Forked
    log_path: Path
    args: list[str] = field(default_factory=list)
    cpu_s: float | None = None  # user + system, known once reaped
    maxrss_mb: float | None = None
    killed: bool = False  # SIGKILLed after the grace period
    stop_requested: bool = False  # the supervisor asked it to stop
    replaced: bool = False  # restarted: a new instance took its place
    forked: bool = False  # forked by the spawner, which reaps it
    host: str | None = None  # runs on this host (launch/hosts/remote.py), None: here
    unreported: bool = False  # its host was unreachable when the run ended: how it ended is not known
    rss_mb: list[tuple[float, float]] = field(default_factory=list)  # (monotonic s, resident MB) samples
    stop_sent: float | None = None  # monotonic s at which the supervisor asked it to stop
    stop_s: float | None = None  # from that to its exit being seen (s)

    @property
    def failed(self) -> bool:
        """Ended badly: a non-zero exit that the supervisor did not ask for, or ignoring a stop."""
        code = self.returncode
        if self.unreported:
            return True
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
        if self.unreported:
            return f"not reported (host {self.host} unreachable)"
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
        self.spawner: Spawner | None = None
        self._spawner_child: Child | None = None
        self.hosts: dict = {}  # host name -> launch.hosts.remote.RemoteHost

    def start_spawner(self, scenario_path: str, overrides: list[str]) -> Child:
        """Start the zygote; `start(..., fork=True)` then forks pieces from it."""
        self.spawner = Spawner(self.run_dir, scenario_path, overrides)
        self._spawner_child = self._add(Child("spawner", self.spawner.process, self.run_dir / "spawner.log"))
        return self._spawner_child

    def start(self, name: str, args: list[str], *, fork: bool = False, host: str | None = None) -> Child:
        """A piece `fleet ARGS...`, forked by the spawner if `fork` and one runs, else a new
        interpreter; on `host`, by that host's daemon (its log comes back when it ends)."""
        log_path = self.run_dir / f"{name}.log"
        if host is not None:
            process = self.hosts[host].fork(name, list(args), log_path, fork=fork)
            return self._add(Child(name, process, log_path, args=list(args), forked=True, host=host))
        if fork and self.spawner is not None:
            return self._add(Child(name, self.spawner.fork(name, list(args), log_path), log_path, args=list(args), forked=True))
        with open(log_path, "wb") as log:
            env = {**os.environ, **CHILD_ENV, PARENT_ENV: str(os.getpid()), "PYTHONUNBUFFERED": "1"}
            process = subprocess.Popen(
                [sys.executable, "-m", "launch.cli", *args], stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                env=env, start_new_session=True,  # our own signals only: the launcher decides the order
            )
        return self._add(Child(name, process, log_path, args=list(args)))

    def _add(self, child: Child) -> Child:
        self.children.append(child)
        pids, partial = self.run_dir / "pids.json", self.run_dir / "pids.tmp"  # replaced whole: never read half-written
        partial.write_text(json.dumps({c.name: c.pid for c in self.children if c.host is None}, indent=1) + "\n")
        partial.replace(pids)
        return child

    def poll(self, child: Child) -> int | None:
        """Reap the child if it has exited (keeping its rusage); its return code or None."""
        if child.returncode is not None:
            return child.returncode
        code = self._reap(child)
        if code is not None and child.stop_sent is not None:
            child.stop_s = time.monotonic() - child.stop_sent
        return code

    def _reap(self, child: Child) -> int | None:
        if child.host is not None:
            remote = self.hosts[child.host]
            remote.poll()
            ended = remote.exits.get(child.pid)
            if ended is not None:
                child.process.returncode = ended["code"]
                child.cpu_s, child.maxrss_mb, child.killed = ended["cpu_s"], ended["maxrss_mb"], ended["killed"]
            return child.returncode
        if child.forked:
            self.spawner.poll()
            ended = self.spawner.exits.get(child.pid)
            if ended is None and self.spawner.process.poll() is not None:  # the spawner is gone, and with it its children
                ended = {"code": -signal.SIGTERM, "cpu_s": None, "maxrss_mb": None}
            if ended is not None:
                child.process.returncode = ended["code"]
                child.cpu_s, child.maxrss_mb = ended["cpu_s"], ended["maxrss_mb"]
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

    def _waitable(self, child: Child) -> bool:
        """Running, and its end can be known (not on a host that is unreachable now)."""
        return self.poll(child) is None and (child.host is None or self.hosts[child.host].reachable)

    def wait(self, children: list[Child], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while any(self._waitable(c) for c in children):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def failed(self) -> list[Child]:
        for child in self.children:
            self.poll(child)
        return [c for c in self.children if c.failed]

    def stop(self, children: list[Child], *, grace: float = 1.5) -> None:
        """SIGTERM each running child (the spawner: close its input, on which it stops its own
        children and exits 0), wait up to `grace` seconds, then SIGKILL the rest. Children on
        other hosts: their daemons do the same; those on an unreachable host are marked
        `unreported` (how they ended cannot be known)."""
        remote = [c for c in children if c.host is not None and self.poll(c) is None]
        for host in sorted({c.host for c in remote}):
            mine = [c for c in remote if c.host == host]
            for child in mine:
                child.stop_requested, child.stop_sent = True, time.monotonic()
            self.hosts[host].stop([c.pid for c in mine], grace)
            for child in mine:
                if self.poll(child) is None and not self.hosts[host].reachable:
                    child.unreported = True
        children = [c for c in children if c.host is None]
        for child in children:
            if self.poll(child) is None:
                child.stop_requested, child.stop_sent = True, time.monotonic()
                try:
                    if child is self._spawner_child:
                        self.spawner.process.stdin.close()
                    else:
                        os.kill(child.pid, signal.SIGTERM)
                except (ProcessLookupError, BrokenPipeError, OSError):
                    pass
        if not self.wait(children, grace):
            for child in children:
                if self.poll(child) is None:
                    child.killed = True
                    _record_stack(child)
                    try:
                        os.kill(child.pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
            self.wait(children, 5.0)

    def sample_memory(self) -> None:
        """Note every running child's resident memory (from /proc, in MB)."""
        now, page = time.monotonic(), os.sysconf("SC_PAGE_SIZE")
        for child in self.children:
            if child.returncode is None and child.host is None:  # (another host's pids are not ours to read)
                try:
                    resident = int(Path(f"/proc/{child.pid}/statm").read_text().split()[1])
                except (OSError, IndexError, ValueError):
                    continue
                child.rss_mb.append((now, resident * page / 2**20))

    def resources(self, warm_up: float = 60.0) -> dict[str, dict]:
        """Per child: exit, CPU, peak resident memory (kernel's rusage) and the memory samples:
        first, after `warm_up` seconds (or halfway, in a shorter run), last, and their growth."""
        return {c.name: {"pid": c.pid, "host": c.host, "exit": c.describe_exit(), "cpu_s": c.cpu_s, "maxrss_mb": c.maxrss_mb,
                         "rss_mb": _memory(c.rss_mb, warm_up), "killed_after_grace": c.killed, "restarted": c.replaced,
                         "stopped_by_launcher": c.stop_requested,
                         "stop_s": None if c.stop_s is None else round(c.stop_s, 3), "failed": c.failed} for c in self.children}


def _record_stack(child: Child) -> None:
    """Before a child that ignored its stop is SIGKILLed: where each of its threads is, appended
    to its log, so that a hang at close leaves its cause behind. Every thread's state, kernel wait
    channel and system call from /proc, then py-spy's Python and native stacks where py-spy can
    attach (it needs ptrace: root, or ptrace_scope 0)."""
    lines = [f"=== pid {child.pid} still running {time.monotonic() - (child.stop_sent or 0):.2f} s after its stop: its threads ==="]
    for task in sorted(Path(f"/proc/{child.pid}/task").glob("*"), key=lambda t: int(t.name)):
        def read(name: str) -> str:
            try:
                return (task / name).read_text().strip()
            except OSError:
                return "?"
        state = read("stat").rsplit(")", 1)[-1].split()[:1]
        lines.append(f"  tid {task.name} {read('comm')!r} state {''.join(state)} wchan {read('wchan')} syscall {read('syscall').split(' ')[0]}")
    spy = Path(sys.executable).with_name("py-spy")
    if spy.exists():
        try:
            dump = subprocess.run([str(spy), "dump", "--native", "--pid", str(child.pid)], capture_output=True, text=True, timeout=10)
            lines += ["=== py-spy dump --native ===", dump.stdout.rstrip(), dump.stderr.rstrip()]
        except (OSError, subprocess.TimeoutExpired) as error:
            lines.append(f"=== py-spy dump failed: {error} ===")
    try:
        with open(child.log_path, "a") as log:
            log.write("\n".join(lines) + "\n")
    except OSError:
        pass


def _thirds(values: list[float]) -> list[float]:
    """The largest value in each third of `values` (a trend shows as a rise from third to third)."""
    n = len(values)
    return [round(max(values[i * n // 3:max((i + 1) * n // 3, i * n // 3 + 1)]), 2) for i in range(3)] if n else []


def _memory(samples: list[tuple[float, float]], warm_up: float) -> dict | None:
    if not samples:
        return None
    t0, t1 = samples[0][0], samples[-1][0]
    warm_at = t0 + min(warm_up, (t1 - t0) / 2)
    warm = next(mb for t, mb in samples if t >= warm_at)
    return {"first": round(samples[0][1], 2), "after_warm_up": round(warm, 2), "last": round(samples[-1][1], 2),
            "max": round(max(mb for _, mb in samples), 2), "growth_after_warm_up": round(samples[-1][1] - warm, 2),
            "max_after_warm_up": round(max(mb for t, mb in samples if t >= warm_at), 2),
            "max_by_thirds": _thirds([mb for t, mb in samples if t >= warm_at]),
            "samples": len(samples)}
