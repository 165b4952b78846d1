"""MPC controllers for a follower: dual-mode MPC (Section III-A, the Algorithm) and, with no
terminal region, the conventional MPC (7)-(8) of Section V-A.

One step k of the Algorithm, for follower j of leader i:

1a  measure q_j(k), receive q_i(k) and the leader's plan u_hat_i(.; k)    (the Observation)
1b  x_e(k) in X_f: u_j^o(k) = u_j^T(k), the terminal controller, saturated to U
1c  otherwise solve (7) warm-started from u_hat_j(.; k), and u_j^o(k) = u_j^*(k; k)
2b  in X_f: u_hat_j(.; k+1) = u_j^T(k+1 .. k+H), predicted on the model
2c  otherwise u_hat_j(.; k+1) = [u_j^*(k+1 .. k+H-1; k), u_j^T(k+H)]
2d  u_hat_j(.; k+1) is the Decision's plan, transmitted to j's followers
At k = 0 both plans are the Algorithm's zeros (agents/plans.py).

Choices where the paper is silent (the README lists them too):
- Warm-start safeguard ("suboptimal MPC", Scokaert, Mayne and Rawlings 1999): if the shifted
  plan u_hat_j(.; k) is feasible and cheaper than what the solver returns, it is kept. Then
  J^*(k+1) <= J_hat(k+1) holds by construction, as Lemma 4.3's proof (14) assumes.
- Solver failure: the shifted previous plan, saturated to U, is applied; mode "fallback".
- Terminal constraint unattainable (the soft constraint of agents/mpc.py is violated and no
  feasible warm start exists): the solver's best sequence is applied; mode "relaxed".
- Conventional MPC: no X_f and no terminal controller; the warm start repeats the last input.
"""

from __future__ import annotations

import numpy as np

from agents.formation import SetPoint
from agents.geometry import cartesian_error
from agents.mpc import FormationOCP, MPCParams, OCPResult, q_norm2
from agents.plans import initial_plan, shift_plan
from agents.terminal import TerminalFunctions
from agents.types import Decision, Observation


class MPCController:
    """Dual-mode MPC when `terminal_law` is given (with params.terminal_radius), else conventional MPC."""

    def __init__(self, *, dt: float, setpoint: SetPoint, params: MPCParams, terminal_law=None, ocp=None):
        """`ocp` replaces the problem's solver (an object with FormationOCP's `solve`/`evaluate`),
        for benchmarks against other solvers; by default FormationOCP."""
        if (terminal_law is None) != (params.terminal_radius is None):
            raise ValueError("dual-mode MPC needs both a terminal law and a terminal radius")
        self.dt = dt
        self.setpoint = setpoint
        self.params = params
        self.horizon = params.horizon
        self.law = terminal_law
        self.ocp = ocp if ocp is not None else FormationOCP(dt=dt, setpoint=setpoint, params=params, law=terminal_law)
        self._plan = initial_plan(params.horizon)  # u_hat_j(.; k)
        self.terminal = None if terminal_law is None else TerminalFunctions(
            terminal_law, bounds=params.bounds, horizon=params.horizon, leader_horizon=params.horizon)
        self._memory = None if terminal_law is None else terminal_law.initial_memory()
        self.last_mpc: dict | None = None  # what the last MPC step weighed (for Lemma 4.3's diagnosis)

    def in_terminal_region(self, x_e) -> bool:
        r = self.params.terminal_radius
        return r is not None and float(q_norm2(x_e, self.params.Q)) <= r * r

    def step(self, obs: Observation) -> Decision:
        q_i, q_j = obs.leader_pose, obs.pose
        leader_plan = obs.leader_plan[: self.horizon]
        x_e = cartesian_error(q_i, q_j, self.setpoint.cartesian)
        self.last_mpc = None
        if self.in_terminal_region(x_e):
            decision = self._terminal_step(q_i, q_j, leader_plan)
        else:
            decision = self._mpc_step(q_i, q_j, leader_plan)
        if self.terminal is not None:
            self._memory = self.terminal.memory_after(q_i, q_j, decision.u)
        self._plan = decision.plan
        return decision

    def _terminal_step(self, q_i, q_j, leader_plan) -> Decision:
        u, status = self.terminal.control(q_i, q_j, self._memory, leader_plan[0])
        plan = self.terminal.rollout(q_i, q_j, u, leader_plan)
        return Decision(u=u, plan=plan, mode="terminal", status=status)

    def _mpc_step(self, q_i, q_j, leader_plan) -> Decision:
        p = self.ocp.parameters(q_j, q_i, leader_plan)
        tol = FormationOCP.FEASIBILITY_TOL
        candidate = self.params.bounds.clip(self._plan)
        cand_cost, cand_excess, cand_errors = self.ocp.evaluate(candidate, p)
        cand_ok = cand_excess <= tol and np.isfinite(cand_cost)
        try:
            result = self.ocp.solve(p=p, guess=self._plan)
        except (RuntimeError, ValueError, FloatingPointError) as error:  # CasADi reports failures as RuntimeError
            result = OCPResult(candidate, cand_cost, cand_excess, False, f"solver error: {error}", 0.0, 0)
        if not result.success:
            used, cost, mode = candidate, cand_cost, "fallback"
        elif cand_ok and (result.terminal_excess > tol or cand_cost < result.cost):
            used, cost, mode = candidate, cand_cost, "mpc"
        elif result.terminal_excess > tol:
            used, cost, mode = result.plan, result.cost, "relaxed"
        else:
            used, cost, mode = result.plan, result.cost, "mpc"
        status = result.status if used is result.plan else f"{result.status}; kept warm start"
        self.last_mpc = {"candidate": candidate, "candidate_cost": cand_cost, "candidate_excess": cand_excess,
                         "candidate_errors": cand_errors,
                         "used_excess": cand_excess if used is candidate else result.terminal_excess}
        plan = shift_plan(used, self._tail(q_i, q_j, leader_plan, used))
        return Decision(u=used[0].copy(), plan=plan, mode=mode, cost=cost, solve_ms=result.solve_ms, status=status)

    def _tail(self, q_i, q_j, leader_plan, used) -> np.ndarray:
        """u_j^T(k+H) at the predicted state x_e(k+H) (step 2c); the last input without a terminal law."""
        if self.terminal is None:
            return used[-1]
        return self.terminal.tail(q_i, q_j, used, leader_plan)
