"""Where a robot-step's CPU goes: every process and thread of a running fleet, and what the
Python threads execute, over the steady part of a run.

    make profile-fleet ARGS="--robots 20"     (python -m bench.profile_fleet [--robots N] [--mode lockstep|realtime])

The fleet is bench-fleet's chain (dt = 0.1), started with `fleet run`. Over a window in the
middle of the run it measures
  - each thread's CPU time (utime + stime from /proc), grouped by role (agents, world,
    recorder, router, launcher) and by thread (Python's main thread; Zenoh's rx, tx, net, app,
    acc; Rerun's writer threads);
  - with py-spy (sampling, --gil: only while a thread holds the interpreter lock), what the
    Python code of one agent in the middle of the chain, the world, the recorder and the
    launcher is doing, sorted into categories by the functions on the stack;
and prints microseconds per robot-step: a thread's CPU is split over its categories in
proportion to its samples. py-spy counts a thread that holds the lock while it waits for a
CPU, so the split is an estimate; the per-thread CPU is exact.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.bench_fleet import chain_scenario
from protocol.scenario import dumps

TICK = os.sysconf("SC_CLK_TCK")
CATEGORIES = [  # (name, pattern on the stack, leaf last); the first that matches wins
    ("decode and validate", r"\bdecode \(protocol/messages"),
    ("encode and put", r"\bencode \(protocol/messages|_publish \(agents/process|_publish_poses|_clock \(world/process|\.put \("),
    ("rerun logging", r"world/recording\.py"),
    ("controller", r"MPCController|FeedbackController|ScriptController|step_poses"),
    ("zenoh callback", r"Inbox\._callback|watch_liveliness"),
    ("waiting and queues", r"Inbox\.get|Tap\.drain|time\.sleep|_drain \(world"),
]


def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds of each thread of pid, by thread name (numbers stripped)."""
    out: dict[str, float] = collections.defaultdict(float)
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
            name = re.sub(r"-?\d+$", "", stat[stat.index("(") + 1:stat.rindex(")")])
            fields = stat[stat.rindex(")") + 2:].split()
            out["main" if name in ("python", "fleet") else name] += (int(fields[11]) + int(fields[12])) / TICK
    except (FileNotFoundError, ProcessLookupError):
        pass
    return out


def classify(stack: str) -> str:
    for name, pattern in CATEGORIES:
        if re.search(pattern, stack):
            return name
    return "other"


def py_spy(pid: int, seconds: float, out: Path) -> subprocess.Popen:
    spy = Path(sys.executable).parent / "py-spy"
    return subprocess.Popen([str(spy), "record", "-p", str(pid), "-d", str(int(seconds)), "-r", "200", "--gil", "-t", "-f", "raw",
                             "-o", str(out), "--nonblocking"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def shares(raw: Path) -> dict[str, float]:
    counts: collections.Counter = collections.Counter()
    if raw.exists():
        for line in raw.read_text().splitlines():
            stack, _, n = line.rpartition(" ")
            if "MainThread" in stack.split(";", 1)[0]:  # the main thread's; other threads are counted whole
                counts[classify(stack)] += int(n)
    total = sum(counts.values()) or 1
    return {k: v / total for k, v in counts.items()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=20)
    parser.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    parser.add_argument("--window", type=float, default=8.0, help="seconds measured, in the middle of the run")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        duration = 60.0 if args.mode == "realtime" else 120.0
        path = tmp / "chain.toml"
        path.write_text(dumps(chain_scenario(args.robots, duration)))
        run_dir = tmp / "run"
        launcher = subprocess.Popen([sys.executable, "-m", "launch.cli", "run", str(path), "--run-dir", str(run_dir), "--quiet",
                                     "--mode", args.mode], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 120
            while not (run_dir / "world.log").exists() or "are up" not in (run_dir / "world.log").read_text():
                if launcher.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"the fleet did not start: {launcher.stderr.read()[-2000:]}")
                time.sleep(0.2)
            watch = Progress(run_dir)
            time.sleep(3.0)  # past the first steps
            pids = {"launcher": launcher.pid, **json.loads((run_dir / "pids.json").read_text())}
            sampled = {"agent": pids[f"agent-{args.robots // 2 + 1}"], "world": pids["world"], "recorder": pids["recorder"],
                       "launcher": launcher.pid}
            spies = [py_spy(pid, args.window, tmp / f"{name}.raw") for name, pid in sampled.items()]
            before, t0, k0 = {n: thread_cpu(p) for n, p in pids.items()}, time.monotonic(), watch.k
            time.sleep(args.window)
            after, t1, k1 = {n: thread_cpu(p) for n, p in pids.items()}, time.monotonic(), watch.k
            watch.close()
            for spy in spies:
                spy.wait(timeout=60)
            python = {name: shares(tmp / f"{name}.raw") for name in sampled}
        finally:
            launcher.terminate()
            launcher.wait(timeout=30)
    steps = k1 - k0
    robot_steps = args.robots * steps
    print(f"{args.robots} robots, {args.mode}: {steps} steps in {t1 - t0:.1f} s; microseconds of CPU per robot-step")
    table: dict[tuple[str, str], float] = collections.defaultdict(float)
    for name in pids:
        role = "agents" if name.startswith("agent-") else name
        for thread, cpu in after[name].items():
            used = cpu - before[name].get(thread, 0.0)
            if used <= 0:
                continue
            if thread == "main" and role.rstrip("s") in python:
                for category, share in python[role.rstrip("s")].items():
                    table[(role, f"python: {category}")] += used * share
            else:
                table[(role, "python" if thread == "main" else f"thread {thread}")] += used
    total = sum(table.values())
    for (role, what), cpu in sorted(table.items(), key=lambda kv: -kv[1]):
        if cpu / robot_steps * 1e6 >= 1.0:
            print(f"  {role:>9}  {what:<32} {cpu / robot_steps * 1e6:8.1f}")
    print(f"  {'all':>9}  {'':<32} {total / robot_steps * 1e6:8.1f}   ({total / (t1 - t0) * 100:.0f}% of one core)")
    return 0


class Progress:
    """The world's latest step, watched with the run's observer credentials (observer.json5)."""

    def __init__(self, run_dir: Path):
        import msgpack
        import zenoh

        info = json.loads((run_dir / "run.json").read_text())
        self.k = -1
        self._session = zenoh.open(zenoh.Config.from_file(info["observer"]))

        def on_poses(sample) -> None:
            self.k = max(self.k, msgpack.unpackb(sample.payload.to_bytes())["k"])

        self._session.declare_subscriber(f"fleet/{info['run']}/world/poses", on_poses)

    def close(self) -> None:
        self._session.close()


if __name__ == "__main__":
    raise SystemExit(main())
