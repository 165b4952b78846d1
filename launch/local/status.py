"""`fleet ctl RUN_DIR status`: a running fleet at a glance, read off its bus as the run's
observer (observer.json5, subscribe-only: it can change nothing).

For WINDOW seconds it takes the newest decision of every robot, the newest poses and the robots'
liveliness tokens, and prints a line per robot: its leader, whether its process is alive, its
mode, its avoidance state, its position and heading error (from its own decision), and the step
its last decision was for ("spare" after it for a spare); the run's changes above it. Exit 0 with the table; 1 if the run cannot be reached (it has
ended); 2 if RUN_DIR is not a run directory.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import threading
import time
from pathlib import Path

CONNECT_S = 2.0  # s: a run's router on this host answers in milliseconds
WINDOW = 1.5  # s: a decision of every robot at any dt the scenarios use (0.05-0.2 s) and a lost sample


def status(run_dir: Path, *, window: float = WINDOW, out=sys.stdout) -> int:
    try:
        info = json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError):
        print(f"fleet ctl: {run_dir} is not a run directory (no readable run.json)", file=sys.stderr)
        return 2
    from protocol.bus import ConnectError, Rejections, decode_observed, observer_session
    from protocol.keys import Keys
    from protocol.scenario import load

    scenario = load(info["scenario_path"], info.get("overrides", []))
    keys, ids = Keys(info["run"]), tuple(r.id for r in scenario.robots)
    rows = {"poses": len(ids), **{rid: scenario.plan_length(rid) for rid in ids}}
    newest: dict[str, object] = {}
    poses_k = [-1]
    changes: list = []  # the run's changes, as the newest poses carry them
    lock = threading.Lock()
    rejections = Rejections(logging.getLogger("fleet ctl"))  # a bad message is counted and left out

    def on_sample(sample) -> None:
        observed = decode_observed(keys, ids, str(sample.key_expr), sample.payload.to_bytes(), rows, rejections)
        if observed is None:
            return
        family, subject, message = observed
        with lock:
            if family == "decision" and (subject not in newest or message.k >= newest[subject].k):
                newest[subject] = message
            elif family == "poses":
                poses_k[0] = max(poses_k[0], message.k)
                if len(message.changes) > len(changes):
                    changes[:] = message.changes

    try:
        session = observer_session(info.get("observer"), info["router"], timeout=CONNECT_S)
    except ConnectError:
        print(f"fleet ctl: cannot reach the run's router {info['router']}: the run has ended", file=sys.stderr)
        return 1
    try:
        began = time.monotonic()
        subscribers = [session.declare_subscriber(key, on_sample) for key in (keys.all_decisions, keys.poses)]
        alive = {parsed[1] for reply in session.liveliness().get(keys.alive_role("robot"), timeout=window)
                 if reply.ok is not None and (parsed := keys.parse_alive(str(reply.ok.key_expr))) is not None}
        time.sleep(max(0.0, window - (time.monotonic() - began)))
        for subscriber in subscribers:
            subscriber.undeclare()
    finally:
        session.close()
    if poses_k[0] < 0 and not newest:
        print(f"fleet ctl: nothing heard from run {info['run']} in {window:g} s: it has ended or not begun", file=sys.stderr)
        return 1
    from protocol.scenario.changes import epochs

    scenario = epochs(scenario, [c for c in changes if c.at <= poses_k[0]])[-1][1]
    for n, change in enumerate(changes):
        print(f"change {n + 1}{' (to come)' if change.at > poses_k[0] else ''}: {change.describe()}", file=out)
    print(f"run {info['run']} ({scenario.name}, {info.get('mode')}): step {poses_k[0]} of {scenario.steps}, "
          f"t = {max(poses_k[0], 0) * scenario.dt:.2f}; {len(alive)} of {len(ids)} robots alive", file=out)
    print(f"{'robot':>8} {'leader':>8} {'alive':>5} {'mode':>9} {'avoid':>7} {'|e| pos':>8} {'e theta':>8} {'step':>6}", file=out)
    for robot in scenario.robots:
        d = newest.get(robot.id)
        errors = getattr(d, "errors", None) or {}
        position = math.hypot(errors["dx"], errors["dy"]) if "dx" in errors else None
        print(f"{robot.id:>8} {robot.leader or '-':>8} {'yes' if robot.id in alive else 'NO':>5} {d.mode if d else '-':>9} "
              f"{d.avoid if d else '-':>7} {_number(position):>8} {_number(errors.get('dtheta')):>8} {d.k if d else '-':>6}{'  spare' if robot.spare else ''}", file=out)
    return 0


def _number(x) -> str:
    return "-" if x is None else f"{x:.3f}"
