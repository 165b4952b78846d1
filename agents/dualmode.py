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

Choices where the paper is silent (docs/paper.md lists them too):
- Warm-start safeguard ("suboptimal MPC", Scokaert, Mayne and Rawlings 1999): if the shifted
  plan u_hat_j(.; k) is feasible and cheaper than what the solver returns, it is kept. Then
  J^*(k+1) <= J_hat(k+1) holds by construction, as Lemma 4.3's proof (14) assumes.
- Solver failure: the shifted previous plan, saturated to U, is applied; mode "fallback".
- Terminal constraint unattainable (the soft constraint of agents/mpc.py is violated and no
  feasible warm start exists): the solver's best sequence is applied; mode "relaxed".
- Conventional MPC: no X_f and no terminal controller; the warm start repeats the last input.
- Rate limits in U (not in the paper): the problem keeps its inputs within them of u(k-1)
  (agents/mpc.py), the terminal law's inputs are held within them (agents/terminal.py), and the
  warm start is brought within them before it is weighed.

Collision avoidance (params.avoid; agents/avoidance.py), not in the paper:
- The robots and obstacles in range fill the problem's slots; with none in range the problem is
  exactly the paper's (every slot parked), with some the distance constraints are part of (7).
- The terminal laws know nothing of collisions. In X_f the terminal input is applied only if the
  sequence it predicts (u^T(k), then the 2b rollout) keeps every distance; otherwise the robot
  leaves terminal mode for this step and solves (7) with the constraints (status says so).
- The warm start is kept only if it keeps every distance too; and where the solver's plan
  intrudes and the warm start (the plan sent, shifted) does not, the warm start is applied even
  if it misses X_f (mode "relaxed"): a clear plan is never traded for one that intrudes.
- A robot others avoid by its plan (Scenario.relying_on) leaves terminal mode for the step where
  the terminal input is farther than avoid.compatible from what its plan sent had for it.
- Where more robots are in range than the problem has slots, the ones whose predicted paths come
  nearest its own (its plan sent, rolled out) take them (agents/avoidance.py: by_approach).
- Emergency manoeuvres (avoid.brake, default on; docs/avoidance.md):
  - When the plan chosen still intrudes, the best of braking (the speed in U nearest 0, straight
    on or turning hard either way) and U's top speed (the same three ways) is applied instead, where it keeps
    more distance. The SQP's linearised constraints can miss a way out: in random obstacle
    fields followers drove into one another's and the obstacles' safety distances with the
    solver's plan, and robots scattered beside a scripted root's path stayed in its way.
  - When the next step would end within a robot's required distance of where that robot stands
    now, and braking stops this robot within the step, it brakes. The others' plans are one step
    old when used (the Algorithm's transmit step): a robot ahead that brakes at k is where it
    stands at k+1, not where its plan put it.
  - The same rule keeps the next step the required distance plus a margin from where each robot
    this one gives way to (Scenario.gives_way_to) is predicted at k+1 by the plan it sent: an
    avoiding robot keeps its MPC's input within `compatible` of that plan, so unless it takes an
    emergency manoeuvre (which `compatible` does not bind) it is there within dv x dt; a script
    is exactly there (agents/factory.py: ahead_of). Why: in random field 65
    (seed 1) robot 3 drove on towards robot 2, whose plan it gave way to, and when robot 2
    braked instead, swerved into an obstacle's margin and stood there for good; in field 139
    (seed 5) robot 3 drove off at 50 as robot 2, whose plan stood, drove off too, 6.28 apart.
  - The step counts as avoiding ("active" or "relaxed"); its status says which and why.
- Decision.avoid: "off" (nothing in range), "clear" (in range, no constraint binds), "active"
  (a distance constraint binds: the plan is bent by it), "relaxed" (the plan intrudes: the
  exact penalty's slack is in use); Decision.clearance: the smallest predicted distance minus
  the required one over the horizon.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from agents.avoidance import Slots, by_approach
from agents.formation import SetPoint
from agents.geometry import cartesian_error
from agents.mpc import FormationOCP, MPCParams, OCPResult, terminal_measure
from agents.plans import initial_plan, shift_plan
from agents.terminal import TerminalFunctions
from agents.types import Decision, Observation
from world.model import step_poses


class MPCController:
    """Dual-mode MPC when `terminal_law` is given (with params.terminal_radius), else conventional MPC."""

    ACTIVE = 1e-2  # clearance (length) under which a distance constraint counts as binding
    INTRUSION = 1e-3  # clearance under which the plan counts as intruding (avoidance relaxed)

    def __init__(self, *, dt: float, setpoint: SetPoint, params: MPCParams, terminal_law=None, ocp=None,
                 radius: float = 0.0, obstacles=(), ahead=None):
        """`ocp` replaces the problem's solver (an object with FormationOCP's `solve`/`evaluate`),
        for benchmarks against other solvers; by default FormationOCP. radius: this robot's
        safety radius; obstacles: the scenario's; ahead: the robots it gives way to, each with how
        far it may be from where its plan puts it a step on (agents/factory.py: ahead_of; all three
        used with params.avoid only)."""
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
        self.slots = None if params.avoid is None else Slots(params.avoid, params.horizon, radius, obstacles)
        self._left_terminal = None  # why this step left terminal mode, if it did
        self._before = None  # u(k-1), the rate limits' reference (None at k = 0)
        self._standing = None  # the robots in range as they stand at k (the one-step rule of _emergency)
        self._stop = None  # braking over the horizon from u(k-1)
        self.ahead = dict(ahead or {})
        self._relied = None  # the robots it gives way to at k+1 by their plans, (positions, required distances plus margins)

    def in_terminal_region(self, x_e) -> bool:
        r = self.params.terminal_radius
        return r is not None and float(terminal_measure(x_e, self.params)) <= r * r

    def step(self, obs: Observation) -> Decision:
        q_i, q_j = obs.leader_pose, obs.pose
        leader_plan = obs.leader_plan[: self.horizon]
        x_e = cartesian_error(q_i, q_j, self.setpoint.cartesian)
        self.last_mpc = None
        neighbours = obs.neighbours
        if self.slots is not None and len(neighbours) > self.params.avoid.neighbours:  # the ones it heads for take the slots
            neighbours = by_approach(q_j, self._plan, neighbours, self.dt)
        slots, near = self.slots.fill(q_j, neighbours) if self.slots is not None else (None, 0)
        self._stop = self._stop_plan() if near else None  # braking from u(k-1), for this step's emergency rules
        standing = self.slots.robots(slots) if near else None
        # the one-step rule's robots as they stand: if there are any and braking stops this robot within the step
        self._standing = standing if near and len(standing[0]) and self._stop[0, 0] == 0.0 else None
        self._relied = self.slots.next_positions(slots, neighbours, self.ahead, self.dt) if self._standing is not None else None
        decision = None
        promise = self._plan[0] if obs.relied_on and self._before is not None else None
        if self.in_terminal_region(x_e):
            decision = self._terminal_step(q_i, q_j, leader_plan)
            if near:
                decision = self._if_safe(decision, self.ocp.parameters(q_j, q_i, leader_plan, slots, self._before), promise)
        if decision is None:
            decision = self._mpc_step(q_i, q_j, leader_plan, slots, near, promise)
        if self.terminal is not None:
            self._memory = self.terminal.memory_after(q_i, q_j, decision.u)
        self._plan = decision.plan
        self._before = decision.u
        return decision

    def _terminal_step(self, q_i, q_j, leader_plan) -> Decision:
        u, status = self.terminal.control(q_i, q_j, self._memory, leader_plan[0], self._before)
        plan = self.terminal.rollout(q_i, q_j, u, leader_plan)
        return Decision(u=u, plan=plan, mode="terminal", status=status)

    def _if_safe(self, decision: Decision, p, promise=None) -> Decision | None:
        """The terminal decision, if the sequence it predicts keeps every distance and, where others
        rely on the plan sent (promise: its input for this step), its input is within
        avoid.compatible of it; else None."""
        clearance = self.ocp.evaluate(np.vstack([decision.u, decision.plan[:-1]]), p)[3]
        if clearance < 0 or self._guard(p[0:3], decision.u)[0] < -self.INTRUSION:
            self._left_terminal = "terminal input unsafe"
            return None
        compatible = self.params.avoid.compatible
        if promise is not None and compatible is not None and np.any(np.abs(decision.u - promise) > np.asarray(compatible)):
            self._left_terminal = "terminal input far from the plan sent"
            return None
        return dataclasses.replace(decision, avoid=self._avoid_word(clearance), clearance=clearance)

    def _avoid_word(self, clearance: float) -> str:
        if clearance < -self.INTRUSION:
            return "relaxed"
        return "active" if clearance < self.ACTIVE else "clear"

    def _mpc_step(self, q_i, q_j, leader_plan, slots=None, near: int = 0, promise=None) -> Decision:
        p = self.ocp.parameters(q_j, q_i, leader_plan, slots, self._before, promise)
        tol = FormationOCP.FEASIBILITY_TOL
        bounds = self.params.bounds
        candidate = self._within_rates(bounds.clip(self._plan))
        cand_cost, cand_excess, cand_errors, cand_clear = self.ocp.evaluate(candidate, p)
        cand_ok = cand_excess <= tol and np.isfinite(cand_cost) and cand_clear >= -self.INTRUSION
        try:
            result = self.ocp.solve(p=p, guess=self._plan if bounds.rates is None else candidate)
        except (RuntimeError, ValueError, FloatingPointError) as error:  # CasADi reports failures as RuntimeError
            result = OCPResult(candidate, cand_cost, cand_excess, cand_clear, False, f"solver error: {error}", 0.0, 0)
        result = self._exact(result, p)
        if result.success and near and self._stalled(result):
            result = self._restarted(result, p)
        intrudes = result.clearance < -self.INTRUSION
        if not result.success:
            used, cost, mode = candidate, cand_cost, "fallback"
        elif cand_ok and (result.terminal_excess > tol or intrudes or cand_cost < result.cost):
            used, cost, mode = candidate, cand_cost, "mpc"
        elif intrudes and cand_clear >= -self.INTRUSION and np.isfinite(cand_cost):  # out of X_f's reach, but it keeps every distance
            used, cost, mode = candidate, cand_cost, "relaxed"
        elif result.terminal_excess > tol:
            used, cost, mode = result.plan, result.cost, "relaxed"
        else:
            used, cost, mode = result.plan, result.cost, "mpc"
        status = result.status if used is result.plan else f"{result.status}; kept warm start"
        if self._left_terminal:
            status, self._left_terminal = f"left X_f ({self._left_terminal}); {status}", None
        self.last_mpc = {"candidate": candidate, "candidate_cost": cand_cost, "candidate_excess": cand_excess,
                         "candidate_errors": cand_errors,
                         "used_excess": cand_excess if used is candidate else result.terminal_excess}
        clearance = cand_clear if used is candidate else result.clearance
        emergency = self._emergency(q_j, used, clearance, p) if near and self.params.avoid.brake else None
        if emergency is not None:
            used, cost, clearance, why = emergency
            status = f"{why}; {status}"
        plan = shift_plan(used, self._tail(q_i, q_j, leader_plan, used))
        avoid, clearance = (self._avoid_word(clearance), clearance) if near else ("off", None)
        if emergency is not None:  # the distance constraints made the plan, whatever the clearance now
            avoid = "relaxed" if clearance < -self.INTRUSION else "active"
        return Decision(u=used[0].copy(), plan=plan, mode=mode, cost=cost, solve_ms=result.solve_ms, status=status,
                        avoid=avoid, clearance=clearance)

    def _emergency(self, q_j, used, clearance: float, p):
        """(plan, cost, clearance, why) of a manoeuvre that replaces the plan chosen, or None.
        - The plan intrudes (clearance < 0): of braking (the speed in U nearest 0) and U's top
          speed, each straight on or turning at either bound of w (each over the horizon,
          within the rate limits from u(k-1)), the one that keeps the most distance, if it keeps
          more than the plan; ties go to braking.
        - Its first step, or the manoeuvre's, ends within the required distance of a robot in
          range as it stands at k, and braking stops this robot within the step: braking, if it
          keeps more distance from them. Every robot's plan is one step old when the others use
          it (the Algorithm's transmit step); one that stops at k is where it stands at k+1, and
          only braking then is sure to keep the distance."""
        chosen, why = None, ""
        if clearance < -self.INTRUSION:
            for name, plan in self._manoeuvres():
                cost, _, _, kept = self.ocp.evaluate(plan, p)
                if kept > clearance and (chosen is None or kept > chosen[2]):
                    chosen, why = (plan, cost, kept), f"{name} (the plan found intruded by {-clearance:.3g})"
        first = (used if chosen is None else chosen[0])[0]
        guard, where = self._guard(q_j, first)
        if guard < -self.INTRUSION:
            stop = self._stop
            if self._guard(q_j, stop[0])[0] > guard:
                cost, _, _, kept = self.ocp.evaluate(stop, p)
                chosen, why = (stop, cost, kept), f"braking (its next step {-guard:.3g} inside a robot's distance {where})"
        return None if chosen is None else (*chosen, why)

    def _exact(self, result, p):
        """The solver's answer with the QP's tolerance (agents/sqp.py) on the rate limits taken off exactly,
        and weighed again: the plan weighed is the plan applied."""
        if not result.success or self.params.bounds.rates is None:
            return result
        within = self._within_rates(result.plan)
        cost, excess, _, clear = self.ocp.evaluate(within, p)
        return dataclasses.replace(result, plan=within, cost=cost, terminal_excess=excess, clearance=clear)

    def _stalled(self, result) -> bool:
        """Standing where U lets it (v_min <= 0), with a plan that stands too or intrudes."""
        bounds = self.params.bounds
        still = 1e-3 * (bounds.v_max - bounds.v_min)
        return (bounds.v_min <= 0.0 and self._before is not None and abs(self._before[0]) <= still
                and (float(np.max(np.abs(result.plan[:, 0]))) <= still or result.clearance < -self.INTRUSION))

    def _restarted(self, result, p):
        """The solver's answers from guesses that turn on the spot at either bound of w for 1 to H-1
        steps and then drive at a quarter of U's top speed: the first that keeps every distance where
        the best so far does not, or else costs less (and meets the terminal constraint as well),
        replaces `result`. A robot standing before an obstacle it faces is at a local minimum of the
        linearised problem (turning raises the heading error before driving can lower the rest)."""
        bounds, H = self.params.bounds, self.horizon
        best, spent = result, result.solve_ms
        for w, turning in ((w, n) for n in range(1, H) for w in (bounds.w_min, bounds.w_max)):
            guess = np.array([[0.0, w]] * turning + [[0.25 * bounds.v_max, 0.0]] * (H - turning))
            other = self._exact(self.ocp.solve(p=p, guess=self._within_rates(bounds.clip(guess))), p)
            spent += other.solve_ms
            clear_now, clear_before = other.clearance >= -self.INTRUSION, best.clearance >= -self.INTRUSION
            if other.success and ((clear_now and not clear_before) or (clear_now == clear_before and other.cost < best.cost
                                  and other.terminal_excess <= max(best.terminal_excess, FormationOCP.FEASIBILITY_TOL))):
                best = dataclasses.replace(other, status=f"{other.status}; restarted turning")
        return dataclasses.replace(best, solve_ms=spent)

    def _manoeuvres(self):
        """(name, plan) of the emergency manoeuvres, braking first."""
        bounds = self.params.bounds
        stop = self._stop
        yield "braking", stop
        for w in (bounds.w_min, bounds.w_max):
            yield "braking", self._within_rates(np.column_stack([stop[:, 0], np.full(self.horizon, w)]))
        for w in (0.0, bounds.w_min, bounds.w_max):
            yield "escaping", self._within_rates(np.tile([bounds.v_max, min(max(w, bounds.w_min), bounds.w_max)], (self.horizon, 1)))

    def _stop_plan(self) -> np.ndarray:
        bounds = self.params.bounds
        stop = [min(max(0.0, bounds.v_min), bounds.v_max), min(max(0.0, bounds.w_min), bounds.w_max)]
        return self._within_rates(np.tile(stop, (self.horizon, 1)))

    def _guard(self, q_j, u) -> tuple[float, str]:
        """(the smallest distance minus required distance at k+1 under u, from where): from the
        robots in range as they stand at k ("where it stands"), and from where the robots this one
        gives way to are predicted at k+1 by their plans, less their margins (self.ahead; "where
        its plan puts it"); inf with none in range, or where braking cannot stop this robot in a
        step (then no standing robot can be kept clear by it)."""
        if self._standing is None:
            return np.inf, ""
        at, required = self._standing
        p = step_poses(np.asarray(q_j, dtype=np.float64)[None, :], np.asarray(u, dtype=np.float64)[None, :], self.dt)[0, :2]
        then, needed = self._relied
        now, planned = float((np.hypot(*(at - p).T) - required).min()), float((np.hypot(*(then - p).T) - needed).min(initial=np.inf))
        return (now, "where it stands") if now <= planned else (planned, "where its plan puts it")

    def _within_rates(self, plan: np.ndarray) -> np.ndarray:
        """plan (H, 2) brought within the rate limits step by step from u(k-1); itself without them."""
        bounds = self.params.bounds
        if bounds.rates is None:
            return plan
        rows, before = [], self._before
        for u in plan:
            before = bounds.rate_clip(u, before)
            rows.append(before)
        return np.array(rows)

    def _tail(self, q_i, q_j, leader_plan, used) -> np.ndarray:
        """u_j^T(k+H) at the predicted state x_e(k+H) (step 2c); the last input without a terminal law."""
        if self.terminal is None:
            return used[-1]
        return self.terminal.tail(q_i, q_j, used, leader_plan)
