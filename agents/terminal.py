"""Terminal controllers u_j^T as controllers of their own, and their predicted plans.

A terminal law (SBC, eq. (10)-(11), or robust, eq. (12)) has the interface
`control(q_i, q_j, memory) -> (u, status)` with explicit memory (`initial_memory()`,
`memory_after(q_i, q_j, u_applied)`). A law that needs the leader's velocity says so with
`needs_leader_input = True` and is then called `control(q_i, q_j, memory, leader_input=u_i)`;
the robust law does not, and never receives it. Its output is saturated to U here, never
inside the law.

Step 2b of the Algorithm transmits u_j^T(l), l = k+1..k+H: the terminal law's own future
inputs. They are predicted by closing the loop on the model: the follower rolls forward
under the law, the leader under its transmitted plan (`rollout_terminal`).
"""

from __future__ import annotations

import numpy as np

from agents.plans import leader_input
from agents.types import Decision, InputBounds, Observation
from world.model import numeric_step


def saturate(u: np.ndarray, bounds: InputBounds | None) -> np.ndarray:
    return u if bounds is None else bounds.clip(u)


def terminal_input(law, *, q_i, q_j, u_i, memory, bounds: InputBounds | None) -> tuple[np.ndarray, str]:
    """u_j^T at (q_i, q_j), saturated to U; u_i reaches only a law that needs it."""
    if law.needs_leader_input:
        u, status = law.control(q_i, q_j, memory, leader_input=u_i)
    else:
        u, status = law.control(q_i, q_j, memory)
    return saturate(u, bounds), status


def rollout_terminal(law, *, q_i, q_j, u_now, leader_plan, bounds, dt: float, horizon: int) -> np.ndarray:
    """u_j^T(k+1 .. k+H) predicted after u_now = u_j^T(k) is applied at (q_i(k), q_j(k))."""
    step = numeric_step(dt)
    memory = law.memory_after(q_i, q_j, u_now)
    u = u_now
    plan = np.empty((horizon, 2))
    for m in range(1, horizon + 1):
        q_j = step(q_j, u)
        q_i = step(q_i, leader_input(leader_plan, m - 1))
        u, _ = terminal_input(law, q_i=q_i, q_j=q_j, u_i=leader_input(leader_plan, m), memory=memory, bounds=bounds)
        memory = law.memory_after(q_i, q_j, u)
        plan[m - 1] = u
    return plan


class FeedbackController:
    """A terminal law used alone (Sections V-B): u_j = sat(u_j^T), plan from `rollout_terminal`."""

    def __init__(self, law, *, bounds: InputBounds | None, dt: float, horizon: int):
        self.law = law
        self.bounds = bounds
        self.dt = dt
        self.horizon = horizon
        self._memory = law.initial_memory()

    def step(self, obs: Observation) -> Decision:
        u_i = obs.leader_plan[0]
        u, status = terminal_input(
            self.law, q_i=obs.leader_pose, q_j=obs.pose, u_i=u_i, memory=self._memory, bounds=self.bounds
        )
        plan = rollout_terminal(
            self.law, q_i=obs.leader_pose, q_j=obs.pose, u_now=u, leader_plan=obs.leader_plan,
            bounds=self.bounds, dt=self.dt, horizon=self.horizon,
        )
        self._memory = self.law.memory_after(obs.leader_pose, obs.pose, u)
        return Decision(u=u, plan=plan, mode="singular" if status == "singular" else "feedback", status=status)
