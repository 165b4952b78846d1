"""Lockstep fleet throughput and latency for N = 5, 10, 20 robots, against the in-process reference.

    make bench-fleet          (python -m bench.bench_fleet [--sizes 5 10 20] [--duration 20])

For each N a chain of N robots like paper-c-chain5 (a scripted leader, N-1 dual-mode followers
with the robust terminal controller, F = [-20, 0], the same U, H and gains) is run twice in
this same session: in one process (the reference) and as the fleet over Zenoh in lockstep
(router, world, recorder, N agents) through `fleet run`. Printed per N:
  steps/s of both and their ratio; the step latency (world: poses of step k out -> the last
  cmd(k) in), median and p99; CPU per robot-step (each agent's CPU time between its first and
  last telemetry, per step); peak resident memory per agent process (from the kernel's rusage).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import numpy as np

from launch.runner import run_in_process
from launch.scenario import dumps, parse
from launch.summary import cmd_sha256

TEMPLATE = Path(__file__).resolve().parent.parent / "launch" / "scenarios" / "paper-c-chain5.toml"


def chain_scenario(n: int, duration: float) -> dict:
    """paper-c-chain5's tables with n robots; follower j starts a few units off its slot."""
    raw = tomllib.loads(TEMPLATE.read_text())
    raw["scenario"]["name"] = f"chain{n}"
    raw["scenario"]["duration"] = duration
    leader = raw["robots"][0]
    template = raw["robots"][1]
    rng = np.random.default_rng(n)
    robots = [leader]
    for j in range(2, n + 1):
        offset = rng.uniform([-8.0, -4.0, -0.1], [-2.0, 4.0, 0.1])
        pose = [-20.0 * (j - 1) + offset[0], offset[1], offset[2]]
        robots.append({**template, "id": str(j), "leader": str(j - 1), "pose": [float(x) for x in pose]})
    raw["robots"] = robots
    return raw


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[5, 10, 20])
    parser.add_argument("--duration", type=float, default=20.0, help="sim time per run")
    args = parser.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            raw = chain_scenario(n, args.duration)
            path = Path(tmp) / f"chain{n}.toml"
            path.write_text(dumps(raw))
            scenario = parse(tomllib.loads(path.read_text()))
            reference = run_in_process(scenario)
            run_dir = Path(tmp) / f"run{n}"
            result = subprocess.run([sys.executable, "-m", "launch.cli", "run", str(path), "--run-dir", str(run_dir), "--quiet"],
                                    capture_output=True, text=True, timeout=1800)
            if result.returncode != 0:
                print(result.stderr[-2000:], file=sys.stderr)
                return 1
            summary = json.loads((run_dir / "summary.json").read_text())
            timing = json.loads((run_dir / "timing.json").read_text())
            identical = all(summary["robots"][r.id]["cmd_sha256"] == cmd_sha256(reference.inputs[:, i])
                            for i, r in enumerate(scenario.robots))
            latency = timing["step_latency_ms"]
            agents = [p for name, p in summary["processes"].items() if name.startswith("agent-")]
            cpu = [r["cpu_ms_per_step"] for r in summary["robots"].values() if "cpu_ms_per_step" in r]
            rows.append({
                "n": n, "steps": scenario.steps,
                "ref_sps": scenario.steps / reference.wall_time, "fleet_sps": timing["steps"] / timing["loop_s"],
                "lat_med": statistics.median(latency), "lat_p99": float(np.percentile(latency, 99)),
                "cpu_ms": statistics.mean(cpu), "cpu_max": max(cpu),
                "mem_max": max(p["maxrss_mb"] for p in agents), "identical": identical,
            })
    print(f"{'N':>3} {'steps':>5} {'in-process st/s':>15} {'fleet st/s':>10} {'ratio':>6} {'latency med/p99 ms':>19} "
          f"{'CPU ms/robot-step mean/max':>27} {'agent peak MB':>13} {'bit-identical':>13}")
    for r in rows:
        print(f"{r['n']:>3} {r['steps']:>5} {r['ref_sps']:>15.1f} {r['fleet_sps']:>10.1f} {r['fleet_sps'] / r['ref_sps']:>6.2f} "
              f"{r['lat_med']:>9.2f}/{r['lat_p99']:<9.2f} {r['cpu_ms']:>13.3f}/{r['cpu_max']:<13.3f} {r['mem_max']:>13.1f} {str(r['identical']):>13}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
