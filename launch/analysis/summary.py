"""The run summary (docs/scenarios.md, "Summary JSON"): the same schema for every way of running a scenario.

Lemma 4.3 is checked on the recorded run for every dual-mode follower, at every step k where
the MPC ran at k and k+1 (mode "mpc" both times), apart for the steps where its leader kept
the plan the follower predicted with (the Lemma's perfect model; always, for a scripted
leader, but where its script changes within the horizon) and the others (`lyapunov_check`):

    J*(k+1) - J*(k) <= -L(x_e(k+1), u*(k; k)) + tol,   tol = LYAPUNOV_RTOL (1 + |J*(k)|).

Why this tol: plant and prediction share one discretisation, the warm start is re-evaluated
exactly, and lambda is exactly 0 inside X_f, so the inequality holds up to floating-point
rounding of the cost sums (~1e-15 relative per operation over a few hundred operations) and
lambda's quadratic onset on the solver's 1e-6 terminal feasibility tolerance (< 1e-12 of the
cost). 1e-9 relative leaves a thousandfold margin on both, far below any genuine decrease.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from agents.factory import build_controller
from agents.geometry import cartesian_error, formation_errors
from agents.mpc import stage_cost
from launch.analysis.runner import RunRecord
from launch.analysis.smoothness import formation_string_gain, input_measures, string_gains
from protocol.scenario import Scenario
from protocol.scenario.changes import in_effect, restarted

LYAPUNOV_RTOL = 1e-9
PLAN_TOL = 1e-9  # a leader's input or plan entry this close to the predicted one counts as kept


def cmd_sha256(inputs: np.ndarray) -> str:
    """SHA-256 of the little-endian float64 bytes of every applied (v, w), in step order."""
    return hashlib.sha256(np.ascontiguousarray(inputs, dtype="<f8").tobytes()).hexdigest()


def _stats(values: list[float]) -> dict | None:
    if not values:
        return None
    a = np.array(values)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def leader_kept_plan(record: RunRecord, i: int, k: int) -> bool:
    """Did leader i act at step k as its plan sent at k-1 said (u_i(k) = u_hat_i(k; k)), and is
    the plan it sent at k that plan's continuation with its last input held (what the
    follower's prediction at k assumed)? Up to PLAN_TOL."""
    before = record.plans[k - 1][i] if k > 0 else None
    after = record.plans[k][i]
    if before is None or after is None or len(before) != len(after):
        return False
    expected = np.vstack([before[1:], before[-1:]])
    return bool(np.abs(record.inputs[k, i] - before[0]).max() <= PLAN_TOL and np.abs(after - expected).max() <= PLAN_TOL)


@dataclass(frozen=True)
class LemmaStep:
    """One step k where a follower ran the MPC at k and k+1: the terms of (16)."""

    k: int
    j_k: float  # J*(k)
    j_next: float  # J*(k+1)
    decrease: float  # L(x_e(k+1), u*(k; k))
    leader_kept_plan: bool  # the Lemma's perfect model, for the leader's part
    avoiding: bool = False  # a distance constraint bound (or was relaxed) at k or k+1: not the paper's problem

    @property
    def excess(self) -> float:
        return (self.j_next - self.j_k) + self.decrease

    @property
    def tol(self) -> float:
        return LYAPUNOV_RTOL * (1.0 + abs(self.j_k))


def lemma_steps(scenario: Scenario, record: RunRecord, robot_id: str, epochs=None) -> list[LemmaStep] | None:
    """Every step where Lemma 4.3 is checked for a dual-mode follower (None for other robots):
    with changes, of the scenario in effect at k, and not across a change of this robot's leader
    or set point (its problem changes there: no decrease is claimed)."""
    epochs = epochs or [(0, scenario)]
    robot = scenario.robot(robot_id)
    if robot.controller != "dual-mode" or not record.plans:
        return None
    j = record.robot_ids.index(robot_id)
    steps = []
    for k in range(record.steps - 1):
        if record.modes[k][j] != "mpc" or record.modes[k + 1][j] != "mpc":
            continue
        robot, after = in_effect(epochs, k).robot(robot_id), in_effect(epochs, k + 1).robot(robot_id)
        if (after.leader, after.setpoint) != (robot.leader, robot.setpoint) or robot.leader is None:
            continue
        i = record.robot_ids.index(robot.leader)
        x_next = cartesian_error(record.poses[k + 1, i], record.poses[k + 1, j], robot.setpoint.cartesian)
        avoiding = bool(record.avoid) and any(record.avoid[s][j] in ("active", "relaxed") for s in (k, k + 1))
        steps.append(LemmaStep(k, record.costs[k][j], record.costs[k + 1][j],
                               float(stage_cost(x_next, record.inputs[k, j], robot.mpc)), leader_kept_plan(record, i, k), avoiding))
    return steps


def lyapunov_check(scenario: Scenario, record: RunRecord, robot_id: str, epochs=None) -> dict | None:
    """Lemma 4.3 for one dual-mode follower, or None if it does not apply, split by the Lemma's
    assumption that the model is perfect, which for the leader's part means that it kept the
    plan the follower predicted with from k to k+1 (`leader_kept_plan`; a scripted leader keeps
    it except where its script changes within the horizon). {"checked", "violations",
    "worst_excess"} where it held, and the same under "leader_changed_plan" where it did not
    (reported, not a failure of the method), and under "avoiding" the steps where a distance
    constraint bound at k or k+1 (the problem is then not the paper's: no decrease is claimed)."""
    steps = lemma_steps(scenario, record, robot_id, epochs)
    if steps is None:
        return None

    def counts(subset):
        return {"checked": len(subset), "violations": sum(s.excess > s.tol for s in subset),
                "worst_excess": max((float(s.excess) for s in subset), default=None)}

    return {**counts([s for s in steps if s.leader_kept_plan and not s.avoiding]),
            "leader_changed_plan": counts([s for s in steps if not s.leader_kept_plan and not s.avoiding]),
            "avoiding": counts([s for s in steps if s.avoiding])}


def avoidance_summary(record: RunRecord, j: int) -> dict:
    """Steps by Decision.avoid, and the smallest predicted clearance of the plans applied."""
    steps: dict[str, int] = {}
    for step in record.avoid:
        steps[step[j]] = steps.get(step[j], 0) + 1
    clear = [step[j] for step in record.clearance if step[j] is not None]
    return {"steps": steps, "min_clearance": min(clear, default=None)}


def _errors_at(scenario: Scenario, record: RunRecord, robot_id: str, k: int, epochs=None) -> dict:
    robot = (in_effect(epochs, k) if epochs else scenario).robot(robot_id)
    i, j = record.robot_ids.index(robot.leader), record.robot_ids.index(robot_id)
    return formation_errors(record.poses[k, i], record.poses[k, j], robot.setpoint.cartesian, robot.setpoint.polar)


def segment_end_steps(scenario: Scenario, steps: int | None = None) -> list[int]:
    """The steps at which the root's script segments end, within the first `steps` (default K);
    none for a waypoint root."""
    root = scenario.robot(scenario.graph.roots[0])
    if root.controller != "script":
        return []
    script = build_controller(scenario, root.id)
    last = scenario.steps if steps is None else steps
    return [k for k in script.segment_end_steps if k <= last]


def robot_summary(scenario: Scenario, record: RunRecord, robot_id: str, epochs=None) -> dict:
    epochs = epochs or [(0, scenario)]
    robot = epochs[-1][1].robot(robot_id)  # as at the end
    j = record.robot_ids.index(robot_id)
    modes = [step[j] for step in record.modes]
    solve = [step[j] for step in record.solve_ms if step[j] is not None]
    inputs = record.inputs[:, j]
    follower = robot.leader is not None
    lyap = lyapunov_check(scenario, record, robot_id, epochs)
    mode_steps: dict[str, int] = {}
    for mode in modes:
        mode_steps[mode] = mode_steps.get(mode, 0) + 1
    return {
        "leader": robot.leader,
        "controller": robot.controller if robot.controller != "dual-mode" else f"dual-mode/{robot.terminal}",
        "final_pose": [float(x) for x in record.poses[-1, j]],
        "final_error": _errors_at(scenario, record, robot_id, record.steps, epochs) if follower else None,
        "segment_end_errors": (
            [{"step": k, "t": k * scenario.dt, **_errors_at(scenario, record, robot_id, k, epochs)}
             for k in segment_end_steps(scenario, record.steps) if in_effect(epochs, k).robot(robot_id).leader]
            if follower else None
        ),
        "first_terminal_step": next((k for k, m in enumerate(modes) if m == "terminal"), None),
        "mode_steps": mode_steps,
        "input_bound_violations": (
            None if robot.limits is None else int(sum(not robot.limits.contains(u) for u in inputs))
        ),
        "input_rate_violations": None if robot.limits is None else robot.limits.rate_violations(inputs),
        "lyapunov_violations": None if lyap is None else lyap["violations"],
        "lyapunov_checked": None if lyap is None else lyap["checked"],
        "lyapunov_worst_excess": None if lyap is None else lyap["worst_excess"],
        "lyapunov_leader_changed_plan": None if lyap is None else lyap["leader_changed_plan"],
        "lyapunov_avoiding": None if lyap is None else lyap["avoiding"],
        "avoidance": avoidance_summary(record, j) if robot.avoid is not None else None,
        "smoothness": input_measures(inputs, modes, robot.limits, scenario.dt),
        "solve_ms": _stats(solve),
        "cmd_sha256": cmd_sha256(inputs),
    }


def separation(scenario: Scenario, record: RunRecord) -> tuple[dict, list[dict]]:
    """Over every recorded pose q(0..K): per robot, the smallest distance to every other robot
    and obstacle ("obstacle <n>") and the steps closer than the safety distance (the sum of the
    safety radii); and the pairs that came closer than it, nearest first."""
    ids = record.robot_ids
    xy = record.poses[:, :, :2]  # (K + 1, N, 2)
    radius = np.array([scenario.robot(rid).safety_radius for rid in ids])
    others = [(f"robot {b}", xy[:, n], radius[n]) for n, b in enumerate(ids)]
    others += [(f"obstacle {m}", np.broadcast_to(np.array(o.center), xy[:, 0].shape), o.radius)
               for m, o in enumerate(scenario.obstacles)]
    per_robot: dict[str, dict] = {rid: {"min_distance": {}, "steps_unsafe": {}} for rid in ids}
    pairs = []
    for a, rid in enumerate(ids):
        for name, where, r_other in others:
            if name == f"robot {rid}":
                continue
            distance = np.linalg.norm(xy[:, a] - where, axis=1)
            unsafe = distance < radius[a] + r_other
            per_robot[rid]["min_distance"][name] = round(float(distance.min()), 6)
            per_robot[rid]["steps_unsafe"][name] = int(unsafe.sum())
            if unsafe.any() and (name.startswith("obstacle") or ids.index(name.split(" ", 1)[1]) > a):
                pairs.append({"between": [f"robot {rid}", name], "min_distance": round(float(distance.min()), 6),
                              "safety_distance": float(radius[a] + r_other), "steps_unsafe": int(unsafe.sum()),
                              "first_step": int(np.argmax(unsafe)), "closest_step": int(np.argmin(distance))})
    return per_robot, sorted(pairs, key=lambda p: p["min_distance"])


def change_rows(epochs: list[tuple[int, Scenario]], record: RunRecord) -> list[dict]:
    """Per change that took effect: when, what, who made it, the robots it restarted, and the
    steps until every restarted dual-mode follower was in X_f (terminal mode) at once (None: not
    by the end, or before the next change)."""
    rows = []
    for n, change in enumerate(record.changes):
        before, after = epochs[n][1], epochs[n + 1][1]
        again = restarted(before, after, change)
        dual = [record.robot_ids.index(r) for r in again if after.robot(r).controller == "dual-mode"]
        end = record.changes[n + 1].at if n + 1 < len(record.changes) else record.steps
        settled = next((k for k in range(change.at, end) if all(record.modes[k][j] == "terminal" for j in dual)), None) if dual else None
        rows.append({"change": n + 1, "step": change.at, "t": change.at * after.dt, "kind": change.kind, "origin": change.origin,
                     "note": change.note, "robots": change.robots, "restarted": list(again),
                     "steps_to_x_f": None if settled is None else settled - change.at})
    return rows


def build_summary(scenario: Scenario, record: RunRecord, *, mode: str) -> dict:
    epochs = record.scenarios(scenario)
    robots = {rid: robot_summary(scenario, record, rid, epochs) for rid in record.robot_ids}
    per_robot, unsafe = separation(scenario, record)
    for rid, entry in per_robot.items():
        robots[rid]["separation"] = entry
    gains = string_gains(epochs[-1][1], record.poses, record.robot_ids)  # (with changes: the graph at the end)
    for rid, entry in gains.items():
        robots[rid]["string"] = entry
    return {
        "scenario": scenario.name,
        "mode": mode,
        "dt": scenario.dt,
        "steps": record.steps,
        "sim_time": record.steps * scenario.dt,
        "wall_time": record.wall_time,
        "robots": robots,
        "unsafe_pairs": unsafe,
        "string_gain": formation_string_gain(gains),
        "changes": change_rows(epochs, record),
    }


def format_summary(summary: dict) -> str:
    """A short human-readable table of a summary."""
    lines = [
        f"{summary['scenario']} ({summary['mode']}): {summary['steps']} steps of {summary['dt']} = "
        f"{summary['sim_time']:.1f} sim time in {summary['wall_time']:.2f} s wall",
        f"{'robot':>6} {'leader':>6} {'controller':>16} {'dx':>8} {'dy':>8} {'dtheta':>8} {'l':>8} {'eta':>8}"
        f"  {'first X_f':>9} {'U viol':>6} {'Lyap':>7} {'solve ms med/p99':>17} {'w jumps/TV':>11}  modes",
    ]
    for rid, r in summary["robots"].items():
        e = r["final_error"]
        errors = " ".join(f"{e[k]:8.3f}" for k in ("dx", "dy", "dtheta", "l", "eta")) if e else " ".join(["       -"] * 5)
        solve = f"{r['solve_ms']['median']:.3f}/{r['solve_ms']['p99']:.3f}" if r["solve_ms"] else "-"
        lyap = "-" if r["lyapunov_violations"] is None else f"{r['lyapunov_violations']}/{r['lyapunov_checked']}"
        modes = ", ".join(f"{m} {n}" for m, n in sorted(r["mode_steps"].items()))
        smooth = r["smoothness"]
        chatter = f"{'-' if smooth['w_jumps'] is None else smooth['w_jumps']}/{smooth['tv_w_per_time']:.3f}"
        if (avoid := r.get("avoidance")) is not None:
            busy = {w: n for w, n in avoid["steps"].items() if w in ("active", "relaxed")}
            modes += "; avoiding " + (", ".join(f"{w} {n}" for w, n in sorted(busy.items())) or "never")
            if busy.get("relaxed"):
                modes += f" (worst {avoid['min_clearance']:.2f})"
        lines.append(
            f"{rid:>6} {r['leader'] or '-':>6} {r['controller']:>16} {errors}  {str(r['first_terminal_step'] if r['first_terminal_step'] is not None else '-'):>9}"
            f" {str(r['input_bound_violations'] if r['input_bound_violations'] is not None else '-'):>6} {lyap:>7} {solve:>17}"
            f" {chatter:>11}  {modes}"
        )
    if (gain := summary.get("string_gain")) is not None:
        peaks = ", ".join(f"{rid} {r['string']['string_gain']:.2f}" for rid, r in summary["robots"].items()
                          if r.get("string") and r["string"]["string_gain"] is not None)
        lines.append(f"string gain (peak position error after the root's first manoeuvre / the first follower's): "
                     f"max {gain['max']:.2f} (robot {gain['robot']}); {peaks}")
    for row in summary.get("changes") or ():
        settled = "not by its end" if row["steps_to_x_f"] is None else f"every restarted follower in X_f {row['steps_to_x_f']} steps later"
        robots = "; ".join(f"{rid}: " + ", ".join(f"{k} {v}" for k, v in fields.items()) for rid, fields in row["robots"].items())
        lines.append(f"change {row['change']} at step {row['step']} ({row['kind']}, {row['origin']}{': ' + row['note'] if row['note'] else ''}): "
                     f"{robots}; {settled}")
    if (plant := summary.get("plant")) is not None:
        events = ", ".join(f"{reason} {n}" for reason, n in sorted(plant["events"].items())) or "none"
        lines.append(f"plant {plant['kind']}: events at the boundary: {events}")
    if (recording := summary.get("recording")) is not None:
        if not recording["reported"]:
            lines.append("recording: the recorder did not report what its file holds (see recorder.log)")
        elif recording["steps_without_poses"]:
            runs = ", ".join(f"{a}-{b}" if a != b else str(a) for a, b in recording["missing"][:10])
            lines.append(f"recording: {recording['steps_with_poses']} steps with poses; "
                         f"{recording['steps_without_poses']} the recorder never received ({runs})")
    for warning in summary.get("teardown_warnings") or []:
        lines.append(f"warning: {warning}")
    unsafe = summary.get("unsafe_pairs") or []
    lines.append("closer than the safety distance: " + ("none" if not unsafe else f"{len(unsafe)} pairs"))
    for pair in unsafe[:10]:
        lines.append(f"  {' - '.join(pair['between'])}: {pair['min_distance']:.2f} at step {pair['closest_step']} "
                     f"(safety {pair['safety_distance']:g}; {pair['steps_unsafe']} steps from step {pair['first_step']})")
    return "\n".join(lines)
