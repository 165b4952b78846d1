"""Plans u_hat(.; k): the H next inputs a robot transmits (Algorithm, steps 2b-2d)."""

from __future__ import annotations

import numpy as np


def initial_plan(horizon: int) -> np.ndarray:
    """The Algorithm's initial step: u_hat(l; 0) = 0 for l in [0, H-1]."""
    return np.zeros((horizon, 2))


def shift_plan(plan: np.ndarray, tail: np.ndarray) -> np.ndarray:
    """[plan[1:], tail]: the previous sequence advanced one step with `tail` appended (step 2c)."""
    plan = np.asarray(plan, dtype=np.float64)
    return np.vstack([plan[1:], np.asarray(tail, dtype=np.float64).reshape(1, 2)])


def leader_input(plan: np.ndarray, m: int) -> np.ndarray:
    """The leader's input m steps ahead, holding the plan's last input beyond its end."""
    return plan[min(m, len(plan) - 1)]
