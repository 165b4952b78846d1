"""A long real-time run, for memory growth and rare late commands: `make soak`.

    python -m bench.soak [--robots 32] [--minutes 10] [--part-minutes 1] [--live]

bench-fleet's chain of N robots (its leader's script repeated; dt = 0.1, recorder and access control on) runs in real time
through `fleet run` for the given time; the run directory is kept (runs/soak-<time>/). The
launcher samples every process's resident memory every 5 s (summary.json: processes.<name>.
rss_mb). Printed: late and missing commands, the world's step latency, per process its
resident memory after the first minute, at the end and at most after the first minute, and the
world steps that took more than 20 ms of its CPU after start-up, with the phase that took it.

The recording is written in parts of --part-minutes ([recording] part_minutes): within a part
the recorder's memory grows with the file (the rerun SDK's chunk index, docs/recording.md) and
a new part returns it, so the part's length bounds it; the recorder is judged by its trend (its
peak in the last third of the run against its peak in the first) and its bound is printed. It
exits 1 unless there is no late or missing command, no other process rose more than 1 MB above
its size after the first minute, the recorder's trend is under 1 MB, and no world step after
start-up took more than 20 ms of CPU. With --live, the live view's server is printed and not
judged: it keeps the whole stream for viewers that attach late, up to its memory limit.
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

GROWTH_LIMIT_MB = 1.0  # above a process's size after the first minute, at any sample after it
WORLD_STEP_CPU_MS = 20.0  # the world's CPU in one step, after start-up
START_UP_STEPS = 10


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=32)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--part-minutes", type=float, default=1.0, help="recording.part_minutes (0: one file)")
    parser.add_argument("--live", action="store_true", help="serve the recording live (fleet run --live): its server's cost")
    args = parser.parse_args(argv)
    run_dir = Path("runs") / f"soak-{time.strftime('%Y%m%d-%H%M%S')}"
    run_dir.mkdir(parents=True)
    path = run_dir / "scenario.toml"
    raw = chain_scenario(args.robots, args.minutes * 60.0)
    leader = raw["robots"][0]  # its 60-s script, repeated: standing still after it, the followers (v >= 15) could not keep formation
    leader["script"] = leader["script"] * math.ceil(args.minutes * 60.0 / sum(s[2] for s in leader["script"]))
    path.write_text(dumps(raw))
    command = [sys.executable, "-m", "launch.cli", "run", str(path), "--mode", "realtime", "--run-dir", str(run_dir), "--quiet",
               "--set", f"recording.part_minutes={args.part_minutes}", *(["--live"] if args.live else [])]
    print(f"soak: {args.robots} robots in real time for {args.minutes:g} min -> {run_dir}", flush=True)
    result = subprocess.run(command)
    summary = json.loads((run_dir / "summary.json").read_text())
    timing = json.loads((run_dir / "timing.json").read_text())
    late, missing = sum(summary["late_commands"].values()), sum(summary["missing_commands"].values())
    latency = [x for x in timing["latency_ms"] if x is not None]
    print(f"outcome {summary['outcome']}, {summary['steps']} steps; late {late}, missing {missing}; "
          f"step latency median {np.median(latency):.1f} ms, p99 {np.percentile(latency, 99):.1f} ms, max {max(latency):.1f} ms")
    worst, trend = 0.0, 0.0
    print(f"{'process':>12} {'after 1 min MB':>14} {'end MB':>8} {'growth MB':>9} {'peak above MB':>13} {'peaks by thirds MB':>22}")
    for name, process in summary["processes"].items():
        memory = process.get("rss_mb")
        if memory:
            peak = memory["max_after_warm_up"] - memory["after_warm_up"]
            thirds = memory["max_by_thirds"]
            if name == "recorder":  # its file's chunk index grows within a part: judged by its trend (module doc)
                trend, bound = thirds[-1] - thirds[0], peak
            elif name != "live":  # (the live view's server keeps the whole stream for late viewers: not judged)
                worst = max(worst, peak)
            print(f"{name:>12} {memory['after_warm_up']:>14.1f} {memory['last']:>8.1f} {memory['growth_after_warm_up']:>+9.2f} "
                  f"{peak:>+13.2f} {' / '.join(f'{x:.1f}' for x in thirds):>22}")
    print(f"recording: {summary['recording'].get('parts')} parts of {args.part_minutes:g} min; the recorder rose at most "
          f"{bound:+.2f} MB above its size after the first minute, and its peak in the last third of the run is {trend:+.2f} MB "
          f"from its peak in the first (limit {GROWTH_LIMIT_MB:g}: no trend)")
    slow = world_stalls(timing)
    cpu = [x for x in timing["world_cpu_ms"][START_UP_STEPS:] if x is not None]
    print(f"world CPU per step after start-up: median {np.median(cpu):.2f} ms, p99 {np.percentile(cpu, 99):.2f} ms, "
          f"max {max(cpu):.2f} ms; {len(slow)} steps over {WORLD_STEP_CPU_MS:g} ms")
    for line in slow[:10]:
        print("  " + line)
    ok = result.returncode == 0 and late == 0 and missing == 0 and worst <= GROWTH_LIMIT_MB and trend <= GROWTH_LIMIT_MB and not slow
    print(f"largest rise of any other process above its size after the first minute {worst:+.2f} MB (limit {GROWTH_LIMIT_MB:g}); "
          f"{'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


def world_stalls(timing: dict) -> list[str]:
    """The world steps after start-up whose phases took more than WORLD_STEP_CPU_MS of its CPU, each
    with its phases, the kernel's run delay (not always a wait on 6.18: docs/performance.md) and
    the host's steal."""
    phases = timing["phase_cpu_ms"]
    out = []
    for k in range(START_UP_STEPS, len(phases["measure"])):
        parts = {name: values[k] for name, values in phases.items()}
        if sum(parts.values()) > WORLD_STEP_CPU_MS:
            wait, steal = timing["world_wait_ms"][k], timing["steal_ms"][k]
            out.append(f"step {k}: {sum(parts.values()):.1f} ms ({', '.join(f'{n} {v:.1f}' for n, v in parts.items())}); "
                       f"run delay {wait} ms, steal {steal} ms")
    return out


if __name__ == "__main__":
    raise SystemExit(main())
