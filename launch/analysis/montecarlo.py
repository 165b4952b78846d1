"""`fleet montecarlo`: a scenario over random initial poses, in-process, on every core, with
Lemma 4.3 checked and diagnosed at every step where it applies.

Trial t draws each follower's initial pose around its slot: the slot is where the set points
put it with every robot of the nominal start in place (the root at its pose, each follower at
F_ij^d behind its leader's slot, with its leader's heading); the draw adds a position offset
uniform in a disc of radius `offset` and a heading offset uniform in [-heading, heading].
Trial t's generator is the t-th child of numpy's SeedSequence(seed), so a trial's result does
not depend on how many workers run or in what order.

Lemma 4.3's proof, at a step k where the MPC runs at k and at k+1, reads (J* the cost of the
plan applied, J_hat(k+1) the candidate built at k by step 2c and re-evaluated at k+1):

    J*(k+1) - J*(k) + L(x(k+1), u*(k))
      =  [J*(k+1) - J_hat(k+1)]                          (14): <= 0 if the candidate is feasible (safeguard)
       + [J_hat(k+1) - J*(k) + L(x(k+1), u*(k))]         (15): = L(x(k+H+1; k), u^T(k+H)), 0 if that state is in X_f

`diagnose_step` splits every step's excess that way and names the first link of the proof that
fails (see FAILURES). Steps where a distance constraint bound at k or k+1 (collision avoidance:
not the paper's problem) are diagnosed but left out of the counts, as the summary's Lemma check
leaves them out; `lemma_avoiding_checked` says how many there were.
"""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.dualmode import MPCController
from agents.mpc import FormationOCP, stage_cost
from launch.analysis.runner import run_in_process
from launch.analysis.smoothness import string_gains
from launch.analysis.summary import LemmaStep, lemma_steps, robot_summary, separation
from protocol.scenario import parse

FAILURES = {
    "candidate infeasible": "the shifted candidate ends outside X_f at k+1 (X_f not invariant under the sampled, "
                            "saturated terminal law), so (14) has no feasible candidate to compare with",
    "appended stage costs": "the candidate's appended step (u^T(k+H) at x(k+H)) ends where lambda > 0: (15)'s "
                            "L(x(k+H+1; k), u^T(k+H)) = 0 fails",
    "prediction changed": "the candidate's first H-1 steps cost differently at k+1 than predicted at k (the leader's "
                          "plan or the model changed): (15) fails before its last term",
    "solver above candidate": "the solver's answer costs more than a feasible candidate and was kept: (14) fails "
                              "(the warm-start safeguard did not apply)",
    "rounding": "no link fails beyond the check's tolerance",
}


@dataclass(frozen=True)
class Draw:
    offset: float = 30.0  # radius of the disc of position offsets around each slot
    heading: float = 0.6  # heading offsets uniform in [-heading, heading] (rad)


def slot_poses(raw: dict) -> dict[str, np.ndarray]:
    """Each robot's slot pose on the nominal start (Scenario.slot_poses) of the tables `raw`."""
    return {rid: np.array(q) for rid, q in parse(raw).slot_poses().items()}


def perturbed(raw: dict, rng: np.random.Generator, draw: Draw) -> dict:
    """A copy of the scenario's tables with every follower's pose drawn around its slot."""
    slots = slot_poses(raw)
    robots = []
    for robot in raw["robots"]:
        robot = dict(robot)
        if robot.get("leader") is not None:
            radius, angle = draw.offset * math.sqrt(rng.uniform()), rng.uniform(-math.pi, math.pi)
            q = slots[robot["id"]]
            robot["pose"] = [float(q[0] + radius * math.cos(angle)), float(q[1] + radius * math.sin(angle)),
                             float(q[2] + rng.uniform(-draw.heading, draw.heading))]
        robots.append(robot)
    return {**raw, "robots": robots}


def diagnose_step(params, step: LemmaStep, info_k: dict | None, info_next: dict) -> dict:
    """One checked step: the excess of (13)-(16) split into the proof's links (module docstring).
    info_k, info_next: what the controller weighed at k and k+1 (MPCController.last_mpc)."""
    excess, tol_abs = step.excess, step.tol
    candidate = info_next["candidate"]
    cand_cost, cand_excess = info_next["candidate_cost"], info_next["candidate_excess"]
    # L(x(k+H+1; k), u^T(k+H)), evaluated at k+1: the candidate's last predicted error and input
    appended = stage_cost(info_next["candidate_errors"][-1], candidate[-1], params)
    solver_gap = step.j_next - cand_cost
    prediction = cand_cost - step.j_k + step.decrease - appended
    feasible = cand_excess <= FormationOCP.FEASIBILITY_TOL
    if excess <= tol_abs:
        failure = None
    elif not feasible and solver_gap > tol_abs:
        failure = "candidate infeasible"
    elif appended > tol_abs:
        failure = "appended stage costs"
    elif prediction > tol_abs:
        failure = "prediction changed"
    elif solver_gap > tol_abs:
        failure = "solver above candidate"
    else:
        failure = "rounding"
    appended_input = candidate[-1]
    bounds = params.bounds
    return {"k": step.k, "excess": float(excess), "solver_minus_candidate": float(solver_gap), "appended_stage": float(appended),
            "terminal_excess_at_k": None if info_k is None else float(info_k["used_excess"]),
            "appended_input": [float(x) for x in appended_input],
            "appended_input_saturated": bool(np.any(np.isclose(appended_input, bounds.lower) | np.isclose(appended_input, bounds.upper))),
            "prediction_change": float(prediction), "candidate_terminal_excess": float(cand_excess),
            "candidate_feasible": bool(feasible), "J_k": float(step.j_k), "J_next": float(step.j_next), "failure": failure,
            "leader_kept_plan": step.leader_kept_plan, "avoiding": step.avoiding}


def run_trial(raw: dict) -> dict:
    """One in-process run of the tables `raw`: per follower its convergence, Lemma 4.3 and failures."""
    scenario = parse(raw)
    captured: dict[str, dict[int, dict]] = {}

    def inspect(k, controllers, decisions):
        for rid, controller in controllers.items():
            if isinstance(controller, MPCController) and controller.last_mpc is not None:
                captured.setdefault(rid, {})[k] = controller.last_mpc

    record = run_in_process(scenario, inspect=inspect)
    return summarise_trial(scenario, record, captured)


CHAIN_CRITERIA = (0.5, 0.5, 0.05)  # |dx|, |dy|, |dtheta| of a converged (re-formed) follower at the end: paper-c's


def summarise_trial(scenario, record, captured) -> dict:
    robots = {}
    apart, _ = separation(scenario, record)
    gains = string_gains(scenario, record.poses, record.robot_ids)
    for robot in scenario.robots:
        if robot.leader is None:
            continue
        summary = robot_summary(scenario, record, robot.id)
        err = summary["final_error"]
        converged = (summary["first_terminal_step"] is not None and abs(err["dx"]) <= CHAIN_CRITERIA[0]
                     and abs(err["dy"]) <= CHAIN_CRITERIA[1] and abs(err["dtheta"]) <= CHAIN_CRITERIA[2]
                     and not summary["input_bound_violations"]
                     and not summary["input_rate_violations"] and summary["mode_steps"].get("fallback", 0) == 0)
        steps = diagnosed_steps(scenario, record, robot.id, captured.get(robot.id, {}))
        # as the summary's Lemma check: a step where a distance constraint bound at k or k+1 is not the paper's problem
        held = [s for s in steps if s["leader_kept_plan"] and not s["avoiding"]]
        changed = [s for s in steps if not s["leader_kept_plan"] and not s["avoiding"]]
        bad = [s for s in steps if s["failure"] is not None]
        robots[robot.id] = {
            "leader": robot.leader, "leader_controller": scenario.robot(robot.leader).controller,
            "converged": bool(converged), "first_terminal_step": summary["first_terminal_step"],
            "final_error": err, "input_bound_violations": summary["input_bound_violations"],
            "input_rate_violations": summary["input_rate_violations"],
            "solver_failures": summary["mode_steps"].get("fallback", 0), "relaxed_steps": summary["mode_steps"].get("relaxed", 0),
            "lemma_checked": len(held), "lemma_violations": sum(s["failure"] is not None for s in held),
            "lemma_worst_excess": max((s["excess"] for s in held), default=None),
            "lemma_leader_changed_checked": len(changed),
            "lemma_leader_changed_violations": sum(s["failure"] is not None for s in changed),
            "lemma_avoiding_checked": sum(s["avoiding"] for s in steps),
            "lemma_failures": bad,
            "min_separation": min(apart[robot.id]["min_distance"].values(), default=None),  # to any robot or obstacle
            "unsafe_steps": sum(apart[robot.id]["steps_unsafe"].values()),
            **{key: summary["smoothness"][key] for key in ("tv_v_per_time", "tv_w_per_time", "w_jumps", "w_sign_changes")},
            "string_gain": gains[robot.id]["string_gain"],
        }
    return robots


def diagnosed_steps(scenario, record, robot_id: str, captured: dict[int, dict]) -> list[dict]:
    """Every step where Lemma 4.3 is checked for follower robot_id (launch/analysis/summary.py), diagnosed."""
    robot = scenario.robot(robot_id)
    return [diagnose_step(robot.mpc, step, captured.get(step.k), captured[step.k + 1])
            for step in lemma_steps(scenario, record, robot_id) or [] if step.k + 1 in captured]


# ---------------------------------------------------------------- the study
def _one(job: tuple) -> dict:
    """Worker: trial t of the study (its own generator: results do not depend on the workers)."""
    raw, t, seed, draw = job
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(t + 1)[t])
    tables = perturbed(raw, rng, draw)
    slots = slot_poses(raw)
    starts = {r["id"]: r["pose"] for r in tables["robots"]}
    robots = run_trial(tables)
    for rid, result in robots.items():
        q, slot = np.array(starts[rid]), slots[rid]
        result["start"] = [float(x) for x in q]
        result["start_offset"] = float(math.hypot(*(q[:2] - slot[:2])))
        result["start_heading_offset"] = float(q[2] - slot[2])
    return {"trial": t, "robots": robots}


def run_study(raw: dict, *, trials: int, seed: int, draw: Draw, workers: int, progress=None) -> list[dict]:
    return run_trials(_one, [(raw, t, seed, draw) for t in range(trials)], workers=workers, progress=progress)


def run_trials(one, jobs: list, *, workers: int, progress=None) -> list[dict]:
    """[one(job) for job in jobs], in this process (workers <= 1) or on a pool, in order;
    progress(done, total) after each (the Monte Carlo studies and fleet encounters)."""
    results = []
    if workers <= 1:
        for job in jobs:
            results.append(one(job))
            if progress:
                progress(len(results), len(jobs))
        return results
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for result in pool.map(one, jobs, chunksize=max(1, len(jobs) // (8 * workers))):
            results.append(result)
            if progress:
                progress(len(results), len(jobs))
    return results


def table(results: list[dict]) -> list[dict]:
    """Per follower, over the trials: convergence, X_f entry, the Lemma's checks and failures by link."""
    rows = []
    for rid in results[0]["robots"]:
        per = [r["robots"][rid] for r in results]
        entries = [p["first_terminal_step"] for p in per if p["first_terminal_step"] is not None]
        links: dict[str, int] = {}
        for p in per:
            for f in p["lemma_failures"]:
                name = f["failure"] + ("" if f["leader_kept_plan"] else " (leader changed plan)")
                links[name] = links.get(name, 0) + 1
        rows.append({
            "robot": rid, "leader": per[0]["leader"], "leader_controller": per[0]["leader_controller"],
            "trials": len(per), "converged": sum(p["converged"] for p in per),
            "first_terminal_step": {"median": float(np.median(entries)), "max": int(max(entries))} if entries else None,
            "lemma_checked": sum(p["lemma_checked"] for p in per), "lemma_violations": sum(p["lemma_violations"] for p in per),
            "trials_with_violations": sum(p["lemma_violations"] > 0 for p in per),
            "lemma_worst_excess": max((p["lemma_worst_excess"] for p in per if p["lemma_worst_excess"] is not None), default=None),
            "leader_changed_checked": sum(p["lemma_leader_changed_checked"] for p in per),
            "leader_changed_violations": sum(p["lemma_leader_changed_violations"] for p in per),
            "input_bound_violations": sum(p["input_bound_violations"] or 0 for p in per),
            "solver_failures": sum(p["solver_failures"] for p in per), "failures_by_link": links,
            "trials_unsafe": sum(p["unsafe_steps"] > 0 for p in per),
            "min_separation": min((p["min_separation"] for p in per if p["min_separation"] is not None), default=None),
            **{key: _spread([p[key] for p in per]) for key in ("tv_v_per_time", "tv_w_per_time", "w_jumps", "w_sign_changes", "string_gain")},
        })
    return rows


def _spread(values: list) -> dict | None:
    """{"median", "max"} of the defined values over the trials, or None."""
    defined = [v for v in values if v is not None]
    return {"median": float(np.median(defined)), "max": float(max(defined))} if defined else None


def _med_max(spread: dict | None, digits: int) -> str:
    return "-" if spread is None else f"{spread['median']:.{digits}f}/{spread['max']:.{digits}f}"


def format_table(rows: list[dict]) -> str:
    head = (f"{'robot':>5} {'leader':>10} {'converged':>9} {'X_f at med/max':>14} {'Lemma checked':>13} {'viol':>5} "
            f"{'trials':>6} {'worst':>9}  {'leader changed plan':>19}  {'U viol':>6} {'fallback':>8} {'unsafe':>6} {'min sep':>7}"
            f" {'w jumps':>9} {'TV w/t':>11} {'string gain':>11}  failures by link")
    lines = [head]
    for r in rows:
        entry = f"{r['first_terminal_step']['median']:.0f}/{r['first_terminal_step']['max']}" if r["first_terminal_step"] else "-"
        worst = "-" if r["lemma_worst_excess"] is None else f"{r['lemma_worst_excess']:.2g}"
        changed = f"{r['leader_changed_violations']} of {r['leader_changed_checked']}"
        links = ", ".join(f"{k} {v}" for k, v in sorted(r["failures_by_link"].items())) or "-"
        lines.append(f"{r['robot']:>5} {r['leader'] + ' ' + r['leader_controller'][:6]:>10} {r['converged']:>4}/{r['trials']:<4} "
                     f"{entry:>14} {r['lemma_checked']:>13} {r['lemma_violations']:>5} {r['trials_with_violations']:>6} {worst:>9}  "
                     f"{changed:>19}  {r['input_bound_violations']:>6} {r['solver_failures']:>8} {r['trials_unsafe']:>6} "
                     f"{'-' if r['min_separation'] is None else format(r['min_separation'], '.2f'):>7} "
                     f"{_med_max(r['w_jumps'], 0):>9} {_med_max(r['tv_w_per_time'], 2):>11} {_med_max(r['string_gain'], 2):>11}  {links}")
    seen = sorted({link.split(" (")[0] for r in rows for link in r["failures_by_link"]})
    lines += [f"  {link}: {FAILURES[link]}" for link in seen]
    return "\n".join(lines)


def picture(results: list[dict], path: Path, title: str) -> None:
    """Initial offset from the slot against the worst Lemma 4.3 excess, per follower: where the
    violations start. Steps where the leader kept its plan (the Lemma's assumption) as dots,
    the others as crosses; the excess axis is symmetric-log, so 0 and tiny rounding are visible."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    robots = list(results[0]["robots"])
    colours = plt.get_cmap("tab10")
    for n, rid in enumerate(robots):
        for ax, key, marker in ((axes[0], True, "o"), (axes[1], False, "x")):
            xs, ys = [], []
            for r in results:
                p = r["robots"][rid]
                steps = [f for f in p["lemma_failures"] if f["leader_kept_plan"] == key]
                checked = p["lemma_checked"] if key else p["lemma_leader_changed_checked"]
                if checked:
                    xs.append(p["start_offset"])
                    ys.append(max((f["excess"] for f in steps), default=0.0))
            ax.scatter(xs, ys, s=14, marker=marker, color=colours(n % 10), label=f"robot {rid}", alpha=0.8)
    axes[0].set_title("leader kept its plan (the Lemma's assumption)")
    axes[1].set_title("leader changed its plan")
    for ax in axes:
        ax.set_yscale("symlog", linthresh=1e-6)
        ax.set_xlabel("initial distance from the slot")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("worst excess of (16) over the run (0: the Lemma holds)")
    axes[1].legend(loc="upper left", fontsize=8)
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
