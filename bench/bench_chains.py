"""Formations that hold at length: long chains in one process, and the demo chain's inputs.

    make bench-chains    (python -m bench.bench_chains [--seed 1] [--quick])

Chains of paper-c-chain5's robots, gains and U behind its scripted root: follower j starts at
(-20 (j - 1) + a, b) with heading c, a uniform in [-6, -1], b in [-3, 3], c in [-0.08, 0.08]
(seeded). Each chain runs in process (no messaging) with the scenario's settings (the
slot-tracking terminal law, X_f computed, w's rate limited to 0.15 per step, one invariance
step), without the rate limit (dw = inf, and (9) alone) and with the paper's
robust law (12) as terminal law (its ball X_f, invariance_steps = 10, no rate limit: the method
before the tracking law), in the same run:

    chain20       20 robots, dt = 0.2, 60 s (the root's last 20 s straight)
    chain64       64 robots, dt = 0.1, 30 s
    chain64-long  64 robots, dt = 0.1, 100 s (the scenario's settings only): time for the root's
                  last turn to travel down the chain (63 links of 20 at speed 30 take 42 s)

Printed per run: the followers' relaxed steps (min / median / max), the final position error
|(dx, dy)| (median / max), the followers over 0.5 at the end, the median total variation of w
per unit time, the w jumps (more than half of U's width in one step; median / max) and the
largest string gain (launch/analysis/smoothness.py). Then paper-c-chain5 (`make demo`'s chain)
per robot: w jumps, those into terminal mode, total variation of w, and robot 5's over robot 2's.
Results also go to runs/bench-chains.json.
"""

from __future__ import annotations

import argparse
import json
import time
import tomllib
from pathlib import Path

import numpy as np

from launch.analysis.runner import run_in_process
from launch.analysis.summary import build_summary
from protocol.scenario import load, parse

TEMPLATE = Path(__file__).resolve().parent.parent / "launch" / "scenarios" / "paper-c-chain5.toml"
CHAINS = {"chain20": (20, 0.2, 60.0), "chain64": (64, 0.1, 30.0), "chain64-long": (64, 0.1, 100.0)}
FREE = {"limits.dw": "inf"}  # no rate limit
PAPER = {"mpc.terminal": '"robust"', "mpc.invariance_steps": 10, **FREE}
SETTINGS = (("scenario's", None), ("no rate limit, M=0", {**FREE, "mpc.invariance_steps": 0}), ("paper's robust, M=10", PAPER))


def long_chain(n: int, dt: float, duration: float, rng: np.random.Generator, overrides: dict | None = None) -> dict:
    """paper-c-chain5's tables with n robots, its root's script, followers drawn as the module says."""
    raw = tomllib.loads(TEMPLATE.read_text())
    raw["scenario"].update(name=f"chain{n}", duration=duration, dt=dt)
    root, template = raw["robots"][0], raw["robots"][1]
    scripted = sum(segment[2] for segment in root["script"])
    if duration > scripted:  # the root drives on straight (a script stops the robot at its end)
        root = {**root, "script": [*root["script"], [root["script"][-1][0], 0.0, duration - scripted]]}
    robots = [root]
    for j in range(2, n + 1):
        a, b, c = rng.uniform(-6.0, -1.0), rng.uniform(-3.0, 3.0), rng.uniform(-0.08, 0.08)
        robots.append({**template, "id": str(j), "leader": str(j - 1), "pose": [-20.0 * (j - 1) + a, b, c]})
    raw["robots"] = robots
    for key, value in (overrides or {}).items():
        section, name = key.split(".")
        raw["defaults"][section][name] = tomllib.loads(f"x = {value}")["x"]
    return raw


def chain_figures(summary: dict) -> dict:
    followers = [r for r in summary["robots"].values() if r["leader"] is not None]
    relaxed = [r["mode_steps"].get("relaxed", 0) for r in followers]
    final = [float(np.hypot(r["final_error"]["dx"], r["final_error"]["dy"])) for r in followers]
    jumps = [r["smoothness"]["w_jumps"] for r in followers]
    gain = summary["string_gain"]
    return {
        "followers": len(followers), "relaxed_steps": [min(relaxed), float(np.median(relaxed)), max(relaxed)],
        "final_error": [float(np.median(final)), max(final)], "over_0_5": sum(e > 0.5 for e in final),
        "tv_w_per_time_median": float(np.median([r["smoothness"]["tv_w_per_time"] for r in followers])),
        "w_jumps": [float(np.median(jumps)), max(jumps)], "string_gain_max": None if gain is None else gain["max"],
        "string_gain_robot": None if gain is None else gain["robot"],
    }


def demo_figures(overrides: dict | None = None) -> dict:
    scenario = load(TEMPLATE, [f"defaults.{k}={v}" for k, v in (overrides or {}).items()])
    summary = build_summary(scenario, run_in_process(scenario), mode="in-process")
    robots = {rid: {key: r["smoothness"][key] for key in ("w_jumps", "w_jumps_terminal", "tv_w_per_time")}
              for rid, r in summary["robots"].items()}
    return {"robots": robots, "tv_w_ratio_5_over_2": robots["5"]["tv_w_per_time"] / robots["2"]["tv_w_per_time"],
            "relaxed_steps": {rid: r["mode_steps"].get("relaxed", 0) for rid, r in summary["robots"].items()},
            "string_gain": summary["string_gain"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="chain20 and the demo chain only")
    parser.add_argument("--out", type=Path, default=Path("runs") / "bench-chains.json")
    args = parser.parse_args(argv)
    results = {"seed": args.seed, "chains": {}}
    print(f"{'chain':<12} {'settings':<22} {'relaxed min/med/max':>20} {'final err med/max':>18} {'>0.5':>5} "
          f"{'TV w/t med':>10} {'w jumps med/max':>15} {'string gain':>16} {'wall s':>7}")
    for name, (n, dt, duration) in CHAINS.items():
        if args.quick and name != "chain20":
            continue
        for label, overrides in SETTINGS[:1] if name.endswith("-long") else SETTINGS:
            rng = np.random.default_rng(args.seed)  # the same starts for both settings
            scenario = parse(long_chain(n, dt, duration, rng, overrides))
            started = time.perf_counter()
            record = run_in_process(scenario)
            wall = time.perf_counter() - started
            figures = {**chain_figures(build_summary(scenario, record, mode="in-process")), "wall_s": wall}
            results["chains"][f"{name}, {label}"] = figures
            r, e, j = figures["relaxed_steps"], figures["final_error"], figures["w_jumps"]
            gain = "-" if figures["string_gain_max"] is None else f"{figures['string_gain_max']:.2f} (robot {figures['string_gain_robot']})"
            print(f"{name:<12} {label:<22} {r[0]:>6}/{r[1]:>5.0f}/{r[2]:<6}  {e[0]:>8.2f}/{e[1]:<8.2f} "
                  f"{figures['over_0_5']:>2}/{figures['followers']:<2} {figures['tv_w_per_time_median']:>10.3f} "
                  f"{j[0]:>7.0f}/{j[1]:<7} {gain:>16} {wall:>7.1f}", flush=True)
    for label, overrides in SETTINGS:
        demo = results[f"demo, {label}"] = demo_figures(overrides)
        print(f"paper-c-chain5 (make demo's chain), {label}: robot, w jumps (into terminal mode), TV w per unit time, relaxed steps")
        for rid, r in demo["robots"].items():
            print(f"  {rid}: {r['w_jumps']:>3} ({r['w_jumps_terminal']:>3})  {r['tv_w_per_time']:.3f}  {demo['relaxed_steps'][rid]}")
        print(f"  robot 5's TV of w over robot 2's: {demo['tv_w_ratio_5_over_2']:.2f}; string gain max "
              f"{demo['string_gain']['max']:.2f} (robot {demo['string_gain']['robot']})")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1) + "\n")
    print(f"results: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
