"""The `fleet` command: `fleet check SCENARIO`, `fleet run SCENARIO --in-process`.

Exit codes: 0 success, 2 bad scenario or arguments (one line naming the field), 1 a run failed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from launch.scenario import ScenarioError, load


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fleet", description="Leader-follower formations under dual-mode MPC")
    sub = parser.add_subparsers(dest="command", required=True)

    def scenario_args(p):
        p.add_argument("scenario", help="scenario TOML file")
        p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                       help="override a scenario value (TOML syntax), e.g. scenario.dt=0.1 or robots.2.mpc.H=8")

    check = sub.add_parser("check", help="validate a scenario file")
    scenario_args(check)
    run = sub.add_parser("run", help="run a scenario")
    scenario_args(run)
    run.add_argument("--in-process", action="store_true", help="run the single-process reference runner")
    run.add_argument("--summary", type=Path, help="write the summary JSON here")
    run.add_argument("--quiet", action="store_true", help="print no progress")
    return parser


def _progress(done: int, total: int) -> None:
    if done == total or done % max(1, total // 20) == 0:
        print(f"\r  step {done}/{total}", end="" if done < total else "\n", file=sys.stderr, flush=True)


def run_command(args) -> int:
    from launch.runner import run_in_process
    from launch.summary import build_summary, format_summary

    scenario = load(args.scenario, args.overrides)
    if not args.in_process:
        print("fleet run: distributed runs are not available yet; use --in-process", file=sys.stderr)
        return 2
    record = run_in_process(scenario, progress=None if args.quiet else _progress)
    summary = build_summary(scenario, record, mode="in-process")
    print(format_summary(summary))
    if args.summary is not None:
        args.summary.parent.mkdir(parents=True, exist_ok=True)
        args.summary.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"summary written to {args.summary}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "check":
            scenario = load(args.scenario, args.overrides)
            print(f"{args.scenario}: ok ({len(scenario.robots)} robots, {scenario.steps} steps of {scenario.dt})")
            return 0
        return run_command(args)
    except ScenarioError as error:
        print(f"scenario error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
