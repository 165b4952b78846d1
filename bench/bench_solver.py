"""Dual-mode MPC solve time on paper-c-chain5's follower problems, against a naive baseline.

    make bench-solver            (python -m bench.bench_solver [--scenario FILE] [--repeat N])

1. Closed loop with the project's solver (Gauss-Newton SQP, daqp, buffered calls): every
   follower problem (parameters and warm start) met in the run is recorded.
2. The baseline: CasADi Opti + IPOPT on MX, cold start (Opti's default initial guess), the
   same problem built from the same `formation_terms`. Each solver in turn solves every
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
from agents.geometry import cartesian_error
from agents.mpc import FormationOCP, OCPResult, formation_cost, stage_cost
from launch.runner import RunRecord, run_in_process
from launch.scenario import Scenario, load

DEFAULT_SCENARIO = Path(__file__).resolve().parent.parent / "launch" / "scenarios" / "paper-c-chain5.toml"


class OptiIpoptOCP:
    """The naive baseline: Opti + IPOPT, MX, cold start, the same problem as FormationOCP."""

    def __init__(self, *, dt, setpoint, params):
        self.params = params
        self._exact = FormationOCP(dt=dt, setpoint=setpoint, params=params)  # only to score results identically
        H = params.horizon
        opti = ca.Opti()
        U, s = opti.variable(2, H), opti.variable()
        self._q_j, self._q_i, self._U_i = opti.parameter(3), opti.parameter(3), opti.parameter(2, H)
        J, x2_H, _ = formation_cost(U, self._q_j, self._q_i, self._U_i, dt=dt, setpoint=setpoint, params=params)
        opti.minimize(J + params.terminal_penalty * s + s ** 2)
        opti.subject_to(x2_H - params.terminal_radius ** 2 <= s)
        opti.subject_to(s >= 0)
        b = params.bounds
        opti.subject_to(opti.bounded(b.v_min, U[0, :], b.v_max))
        opti.subject_to(opti.bounded(b.w_min, U[1, :], b.w_max))
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
        self._opti, self._U = opti, U

    def parameters(self, q_j, q_i, leader_plan):
        return self._exact.parameters(q_j, q_i, leader_plan)

    def evaluate(self, plan, p):
        return self._exact.evaluate(plan, p)

    def solve(self, *, p, guess) -> OCPResult:
        H = self.params.horizon
        opti = self._opti
        opti.set_value(self._q_j, p[:3])
        opti.set_value(self._q_i, p[3:6])
        opti.set_value(self._U_i, np.asarray(p[6:6 + 2 * H]).reshape(H, 2).T)  # then the set point, a constant here
        start = time.perf_counter()
        try:
            sol = opti.solve()
            U, ok, status = sol.value(self._U), True, "Solve_Succeeded"
        except RuntimeError:
            U, ok, status = opti.debug.value(self._U), False, opti.debug.stats()["return_status"]
        solve_ms = (time.perf_counter() - start) * 1e3
        plan = self.params.bounds.clip(np.asarray(U).reshape(2, H).T)
        cost, excess, _ = self.evaluate(plan, p)
        return OCPResult(plan, cost, excess, ok and np.isfinite(cost), status, solve_ms, 0)


class Recording:
    """Wraps an OCP to keep every problem it is asked to solve."""

    def __init__(self, ocp, problems: list):
        self._ocp, self._problems = ocp, problems

    def parameters(self, q_j, q_i, leader_plan):
        return self._ocp.parameters(q_j, q_i, leader_plan)

    def evaluate(self, plan, p):
        return self._ocp.evaluate(plan, p)

    def solve(self, *, p, guess):
        self._problems.append((p.copy(), np.array(guess, dtype=np.float64)))
        return self._ocp.solve(p=p, guess=guess)


def closed_loop(scenario: Scenario, make_ocp) -> RunRecord:
    """Run the scenario with every MPC robot's problem solved by make_ocp(robot)."""
    import launch.controllers as factory

    original = factory.MPCController

    def patched(*, dt, setpoint, params, terminal_law=None):
        robot = next(r for r in scenario.robots if r.setpoint is setpoint)
        return MPCController(dt=dt, setpoint=setpoint, params=params, terminal_law=terminal_law, ocp=make_ocp(robot))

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


def _stats(ms: list[float]) -> tuple[float, float]:
    return statistics.median(ms), float(np.percentile(ms, 99))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=str(DEFAULT_SCENARIO))
    parser.add_argument("--repeat", type=int, default=3, help="solves of each recorded problem per solver")
    args = parser.parse_args(argv)
    scenario = load(args.scenario)
    mpc_robots = [r for r in scenario.robots if r.mpc is not None]

    problems: dict[str, list] = {r.id: [] for r in mpc_robots}
    ours = {r.id: FormationOCP(dt=scenario.dt, setpoint=r.setpoint, params=r.mpc) for r in mpc_robots}
    record = closed_loop(scenario, lambda r: Recording(ours[r.id], problems[r.id]))
    cost_ours = closed_loop_cost(scenario, record)
    baseline = {r.id: OptiIpoptOCP(dt=scenario.dt, setpoint=r.setpoint, params=r.mpc) for r in mpc_robots}

    def solve_all(solvers) -> tuple[list[float], list[float]]:
        """Every recorded problem, `repeat` times in a row per solver; (times, objectives)."""
        times, objectives = [], []
        for rid, items in problems.items():
            penalty = scenario.robot(rid).mpc.terminal_penalty
            for p, guess in items:
                for _ in range(args.repeat):
                    result = solvers[rid].solve(p=p, guess=guess)
                    times.append(result.solve_ms)
                objectives.append(result.cost + penalty * max(result.terminal_excess, 0.0))
        return times, objectives

    times, objectives = {}, {}
    times["ours"], objectives["ours"] = solve_all(ours)
    times["baseline"], objectives["baseline"] = solve_all(baseline)
    gap = [a - b for a, b in zip(objectives["ours"], objectives["baseline"])]

    record_base = closed_loop(scenario, lambda r: baseline[r.id])
    cost_base = closed_loop_cost(scenario, record_base)

    n = sum(len(v) for v in problems.values())
    med_o, p99_o = _stats(times["ours"])
    med_b, p99_b = _stats(times["baseline"])
    print(f"scenario {scenario.name}: {n} follower MPC problems from the closed loop, each solved {args.repeat}x per solver")
    print(f"{'solver':<44} {'median ms':>10} {'p99 ms':>10}")
    print(f"{'Gauss-Newton SQP + daqp, buffered (project)':<44} {med_o:10.3f} {p99_o:10.3f}")
    print(f"{'Opti + IPOPT, MX, cold start (baseline)':<44} {med_b:10.3f} {p99_b:10.3f}")
    print(f"speed-up (baseline / project): median {med_b / med_o:.1f}x, p99 {p99_b / p99_o:.1f}x")
    print(f"per-problem objective, project - baseline: median {statistics.median(gap):+.3g}, max {max(gap):+.3g}")
    total_ours, total_base = sum(cost_ours.values()), sum(cost_base.values())
    print(f"closed-loop cost sum L(x_e(k+1), u(k)): project {total_ours:.4f}, baseline {total_base:.4f}, "
          f"ratio {total_ours / total_base:.4f}")
    for rid in cost_ours:
        print(f"  robot {rid} (leader {scenario.robot(rid).leader}): project {cost_ours[rid]:.4f}, "
              f"baseline {cost_base[rid]:.4f}, ratio {cost_ours[rid] / cost_base[rid]:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
