"""`make demo-hosts` again and again: does a good run over hosts ever fail, at teardown or before?

    python -m bench.repeat_hosts [--times 20]

Each round is what `make demo-hosts` does: paper-c-chain5 over three simulated hosts in
lockstep, compared bit for bit with the in-process run, then in real time (needs root and
iproute2, as the demo). Printed per round and run: the exit code, late and missing commands,
the router's time from its stop to its exit, and any teardown warning; at the end the count of
rounds that failed. It exits 1 if any did.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

RUNS = {"lockstep": Path("runs/repeat-hosts"), "realtime": Path("runs/repeat-hosts-realtime")}


def _run(mode: str) -> tuple[int, dict | None]:
    code = subprocess.run([sys.executable, "-m", "launch.hosts.simulated", "--run-dir", str(RUNS[mode]), "--mode", mode],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode
    try:
        return code, json.loads((RUNS[mode] / "summary.json").read_text())
    except (OSError, ValueError):
        return code, None


def _compare() -> int:
    reference = RUNS["lockstep"] / "reference.json"
    fleet = [sys.executable, "-m", "launch.cli"]
    subprocess.run([*fleet, "run", "paper-c-chain5", "--in-process", "--quiet", "--summary", str(reference)],
                   stdout=subprocess.DEVNULL, check=True)
    return subprocess.run([*fleet, "compare", str(RUNS["lockstep"] / "summary.json"), str(reference)],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--times", type=int, default=20)
    args = parser.parse_args(argv)
    failed = 0
    for n in range(1, args.times + 1):
        began, cells, bad = time.monotonic(), [], False
        for mode in RUNS:
            code, summary = _run(mode)
            if mode == "lockstep" and code == 0:
                code = _compare()  # bit-identical to the in-process run, as make demo-hosts checks
            bad |= code != 0
            if summary is None:
                cells.append(f"{mode} exit {code}, no summary")
                continue
            router = summary["processes"]["router"]
            late, missing = (sum(summary.get(key, {}).values()) for key in ("late_commands", "missing_commands"))
            warned = len(summary.get("teardown_warnings") or [])
            bad |= warned > 0
            cells.append(f"{mode} exit {code}, late {late}, missing {missing}, router closed in {router['stop_s']} s"
                         f"{f', {warned} teardown warnings' if warned else ''}")
        failed += bad
        print(f"round {n}: {'FAILED' if bad else 'ok'} ({time.monotonic() - began:.0f} s): {'; '.join(cells)}", flush=True)
    print(f"{args.times - failed} of {args.times} rounds ok")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
