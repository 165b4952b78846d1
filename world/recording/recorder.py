"""`fleet record`: taps the world's poses, every robot's decisions and the clock, and writes
one Rerun recording (.rrd); what it holds: world/recording/writer.py.

Steps are logged in order, each once all of it is in (the world's Poses of step k, every
robot's Decision of step k, and the Poses of step k+1, which carry the latency of step k's
commands), or once the poses of step k + LAG are in (something was lost: it is logged as it
is). The recorder reads the bus in batches every TICK, off the fleet's critical path.

Steps of which no poses arrived (its host cut off, the bus dropping them) cannot be logged; the
recorder says so: each run of them is an event in the recording ("no poses of steps a-b"),
and as the file closes it puts a RecordReport (protocol/messages.py) for the run's summary.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from protocol.bus import APPEARED, Inbox, Rejections, Tap, decode_observed
from protocol.keys import RECORDER, Keys
from protocol.lifecycle import StopFlag, instance_id, settle_memory
from protocol.messages import RecordReport, encode, now_ns
from protocol.scenario import Scenario, ScenarioError
from protocol.scenario.changes import apply
from world.recording.writer import Recording


@dataclass
class Step:
    """What has arrived for one step k."""

    poses: np.ndarray | None = None  # (N, 3), from the world's Poses
    stamp_ns: int = 0
    decisions: dict[str, object] = field(default_factory=dict)  # robot -> Decision of step k
    latency_ms: dict[str, float] = field(default_factory=dict)  # of the commands of step k, as the world received them


class Recorder:
    LAG = 10  # steps: a step still incomplete when the poses of k + LAG are in is logged as it is
    TICK = 0.05  # s between reads of the bus

    def __init__(self, *, scenario: Scenario, keys: Keys, session, log: logging.Logger, path: str, stop: StopFlag | None = None,
                 live: str | None = None):
        self.scenario, self.keys, self.session, self.log, self.path = scenario, keys, session, log, path
        self.live = live  # the live view's server, or None (world/recording/live.py)
        self.stop = stop or StopFlag()  # set by the signal handler: rerun swallows exceptions raised inside its calls
        self.ids = tuple(r.id for r in scenario.robots)
        self.rejections = Rejections(log)
        self.tap = Tap(self.rejections)
        self.steps: dict[int, Step] = {}
        self.logged = -1  # last step logged (or passed over: nothing of it came)
        self.with_poses = 0  # steps logged with the world's poses
        self.missing: list[list[int]] = []  # runs [first, last] of steps of which no poses came
        self.finished: str | None = None
        self.changes: list = []  # the run's changes and the scenario after each (protocol/scenario/changes.py)
        self._after: list[Scenario] = []
        self._effective = 0  # how many are in effect in what is logged
        self.rows = {"poses": len(self.ids), **{rid: scenario.plan_length(rid) for rid in self.ids}}
        self.recording: Recording | None = None
        self._said_last = True  # the last run of missing steps has its event
        self.part_steps = scenario.recording.part_steps(scenario.dt)
        self.next_part_at = self.part_steps or 0
        self.newest = 0  # the newest step whose poses came in
        self.tokens = Inbox(self.rejections)  # the robots' liveliness changes
        self._instances: dict[str, set[str]] = {}
        self._lost: set[str] = set()
        self._vanished: dict[str, tuple[float, float]] = {}  # robot -> (monotonic time, sim time) its last token went

    # ------------------------------------------------------------ intake
    def _handle(self, key: str, payload: bytes) -> None:
        observed = decode_observed(self.keys, self.ids, key, payload, self.rows, self.rejections)
        if observed is None:
            return
        family, subject, message = observed
        if family == "clock":
            if message.phase == "event":  # at the plant's boundary: a time-out, bad odometry
                self.recording.event(f"step {message.k}: {message.detail}", level="WARN", t=message.k * self.scenario.dt)
            elif message.phase in ("done", "abort"):
                self.finished = message.phase
                self.recording.event(f"{message.phase} at step {message.k} {message.detail}".strip(),
                                     level="INFO" if message.phase == "done" else "ERROR", t=message.k * self.scenario.dt)
        elif family == "poses":
            if message.k - 1 > self.logged and message.cmd_latency_ms:
                self.steps.setdefault(message.k - 1, Step()).latency_ms = message.cmd_latency_ms
            self.newest = max(self.newest, message.k)
            for change in message.changes[len(self.changes):]:  # the run's changes, as the poses carry them
                try:
                    self._after.append(apply(self._after[-1] if self._after else self.scenario, change))
                except ScenarioError as error:
                    self.log.error("change %d cannot be made here: %s", len(self.changes) + 1, error)
                    self._after.append(self._after[-1] if self._after else self.scenario)
                self.changes.append(change)
            if message.k > self.logged:
                step = self.steps.setdefault(message.k, Step())
                step.poses, step.stamp_ns = message.poses, message.stamp_ns
        elif family == "decision" and message.k > self.logged:
            self.steps.setdefault(message.k, Step()).decisions[subject] = message

    def _flush_ready(self, final: bool = False) -> None:
        """Log steps in order: step k once all of it is in, or once the poses of step k + LAG
        are (something was lost); at the end, everything."""
        n = len(self.ids)
        while self.steps:
            k = min(self.steps)
            step, later, after = self.steps[k], self.steps.get(k + self.LAG), self.steps.get(k + 1)
            complete = step.poses is not None and len(step.decisions) == n and after is not None and after.poses is not None
            if not (final or complete or (later is not None and later.poses is not None)):
                return
            self.steps.pop(k)
            if self.part_steps and self.next_part_at <= k < self.scenario.steps:  # a new file frees the old one's index (writer.py)
                self.next_part_at = (k // self.part_steps + 1) * self.part_steps
                self.log.info("recording part %d from step %d: %s", len(self.recording.parts), k, self.recording.next_part(k))
            self._passed_over(self.logged + 1, k - 1)
            while self._effective < len(self.changes) and self.changes[self._effective].at <= k:
                self.recording.adopt(self._after[self._effective])  # leaders, slots and set points from step k on
                self._effective += 1
            if step.poses is not None:
                if not self._said_last:
                    self._say_missing()
                self.recording.add(k, step.stamp_ns, step.poses, [step.decisions.get(rid) for rid in self.ids], step.latency_ms)
                self.with_poses += 1
            else:
                self._passed_over(k, k)
            self.logged = k
        if final and self.finished == "done":
            self._passed_over(self.logged + 1, self.scenario.steps)  # the run's end never came
            self.logged = max(self.logged, self.scenario.steps)

    def _passed_over(self, first: int, last: int) -> None:
        """Steps first..last are done with and no poses of them came: note them, one event per run
        of such steps (the run grows while it lasts; its event is logged when a step with poses
        follows, or at the close)."""
        if last < first:
            return
        if self.missing and self.missing[-1][1] == first - 1 and not self._said_last:
            self.missing[-1][1] = last
        else:
            if self.missing and not self._said_last:
                self._say_missing()
            self.missing.append([first, last])
            self._said_last = False

    def _say_missing(self) -> None:
        first, last = self.missing[-1]
        self._said_last = True
        what = f"step {first}" if first == last else f"steps {first}-{last} ({last - first + 1} steps)"
        self.recording.event(f"no poses of {what}: the recorder did not receive them (its host cut off, or the bus "
                             f"dropped them), so the recording lacks them", level="WARN", t=first * self.scenario.dt)

    # ------------------------------------------------------------ run
    def run(self) -> str:
        """Record until the run is done or aborted (its outcome) or a stop signal (raises Stop)."""
        self.stop.check()  # stopped before the recording began: no file
        self.recording = Recording(self.scenario, self.path, recording_id=self.keys.run, live=self.live)
        self.recording.event(f"run {self.keys.run}: scenario {self.scenario.name}, {len(self.ids)} robots", t=0.0)
        for key in (self.keys.clock, self.keys.poses, self.keys.all_decisions):
            self.tap.subscribe(self.session, key)
        self.tokens.watch_liveliness(self.session, self.keys.alive_role("robot"))
        token = self.session.liveliness().declare_token(self.keys.alive("recorder", "recorder", instance_id()))
        settle_memory()
        try:
            while self.finished is None:
                self.stop.check()
                self._take(lambda: self.stop.signum is None)  # a busy bus must not delay a stop
                self._flush_ready()
                time.sleep(self.TICK)
            return self.finished
        finally:
            try:
                self.close()  # the file first: it is what a stop must not lose
            finally:
                token.undeclare()
                self.tokens.unsubscribe_all()

    LOSS_GRACE = 0.5  # s: a token that vanishes as the run ends (the robots leave on the final poses) is no loss

    def _liveliness(self) -> None:
        """A robot whose last token vanished during the run is lost, one whose token comes back
        after that is back: events at the step it happened (what the world concludes from the
        same tokens, as the recording sees it). A loss is logged once LOSS_GRACE has passed
        without the run ending: the robots leave when the final poses come, and their tokens
        can reach the recorder before those poses do."""
        while (item := self.tokens.get(0)) is not None:
            key, marker, _ = item
            appeared = marker is APPEARED
            parsed = self.keys.parse_alive(key)
            if parsed is None or parsed[1] not in self.ids:
                continue
            _, rid, instance = parsed
            live = self._instances.setdefault(rid, set())
            t = self.newest * self.scenario.dt
            if appeared:
                live.add(instance)
                self._vanished.pop(rid, None)
                if rid in self._lost:
                    self._lost.discard(rid)
                    self.recording.event(f"robot {rid} back (instance {instance})", "INFO", t)
            else:
                live.discard(instance)
                if not live and self.finished is None and self.newest < self.scenario.steps:
                    self._vanished.setdefault(rid, (time.monotonic(), t))

    def _losses(self, final: bool = False) -> None:
        """Log the losses whose grace is over (all of them at the end of a run that was not done)."""
        now = time.monotonic()
        for rid, (when, t) in list(self._vanished.items()):
            if self.finished == "done" or self.newest >= self.scenario.steps:
                del self._vanished[rid]  # the run ended: they left
            elif final or now - when >= self.LOSS_GRACE:
                del self._vanished[rid]
                self._lost.add(rid)
                self.recording.event(f"robot {rid} lost: its liveliness token vanished (process or host gone, or cut off)", "ERROR", t)

    def _take(self, go_on) -> None:
        """Handle what the tap holds, while go_on()."""
        self._liveliness()
        for key, payload, _ in self.tap.drain():
            self._handle(key, payload)
            if not go_on():
                break
        self._losses()

    def _complete(self, K: int) -> bool:
        n, last, final = len(self.ids), self.steps.get(K - 1), self.steps.get(K)
        return final is not None and final.poses is not None and (last is None or len(last.decisions) == n)

    def close(self) -> None:
        """Log what has arrived and close the file (its footer makes `rerun rrd verify` pass).
        After "done", messages on other keys may still be on their way: wait (at most 1 s) for
        the final poses of step K and everything of step K-1."""
        began = time.monotonic()
        K, deadline = self.scenario.steps, began + (1.0 if self.finished == "done" else 0.05)
        while True:
            self._take(lambda: time.monotonic() < deadline)
            if time.monotonic() >= deadline or self._complete(K):
                break
            time.sleep(0.02)
        pending = len(self.steps)
        self._losses(final=True)
        try:
            self._flush_ready(final=True)
            if not self._said_last:
                self._say_missing()
            if self.rejections.nonzero():
                self.recording.event(f"rejected messages: {self.rejections.nonzero()}", level="WARN")
        finally:
            flushed = time.monotonic()
            self.recording.close()
        missed = sum(b - a + 1 for a, b in self.missing)
        self.log.info("recording closed: last step %d, %d pending steps logged in %.0f ms, file closed in %.0f ms; "
                      "%d steps with poses, %d without%s", self.logged, pending, (flushed - began) * 1e3,
                      (time.monotonic() - flushed) * 1e3, self.with_poses, missed,
                      f" ({', '.join(f'{a}-{b}' for a, b in self.missing)})" if missed else "")
        self._report()

    def _report(self) -> None:
        """Tell the launcher what the recording holds (a stop may find the session gone: logged only)."""
        report = RecordReport(k=max(self.logged, 0), t=max(self.logged, 0) * self.scenario.dt, sender=RECORDER, stamp_ns=now_ns(),
                              logged=self.with_poses, missing=tuple((a, b) for a, b in self.missing),
                              parts=len(self.recording.parts))
        try:
            self.session.put(self.keys.record_report, encode(report))
        except Exception as error:  # zenoh raises its own ZError once the session is closing
            self.log.warning("could not put the record report: %s", error)
