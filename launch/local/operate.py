"""`fleet ctl RUN_DIR reshape FILE [--at STEP]` and `fleet ctl RUN_DIR route FILE [--at STEP]`:
change a running fleet, as its operator (operator.json5: the one credential that may ask).

FILE holds [robots.<id>] tables with the fields that change (protocol/scenario/changes.py):
leader and setpoint (or polar_setpoint) for a reshape, a root's script or waypoints for a
route. The change is checked here against the run's scenario (so a bad one is refused before
anything is sent) and then by the world, which is the one to accept it, against the scenario
the run's changes so far have left: it answers with the step the change takes effect at (STEP,
or LEAD_STEPS after the step it is at), or the one-line reason it cannot. Either way nothing
else happens to the run.

Exit 0: accepted (the step is printed); 2: refused, or a bad FILE or RUN_DIR; 1: the run
cannot be reached (it has ended).
"""

from __future__ import annotations

import json
import sys
import tomllib
from pathlib import Path

ANSWER_S = 5.0  # s: the world answers within a step; a change that compiles a new problem is checked in about 0.5 s


def operate(run_dir: Path, action: str, path: Path, at: int | None, *, out=sys.stdout) -> int:
    from protocol.scenario import ScenarioError, load
    from protocol.scenario.changes import apply, read_change

    try:
        info = json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError):
        print(f"fleet ctl: {run_dir} is not a run directory (no readable run.json)", file=sys.stderr)
        return 2
    try:
        raw = tomllib.loads(Path(path).read_text())
        scenario = load(info["scenario_path"], info.get("overrides", []))
        change = read_change(raw, at=at if at is not None else scenario.steps - 1, kind=action)
        apply(scenario, change)  # the fields and their values; the world checks it again on the run as it is now
    except OSError as error:
        print(f"fleet ctl: {path}: {error.strerror}", file=sys.stderr)
        return 2
    except tomllib.TOMLDecodeError as error:
        print(f"fleet ctl: {path}: not valid TOML: {error}", file=sys.stderr)
        return 2
    except ScenarioError as error:
        print(f"fleet ctl: {action} refused: {error}", file=sys.stderr)
        return 2
    import msgpack

    from protocol.bus import ConnectError, observer_session
    from protocol.keys import Keys

    try:
        session = observer_session(info.get("operator"), info["router"], timeout=2.0)  # (None: an --insecure run)
    except ConnectError:
        print(f"fleet ctl: cannot reach the run's router {info['router']}: the run has ended", file=sys.stderr)
        return 1
    try:
        request = msgpack.packb({"at": at, "kind": action, "robots": change.robots})
        replies = list(session.get(Keys(info["run"]).operator_change, payload=request, timeout=ANSWER_S))
    finally:
        session.close()
    for reply in replies:
        if reply.ok is not None:
            answer = msgpack.unpackb(reply.ok.payload.to_bytes())
            print(f"change {answer['change']} accepted: takes effect at step {answer['at']} (t = {answer['t']:.2f})", file=out)
            return 0
        if reply.err is not None:
            print(f"fleet ctl: {action} refused: {msgpack.unpackb(reply.err.payload.to_bytes())['refused']}", file=sys.stderr)
            return 2
    print(f"fleet ctl: the world of run {info['run']} did not answer within {ANSWER_S:g} s: the run has ended", file=sys.stderr)
    return 1
