"""What a run's events say, step by step: the milestones a person looks for in `events`, and
every mode switch in `modes/<robot>`.

In `events` (the top-level list): each robot's first entry into X_f; the first step at which
every follower is in X_f; a robot that stops deciding (lost or late: once per streak) and
resumes; new rejected messages (at most once per robot and second of sim time: the count is
cumulative, so nothing is lost); a pair closer than the safety distance (once per streak); a
streak of STREAK relaxed or fallback steps; a robot that starts giving way and a plan that
intrudes (avoidance). The recorder adds the start, robots lost and back, steps without poses,
the parts and the end.

In `modes/<robot>`: each switch of mode (relaxed, fallback, singular as warnings) and each
avoidance state, with no debouncing: a robot's whole story, on demand.
"""

from __future__ import annotations

import numpy as np

STREAK = 5  # steps: a run of relaxed or fallback steps this long is a milestone
REJECTED_EVERY = 1.0  # s of sim time: at most one rejected-messages event per robot this often
WARNING_MODES = ("relaxed", "fallback", "singular")


class Milestones:
    """Fed one step at a time (step()); events come out as (t, text, level) in `events` and
    (robot, t, text, level) in `switches`, for the writer to send with its next batch."""

    def __init__(self, ids: tuple[str, ...], roots: np.ndarray):
        self.ids = ids
        self.roots = roots  # (N,) bool: roots decide by script or route (no X_f)
        n = len(ids)
        self.events: list[tuple[float, str, str]] = []
        self.switches: list[tuple[str, float, str, str]] = []
        self._modes: list = [None] * n
        self._entered: set[int] = set()
        self._all_in = False
        self._silent = [0] * n  # steps without a decision, in the current streak
        self._bad = [0] * n  # relaxed or fallback steps, in the current streak
        self._rejected = [0] * n
        self._rejected_at = [-np.inf] * n
        self._avoid = ["clear"] * n
        self._close: set[tuple[int, int]] = set()

    def step(self, t: float, modes: list, decisions: list, pairs: list[tuple[int, int, float]]) -> None:
        """modes[j] (None: no decision); decisions[j] (a Decision message or None); pairs: (i, j,
        gap) of robots closer than their safety distance at this step (gap < 0)."""
        for j, (mode, decision) in enumerate(zip(modes, decisions)):
            self._robot(t, j, mode, decision)
        followers = [j for j in range(len(self.ids)) if not self.roots[j]]
        all_in = bool(followers) and all(self._modes[j] == "terminal" for j in followers)
        if all_in and not self._all_in:
            self.events.append((t, f"all {len(followers)} followers in X_f", "INFO"))
        self._all_in = all_in
        close = {(i, j) for i, j, _ in pairs}
        for i, j, gap in pairs:
            if (i, j) not in self._close:
                self.events.append((t, f"robots {self.ids[i]} and {self.ids[j]} closer than their safety distance (by {-gap:.2f})",
                                    "WARN"))
        self._close = close

    def _robot(self, t: float, j: int, mode, decision) -> None:
        rid, before = self.ids[j], self._modes[j]
        if decision is None and not self.roots[j]:
            if self._silent[j] == 0 and before is not None:
                self.events.append((t, f"robot {rid}: no decision (lost or late)", "WARN"))
            self._silent[j] += 1
            self._modes[j] = None
            return
        if decision is not None and self._silent[j] and t > 0:
            self.events.append((t, f"robot {rid}: deciding again ({mode}) after {self._silent[j]} steps without", "INFO"))
        self._silent[j] = 0
        if mode != before and before is not None and mode is not None:
            self.switches.append((rid, t, f"{before} -> {mode}", "WARN" if mode in WARNING_MODES else "INFO"))
        if mode == "terminal" and j not in self._entered:
            self._entered.add(j)
            self.events.append((t, f"robot {rid} enters X_f", "INFO"))
        self._bad[j] = self._bad[j] + 1 if mode in ("relaxed", "fallback") else 0
        if self._bad[j] == STREAK:
            self.events.append((t, f"robot {rid}: {mode} for {STREAK} steps in a row", "WARN"))
        self._modes[j] = mode
        if decision is not None:
            self._avoidance(t, j, decision)
            self._rejections(t, j, decision)

    def _avoidance(self, t: float, j: int, decision) -> None:
        """A robot starts giving way (a distance constraint binds) or its plan intrudes (relaxed)."""
        now = decision.avoid if decision.avoid in ("active", "relaxed") else "clear"
        before, self._avoid[j] = self._avoid[j], now
        if now == before:
            return
        rid, near = self.ids[j], ", ".join(decision.near) or "obstacles"
        if now == "relaxed":
            text = f"robot {rid}: avoidance relaxed, its plan comes {-decision.clearance:.2f} too close (near {near})"
            self.events.append((t, text, "WARN"))
            self.switches.append((rid, t, text, "WARN"))
        elif now == "active":
            if before == "clear":
                self.events.append((t, f"robot {rid} gives way (near {near})", "INFO"))
            self.switches.append((rid, t, f"gives way (near {near})", "INFO"))
        else:
            self.switches.append((rid, t, "clear again", "INFO"))

    def _rejections(self, t: float, j: int, decision) -> None:
        total = sum(decision.rejected.values()) if decision.rejected else 0
        if total > self._rejected[j] and t - self._rejected_at[j] >= REJECTED_EVERY:
            self.events.append((t, f"robot {self.ids[j]} rejected {total - self._rejected[j]} messages ({decision.rejected})", "WARN"))
            self._rejected[j], self._rejected_at[j] = total, t
