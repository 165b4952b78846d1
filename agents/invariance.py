"""X_f for the slot-tracking law: chosen so that the sampled, saturated law keeps it invariant.

The MPC's stability argument (Lemma 4.3; the usual sufficient conditions of Mayne, Rawlings,
Rao and Scokaert 2000) needs of the terminal set X_f and the terminal law u^T:
  (a) u^T(x) in U for every x in X_f (so the saturation never acts there),
  (b) X_f positively invariant under the sampled closed loop x+ = F(x, u^T(x), u_i),
  (c) the stage cost 0 on X_f (lambda of (5) is 0 there: agents/mpc.py), so the decrease
      holds once the candidate of step 2c ends in X_f, which (b) gives.
The paper's X_f, a ball in the Q-norm, meets (c) but is not chosen to meet (a) and (b), and
under the robust law it does not (docs/paper.md). For the
slot-tracking law (agents/tracking.py) the natural coordinates are the offset point's error E
(which the law shrinks by exp(-k dt) per step whatever the leader does, when the leader applies
its plan) and the heading error, which the law does not steer and which trails like a trailer's:

    t(x_e) = [E_x, E_y, beta d dtheta],   E = [e_x + d (1 - cos dtheta), e_y + d sin dtheta]
    X_f = { x_e : |t(x_e)| <= r }                  (agents/mpc.py: terminal_residual)

beta weighs the heading against the offset point's error. For each beta of `BETAS`, r is the
largest radius for which (a) holds on a sample of X_f (bisection: (a) only gets harder as X_f
grows), then the first on a grid below it (ratio `GRID_RATIO`) for which (b) holds too; of
the pairs found, the one of the largest volume (r^3 / beta) is kept. "On a sample": states
drawn uniformly in the t-ball and on its boundary (seeded, so every process of a fleet computes
the same set), each under every leader input of the assumption below, (b) up to 1e-9
relative. The radius used is `MARGIN` times the one found, checked again on a sample ten times
larger (`terminal_set` reports what that check saw). The assumption on the leader's motion: it applies the first input of the plan
it transmitted, with v_i in `leader_v` and |w_i| <= `leader_w` ([tracking] keys; defaults in
agents/tracking.py: TrackingParams.leader_motion); the sample's leader inputs are the four corners
of that box, its centre and three draws inside it. Outside it (a leader turning harder, or
re-planning) nothing is claimed, and the invariance constraints ([mpc] invariance_steps) are
what remains.

With rate limits ([limits] dv, dw; not in the paper) X_f must also meet
  (d) |u^T(x+) - u^T(x)| within the rate limits for every x in X_f, the leader's inputs at k and
      k+1 anywhere in the box above and within the same limits of each other (`input_change`),
so that the limits never bind in X_f once the law's input is within them of the input before,
and X_f is invariant under the rate-limited law as under the unlimited one. (d) joins (a) in the
bisection: it too only gets harder as X_f grows. The MPC keeps its last input within the limits
of the law's input at its end (agents/mpc.py: terminal_rates), so that step 2c's appended input
is the law's own, and (9) alone serves Lemma 4.3 (docs/paper.md).
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from agents.geometry import cartesian_error
from agents.mpc import shape_residual
from agents.types import InputBounds
from world.buffered import compiled, remembered
from world.model import unicycle_step

SEARCH, VERIFY = (300, 150), (3000, 1500)  # (inside, on the boundary) per leader input
BETAS = (0.25, 0.35, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
MARGIN = 0.9
GRID_RATIO = 1.1
SEED = 20251217


@dataclass(frozen=True)
class LeaderMotion:
    """The leader's inputs the set is verified against: v in [v_lo, v_hi], |w| <= w_max."""

    v_lo: float
    v_hi: float
    w_max: float

    def inputs(self, rng: np.random.Generator) -> np.ndarray:
        corners = [[v, w] for v in (self.v_lo, self.v_hi) for w in (-self.w_max, self.w_max)]
        centre = [[(self.v_lo + self.v_hi) / 2.0, 0.0]]
        draws = np.c_[rng.uniform(self.v_lo, self.v_hi, 3), rng.uniform(-self.w_max, self.w_max, 3)]
        return np.vstack([corners, centre, draws])


@dataclass(frozen=True)
class TerminalSet:
    radius: float | None  # r of X_f; None: no set passed
    beta: float | None  # the heading's weight in t(x_e)
    checked: int  # states x leader inputs verified at `radius`
    worst_input_margin: float  # the smallest distance of u^T to U's bounds over the sample (>= 0)
    worst_growth: float  # the largest |t(x+)|^2 / r^2 over the sample (<= 1)
    leader: LeaderMotion
    d: float = 0.0  # the law's lever
    worst_change: tuple[float, float] = (np.inf, np.inf)  # the largest |u^T(x+) - u^T(x)| (v, w) from one step to the next on the sample

    @property
    def shape(self) -> tuple[float, float] | None:
        """(d, beta) of agents/mpc.py's terminal_shape, or None."""
        return None if self.radius is None else (self.d, self.beta)


_LOOPS: dict[tuple, ca.Function] = {}


def _closed_loop(law, n: int) -> ca.Function:
    """(x_e, u_i) -> (x_e+, u^T unsaturated) on numbers, the leader at the origin, mapped over n
    columns (built and compiled once per process for each law and n)."""
    key = (law.cache_key, tuple(law.setpoint), n)
    if key not in _LOOPS:
        x_e, u_i = ca.SX.sym("x_e", 3), ca.SX.sym("u_i", 2)
        sp = law.setpoint
        q_i = ca.DM.zeros(3)
        q_j = ca.vertcat(sp[0] - x_e[0], sp[1] - x_e[1], -x_e[2])
        u, _ = law.symbolic(q_i, q_j, ca.SX(0, 1), u_i, ca.DM(sp))
        step = unicycle_step(law.dt)
        after = ca.vertcat(*cartesian_error(step(q_i, u_i), step(q_j, u), (sp[0], sp[1])))
        one = compiled(ca.Function(f"{law.name}_closed_loop", [x_e, u_i], [after, u]))
        _LOOPS[key] = one.map(n, "serial") if n > 1 else one
    return _LOOPS[key]


def _states(d: float, beta: float, radius: float, sizes: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """x_e (3 x n) with t(x_e) uniform in the ball of this radius and on its surface."""
    inside, surface = sizes
    direction = rng.normal(size=(3, inside + surface))
    direction /= np.linalg.norm(direction, axis=0)
    t = direction * np.r_[rng.uniform(0.0, 1.0, inside) ** (1.0 / 3.0), np.ones(surface)] * radius
    dtheta = t[2] / (beta * d)
    return np.vstack([t[0] - d * (1.0 - np.cos(dtheta)), t[1] - d * np.sin(dtheta), dtheta])


def check(law, bounds: InputBounds, leader: LeaderMotion, beta: float, radius: float,
          sizes: tuple[int, int] = VERIFY) -> tuple[float, float, int]:
    """(input margin, growth, states x inputs) of (a) and (b) on a sample at this beta and radius:
    (a) holds if the margin is >= 0, (b) if the growth is <= 1."""
    rng = np.random.default_rng(SEED)
    states = _states(law.d, beta, radius, sizes, rng)
    inputs = leader.inputs(rng)
    n = states.shape[1] * len(inputs)
    after, u = (np.array(a) for a in _closed_loop(law, n)(np.tile(states, len(inputs)), np.repeat(inputs.T, states.shape[1], axis=1)))
    margin = float(np.min(np.r_[u[0] - bounds.v_min, bounds.v_max - u[0], u[1] - bounds.w_min, bounds.w_max - u[1]]))
    t = np.array(shape_residual(after, law.d, beta))
    return margin, float(np.max(np.sum(t * t, axis=0))) / radius**2, n


def input_change(law, bounds: InputBounds, leader: LeaderMotion, beta: float, radius: float,
                 sizes: tuple[int, int] = VERIFY) -> tuple[float, float]:
    """The largest change (|dv|, |dw|) of the law's input from one step to the next inside X_f:
    u^T(x+, u_i') - u^T(x, u_i) over the sample's states x, every leader input u_i of the sample
    and, for the next step, every one again as u_i' that is within `bounds`' rate limits of u_i
    (the leader's inputs change no faster than the follower's may: a fleet's [defaults.limits];
    without rate limits, a leader that jumps between any two inputs of its box). Where it is
    within the rate limits, they never bind in X_f once the law's input is within them of the
    input before: the closed loop, and so X_f's invariance, is then the unlimited law's."""
    rng = np.random.default_rng(SEED)
    states = _states(law.d, beta, radius, sizes, rng)
    inputs = leader.inputs(rng)
    m, count = len(inputs), states.shape[1]
    n = count * m
    after, u = (np.array(a) for a in _closed_loop(law, n)(np.tile(states, m), np.repeat(inputs.T, count, axis=1)))
    _, u_next = (np.array(a) for a in _closed_loop(law, n * m)(np.tile(after, m), np.repeat(inputs.T, n, axis=1)))
    rates = bounds.rates if bounds.rates is not None else np.full(2, np.inf)
    # column c of u_next: state c % count, leader input (c // count) % m at k, c // n at k+1
    c = np.arange(n * m)
    allowed = np.all(np.abs(inputs[c // n] - inputs[(c // count) % m]) <= rates + 1e-12, axis=1)
    change = np.abs(u_next - np.tile(u, m))[:, allowed]
    return float(change[0].max()), float(change[1].max())


def _passes(margin: float, growth: float) -> bool:
    return margin >= 0.0 and growth <= 1.0 + 1e-9


def _within(change: tuple[float, float], bounds: InputBounds) -> bool:
    """(d): the law's largest change from one step to the next within the rate limits (always, without them)."""
    return bounds.rates is None or bool(np.all(np.array(change) <= bounds.rates))


def _inside(law, bounds: InputBounds, leader: LeaderMotion, beta: float, radius: float) -> bool:
    """(a) and (d) on the search's sample."""
    return (check(law, bounds, leader, beta, radius, SEARCH)[0] >= 0.0
            and (bounds.rates is None or _within(input_change(law, bounds, leader, beta, radius, SEARCH), bounds)))


def _radius(law, bounds: InputBounds, leader: LeaderMotion, beta: float) -> float | None:
    lo, hi = 1e-3 * law.d, 2.0 * law.d  # beyond hi the heading error passes 2 / beta rad
    if not _inside(law, bounds, leader, beta, lo):
        return None
    for _ in range(30):  # (a) and (d) by bisection
        mid = (lo * hi) ** 0.5
        lo, hi = (mid, hi) if _inside(law, bounds, leader, beta, mid) else (lo, mid)
        if hi / lo < 1.01:
            break
    r = lo
    while r > 1e-3 * law.d:  # then (b), down the grid
        if _passes(*check(law, bounds, leader, beta, r, SEARCH)[:2]):
            return r
        r /= GRID_RATIO
    return None


_FOUND: dict[tuple, TerminalSet] = {}


def _largest(law, bounds: InputBounds, leader: LeaderMotion) -> TerminalSet:
    found = {beta: r for beta in BETAS if (r := _radius(law, bounds, leader, beta)) is not None}
    for beta in sorted(found, key=lambda b: -found[b] ** 3 / b):
        used = float(f"{found[beta] * MARGIN:.3g}")
        margin, growth, count = check(law, bounds, leader, beta, used)
        change = input_change(law, bounds, leader, beta, used)
        if _passes(margin, growth) and _within(change, bounds):
            return TerminalSet(radius=used, beta=beta, checked=count, worst_input_margin=margin, worst_growth=growth,
                               leader=leader, d=law.d, worst_change=change)
    return TerminalSet(radius=None, beta=None, checked=0, worst_input_margin=-np.inf, worst_growth=np.inf, leader=leader,
                       d=law.d)


def terminal_set(law, bounds: InputBounds, leader: LeaderMotion) -> TerminalSet:
    """X_f for this law, U and assumption on the leader: once per process for each, and once
    per machine (kept in the compiled-code cache, keyed by everything it depends on, the code of
    the law, the model and this module included), since every process of a fleet reads the
    scenario and the search takes about half a second."""
    key = (law.cache_key, tuple(law.setpoint), bounds, leader)
    if key not in _FOUND:
        _FOUND[key] = _cached(law, bounds, leader)
    return _FOUND[key]


def _cached(law, bounds: InputBounds, leader: LeaderMotion) -> TerminalSet:
    sources = b"".join(Path(m.__file__).read_bytes() for m in (sys.modules[__name__], sys.modules[type(law).__module__],
                                                                 sys.modules[unicycle_step.__module__]))
    material = repr((law.name, law.params, law.dt, law.d, tuple(map(float, law.setpoint)), bounds, leader,
                     SEARCH, VERIFY, BETAS, MARGIN, GRID_RATIO, SEED)).encode()

    def compute() -> dict:
        return {k: v for k, v in dataclasses.asdict(_largest(law, bounds, leader)).items() if k != "leader"}

    found = remembered("terminal-sets", material + sources, compute)
    return TerminalSet(**{**found, "worst_change": tuple(found["worst_change"])}, leader=leader)
