"""The root robot's operator script: segments of constant (v, w) held for a duration.

It is the "operator specified motion" of Section III. Time is counted in steps: a segment
of duration T starting at t covers steps round(t/dt) .. round((t+T)/dt) - 1, and after the
last segment the robot stands still. A script given mid-run (a route change) counts from the
step it starts at, `start`. Its plan u_hat(.; k+1) is the script's next H inputs,
exact by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.types import Decision, Observation


@dataclass(frozen=True)
class Segment:
    v: float
    w: float
    duration: float


class ScriptController:
    def __init__(self, segments: tuple[Segment, ...], *, dt: float, horizon: int, start: int = 0):
        self.horizon, self.start = horizon, start
        self._inputs = np.array([[s.v, s.w] for s in segments], dtype=np.float64).reshape(-1, 2)
        ends = np.cumsum([s.duration for s in segments]) if segments else np.zeros(0)
        self.segment_end_steps = tuple(int(round(t / dt)) for t in ends)

    def input_at(self, k: int) -> np.ndarray:
        k -= self.start
        for index, end in enumerate(self.segment_end_steps):
            if k < end:
                return self._inputs[index].copy()
        return np.zeros(2)

    def step(self, obs: Observation) -> Decision:
        plan = np.array([self.input_at(obs.k + m) for m in range(1, self.horizon + 1)])
        return Decision(u=self.input_at(obs.k), plan=plan, mode="script")
