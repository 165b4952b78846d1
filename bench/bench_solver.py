"""Dual-mode MPC solve time on paper-c-chain5's follower problems, against a naive baseline.

    make bench-solver            (python -m bench.bench_solver [--scenario FILE] [--set K=V] [--repeat N])

1. Closed loop with the project's solver (Gauss-Newton SQP, daqp, buffered calls): every
   follower problem (parameters and warm start) met in the run is recorded.
2. The baseline: CasADi Opti + IPOPT on MX, the same problem built from the same
   `formation_terms`, cold start (Opti's default initial guess) and warm-started with the
   project's own warm start (the fair comparison of the closed loops). Each solver in turn solves every
   recorded problem `--repeat` times in this run; times are per solve; the objectives
   (cost + terminal penalty) are compared problem by problem.
3. Closed loop again with the baseline solving every MPC step; both runs' closed-loop costs
   are sum over followers and steps of L(x_e(k+1), u(k)), the incremental cost (5)-(6).

The machine is shared and noisy: figures are printed with their ratio to the baseline
measured in the same run, which is what the targets are about.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import casadi as ca
import numpy as np

from agents.dualmode import MPCController
from agents.factory import terminal_law
from agents.geometry import cartesian_error
from agents.mpc import FormationOCP, OCPResult, formation_terms, stage_cost
from launch.analysis.runner import RunRecord, run_in_process
from protocol.scenario import Scenario, load

DEFAULT_SCENARIO = Path(__file__).resolve().parent.parent / "launch" / "scenarios" / "paper-c-chain5.toml"
# The problem both solvers are given: (7)-(9) without invariance constraints or rate limits (the
# baseline is built from formation_terms, which has neither).
PAPERS_PROBLEM = ("defaults.mpc.invariance_steps=0", "defaults.limits.dv=inf", "defaults.limits.dw=inf")


class OptiIpoptOCP:
    """The baseline: Opti + IPOPT, MX, the same problem as FormationOCP (terminal and invariance
    constraints, one inequality each, softened by the same slack); cold start (Opti's default
    initial guess) or, with warm=True, the project's own warm start."""

    def __init__(self, *, dt, setpoint, params, law, warm: bool = False):
        self.params, self.warm = params, warm
        self._exact = FormationOCP(dt=dt, setpoint=setpoint, params=params, law=law)  # only to score results identically
        H = params.horizon
        opti = ca.Opti()
        U, s = opti.variable(2, H), opti.variable()
        self._q_j, self._q_i, self._U_i = opti.parameter(3), opti.parameter(3), opti.parameter(2, H)
        self._law_xy = opti.parameter(2)
        residuals, terminals, *_ = formation_terms(U, self._q_j, self._q_i, self._U_i, dt=dt, setpoint=setpoint, params=params,
                                                  law=law, law_setpoint=self._law_xy)
        J = sum(ca.sumsqr(r) for r in residuals)
        opti.minimize(J + params.terminal_penalty * s + s ** 2)
        for t in terminals:
            opti.subject_to(ca.sumsqr(t) - params.terminal_radius ** 2 <= s)
        opti.subject_to(s >= 0)
        b = params.bounds
        opti.subject_to(opti.bounded(b.v_min, U[0, :], b.v_max))
        opti.subject_to(opti.bounded(b.w_min, U[1, :], b.w_max))
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
        self._opti, self._U = opti, U

    def parameters(self, q_j, q_i, leader_plan, slots=None, before=None, promise=None):
        return self._exact.parameters(q_j, q_i, leader_plan, slots, before, promise)

    def evaluate(self, plan, p):
        return self._exact.evaluate(plan, p)

    def solve(self, *, p, guess) -> OCPResult:
        H = self.params.horizon
        opti = self._opti
        opti.set_value(self._q_j, p[:3])
        opti.set_value(self._q_i, p[3:6])
        opti.set_value(self._U_i, np.asarray(p[6:6 + 2 * H]).reshape(H, 2).T)  # then the set point, a constant here
        opti.set_value(self._law_xy, p[-2:])
        if self.warm:
            opti.set_initial(self._U, np.asarray(guess, dtype=np.float64).reshape(H, 2).T)
        start = time.perf_counter()
        try:
            sol = opti.solve()
            U, ok, status = sol.value(self._U), True, "Solve_Succeeded"
        except RuntimeError:
            U, ok, status = opti.debug.value(self._U), False, opti.debug.stats()["return_status"]
        solve_ms = (time.perf_counter() - start) * 1e3
        plan = self.params.bounds.clip(np.asarray(U).reshape(2, H).T)
        cost, excess, _, clearance = self.evaluate(plan, p)
        return OCPResult(plan, cost, excess, clearance, ok and np.isfinite(cost), status, solve_ms, 0)


class Recording:
    """Wraps an OCP to keep every problem it is asked to solve."""

    def __init__(self, ocp, problems: list):
        self._ocp, self._problems = ocp, problems

    def parameters(self, q_j, q_i, leader_plan, slots=None, before=None, promise=None):
        return self._ocp.parameters(q_j, q_i, leader_plan, slots, before, promise)

    def evaluate(self, plan, p):
        return self._ocp.evaluate(plan, p)

    def solve(self, *, p, guess):
        self._problems.append((p.copy(), np.array(guess, dtype=np.float64)))
        return self._ocp.solve(p=p, guess=guess)


def closed_loop(scenario: Scenario, make_ocp) -> RunRecord:
    """Run the scenario with every MPC robot's problem solved by make_ocp(robot)."""
    import agents.factory as factory

    original = factory.MPCController

    def patched(*, dt, setpoint, params, terminal_law=None, **avoidance):
        robot = next(r for r in scenario.robots if r.setpoint is setpoint)
        return MPCController(dt=dt, setpoint=setpoint, params=params, terminal_law=terminal_law, ocp=make_ocp(robot), **avoidance)

    factory.MPCController = patched
    try:
        return run_in_process(scenario)
    finally:
        factory.MPCController = original


def closed_loop_cost(scenario: Scenario, record: RunRecord) -> dict[str, float]:
    """sum_k L(x_e(k+1), u(k)) per MPC robot."""
    costs = {}
    for robot in scenario.robots:
        if robot.mpc is None:
            continue
        i, j = record.robot_ids.index(robot.leader), record.robot_ids.index(robot.id)
        costs[robot.id] = sum(
            stage_cost(cartesian_error(record.poses[k + 1, i], record.poses[k + 1, j], robot.setpoint.cartesian),
                       record.inputs[k, j], robot.mpc)
            for k in range(record.steps)
        )
    return costs


def spread(path: str, trials: int, overrides: list[str] = ()) -> None:
    """The closed-loop cost ratio (project / IPOPT with the same warm start) over random starts:
    is a ratio away from 1 the solver, or which local minimum each one falls into?"""
    from launch.analysis.montecarlo import Draw, perturbed
    from protocol.scenario import load_raw, parse

    raw = load_raw(path, [*overrides, *PAPERS_PROBLEM])
    ratios, per_robot = [], {}
    for t, child in enumerate(np.random.SeedSequence(1).spawn(trials)):
        scenario = parse(perturbed(raw, np.random.default_rng(child), Draw()))
        robots = [r for r in scenario.robots if r.mpc is not None]
        law = {r.id: terminal_law(r, scenario.dt) for r in robots}
        ours = closed_loop_cost(scenario, closed_loop(scenario, lambda r: FormationOCP(
            dt=scenario.dt, setpoint=r.setpoint, params=r.mpc, law=law[r.id])))
        ipopt = closed_loop_cost(scenario, closed_loop(scenario, lambda r: OptiIpoptOCP(
            dt=scenario.dt, setpoint=r.setpoint, params=r.mpc, law=law[r.id], warm=True)))
        ratios.append(sum(ours.values()) / sum(ipopt.values()))
        for rid in ours:
            per_robot.setdefault(rid, []).append(ours[rid] / ipopt[rid])
    q = lambda a: np.percentile(a, [0, 25, 50, 75, 100])  # noqa: E731
    print(f"closed-loop cost ratio project / warm IPOPT over {trials} random starts (offset 30, heading 0.6; seed 1): "
          "min / quartiles / max")
    print("  all followers " + " / ".join(f"{x:.4f}" for x in q(ratios)))
    for rid, values in per_robot.items():
        print(f"  robot {rid}       " + " / ".join(f"{x:.4f}" for x in q(values)))


def _stats(ms: list[float]) -> tuple[float, float]:
    return statistics.median(ms), float(np.percentile(ms, 99))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=str(DEFAULT_SCENARIO))
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a scenario value, e.g. defaults.mpc.terminal='\"robust\"' (the paper's law)")
    parser.add_argument("--repeat", type=int, default=3, help="solves of each recorded problem per solver")
    parser.add_argument("--trials", type=int, default=20,
                        help="closed loops from random starts (fleet montecarlo's draw) for the spread of the cost ratio")
    args = parser.parse_args(argv)
    # The comparison is on the paper's problem (7)-(9): IPOPT does not cope with the invariance
    # constraints (NaN gradients where the robust law's v_j / l_ij terms blow up from a cold
    # start, tens of seconds per problem warm-started); the project's solver on the default
    # problem (with them) is timed on its own closed loop at the end.
    scenario = load(args.scenario, [*args.overrides, *PAPERS_PROBLEM])
    mpc_robots = [r for r in scenario.robots if r.mpc is not None]

    def solvers(kind, **kw):
        return {r.id: kind(dt=scenario.dt, setpoint=r.setpoint, params=r.mpc, law=terminal_law(r, scenario.dt), **kw)
                for r in mpc_robots}

    problems: dict[str, list] = {r.id: [] for r in mpc_robots}
    ours, baseline, warm = solvers(FormationOCP), solvers(OptiIpoptOCP), solvers(OptiIpoptOCP, warm=True)
    costs = {"ours": closed_loop_cost(scenario, closed_loop(scenario, lambda r: Recording(ours[r.id], problems[r.id])))}
    times, objectives = {}, {}
    for name, chosen in (("ours", ours), ("baseline", baseline), ("warm", warm)):
        times[name], objectives[name] = _solve_all(scenario, problems, chosen, args.repeat)
    costs["baseline"] = closed_loop_cost(scenario, closed_loop(scenario, lambda r: baseline[r.id]))
    costs["warm"] = closed_loop_cost(scenario, closed_loop(scenario, lambda r: warm[r.id]))
    _print_comparison(scenario, problems, times, objectives, costs, repeat=args.repeat)
    if args.trials:
        spread(args.scenario, args.trials, args.overrides)
    _default_problem(args.scenario, args.repeat, paper=_stats(times["ours"]), overrides=args.overrides)
    avoidance_cost(args.repeat)
    return 0


def _solve_all(scenario, problems: dict, solvers: dict, repeat: int) -> tuple[list[float], list[float]]:
    """Every recorded problem, `repeat` times in a row per solver; (times, objectives)."""
    times, objectives = [], []
    for rid, items in problems.items():
        penalty = scenario.robot(rid).mpc.terminal_penalty
        for p, guess in items:
            for _ in range(repeat):
                result = solvers[rid].solve(p=p, guess=guess)
                times.append(result.solve_ms)
            objectives.append(result.cost + penalty * max(result.terminal_excess, 0.0))
    return times, objectives


def _print_comparison(scenario, problems, times, objectives, costs, *, repeat) -> None:
    gap = [a - b for a, b in zip(objectives["ours"], objectives["baseline"])]
    gap_warm = [a - b for a, b in zip(objectives["ours"], objectives["warm"])]
    n = sum(len(v) for v in problems.values())
    (med_o, p99_o), (med_b, p99_b), (med_w, p99_w) = (_stats(times[k]) for k in ("ours", "baseline", "warm"))
    print(f"scenario {scenario.name}: {n} follower MPC problems from the closed loop, each solved {repeat}x per solver")
    print(f"{'solver':<44} {'median ms':>10} {'p99 ms':>10}")
    print(f"{'Gauss-Newton SQP + daqp, buffered (project)':<44} {med_o:10.3f} {p99_o:10.3f}")
    print(f"{'Opti + IPOPT, MX, cold start (baseline)':<44} {med_b:10.3f} {p99_b:10.3f}")
    print(f"{'Opti + IPOPT, MX, the same warm start':<44} {med_w:10.3f} {p99_w:10.3f}")
    print(f"speed-up (cold baseline / project): median {med_b / med_o:.1f}x, p99 {p99_b / p99_o:.1f}x; "
          f"(warm / project): median {med_w / med_o:.1f}x, p99 {p99_w / p99_o:.1f}x")
    print(f"per-problem objective, project - cold baseline: median {statistics.median(gap):+.3g}, max {max(gap):+.3g}; "
          f"- warm baseline: median {statistics.median(gap_warm):+.3g}, max {max(gap_warm):+.3g}")
    cost_ours, cost_base, cost_warm = costs["ours"], costs["baseline"], costs["warm"]
    total_ours, total_base, total_warm = sum(cost_ours.values()), sum(cost_base.values()), sum(cost_warm.values())
    print(f"closed-loop cost sum L(x_e(k+1), u(k)): project {total_ours:.4f}, cold baseline {total_base:.4f} "
          f"(ratio {total_ours / total_base:.4f}), warm baseline {total_warm:.4f} (ratio {total_ours / total_warm:.4f})")
    for rid in cost_ours:
        print(f"  robot {rid} (leader {scenario.robot(rid).leader}): project {cost_ours[rid]:.4f}, "
              f"cold {cost_base[rid]:.4f} (ratio {cost_ours[rid] / cost_base[rid]:.4f}), "
              f"warm {cost_warm[rid]:.4f} (ratio {cost_ours[rid] / cost_warm[rid]:.4f})")


def _default_problem(path: str, repeat: int, *, paper: tuple[float, float], overrides: list[str] = ()) -> None:
    """The project's solver on the scenario's own problem (with its invariance constraints),
    against `paper`: (median, p99) ms on the paper's problem (7)-(9)."""
    default = load(path, list(overrides))
    with_invariance: dict[str, list] = {r.id: [] for r in default.robots if r.mpc is not None}
    solvers = {r.id: FormationOCP(dt=default.dt, setpoint=r.setpoint, params=r.mpc, law=terminal_law(r, default.dt))
               for r in default.robots if r.mpc is not None}
    cost_default = closed_loop_cost(default, closed_loop(default, lambda r: Recording(solvers[r.id], with_invariance[r.id])))
    timed = [solvers[rid].solve(p=p, guess=g).solve_ms for rid, items in with_invariance.items() for p, g in items
             for _ in range(repeat)]
    med_d, p99_d = _stats(timed)
    steps = {r.mpc.invariance_steps for r in default.robots if r.mpc is not None}
    print(f"the project's solver on the default problem (invariance_steps {sorted(steps)}): "
          f"{len(timed) // repeat} problems, median {med_d:.3f} ms, p99 {p99_d:.3f} ms "
          f"({med_d / paper[0]:.2f}x / {p99_d / paper[1]:.2f}x the paper's problem); closed-loop cost {sum(cost_default.values()):.4f}")


AVOIDING = ("crossing-formations", "obstacle-field", "wedge7-scattered")


def avoidance_cost(repeat: int) -> None:
    """Solve times with the distance constraints (4 neighbour and 4 obstacle slots) beside the
    plain problem (7)-(9) on the very same problems: every follower MPC problem of a closed
    loop with avoidance on in which a robot or an obstacle was in range, solved `repeat` times
    by each (the plain one without the slots' parameters)."""
    import dataclasses

    from agents.avoidance import Slots

    here = Path(__file__).resolve().parent.parent / "launch" / "scenarios"
    print("avoidance: follower problems with something in range, solved with the distance constraints and without them")
    print(f"{'scenario':<22} {'problems':>8} {'plain median/p99 ms':>20} {'avoiding median/p99 ms':>23} {'ratio med/p99':>14}")
    for name in AVOIDING:
        scenario = load(here / f"{name}.toml")
        robots = [r for r in scenario.robots if r.mpc is not None and r.leader is not None]
        laws = {r.id: terminal_law(r, scenario.dt) for r in robots}
        ours = {r.id: FormationOCP(dt=scenario.dt, setpoint=r.setpoint, params=r.mpc, law=laws[r.id]) for r in robots}
        plain = {r.id: FormationOCP(dt=scenario.dt, setpoint=r.setpoint, params=dataclasses.replace(r.mpc, avoid=None),
                                    law=laws[r.id]) for r in robots}
        problems: dict[str, list] = {r.id: [] for r in robots}
        closed_loop(scenario, lambda r: Recording(ours[r.id], problems[r.id]))
        t_plain, t_avoid, count = [], [], 0
        for robot in robots:
            empty = Slots(robot.mpc.avoid, robot.mpc.horizon, 0.0).fill((0.0, 0.0), ())[0]
            for p, guess in problems[robot.id]:
                slots, without = ours[robot.id].split_avoidance(p)
                if np.array_equal(slots, empty):
                    continue  # nothing in range: the same problem as the plain one
                count += 1
                for _ in range(repeat):
                    t_avoid.append(ours[robot.id].solve(p=p, guess=guess).solve_ms)
                    t_plain.append(plain[robot.id].solve(p=without, guess=guess).solve_ms)
        (pm, pp), (am, ap) = _stats(t_plain), _stats(t_avoid)
        print(f"{name:<22} {count:8d} {pm:9.3f} / {pp:7.3f} {am:12.3f} / {ap:7.3f} {am / pm:8.2f} / {ap / pp:.2f}")


if __name__ == "__main__":
    raise SystemExit(main())
