"""Whether a run's inputs are ones a robot can drive, and whether errors grow down a chain.

Per robot, over its applied inputs u(k) = (v(k), w(k)), k = 0 .. K-1, at sampling time dt:

    total variation per unit time   TV(x) = sum_k |x(k) - x(k-1)| / (K dt)        (v and w)
    w jumps                         #{k : |w(k) - w(k-1)| > (w_max - w_min) / 2}  (half of U's width)
    of them into terminal mode      the jumps whose w(k) is the terminal law's (mode "terminal" at k)
    w sign changes                  #{k : w(k) w(k-1) < 0}

Per follower j, the string gain: its peak position error |(dx, dy)| of (3) after the first
manoeuvre of its root (the first step at which the root's scripted input changes), over the
same peak of the first follower on its path from the root (its ancestor at depth 1). The peak
is taken from the first step, at or after the manoeuvre, at which the follower is settled
(error at most SETTLED), so that what is left of its start is not counted as the manoeuvre's
effect (deep in a long chain the start's transient outlasts the root's first straight); a
follower never settled counts from the manoeuvre. A gain
above 1 deeper in a chain means errors grow down it (string amplification). Defined for
scripted roots only (a waypoint root changes its input at every step).
"""

from __future__ import annotations

import numpy as np

from agents.factory import build_controller
from agents.geometry import cartesian_error
from agents.types import InputBounds
from protocol.scenario import Scenario

JUMP_SHARE = 0.5  # a w jump: a change of more than this share of U's width in w between two steps
SETTLED = 0.5  # a follower counts as settled once its position error is at most this (the chain criteria's)


def jump_steps(w: np.ndarray, limits: InputBounds | None) -> np.ndarray:
    """The steps k >= 1 at which w jumps (|w(k) - w(k-1)| > JUMP_SHARE (w_max - w_min)); none without U."""
    if limits is None or len(w) < 2:
        return np.zeros(0, dtype=int)
    return np.flatnonzero(np.abs(np.diff(w)) > JUMP_SHARE * (limits.w_max - limits.w_min)) + 1


def input_measures(inputs: np.ndarray, modes: list[str], limits: InputBounds | None, dt: float) -> dict:
    """The measures of the module docstring for one robot's inputs (K, 2) and modes (K)."""
    steps = len(inputs)
    if steps < 2:
        return {"tv_v_per_time": 0.0, "tv_w_per_time": 0.0, "w_jumps": None if limits is None else 0,
                "w_jumps_terminal": None if limits is None else 0, "w_sign_changes": 0}
    v, w = inputs[:, 0], inputs[:, 1]
    jumps = jump_steps(w, limits)
    return {
        "tv_v_per_time": float(np.abs(np.diff(v)).sum() / (steps * dt)),
        "tv_w_per_time": float(np.abs(np.diff(w)).sum() / (steps * dt)),
        "w_jumps": None if limits is None else int(len(jumps)),
        "w_jumps_terminal": None if limits is None else int(sum(modes[k] == "terminal" for k in jumps)),
        "w_sign_changes": int(np.sum(w[1:] * w[:-1] < 0)),
    }


def first_manoeuvre(scenario: Scenario, root: str) -> int | None:
    """The first step at which a scripted root's input changes (None for other roots, or none)."""
    robot = scenario.robot(root)
    if robot.controller != "script":
        return None
    script = build_controller(scenario, root)
    for k in script.segment_end_steps:
        if k < scenario.steps and not np.array_equal(script.input_at(k), script.input_at(k - 1)):
            return k
    return None


def _ancestors(scenario: Scenario, rid: str) -> list[str]:
    """rid's leaders up to the root, nearest first."""
    chain = []
    while (leader := scenario.robot(rid).leader) is not None:
        chain.append(leader)
        rid = leader
    return chain


def string_gains(scenario: Scenario, poses: np.ndarray, ids: tuple[str, ...]) -> dict[str, dict]:
    """Per follower {"peak_error", "string_gain", "from_step"} (None where undefined): poses (K+1, N, 3)."""
    out = {}
    peaks: dict[str, float | None] = {}
    for robot in scenario.robots:
        if robot.leader is None:
            continue
        root = _ancestors(scenario, robot.id)[-1]
        start = first_manoeuvre(scenario, root)
        peak = None
        if start is not None and start < len(poses):  # (a run stopped before the manoeuvre has no peak)
            i, j = ids.index(robot.leader), ids.index(robot.id)
            errors = [cartesian_error(poses[k, i], poses[k, j], robot.setpoint.cartesian) for k in range(start, len(poses))]
            sizes = np.array([np.hypot(e[0], e[1]) for e in errors])
            settled = np.nonzero(sizes <= SETTLED)[0]
            if len(settled):  # the peak the manoeuvre causes, not what is left of the start
                start += int(settled[0])
                sizes = sizes[settled[0]:]
            peak = float(sizes.max())
        peaks[robot.id] = peak
        out[robot.id] = {"peak_error": peak, "from_step": start}
    for rid, entry in out.items():
        chain = [rid, *_ancestors(scenario, rid)]
        first = chain[-2]  # the ancestor at depth 1 (rid itself for a follower of the root)
        peak, reference = entry["peak_error"], peaks[first]
        entry["string_gain"] = None if peak is None or not reference else peak / reference
    return out


def formation_string_gain(gains: dict[str, dict]) -> dict | None:
    """The largest string gain of a formation and whose it is, or None where none is defined."""
    defined = {rid: g["string_gain"] for rid, g in gains.items() if g["string_gain"] is not None}
    if not defined:
        return None
    worst = max(defined, key=defined.get)
    return {"max": defined[worst], "robot": worst}
