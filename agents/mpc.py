"""The formation MPC problem, eq. (5)-(9): cost, constraints and solver (controllers: agents/dualmode.py).

For follower j of leader i, with decision U = [u_j(k), ..., u_j(k+H-1)] and parameters
q_j(k), q_i(k) and the leader's plan u_hat_i(k..k+H-1; k):

    J_H = sum_{m=1..H} lambda(x_e(k+m)) * ( |x_e(k+m)|_Q^2 + |u_j(k+m-1)|_R^2 )      (5)-(8)
    s.t. x_e(k+m) from the model (1) for both robots (single shooting), u_j in U,
         x_e(k+H) in X_f = { x : |x|_Q <= r }                                          (9)

The error x_e is eq. (3) (agents/geometry.py), the model is world/model.py; Q and R are diagonal.

The switch lambda (eq. (5): 0 inside X_f, 1 outside) is written for a gradient-based solver
as a C1 smoothstep of the squared Q-norm (`switch_root`): exactly 0 on and inside the ball of
radius r, rising to exactly 1 at radius r + band. It is 0 inside X_f, as Lemma 4.3's proof needs
(a candidate ending in X_f pays nothing there); beyond r + band it is the paper's cost.

The terminal constraint is softened by an exact L1 penalty: |x_e(k+H)|_Q^2 - r^2 <= s, s >= 0,
cost + rho s + s^2 (the quadratic term only keeps the QPs well conditioned). Whenever the hard problem is feasible and rho exceeds the constraint's
multiplier, the solution is the hard one (s = 0); when it is not, the solver still returns
the input sequence closest to reaching X_f, which the dual-mode controller reports as mode
"relaxed" instead of failing. The conventional MPC (no X_f) has lambda = 1 and no constraint.

With rate limits in U (bounds.dv, bounds.dw; not in the paper) the inputs are also kept within
them of each other and of the input applied at k-1: linear constraints, exact in every QP.
With params.terminal_rates the last input is also kept within them of the terminal law's input
at x(k+H), (u^T(x(k+H)) - u(k+H-1)) scaled by r^2 / rate <= s on the terminal constraint's slack
(so a violation by a whole rate weighs like an excess of r^2, and counts in the terminal excess):
the candidate of Lemma 4.3, the plan shifted and u^T(x(k+H)) appended (step 2c), then meets the
rate limits without holding u^T back, and with X_f's condition (d) (agents/invariance.py) so
does every later step of the law in X_f.

With params.avoid (collision avoidance, not in the paper; agents/avoidance.py) the problem also
keeps j's predicted positions at k+1 .. k+H the required distance from each neighbour's path
and obstacle in its slots, every such constraint softened by one more slack a (in units of
length): cost + avoid.penalty a + a^2, the same exact-penalty argument as above. The SQP holds
both slacks at 0 and frees them one at a time, the terminal constraint's first, only when a QP
turns out infeasible (agents/sqp.py): a follower far from X_f then keeps its distance constraints
hard instead of weighing them against a tracking cost that can outweigh any fixed penalty.

Solver: the Gauss-Newton SQP of agents/sqp.py (convex QPs with daqp), built once on an SX
graph and compiled to machine code. `formation_terms` is generic over SX/MX so the benchmark builds the very same problem
in Opti + IPOPT as a baseline.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from agents.avoidance import AvoidParams, Slots, gaps
from agents.formation import SetPoint
from agents.geometry import cartesian_error, ops
from agents.sqp import GaussNewtonSQP
from agents.terminal import saturate, terminal_closed_loop
from agents.types import InputBounds
from world.buffered import Buffered, compiled
from world.model import rollout


@dataclass(frozen=True)
class MPCParams:
    horizon: int
    Q: tuple[float, float, float]  # diagonal of Q
    R: tuple[float, float]  # diagonal of R
    bounds: InputBounds
    terminal_radius: float | None = None  # r of X_f (see terminal_residual); None: conventional MPC
    terminal_band: float = 1.0  # width (Q-norm) over which lambda ramps from 0 to 1
    terminal_penalty: float = 1e4  # rho of the exact L1 penalty on the terminal constraint
    max_iter: int = 30
    invariance_steps: int = 0  # M: the terminal law's predicted closed loop stays in X_f for M steps after x(k+H)
    avoid: AvoidParams | None = None  # collision avoidance (agents/avoidance.py); None: the paper's problem
    terminal_shape: tuple[float, float] | None = None  # (d, beta) of the slot-tracking law's X_f (agents/invariance.py); None: the Q-ball
    # with rate limits: u(k+H-1) within them of u^T(x(k+H)), so that step 2c's appended input is the law's own (module docstring)
    terminal_rates: bool = False


def switch_root(x_norm2, r: float, band: float):
    """sqrt(lambda(x_e)): lambda of eq. (5), smoothed, is the smoothstep s^2 (3 - 2 s) of
    s = (|x|_Q^2 - r^2) / ((r + band)^2 - r^2) clipped to [0, 1]: 0 for |x|_Q <= r, 1 for
    |x|_Q >= r + band, C1 between. Its root s sqrt(3 - 2 s) enters the residuals, so the
    Gauss-Newton model sees how the switch itself moves with the inputs."""
    s = ca.fmin(ca.fmax((x_norm2 - r * r) / ((r + band) ** 2 - r * r), 0.0), 1.0)
    return s * ca.sqrt(3.0 - 2.0 * s)


def terminal_residual(x_e, params: MPCParams) -> list:
    """t(x_e) with X_f = { x_e : |t(x_e)|^2 <= r^2 }: the paper's ball sqrt(Q) x_e, or with a
    terminal shape (d, beta) the slot-tracking law's set [E (the offset point's error in the
    leader's frame), beta d dtheta] (agents/invariance.py), on numbers or symbols."""
    if params.terminal_shape is None:
        return [math.sqrt(q) * x_e[n] for n, q in enumerate(params.Q)]
    return shape_residual(x_e, *params.terminal_shape)


def shape_residual(x_e, d: float, beta: float) -> list:
    """[E_x, E_y, beta d dtheta], E = [e_x + d (1 - cos dtheta), e_y + d sin dtheta]."""
    m = ops(x_e[2]) if not isinstance(x_e, np.ndarray) else np
    return [x_e[0] + d * (1.0 - m.cos(x_e[2])), x_e[1] + d * m.sin(x_e[2]), beta * d * x_e[2]]


def terminal_measure(x_e, params: MPCParams):
    """|t(x_e)|^2 (X_f: <= r^2); for the ball x_e' Q x_e, as the paper writes it."""
    if params.terminal_shape is None:
        Q = params.Q
        return Q[0] * x_e[0] ** 2 + Q[1] * x_e[1] ** 2 + Q[2] * x_e[2] ** 2
    return sum(t * t for t in terminal_residual(x_e, params))


def stage_root(x_e, params: MPCParams):
    """sqrt(lambda(x_e)); 1 without X_f (conventional MPC)."""
    if params.terminal_radius is None:
        return 1.0
    return switch_root(terminal_measure(x_e, params), params.terminal_radius, params.terminal_band)


def stage_residual(x_e, u, params: MPCParams):
    """r with |r|^2 = L(x_e, u) = lambda(x_e) (|x_e|_Q^2 + |u|_R^2), eq. (5)-(6)."""
    q, rr = [math.sqrt(x) for x in params.Q], [math.sqrt(x) for x in params.R]
    root = stage_root(x_e, params)
    return ca.vertcat(q[0] * x_e[0], q[1] * x_e[1], q[2] * x_e[2], rr[0] * u[0], rr[1] * u[1]) * root


def stage_cost(x_e, u, params: MPCParams):
    """L(x_e, u), eq. (5)-(6), computed exactly as the solver's cost is."""
    return float(ca.sumsqr(stage_residual(x_e, u, params)))


def formation_terms(U, q_j, q_i, U_i, *, dt: float, setpoint, params: MPCParams, law=None, law_setpoint=None):
    """The problem's pieces for inputs U (2 x H), on SX, MX or numbers: the stage residuals
    r_m (J_H = sum_m |r_m|^2), the terminal residuals (sqrt(Q) x_e(k+H), then sqrt(Q) x_e of
    the M = params.invariance_steps steps of the terminal law's closed loop after it, when
    `law` is given), X_e (3 x H), j's predicted poses Q_j (3 x H, k+1 .. k+H), and with `law` and
    params.terminal_rates the step u^T(x(k+H)) - u(k+H-1) from the plan's last input to the law's
    input (within U, the leader holding its last input) at the plan's end, what step 2c appends
    (else None). setpoint: a SetPoint, or [dx^d, dy^d] (numbers or symbols);
    law_setpoint: the law's own set point (its `setpoint`, numbers or symbols)."""
    H = params.horizon
    xy = setpoint.cartesian if isinstance(setpoint, SetPoint) else setpoint
    Q_j = rollout(dt, H)(q_j, U)
    Q_i = rollout(dt, H)(q_i, U_i)
    residuals, errors = [], []
    for m in range(H):
        x_e = ca.vertcat(*cartesian_error(Q_i[:, m], Q_j[:, m], (xy[0], xy[1])))
        errors.append(x_e)
        residuals.append(stage_residual(x_e, U[:, m], params))
    weighted = lambda x_e: ca.vertcat(*terminal_residual(x_e, params))  # noqa: E731
    terminals, appended = [weighted(errors[-1])], None
    if law is not None and (params.invariance_steps > 0 or params.terminal_rates):
        before_i = Q_i[:, H - 2] if H > 1 else q_i
        before_j = Q_j[:, H - 2] if H > 1 else q_j
        memory = law.memory_symbolic(before_i, before_j, U[:, H - 1], law_setpoint)  # the law's at k+H
        for q_i_m, q_j_m in terminal_closed_loop(law, params.bounds, Q_i[:, H - 1], Q_j[:, H - 1], memory,
                                                 U_i[:, H - 1], law_setpoint, params.invariance_steps, before=U[:, H - 1]):
            terminals.append(weighted(ca.vertcat(*cartesian_error(q_i_m, q_j_m, (xy[0], xy[1])))))
        if params.terminal_rates:
            u, _ = law.symbolic(Q_i[:, H - 1], Q_j[:, H - 1], memory, U_i[:, H - 1], law_setpoint)
            appended = saturate(u, params.bounds) - U[:, H - 1]
    return residuals, terminals, ca.horzcat(*errors), Q_j, appended


def _largest(values):
    out = values[0]
    for v in values[1:]:
        out = ca.fmax(out, v)
    return out


def _build(dt: float, params: MPCParams, law):
    """(input scale, compiled evaluation, solver) of problem (7)-(9), the set point a parameter;
    with params.avoid, the distance constraints of agents/avoidance.py on one more slack."""
    H = params.horizon
    avoid = params.avoid
    # The solver works on inputs scaled by the half-widths of U, so v and w have like sizes.
    scale = np.tile((params.bounds.upper - params.bounds.lower) / 2.0, H)
    U_scaled = ca.SX.sym("U_scaled", 2, H)
    U = U_scaled * ca.DM(scale.reshape(H, 2).T)
    q_j, q_i = ca.SX.sym("q_j", 3), ca.SX.sym("q_i", 3)
    U_i = ca.SX.sym("U_i", 2, H)
    xy, law_xy = ca.SX.sym("setpoint", 2), ca.SX.sym("law_setpoint", 2)
    slots = ca.SX.sym("slots", Slots.size_for(avoid, H) if avoid else 0)
    rates = params.bounds.rates
    prev = ca.SX.sym("prev", 0 if rates is None else 3)  # [u(k-1), 1 if there was one]
    compatible = avoid.compatible if avoid else None
    promise = ca.SX.sym("promise", 0 if compatible is None else 3)  # [u(k) as the plan sent at k-1 had it, 1 if it binds]
    p = ca.vertcat(q_j, q_i, ca.vec(U_i), xy, law_xy, slots, prev, promise)
    residuals, terminals, X_e, Q_j, change = formation_terms(U, q_j, q_i, U_i, dt=dt, setpoint=xy, params=params, law=law,
                                                        law_setpoint=law_xy)
    J = sum(ca.sumsqr(r) for r in residuals)
    dual = params.terminal_radius is not None
    r2 = params.terminal_radius ** 2 if dual else 0.0
    # the terminal constraints g <= 0: (9) (and the invariance steps'), then the appended input's rate limits
    limits = [ca.sumsqr(t) - r2 for t in terminals]
    if dual and change is not None and rates is not None:
        for c in (n for n in range(2) if np.isfinite(rates[n])):
            limits += [(change[c] - rates[c]) * (r2 / rates[c]), (-change[c] - rates[c]) * (r2 / rates[c])]
    excess = _largest(limits) if dual else ca.SX(-1.0)  # no terminal constraint: always met
    clear = gaps(Q_j, avoid, H, slots, rollout(dt, H)) if avoid else []
    clearance = ca.mmin(ca.vertcat(*clear)) if clear else ca.SX(np.inf)
    name = "ocp_avoid" if avoid else "ocp"
    evaluate = Buffered(compiled(ca.Function(f"{name}_evaluate", [ca.vec(U_scaled), p], [J, excess, X_e, clearance])))
    z, lbz, ubz, cost, extra, constraints, elastic = ca.vec(U_scaled), [], [], 0, [], [], []
    if dual:  # the terminal constraint's slack
        s = ca.SX.sym("s")
        elastic.append(z.shape[0])
        z, lbz, ubz, cost, extra = ca.vertcat(z, s), [0.0], [np.inf], params.terminal_penalty * s, [s]
        constraints += [(t, -r2 - s) for t in terminals] + [(None, g - s) for g in limits[len(terminals):]]
    if avoid:  # one slack, in units of length, for every distance constraint
        a = ca.SX.sym("a")
        elastic.append(z.shape[0])
        z, lbz, ubz, cost, extra = ca.vertcat(z, a), lbz + [0.0], ubz + [np.inf], cost + avoid.penalty * a, extra + [a]
        constraints += [(None, -g - a) for g in clear]
    if rates is not None:  # |u(k+m) - u(k+m-1)| <= rate, from u(k-1) where there was one (linear: exact in the QP)
        free = 1e9 * (1.0 - prev[2])
        for m in range(H):
            before = prev[0:2] if m == 0 else U[:, m - 1]
            for c in (n for n in range(2) if np.isfinite(rates[n])):
                change = U[c, m] - before[c]
                slack = free if m == 0 else 0.0
                constraints += [(None, change - rates[c] - slack), (None, -change - rates[c] - slack)]
    if compatible is not None:  # |u(k) - u_hat(k; k-1)| <= compatible where another robot relies on the plan sent (linear)
        free = 1e9 * (1.0 - promise[2])
        for c in (n for n in range(2) if np.isfinite(compatible[n])):
            change = U[c, 0] - promise[c]
            constraints += [(None, change - compatible[c] - free), (None, -change - compatible[c] - free)]
    lower, upper = np.tile(params.bounds.lower, H) / scale, np.tile(params.bounds.upper, H) / scale
    solver = GaussNewtonSQP(z=z, p=p, residuals=residuals + extra, linear_cost=cost, constraints=constraints,
                            lbz=np.r_[lower, lbz], ubz=np.r_[upper, ubz], max_iter=params.max_iter, elastic=tuple(elastic),
                            name=f"{name}_sqp")
    return scale, evaluate, solver


_PROBLEMS: dict[tuple, tuple] = {}


@dataclass(frozen=True)
class OCPResult:
    plan: np.ndarray  # (H, 2) within U
    cost: float  # J_H at `plan` (stage cost, no penalty)
    terminal_excess: float  # |x_e(k+H)|_Q^2 - r^2 at `plan` (<= 0: terminal constraint met)
    clearance: float  # the smallest distance minus required distance at `plan` (< 0: too close; inf: no avoidance)
    success: bool
    status: str
    solve_ms: float
    iterations: int


class FormationOCP:
    """Problem (7)-(9) for one follower, built once; `solve` and `evaluate` per step.

    The set point is a parameter of the problem, not a constant of its graph, so followers
    with the same dt, H, Q, R, U and X_f share one compiled problem (world/buffered.py)."""

    # A terminal constraint counts as met up to this excess in |x|_Q^2.
    FEASIBILITY_TOL = 1e-6

    def __init__(self, *, dt: float, setpoint: SetPoint, params: MPCParams, law=None):
        """law: the terminal law whose closed loop the invariance constraints predict and whose input
        at x(k+H) the last input meets the rate limits of (needed when params.invariance_steps > 0
        or params.terminal_rates, ignored otherwise)."""
        self.params = params
        self.setpoint = np.array(setpoint.cartesian, dtype=np.float64)
        if (params.invariance_steps > 0 or params.terminal_rates) and params.terminal_radius is not None:
            if law is None:
                raise ValueError("invariance_steps > 0 and terminal_rates need the terminal law")
        else:
            law = None
        key = (dt, params, None if law is None else law.cache_key)
        if key not in _PROBLEMS:  # one per process for every follower with this dt, H, Q, R, U, X_f (and law)
            _PROBLEMS[key] = _build(dt, params, law)
        self._scale, self._evaluate, self._solver = _PROBLEMS[key]
        H = params.horizon
        self._slots = 0 if params.avoid is None else Slots.size_for(params.avoid, H)
        self._rates = params.bounds.rates is not None
        self._promise = params.avoid is not None and params.avoid.compatible is not None
        self._p = np.zeros(6 + 2 * H + 4 + self._slots + (3 if self._rates else 0) + (3 if self._promise else 0))
        self._p[6 + 2 * H:8 + 2 * H] = self.setpoint
        if law is not None:
            self._p[8 + 2 * H:10 + 2 * H] = law.setpoint

    def parameters(self, q_j, q_i, leader_plan, slots=None, before=None, promise=None) -> np.ndarray:
        """p = [q_j(k), q_i(k), u_hat_i(k .. k+H-1; k), F^d, the law's set point, avoidance
        slots (agents/avoidance.py: Slots.fill; empty without avoidance), and with rate limits
        [u(k-1), 1] (the input applied at the step before; [0, 0, 0] at the first)] (a new array)."""
        H = self.params.horizon
        p = self._p.copy()
        p[0:3], p[3:6] = q_j, q_i
        p[6:6 + 2 * H] = np.ravel(leader_plan)
        if self._slots:
            p[10 + 2 * H:10 + 2 * H + self._slots] = slots
        end = len(p) - (3 if self._promise else 0)
        if self._rates and before is not None:
            p[end - 3:end] = [before[0], before[1], 1.0]
        if self._promise and promise is not None:
            p[end:] = [promise[0], promise[1], 1.0]
        return p

    def split_avoidance(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the avoidance slots of p, p without them and the promise: the parameters of the same
        problem built without avoidance)."""
        start = 10 + 2 * self.params.horizon
        end = start + self._slots
        return p[start:end], np.r_[p[:start], p[end:len(p) - (3 if self._promise else 0)]]

    def evaluate(self, plan: np.ndarray, p: np.ndarray) -> tuple[float, float, np.ndarray, float]:
        """(J_H, terminal excess, predicted errors (H, 3), clearance) of an input sequence (H, 2)."""
        J, excess, X_e, clearance = self._evaluate(np.asarray(plan).ravel() / self._scale, p)
        return float(J[0]), float(excess[0]), X_e.reshape(-1, 3).copy(), float(clearance[0])

    def solve(self, *, p: np.ndarray, guess: np.ndarray) -> OCPResult:
        H = self.params.horizon
        z0 = np.asarray(guess, dtype=np.float64).ravel() / self._scale
        z0 = np.r_[z0, np.zeros(self._solver.n - len(z0))]  # the slacks start at 0
        start = time.perf_counter()
        result = self._solver.solve(z0, p)
        solve_ms = (time.perf_counter() - start) * 1e3
        plan = self.params.bounds.clip((result.z[: 2 * H] * self._scale).reshape(H, 2))
        cost, excess, _, clearance = self.evaluate(plan, p)
        ok = result.success and np.isfinite(cost)
        return OCPResult(plan, cost, excess, clearance, ok, result.status, solve_ms, result.iterations)
