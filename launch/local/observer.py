"""What the launcher reads of a run: it subscribes to the clock, the poses and every decision as
an observer, off the fleet's critical path, and rebuilds the run from them for the summary."""

from __future__ import annotations

import time

import numpy as np

from launch.analysis.runner import RunRecord
from protocol.bus import Rejections, Tap, decode_observed
from protocol.keys import Keys
from protocol.scenario import Scenario


class BusRecord:
    """Rebuilds the run from what the world and the robots published: poses and the applied
    commands from the world's Poses, modes, J* and solve times from the robots' Decisions."""

    def __init__(self, scenario: Scenario, keys: Keys, log):
        self.scenario, self.keys = scenario, keys
        self.ids = tuple(r.id for r in scenario.robots)
        K, N = scenario.steps, len(self.ids)
        self.poses = np.full((K + 1, N, 3), np.nan)
        self.applied = np.full((K, N, 2), np.nan)
        self.modes = [["missing"] * N for _ in range(K)]
        self.costs = [[None] * N for _ in range(K)]
        self.solve_ms = [[None] * N for _ in range(K)]
        self.plans = [[None] * N for _ in range(K)]
        self.avoid = [["missing"] * N for _ in range(K)]
        self.clearance = [[None] * N for _ in range(K)]
        self.rejected_by_robot: dict[str, dict[str, int]] = {}
        self.cpu_s: dict[str, list[tuple[int, float]]] = {rid: [] for rid in self.ids}  # (k, cpu_s): first and last
        self.leader_sources = {rid: ["missing"] * K for rid in self.ids}  # telemetry's leader_plan, per step
        self.latency_ms: dict[str, list[float]] = {rid: [] for rid in self.ids}  # the world's, per command
        self.clock = None  # last clock message (start, done or abort)
        self.events: list[tuple[int, str]] = []  # (step, what): the world's events at the plant's boundary
        self.plant_counts: dict[str, int] = {}
        self.progress = 0  # the latest step whose pose was seen
        self.progress_at: float | None = None  # and when
        self.started_at = self.finished_at = None
        self.rejections = Rejections(log)
        self.tap = Tap(self.rejections)
        self.record_report = None  # the recorder's RecordReport, once it has closed its file
        self.changes: list = []  # the run's changes (protocol/scenario/changes.py), as the poses carry them
        self.rows = {"poses": N, **{rid: scenario.plan_length(rid) for rid in self.ids}}

    def subscribe(self, session) -> None:
        for key in (self.keys.clock, self.keys.poses, self.keys.all_decisions, self.keys.record_report):
            self.tap.subscribe(session, key)

    def pump(self, wait: float) -> None:
        """Wait `wait` seconds, then take what has arrived (the launcher is an observer: it reads
        the bus in batches, off the fleet's critical path)."""
        if wait > 0:
            time.sleep(wait)
        for key, payload, _ in self.tap.drain():
            self._handle(key, payload)

    def pump_until(self, done, wait: float) -> None:
        """Take what arrives, in short turns, until done() or `wait` seconds have passed."""
        deadline = time.monotonic() + wait
        self.pump(0.0)
        while not done() and time.monotonic() < deadline:
            self.pump(0.02)

    def _handle(self, key, payload) -> None:
        observed = decode_observed(self.keys, self.ids, key, payload, self.rows, self.rejections)
        if observed is None:
            return
        family, subject, message = observed
        K = self.scenario.steps
        if family == "record":
            self.record_report = message
            return
        if family == "clock":
            self.plant_counts = dict(message.plant)  # the newest: an event's, if the run is stopped before "done"
        if family == "clock" and message.phase == "event":
            self.events.append((message.k, message.detail))
        elif family == "clock":
            self.clock = message
            if message.phase == "start":
                self.started_at = time.monotonic()
            elif message.phase in ("done", "abort"):
                self.finished_at = time.monotonic()
        elif family == "poses" and 0 <= message.k <= K:
            if message.k > self.progress:
                self.progress, self.progress_at = message.k, time.monotonic()
            self.poses[message.k] = message.poses
            if len(message.changes) > len(self.changes):
                self.changes = list(message.changes)
            for rid, ms in message.cmd_latency_ms.items():
                if rid in self.latency_ms:
                    self.latency_ms[rid].append(ms)
            if message.k > 0 and message.applied is not None:
                self.applied[message.k - 1] = message.applied
        elif family == "decision" and 0 <= message.k < K:
            n = self.ids.index(subject)
            self.modes[message.k][n] = message.mode
            self.costs[message.k][n] = message.cost
            self.solve_ms[message.k][n] = message.solve_ms
            self.plans[message.k][n] = message.plan
            self.avoid[message.k][n] = message.avoid
            self.clearance[message.k][n] = message.clearance
            self.rejected_by_robot[subject] = message.rejected
            self.leader_sources[subject][message.k] = message.leader_plan
            marks = self.cpu_s[subject]
            if len(marks) < 2:
                marks.append((message.k, message.cpu_s))
            else:
                marks[1] = max(marks[1], (message.k, message.cpu_s))

    @property
    def done(self) -> bool:
        return self.clock is not None and self.clock.phase in ("done", "abort")

    def complete(self) -> bool:
        """Every pose and every applied command of the run was seen (telemetry may have gaps,
        while a robot was lost: `missing_telemetry` per robot counts them)."""
        return bool(np.isfinite(self.poses).all() and np.isfinite(self.applied).all())

    def steps_run(self) -> int:
        """The scenario's K once the world said "done"; for a run stopped or aborted before its
        end, the steps whose poses all came in (the summary covers those)."""
        if self.clock is not None and self.clock.phase == "done":
            return self.scenario.steps
        seen = np.isfinite(self.poses).all(axis=(1, 2))
        return max(int(np.argmin(seen)) - 1, 0) if not seen.all() else self.scenario.steps

    def run_record(self) -> RunRecord:
        ran = self.steps_run()
        record = RunRecord(robot_ids=self.ids, poses=self.poses[:ran + 1], inputs=self.applied[:ran])
        record.modes, record.costs, record.solve_ms = self.modes[:ran], self.costs[:ran], self.solve_ms[:ran]
        record.plans = self.plans[:ran]
        record.avoid, record.clearance = self.avoid[:ran], self.clearance[:ran]
        record.changes = [c for c in self.changes if c.at < ran]
        if self.started_at is not None:
            record.wall_time = (self.finished_at or self.progress_at or self.started_at) - self.started_at
        return record
