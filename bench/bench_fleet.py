"""The fleet at scale: lockstep and real time for N = 5, 10, 20, 32, 64 robots, against the
in-process reference measured in the same run.

    make bench-fleet          (python -m bench.bench_fleet [--sizes 5 10 20 32 64] [--modes lockstep realtime])
    make bench-fleet-quick    (python -m bench.bench_fleet --quick: N = 5, 20, 64, short runs)
    make bench-fleet-avoid    (python -m bench.bench_fleet --sizes 20 --avoid 45: collision avoidance on)

For each N a chain of N robots like paper-c-chain5 (a scripted leader, N-1 dual-mode followers
with its terminal controller (the slot-tracking law), F = [-20, 0], the same U, H and gains), at dt = 0.1, is
run in one process (the reference) and as the fleet over Zenoh through `fleet run` (router,
world, recorder, launcher, N agents; access control on), in lockstep (60 s of sim time) and in
real time (20 s; 60 s for N = 64). Printed per run:
  steps/s (lockstep) and its ratio to the reference; the world's step latency (poses of step
  k out -> the last cmd(k) in), median and p99; late and missing commands (real time);
  CPU per robot-step of every process of the fleet (router, world, recorder, launcher and
  agents: their CPU time over the steady part of the run, from /proc, divided by N x steps)
  and its ratio to the reference's; the agents' peak resident memory; the time from
  `fleet run` to a ready fleet (every liveliness token seen by the world).
The machine is shared and noisy: the reference runs in the same session, just before.
Results also go to runs/bench-fleet.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path

import numpy as np

from launch.analysis.runner import run_in_process
from launch.analysis.summary import cmd_sha256
from protocol.scenario import dumps, parse

TEMPLATE = Path(__file__).resolve().parent.parent / "launch" / "scenarios" / "paper-c-chain5.toml"
CLOCK_TICK = os.sysconf("SC_CLK_TCK")
WARM_UP = 10  # steps left out at each end of the steady window


def chain_scenario(n: int, duration: float, dt: float = 0.1) -> dict:
    """paper-c-chain5's tables with n robots at dt; follower j starts a few units off its slot."""
    raw = tomllib.loads(TEMPLATE.read_text())
    raw["scenario"].update(name=f"chain{n}", duration=duration, dt=dt)
    leader, template = raw["robots"][0], raw["robots"][1]
    rng = np.random.default_rng(n)
    robots = [leader]
    for j in range(2, n + 1):
        offset = rng.uniform([-8.0, -4.0, -0.1], [-2.0, 4.0, 0.1])
        pose = [-20.0 * (j - 1) + offset[0], offset[1], offset[2]]
        robots.append({**template, "id": str(j), "leader": str(j - 1), "pose": [float(x) for x in pose]})
    raw["robots"] = robots
    return raw


class CpuSampler:
    """CPU time (utime + stime, s) of the launcher and every child it records in pids.json,
    sampled every `period` seconds with monotonic timestamps, until stopped."""

    def __init__(self, launcher_pid: int, run_dir: Path, period: float = 0.05):
        self.launcher_pid, self.run_dir, self.period = launcher_pid, run_dir, period
        self.samples: list[tuple[int, dict[str, float]]] = []  # (monotonic ns, {name: cpu s})
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _pids(self) -> dict[str, int]:
        try:
            children = json.loads((self.run_dir / "pids.json").read_text())
        except (OSError, ValueError):
            children = {}
        return {"launcher": self.launcher_pid, **children}

    def _run(self) -> None:
        while not self._stop.is_set():
            cpu = {}
            for name, pid in self._pids().items():
                try:
                    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                    cpu[name] = (int(fields[11]) + int(fields[12])) / CLOCK_TICK
                except (OSError, IndexError, ValueError):
                    pass
            self.samples.append((time.monotonic_ns(), cpu))
            self._stop.wait(self.period)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def between(self, t0: int, t1: int) -> dict[str, float]:
        """CPU seconds each process used between monotonic t0 and t1 (linear interpolation)."""
        times = np.array([t for t, _ in self.samples], dtype=np.float64)
        names = {name for _, cpu in self.samples for name in cpu}
        used = {}
        for name in names:
            known = [(t, cpu[name]) for t, cpu in self.samples if name in cpu]
            ts, cs = np.array([t for t, _ in known], dtype=np.float64), np.array([c for _, c in known])
            if len(ts) < 2 or ts[0] > t0 or ts[-1] < t1:
                raise RuntimeError(f"the CPU samples of {name} do not cover the steady window: make the run longer")
            used[name] = float(np.interp(t1, ts, cs) - np.interp(t0, ts, cs))
        assert len(times) >= 2
        return used


def role(name: str) -> str:
    return "agents" if name.startswith("agent-") else name


def run_reference(scenario) -> dict:
    cpu0 = time.process_time()
    record = run_in_process(scenario)
    cpu = time.process_time() - cpu0
    n = len(scenario.robots)
    return {"record": record, "sps": scenario.steps / record.wall_time, "cpu_ms": cpu / (n * scenario.steps) * 1e3}


def run_fleet(path: Path, run_dir: Path, scenario, mode: str) -> dict:
    command = [sys.executable, "-m", "launch.cli", "run", str(path), "--run-dir", str(run_dir), "--quiet", "--mode", mode]
    launched = time.monotonic_ns()
    launcher = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sampler = CpuSampler(launcher.pid, run_dir)
    try:
        _, err = launcher.communicate(timeout=3600)
    finally:
        sampler.stop()
    if launcher.returncode != 0:
        raise RuntimeError(f"fleet run ({mode}) exited {launcher.returncode}:\n{err[-2000:]}")
    summary = json.loads((run_dir / "summary.json").read_text())
    timing = json.loads((run_dir / "timing.json").read_text())
    n, steps = len(scenario.robots), timing["steps"]
    first, last = WARM_UP, steps - WARM_UP
    window = timing["published_ns"][first], timing["published_ns"][last]
    cpu = sampler.between(*window)
    by_role: dict[str, float] = {}
    for name, seconds in cpu.items():
        by_role[role(name)] = by_role.get(role(name), 0.0) + seconds
    robot_steps = n * (last - first)
    latency = [x for x in timing["latency_ms"][first:last] if x is not None]
    agents = [p for name, p in summary["processes"].items() if name.startswith("agent-")]
    return {
        "mode": mode, "steps": steps, "sps": steps / timing["loop_s"],
        "latency_median_ms": float(np.median(latency)), "latency_p99_ms": float(np.percentile(latency, 99)),
        "late": sum(summary.get("late_commands", {}).values()), "missing": sum(summary.get("missing_commands", {}).values()),
        "cpu_ms": sum(cpu.values()) / robot_steps * 1e3, "cpu_ms_by_role": {r: s / robot_steps * 1e3 for r, s in by_role.items()},
        "agent_rss_max_mb": max(p["maxrss_mb"] for p in agents), "ready_s": (timing["ready_ns"] - launched) / 1e9,
        "cmd_sha256": {rid: r["cmd_sha256"] for rid, r in summary["robots"].items()},
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[5, 10, 20, 32, 64])
    parser.add_argument("--modes", nargs="+", choices=["lockstep", "realtime"], default=["lockstep", "realtime"])
    parser.add_argument("--lockstep-duration", type=float, default=60.0, help="sim time of a lockstep run (s)")
    parser.add_argument("--realtime-duration", type=float, default=20.0, help="wall = sim time of a real-time run (s)")
    parser.add_argument("--realtime-duration-64", type=float, default=60.0, help="the same for N >= 64")
    parser.add_argument("--quick", action="store_true", help="N = 5, 20, 64; 20 s lockstep, 5 s real-time runs")
    parser.add_argument("--out", type=Path, default=Path("runs") / "bench-fleet.json")
    parser.add_argument("--keep", type=Path, help="keep the runs' directories here (default: a temporary directory)")
    parser.add_argument("--avoid", type=float, metavar="RANGE",
                        help="with collision avoidance on, this sensing range (every robot avoids its neighbours in range)")
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.lockstep_duration, args.realtime_duration, args.realtime_duration_64 = [5, 20, 64], 20.0, 5.0, 5.0
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        tmp = args.keep or Path(scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        for n in args.sizes:
            for mode in args.modes:
                duration = args.lockstep_duration if mode == "lockstep" else (
                    args.realtime_duration_64 if n >= 64 else args.realtime_duration)
                path = Path(tmp) / f"chain{n}-{mode}.toml"
                raw = chain_scenario(n, duration)
                if args.avoid:
                    raw["defaults"]["safety"] = {"radius": 3.0, "avoid": True, "range": args.avoid, "accept_short_range": True}
                path.write_text(dumps(raw))
                scenario = parse(tomllib.loads(path.read_text()))
                reference = run_reference(scenario)
                result = run_fleet(path, Path(tmp) / f"run{n}-{mode}", scenario, mode)
                if mode == "lockstep":
                    result["identical"] = all(result["cmd_sha256"][r.id] == cmd_sha256(reference["record"].inputs[:, i])
                                              for i, r in enumerate(scenario.robots))
                result.update(n=n, ref_sps=reference["sps"], ref_cpu_ms=reference["cpu_ms"])
                del result["cmd_sha256"]
                rows.append(result)
                print(format_row(result), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=1) + "\n")
    print()
    print(format_table(rows))
    print(f"\nresults: {args.out}")
    return 0


def format_row(r: dict) -> str:
    return (f"N={r['n']} {r['mode']}: {r['steps']} steps, latency {r['latency_median_ms']:.1f}/{r['latency_p99_ms']:.1f} ms, "
            f"CPU {r['cpu_ms']:.2f} ms/robot-step ({r['cpu_ms'] / r['ref_cpu_ms']:.2f}x in-process), late {r['late']}, "
            f"missing {r['missing']}, ready {r['ready_s']:.1f} s")


def format_table(rows: list[dict]) -> str:
    head = (f"{'N':>3} {'mode':>8} {'steps':>5} {'ref st/s':>8} {'fleet st/s':>10} {'ratio':>6} {'latency med/p99 ms':>19} "
            f"{'late/missing':>12} {'CPU ms/robot-step':>17} {'vs ref':>6}  {'agents/world/rec/router/launcher':>33} "
            f"{'agent MB':>8} {'ready s':>7} {'identical':>9}")
    lines = [head]
    for r in rows:
        parts = r["cpu_ms_by_role"]
        split = "/".join(f"{parts.get(k, 0.0):.2f}" for k in ("agents", "world", "recorder", "router", "launcher"))
        sps = f"{r['sps']:>10.1f} {r['sps'] / r['ref_sps']:>6.2f}" if r["mode"] == "lockstep" else f"{'-':>10} {'-':>6}"
        lines.append(
            f"{r['n']:>3} {r['mode']:>8} {r['steps']:>5} {r['ref_sps']:>8.1f} {sps} "
            f"{r['latency_median_ms']:>9.2f}/{r['latency_p99_ms']:<9.2f} {r['late']:>6}/{r['missing']:<5} "
            f"{r['cpu_ms']:>17.3f} {r['cpu_ms'] / r['ref_cpu_ms']:>6.2f}  {split:>33} {r['agent_rss_max_mb']:>8.1f} "
            f"{r['ready_s']:>7.1f} {str(r.get('identical', '-')):>9}")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
