"""A long real-time run, for memory growth and rare late commands: `make soak`.

    python -m bench.soak [--robots 32] [--minutes 10]

bench-fleet's chain of N robots (its leader's script repeated; dt = 0.1, recorder and access control on) runs in real time
through `fleet run` for the given time; the run directory is kept (runs/soak-<time>/). The
launcher samples every process's resident memory every 5 s (summary.json: processes.<name>.
rss_mb). Printed: late and missing commands, the world's step latency, and per process its
resident memory after the first minute, at the end, and the growth in between. It exits 1
unless there is no late or missing command and no process grew by 5 MB or more.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.bench_fleet import chain_scenario
from protocol.scenario import dumps

GROWTH_LIMIT_MB = 5.0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=32)
    parser.add_argument("--minutes", type=float, default=10.0)
    args = parser.parse_args(argv)
    run_dir = Path("runs") / f"soak-{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir.mkdir(parents=True)
    path = run_dir / "scenario.toml"
    raw = chain_scenario(args.robots, args.minutes * 60.0)
    leader = raw["robots"][0]  # its 60-s script, repeated: standing still after it, the followers (v >= 15) could not keep formation
    leader["script"] = leader["script"] * math.ceil(args.minutes * 60.0 / sum(s[2] for s in leader["script"]))
    path.write_text(dumps(raw))
    command = [sys.executable, "-m", "launch.cli", "run", str(path), "--mode", "realtime", "--run-dir", str(run_dir), "--quiet"]
    print(f"soak: {args.robots} robots in real time for {args.minutes:g} min -> {run_dir}", flush=True)
    result = subprocess.run(command)
    summary = json.loads((run_dir / "summary.json").read_text())
    timing = json.loads((run_dir / "timing.json").read_text())
    late, missing = sum(summary["late_commands"].values()), sum(summary["missing_commands"].values())
    latency = [x for x in timing["latency_ms"] if x is not None]
    print(f"outcome {summary['outcome']}, {summary['steps']} steps; late {late}, missing {missing}; "
          f"step latency median {np.median(latency):.1f} ms, p99 {np.percentile(latency, 99):.1f} ms, max {max(latency):.1f} ms")
    worst = 0.0
    print(f"{'process':>12} {'after 1 min MB':>14} {'end MB':>8} {'growth MB':>9}")
    for name, process in summary["processes"].items():
        memory = process.get("rss_mb")
        if memory:
            worst = max(worst, memory["growth_after_warm_up"])
            print(f"{name:>12} {memory['after_warm_up']:>14.1f} {memory['last']:>8.1f} {memory['growth_after_warm_up']:>+9.2f}")
    ok = result.returncode == 0 and late == 0 and missing == 0 and worst < GROWTH_LIMIT_MB
    print(f"largest growth {worst:+.2f} MB (limit {GROWTH_LIMIT_MB:g}); {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
