"""The ROS 2 bridge measured: what it adds between a decision and a robot's velocity command, its
CPU per robot-step against the simulated world's in the same session, and 20 robots at 10 Hz.

    make bench-ros2          (python -m bench.bench_ros2 [--sizes 5 20] [--duration 30])

For each N a chain of N TurtleBot-class robots like turtlebot-chain5 (slots 0.5 m apart, its U,
controllers and [plant]; follower j starts a few cm off its slot) runs in real time at dt = 0.1
(10 Hz) twice: through the bridge against `fleet ros2-sim`'s simulated robots (odometry at 50 Hz,
TwistStamped commands), and with the world simulating the same robots itself ([plant] kind =
"simulated": the baseline). Printed per run: late and missing commands; the bridge's forwarding
time (a decision's Zenoh receipt -> its cmd_vel published, in the bridge: timing.json); the ROS 2
delivery (the TwistStamped's stamp -> an independent rclpy subscriber's receipt, on this
machine); the world process's CPU per robot-step (its CPU time over the run / (N x steps),
from the launcher's summary) and the ratio bridge / simulated world. ROS 2 traffic stays on
this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, a ROS_DOMAIN_ID of the bench's own).
Results also go to runs/bench-ros2.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

from protocol.scenario import dumps

TEMPLATE = Path(__file__).resolve().parent.parent / "launch" / "scenarios" / "turtlebot-chain5.toml"


def turtlebot_chain(n: int, duration: float, *, ros2: bool) -> dict:
    raw = tomllib.loads(TEMPLATE.read_text())
    raw["scenario"].update(name=f"turtlebot-chain{n}", duration=duration)
    leader, template = raw["robots"][0], raw["robots"][1]
    rng = np.random.default_rng(n)
    robots = [leader]
    for j in range(2, n + 1):
        offset = rng.uniform([-0.15, -0.1, -0.1], [-0.05, 0.1, 0.1])
        robots.append({**template, "id": str(j), "leader": str(j - 1), "pose": [float(-0.5 * (j - 1) + offset[0]), float(offset[1]), float(offset[2])]})
    raw["robots"] = robots
    if ros2:
        raw["plant"]["twist"] = "TwistStamped"
    else:
        raw["plant"] = {"kind": "simulated"}
    return raw


def run(n: int, duration: float, *, ros2: bool, work: Path) -> dict:
    path = work / f"chain{n}-{'ros2' if ros2 else 'sim'}.toml"
    path.write_text(dumps(turtlebot_chain(n, duration, ros2=ros2)))
    run_dir = work / path.stem
    from world.ros2.probe import CommandProbe

    delivery = CommandProbe([f"/robot{j}/cmd_vel" for j in range(1, n + 1)]) if ros2 else None
    command = [sys.executable, "-m", "launch.cli", "run", str(path), "--mode", "realtime", "--run-dir", str(run_dir), "--quiet",
               *(["--ros2-sim"] if ros2 else [])]
    started = time.monotonic()
    result = subprocess.run(command, capture_output=True, text=True, timeout=duration + 180)
    if delivery is not None:
        delivery.close()
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed ({result.returncode}):\n{result.stderr[-3000:]}")
    summary = json.loads((run_dir / "summary.json").read_text())
    timing = json.loads((run_dir / "timing.json").read_text())
    world = summary["processes"]["world"]
    steps = summary["steps"]
    out = {"n": n, "plant": "ros2" if ros2 else "simulated", "steps": steps, "wall_s": round(time.monotonic() - started, 1),
           "late": sum(summary["late_commands"].values()), "missing": sum(summary["missing_commands"].values()),
           "world_cpu_ms_per_robot_step": world["cpu_s"] * 1e3 / (n * steps), "world_maxrss_mb": world["maxrss_mb"]}
    if ros2:
        out["forward_ms"] = timing["plant"]["forward_ms"]
        ms = np.array(delivery.ms[len(delivery.ms) // 10:])  # the first tenth: discovery and start-up
        out["ros2_delivery_ms"] = {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "n": int(len(ms))}
        out["plant_events"] = summary["plant"]["events"]
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[5, 20])
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--out", type=Path, default=Path("runs/bench-ros2.json"))
    args = parser.parse_args(argv)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("ROS_DOMAIN_ID", str(30 + os.getpid() % 70))
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-ros2-") as tmp:
        for n in args.sizes:
            base = run(n, args.duration, ros2=False, work=Path(tmp))
            bridge = run(n, args.duration, ros2=True, work=Path(tmp))
            bridge["cpu_ratio_to_simulated"] = bridge["world_cpu_ms_per_robot_step"] / base["world_cpu_ms_per_robot_step"]
            rows += [base, bridge]
            f, d = bridge["forward_ms"], bridge["ros2_delivery_ms"]
            print(f"N = {n:>2}, {args.duration:g} s at 10 Hz: simulated world {base['late']} late / {base['missing']} missing, "
                  f"{base['world_cpu_ms_per_robot_step']:.3f} ms CPU per robot-step; bridge {bridge['late']} late / "
                  f"{bridge['missing']} missing, {bridge['world_cpu_ms_per_robot_step']:.3f} ms CPU per robot-step "
                  f"({bridge['cpu_ratio_to_simulated']:.1f}x), forwarding median {f['median']:.3f} ms p99 {f['p99']:.3f} ms, "
                  f"ROS 2 delivery median {d['median']:.3f} ms p99 {d['p99']:.3f} ms; events {bridge['plant_events'] or 'none'}",
                  flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=1) + "\n")
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
