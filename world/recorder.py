"""`fleet record`: taps the world's poses, every robot's decisions and the clock, and writes
one Rerun recording (.rrd).

What it logs, one batch per step (each archetype carries every robot at once):
  map/robots/body      a circle per robot, coloured by its mode (as the paper draws robots)
  map/robots/heading   an arrow per robot (its heading), labelled with its id
  map/trails/<chunk>   each robot's path so far, in chunks of TRAIL_CHUNK steps (only the
                       current chunk is re-logged each step)
  map/predicted        each robot's predicted path: its cmd u(k) then its plan, rolled out on the model
  map/edges            formation edges leader -> follower
  map/slots            each follower's desired slot
  errors/{dx,dy,dtheta,l,eta}     formation errors (3) and e_ij, one series per follower (target 0)
  formation/{l,eta}, formation/{l,eta}_setpoint   actual value and set point per follower
  inputs/{v,w} and inputs/{v,w}_limits            applied inputs and the bounds of U
  mpc/cost (J*), mpc/solve_ms, bus/latency_ms (each command from its send stamp to the world receiving it)
  events               start, done, abort
Timelines: sim_time (the step's t) and wall_time (when the world published the step).
The blueprint lays out the map beside the time series.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from agents.geometry import formation_errors, separation_bearing
from launch.scenario import Scenario
from protocol.bus import Rejections, Tap, decode_observed
from protocol.keys import Keys
from protocol.messages import MessageError
from protocol.process import StopFlag, instance_id
from world.model import numeric_rollout

MODE_COLOURS = {
    "script": (160, 160, 160), "feedback": (150, 90, 200), "mpc": (40, 110, 230), "terminal": (40, 170, 80),
    "relaxed": (240, 150, 30), "fallback": (220, 40, 40), "singular": (0, 0, 0), None: (200, 200, 200),
}
TRAIL_CHUNK = 25  # steps per trail entity
CIRCLE = np.array([(math.cos(a), math.sin(a)) for a in np.linspace(0, 2 * math.pi, 25)])


@dataclass
class Step:
    """What has arrived for one step k."""

    poses: np.ndarray | None = None  # (N, 3), from the world's Poses
    stamp_ns: int = 0
    decisions: dict[str, object] = field(default_factory=dict)  # robot -> Decision of step k
    latency_ms: dict[str, float] = field(default_factory=dict)  # of the commands of step k, as the world received them


def blueprint() -> rrb.Blueprint:
    series = [rrb.TimeSeriesView(origin=f"/{o}", name=o) for o in ("errors", "formation", "inputs", "mpc", "bus")]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="/map", name="formation map"), rrb.TextLogView(origin="/events", name="events"), row_shares=[5, 1]),
            rrb.Vertical(*series),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class Recorder:
    def __init__(self, *, scenario: Scenario, keys: Keys, session, log: logging.Logger, path: str, stop: StopFlag | None = None):
        self.scenario, self.keys, self.session, self.log, self.path = scenario, keys, session, log, path
        self.stop = stop or StopFlag()  # set by the signal handler: rerun swallows exceptions raised inside its calls
        self.ids = tuple(r.id for r in scenario.robots)
        self.followers = tuple(r.id for r in scenario.robots if r.leader is not None)
        self.rejections = Rejections(log)
        self.tap = Tap(self.rejections)
        self.steps: dict[int, Step] = {}
        self.trail = []  # poses (N, 2) of the current trail chunk
        self.logged = -1  # last step logged
        self.finished: str | None = None
        self.rows = {"poses": len(self.ids), **{rid: scenario.plan_length(rid) for rid in self.ids}}
        self.index = {rid: n for n, rid in enumerate(self.ids)}

    # ------------------------------------------------------------ intake
    def _handle(self, key: str, payload: bytes) -> None:
        try:
            observed = decode_observed(self.keys, self.ids, key, payload, self.rows)
        except MessageError as error:
            self.rejections.add(error, key)
            return
        if observed is None:
            return
        family, subject, message = observed
        if family == "clock":
            if message.phase in ("done", "abort"):
                self.finished = message.phase
                rr.log("events", rr.TextLog(f"{message.phase} at step {message.k} {message.detail}".strip(),
                                            level="INFO" if message.phase == "done" else "ERROR"))
            return
        if family == "poses":
            if message.k - 1 > self.logged and message.cmd_latency_ms:
                self.steps.setdefault(message.k - 1, Step()).latency_ms = message.cmd_latency_ms
            if message.k > self.logged:
                step = self.steps.setdefault(message.k, Step())
                step.poses, step.stamp_ns = message.poses, message.stamp_ns
        elif family == "decision" and message.k > self.logged:
            self.steps.setdefault(message.k, Step()).decisions[subject] = message

    LAG = 10  # steps: a step still incomplete when the poses of k + LAG are in is logged as it is

    def _flush_ready(self, final: bool = False) -> None:
        """Log steps in order: step k once all its messages are in (the poses, and every
        robot's decision), or once the poses of step k + LAG are (something was lost); at the
        end, everything."""
        n = len(self.ids)
        while self.steps:
            k = min(self.steps)
            step, later = self.steps[k], self.steps.get(k + self.LAG)
            after = self.steps.get(k + 1)  # its Poses carry the latency of step k's commands
            complete = step.poses is not None and len(step.decisions) == n and after is not None and after.poses is not None
            if not (final or complete or (later is not None and later.poses is not None)):
                return
            self.steps.pop(k)
            if step.poses is not None:
                self._log_step(k, step)
            self.logged = k

    # ------------------------------------------------------------ logging
    def _log_step(self, k: int, step: Step) -> None:
        sc = self.scenario
        rr.set_time("sim_time", duration=k * sc.dt)
        rr.set_time("wall_time", timestamp=step.stamp_ns * 1e-9)
        poses = step.poses
        q = {rid: poses[n] for n, rid in enumerate(self.ids)}
        modes = [getattr(step.decisions.get(rid), "mode", "script" if sc.robot(rid).leader is None else None) for rid in self.ids]
        colours = [MODE_COLOURS.get(m, MODE_COLOURS[None]) for m in modes]
        centres = poses[:, :2]
        radius = 3.0
        rr.log("map/robots/body", rr.LineStrips2D(centres[:, None, :] + radius * CIRCLE[None], colors=colours, radii=0.3))
        headings = np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], axis=1) * radius
        rr.log("map/robots/heading", rr.Arrows2D(origins=centres, vectors=headings, colors=colours, labels=list(self.ids), radii=0.4))
        self._log_trail(k, centres)
        predicted = []
        for rid in self.ids:
            if rid in step.decisions:
                decision = step.decisions[rid]
                inputs = np.vstack([np.array(decision.u).reshape(1, 2), decision.plan])
                path = numeric_rollout(sc.dt, len(inputs))(q[rid], inputs)
                predicted.append(np.vstack([q[rid][:2], path[:, :2]]))
        if predicted:
            strips = np.array(predicted) if len({len(p) for p in predicted}) == 1 else predicted
            rr.log("map/predicted", rr.LineStrips2D(strips, radii=0.25, colors=[(250, 120, 200)]))
        if self.followers:
            self._log_formation(q)
        self._log_series(step, q)

    def _log_trail(self, k: int, centres: np.ndarray) -> None:
        """The path in chunks: map/trails/<c> holds steps c*TRAIL_CHUNK .. of every robot, starting
        where the previous chunk ended; finished chunks stay as they were last logged."""
        if k % TRAIL_CHUNK == 0 and self.trail:
            self.trail = self.trail[-1:]
        self.trail.append(centres)
        if len(self.trail) > 1:
            strips = np.stack(self.trail, axis=1)  # (N, points, 2)
            rr.log(f"map/trails/{k // TRAIL_CHUNK:05d}", rr.LineStrips2D(strips, radii=0.2, colors=[(120, 120, 120)]))

    def _log_formation(self, q) -> None:
        edges, slots = [], []
        for rid in self.followers:
            robot = self.scenario.robot(rid)
            q_i = q[robot.leader]
            edges.append([q_i[:2], q[rid][:2]])
            c, s = math.cos(q_i[2]), math.sin(q_i[2])
            dx, dy = robot.setpoint.cartesian
            slots.append([q_i[0] + c * dx - s * dy, q_i[1] + s * dx + c * dy])
        rr.log("map/edges", rr.LineStrips2D(edges, radii=0.15, colors=[(90, 90, 90)]))
        rr.log("map/slots", rr.Points2D(slots, radii=1.0, colors=[(250, 200, 0)], labels=[f"slot {f}" for f in self.followers]))

    def _log_series(self, step: Step, q) -> None:
        sc, followers = self.scenario, self.followers
        if followers:
            errors, actual = [], []
            for rid in followers:
                robot = sc.robot(rid)
                errors.append(formation_errors(q[robot.leader], q[rid], robot.setpoint.cartesian, robot.setpoint.polar))
                actual.append(separation_bearing(q[robot.leader], q[rid]))
            for name in ("dx", "dy", "dtheta", "l", "eta"):
                rr.log(f"errors/{name}", rr.Scalars([e[name] for e in errors]))
            rr.log("formation/l", rr.Scalars([a[0] for a in actual]))
            rr.log("formation/eta", rr.Scalars([a[1] for a in actual]))
            rr.log("formation/l_setpoint", rr.Scalars([sc.robot(f).setpoint.l for f in followers]))
            rr.log("formation/eta_setpoint", rr.Scalars([sc.robot(f).setpoint.eta for f in followers]))
        nan = float("nan")
        decisions = [step.decisions.get(rid) for rid in self.ids]
        inputs = [(nan, nan) if d is None else d.u for d in decisions]
        rr.log("inputs/v", rr.Scalars([u[0] for u in inputs]))
        rr.log("inputs/w", rr.Scalars([u[1] for u in inputs]))
        limited = [sc.robot(rid).limits for rid in self.ids if sc.robot(rid).limits is not None]
        if limited:
            rr.log("inputs/v_limits", rr.Scalars([min(b.v_min for b in limited), max(b.v_max for b in limited)]))
            rr.log("inputs/w_limits", rr.Scalars([min(b.w_min for b in limited), max(b.w_max for b in limited)]))
        rr.log("mpc/cost", rr.Scalars([nan if d is None or d.cost is None else d.cost for d in decisions]))
        rr.log("mpc/solve_ms", rr.Scalars([nan if d is None or d.solve_ms is None else d.solve_ms for d in decisions]))
        rr.log("bus/latency_ms", rr.Scalars([step.latency_ms.get(rid, nan) for rid in self.ids]))

    def _log_static(self) -> None:
        ids, followers = list(self.ids), list(self.followers)
        for name in ("dx", "dy", "dtheta", "l", "eta"):
            rr.log(f"errors/{name}", rr.SeriesLines(names=[f"{name} {f}" for f in followers]), static=True)
        for name in ("l", "eta"):
            rr.log(f"formation/{name}", rr.SeriesLines(names=[f"{name} {f}" for f in followers]), static=True)
            rr.log(f"formation/{name}_setpoint", rr.SeriesLines(names=[f"{name}^d {f}" for f in followers], widths=0.5), static=True)
        for name in ("v", "w"):
            rr.log(f"inputs/{name}", rr.SeriesLines(names=[f"{name} {r}" for r in ids]), static=True)
            rr.log(f"inputs/{name}_limits", rr.SeriesLines(names=[f"{name} min", f"{name} max"], colors=[(200, 60, 60)] * 2, widths=0.5), static=True)
        for entity, label in (("mpc/cost", "J*"), ("mpc/solve_ms", "solve ms"), ("bus/latency_ms", "cmd latency ms")):
            rr.log(entity, rr.SeriesLines(names=[f"{label} {r}" for r in ids]), static=True)

    # ------------------------------------------------------------ run
    def run(self) -> str:
        """Record until the run is done or aborted (its outcome) or a stop signal (raises Stop)."""
        self.stop.check()  # stopped before the recording began: no file
        rr.init("formation-fleet", recording_id=self.keys.run)
        rr.save(self.path, default_blueprint=blueprint())
        self._log_static()
        rr.log("events", rr.TextLog(f"run {self.keys.run}: scenario {self.scenario.name}, {len(self.ids)} robots"))
        for key in (self.keys.clock, self.keys.poses, self.keys.all_decisions):
            self.tap.subscribe(self.session, key)
        token = self.session.liveliness().declare_token(self.keys.alive("recorder", "recorder", instance_id()))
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

    TICK = 0.05  # s: the recorder takes what arrived in batches, off the fleet's critical path

    def _take(self, go_on) -> None:
        """Handle what the tap holds, while go_on()."""
        for key, payload in self.tap.drain():
            self._handle(key, payload)
            if not go_on():
                return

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
        try:
            self._flush_ready(final=True)
            if self.rejections.nonzero():
                rr.log("events", rr.TextLog(f"rejected messages: {self.rejections.nonzero()}", level="WARN"))
        finally:
            flushed = time.monotonic()
            rr.disconnect()
        self.log.info("recording closed: last step %d, %d pending steps logged in %.0f ms, file closed in %.0f ms",
                      self.logged, pending, (flushed - began) * 1e3, (time.monotonic() - flushed) * 1e3)
