"""Values that cross the controller boundary: what a controller reads at step k and what it decides.

Every field is a number a message can carry, so the same controller runs unchanged in the
single-process reference runner and in a robot's own process.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class InputBounds:
    """The input set U = {v_min <= v <= v_max, w_min <= w <= w_max} (a box, as in Section V-C),
    and optional rate limits (not in the paper; what a real drive has): |v(k) - v(k-1)| <= dv,
    |w(k) - w(k-1)| <= dw, None where unlimited."""

    v_min: float
    v_max: float
    w_min: float
    w_max: float
    dv: float | None = None
    dw: float | None = None

    @property
    def rates(self) -> np.ndarray | None:
        """[dv, dw] (inf where unlimited), or None without rate limits."""
        if self.dv is None and self.dw is None:
            return None
        return np.array([np.inf if self.dv is None else self.dv, np.inf if self.dw is None else self.dw])

    def rate_clip(self, u: np.ndarray, before: np.ndarray | None) -> np.ndarray:
        """u within the rate limits of `before` (the input applied at the step before; None: none),
        then within U (a new array)."""
        rates = self.rates
        if rates is not None and before is not None:
            u = np.clip(u, np.asarray(before) - rates, np.asarray(before) + rates)
        return self.clip(u)

    def rate_violations(self, inputs: np.ndarray, tol: float = 1e-9) -> int | None:
        """Steps k >= 1 at which inputs (K, 2) change by more than the rate limits; None without them."""
        rates = self.rates
        if rates is None:
            return None
        return int(np.sum(np.any(np.abs(np.diff(np.asarray(inputs), axis=0)) > rates + tol, axis=1)))

    @property
    def lower(self) -> np.ndarray:
        return np.array([self.v_min, self.w_min])

    @property
    def upper(self) -> np.ndarray:
        return np.array([self.v_max, self.w_max])

    def clip(self, u: np.ndarray) -> np.ndarray:
        """Saturate inputs (..., 2) to U (a new array)."""
        lower, upper = self._box
        return np.minimum(np.maximum(np.asarray(u, dtype=np.float64), lower), upper)

    @functools.cached_property
    def _box(self) -> tuple[np.ndarray, np.ndarray]:
        return self.lower, self.upper

    def contains(self, u: np.ndarray) -> bool:
        u = np.asarray(u, dtype=np.float64)
        return bool(np.all(u >= self.lower) and np.all(u <= self.upper))


@dataclass(frozen=True)
class Observation:
    """Robot j's inputs at step k.

    pose:        q_j(k) = [x, y, theta] from the world (step 1a, "measure").
    neighbours:  with collision avoidance, the robots within sensing range (pose, plan, radius).
    leader_pose: q_i(k) as robot i transmitted it, None for the root.
    leader_plan: u_hat_i(.; k), shape (H_i, 2): the plan robot i sent during step k-1
                 (at k = 0 the Algorithm's zeros, see `agents.plans.initial_plan`). None for the root.
    """

    k: int
    pose: np.ndarray
    leader_pose: np.ndarray | None = None
    leader_plan: np.ndarray | None = None
    neighbours: tuple = ()  # agents.avoidance.Neighbour: the robots in sensing range, nearest first (avoidance only)
    relied_on: bool = False  # a robot of another formation that predicts this one by its sent plan is in range


@dataclass(frozen=True)
class Decision:
    """Robot j's output at step k.

    u:        u_j^o(k) = [v, w], applied over [t_k, t_k+1) (step 2a).
    plan:     u_hat_j(.; k+1), shape (H, 2), transmitted to j's followers (step 2d).
    mode:     "script", "feedback", "mpc", "terminal", "relaxed", "fallback" or "singular".
    cost:     J_H^*(k) of the applied sequence (stage cost only), None where no MPC ran.
    solve_ms: wall time of the solver call, None where no solver ran.
    status:   the solver's or control law's status word.
    avoid:    "off", "clear", "active" or "relaxed" (agents/dualmode.py); clearance: the smallest
              predicted distance minus the required one, None while nothing is in range.
    """

    u: np.ndarray
    plan: np.ndarray
    mode: str
    cost: float | None = None
    solve_ms: float | None = None
    status: str = "ok"
    avoid: str = "off"
    clearance: float | None = None
