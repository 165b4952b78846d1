"""Terminal controllers u_j^T: the laws' common interface, their compiled uses, and a law as a
controller of its own.

A terminal law (SBC, eq. (10)-(11), or robust, eq. (12)) is written once on CasADi symbols:
`symbolic(q_i, q_j, memory, u_i, setpoint) -> (u, singular)` with an explicit memory vector
(`initial_memory()`, `memory_symbolic(q_i, q_j, u_applied, setpoint)`). A law that needs the
leader's velocity says so with `needs_leader_input = True`; the robust law does not, and its
formula never reads u_i. Its output is saturated to U here, never inside the law.

`TerminalFunctions` compiles, for one law, U, dt and H:
  control   u_j^T(k) at (q_i(k), q_j(k)), saturated (Algorithm step 1b); with rate limits in U
            (not in the paper), first kept within them of the input applied at k-1
  memory    the law's memory after a step
  rollout   u_j^T(k+1 .. k+H) predicted after u_j^T(k) is applied (step 2b): the follower rolls
            forward under the law, the leader under its transmitted plan (each input within the
            rate limits of the one before)
  tail      u_j^T(k+H) at the end of an MPC sequence (step 2c)
Each is one call to machine code (the closed loop of 2b used to be H rounds of Python).
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

from agents.types import Decision, InputBounds, Observation
from world.buffered import Buffered, compiled
from world.model import rollout, unicycle_step


class TerminalLaw:
    """Base of the terminal laws (subclasses: `symbolic`, `setpoint`, and for a law with memory
    MEMORY, `memory_symbolic`, `initial_memory`). `control` and `memory_after` evaluate the law on numbers, unsaturated,
    for single evaluations and tests."""

    name = "law"
    needs_leader_input = False
    MEMORY = 0
    setpoint: np.ndarray
    dt: float

    def initial_memory(self) -> np.ndarray:
        """The memory before the first step (a memoryless law: empty)."""
        return np.zeros(0)

    def memory_symbolic(self, q_i, q_j, u_applied, setpoint):
        """The memory after a step, on symbols (a memoryless law: empty)."""
        return ca.SX(0, 1)

    @property
    def cache_key(self) -> tuple:
        """What the law's compiled functions depend on besides the set point (an argument)."""
        return type(self), self.params, self.dt

    @functools.cached_property
    def _numeric(self):
        q_i, q_j, u_i, u = ca.SX.sym("q_i", 3), ca.SX.sym("q_j", 3), ca.SX.sym("u_i", 2), ca.SX.sym("u", 2)
        memory, setpoint = ca.SX.sym("memory", self.MEMORY), ca.SX.sym("setpoint", 2)
        out, singular = self.symbolic(q_i, q_j, memory, u_i, setpoint)
        control = ca.Function(f"{self.name}_law", [q_i, q_j, memory, u_i, setpoint], [out, singular])
        after = ca.Function(f"{self.name}_memory", [q_i, q_j, u, setpoint], [self.memory_symbolic(q_i, q_j, u, setpoint)])
        return control, after

    def control(self, q_i, q_j, memory, leader_input=None) -> tuple[np.ndarray, str]:
        u, singular = self._numeric[0](q_i, q_j, memory, np.zeros(2) if leader_input is None else leader_input, self.setpoint)
        return np.array(u).ravel(), "singular" if float(singular) else "ok"

    def memory_after(self, q_i, q_j, u_applied) -> np.ndarray:
        return np.array(self._numeric[1](q_i, q_j, u_applied, self.setpoint)).ravel()


_FUNCTIONS: dict[tuple, tuple[Buffered, ...]] = {}


def saturate(u, bounds: InputBounds | None, before=None, has_before=1.0):
    """u within the rate limits of `before` (where has_before > 0.5; with rate limits only), then
    clipped to U, on symbols."""
    if bounds is None:
        return u
    rates = bounds.rates
    if rates is not None and before is not None:
        limited = ca.fmin(ca.fmax(u, before - ca.DM(rates)), before + ca.DM(rates))
        u = ca.if_else(has_before > 0.5, limited, u)
    return ca.fmin(ca.fmax(u, ca.DM(bounds.lower)), ca.DM(bounds.upper))


def terminal_closed_loop(law: TerminalLaw, bounds: InputBounds | None, q_i, q_j, memory, u_i, setpoint, steps: int,
                         before=None):
    """The saturated law's closed loop on symbols, from (q_i, q_j) and the law's memory, the
    leader holding input u_i, for `steps` steps (each input within the rate limits of the one
    before it, the first of `before`): yields the poses (q_i, q_j) after each step.
    The MPC's invariance constraints (agents/mpc.py) are written on it."""
    step = unicycle_step(law.dt)
    for _ in range(steps):
        u, _ = law.symbolic(q_i, q_j, memory, u_i, setpoint)
        u = before = saturate(u, bounds, before)
        memory = law.memory_symbolic(q_i, q_j, u, setpoint)
        q_j, q_i = step(q_j, u), step(q_i, u_i)
        yield q_i, q_j


def _functions(law: TerminalLaw, bounds: InputBounds | None, horizon: int, leader_horizon: int) -> tuple[Buffered, ...]:
    """The compiled functions (see the module docstring), shared by every follower of this
    process with the same law, gains, U, dt and horizons (the set point is an argument)."""
    key = (law.cache_key, bounds, horizon, leader_horizon)
    if key not in _FUNCTIONS:
        _FUNCTIONS[key] = _build(law, bounds, horizon, leader_horizon)
    return _FUNCTIONS[key]


def _build(law: TerminalLaw, bounds: InputBounds | None, horizon: int, leader_horizon: int) -> tuple[Buffered, ...]:
    dt, H, L = law.dt, horizon, leader_horizon
    step, roll = unicycle_step(dt), rollout(dt, H)
    q_i, q_j, u_i, u_now = ca.SX.sym("q_i", 3), ca.SX.sym("q_j", 3), ca.SX.sym("u_i", 2), ca.SX.sym("u", 2)
    memory, setpoint = ca.SX.sym("memory", law.MEMORY), ca.SX.sym("setpoint", 2)
    plan_i, used = ca.SX.sym("plan_i", 2, L), ca.SX.sym("used", 2, H)

    prev = ca.SX.sym("prev", 3)  # [u(k-1), 1 if there was one]: the rate limits' reference

    def law_at(qi, qj, mem, ui, before, has_before=1.0):
        u, singular = law.symbolic(qi, qj, mem, ui, setpoint)
        return saturate(u, bounds, before, has_before), singular

    def leader(m):
        return plan_i[:, min(m, L - 1)]

    control = ca.Function(f"{law.name}_control", [q_i, q_j, memory, u_i, setpoint, prev],
                          list(law_at(q_i, q_j, memory, u_i, prev[0:2], prev[2])))
    after = ca.Function(f"{law.name}_after", [q_i, q_j, u_now, setpoint], [law.memory_symbolic(q_i, q_j, u_now, setpoint)])
    # step 2b: u^T(k+1 .. k+H) after u^T(k) = u_now is applied at (q_i(k), q_j(k))
    mem, u, qi, qj, columns = law.memory_symbolic(q_i, q_j, u_now, setpoint), u_now, q_i, q_j, []
    for m in range(1, H + 1):
        qj, qi = step(qj, u), step(qi, leader(m - 1))
        u, _ = law_at(qi, qj, mem, leader(m), u)
        mem = law.memory_symbolic(qi, qj, u, setpoint)
        columns.append(u)
    plan = ca.Function(f"{law.name}_rollout", [q_i, q_j, u_now, plan_i, setpoint], [ca.horzcat(*columns)])
    # step 2c: u^T(k+H) at the end of the MPC sequence `used` (its inputs for k .. k+H-1)
    Q_j, Q_i = ca.horzcat(q_j, roll(q_j, used)), ca.horzcat(q_i, roll(q_i, plan_i[:, [min(m, L - 1) for m in range(H)]]))
    mem_tail = law.memory_symbolic(Q_i[:, H - 1], Q_j[:, H - 1], used[:, H - 1], setpoint)
    tail, _ = law_at(Q_i[:, H], Q_j[:, H], mem_tail, leader(H), used[:, H - 1])
    tail = ca.Function(f"{law.name}_tail", [q_i, q_j, used, plan_i, setpoint], [tail])
    return tuple(Buffered(compiled(f)) for f in (control, after, plan, tail))


class TerminalFunctions:
    """One law's compiled uses on numbers; plans are (H, 2) arrays (inputs in rows)."""

    def __init__(self, law: TerminalLaw, *, bounds: InputBounds | None, horizon: int, leader_horizon: int):
        self.law, self.horizon, self.leader_horizon = law, horizon, leader_horizon
        self._control, self._after, self._rollout, self._tail = _functions(law, bounds, horizon, leader_horizon)

    def _leader(self, plan) -> np.ndarray:
        plan = np.asarray(plan, dtype=np.float64).reshape(-1, 2)
        L = self.leader_horizon
        return plan[:L] if len(plan) >= L else np.vstack([plan, np.repeat(plan[-1:], L - len(plan), axis=0)])

    def control(self, q_i, q_j, memory, u_i, before=None) -> tuple[np.ndarray, str]:
        """u^T(k), saturated to U, within the rate limits of `before` (the input applied at k-1)."""
        prev = np.zeros(3) if before is None else np.r_[before, 1.0]
        u, singular = self._control(q_i, q_j, memory, u_i, self.law.setpoint, prev)
        return u.copy(), "singular" if singular[0] else "ok"

    def memory_after(self, q_i, q_j, u) -> np.ndarray:
        return self._after(q_i, q_j, u, self.law.setpoint)[0].copy()

    def rollout(self, q_i, q_j, u_now, leader_plan) -> np.ndarray:
        return self._rollout(q_i, q_j, u_now, self._leader(leader_plan).ravel(), self.law.setpoint)[0].reshape(-1, 2).copy()

    def tail(self, q_i, q_j, used, leader_plan) -> np.ndarray:
        return self._tail(q_i, q_j, np.asarray(used).ravel(), self._leader(leader_plan).ravel(), self.law.setpoint)[0].copy()


class FeedbackController:
    """A terminal law used alone (Section V-B): u_j = sat(u_j^T), plan from its rollout (2b)."""

    def __init__(self, law: TerminalLaw, *, bounds: InputBounds | None, dt: float, horizon: int, leader_horizon: int):
        self.law = law
        self.functions = TerminalFunctions(law, bounds=bounds, horizon=horizon, leader_horizon=leader_horizon)
        self._memory = law.initial_memory()
        self._before = None  # the input applied at the step before

    def step(self, obs: Observation) -> Decision:
        q_i, q_j, plan = obs.leader_pose, obs.pose, obs.leader_plan
        u, status = self.functions.control(q_i, q_j, self._memory, plan[0], self._before)
        planned = self.functions.rollout(q_i, q_j, u, plan)
        self._memory = self.functions.memory_after(q_i, q_j, u)
        self._before = u
        return Decision(u=u, plan=planned, mode="singular" if status == "singular" else "feedback", status=status)
