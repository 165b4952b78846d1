"""What a run's Rerun recording holds, and how it is written: a batch of steps at a time, in
columns (`rr.send_columns`), one call per entity per batch. Only the recorder uses this.

Entities (every archetype carries the whole fleet at once; robots in the scenario's order):
  map/robots      an arrow per robot in a circle (as the paper draws robots), coloured by its
                  mode, labelled with its id
  map/trail       each robot's position at every step (the view shows all steps up to the
                  time cursor: the trails)
  map/predicted   each robot's predicted path: its cmd u(k) then its plan, rolled out on the model
  map/edges       formation edges leader -> follower
  map/slots       each follower's desired slot
  errors/{dx,dy,dtheta,l,eta}     formation errors (3) and e_ij, one series per follower (target 0)
  formation/{l,eta}, formation/{l,eta}_setpoint   actual value and set point per follower
  inputs/{v,w} and inputs/{v,w}_limits            applied inputs and the bounds of U
  mpc/cost (J*), mpc/solve_ms, bus/latency_ms (each command from its send stamp to the world receiving it)
  events          start, done, abort, rejected messages
Timelines: sim_time (the step's t) and wall_time (when the world published the step).

Cost (measured, README "Performance"): one rr.log per entity and step costs 25-850 us from
Python (a 64-robot LineStrips2D of circles the most); columns with numpy partition lengths
cost ~20 us per entity and step. Memory: every chunk written adds an entry to the index that
rerun keeps for the file's footer (~1-2 KB), so the recorder writes few, large chunks: a batch
is sent every BATCH steps or FLUSH_S seconds, whichever comes first (a 10-minute, 32-robot run
then grows the recorder by ~4 MB instead of ~27 MB with 10-step batches). A recorder killed
with SIGKILL loses the batch it holds (at most BATCH steps or FLUSH_S seconds).
"""

from __future__ import annotations

import math
import time

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from launch.scenario import Scenario
from world.model import fleet_rollout

MODE_COLOURS = {
    "script": (160, 160, 160), "feedback": (150, 90, 200), "mpc": (40, 110, 230), "terminal": (40, 170, 80),
    "relaxed": (240, 150, 30), "fallback": (220, 40, 40), "singular": (0, 0, 0), None: (200, 200, 200),
}
RADIUS = 3.0  # drawn size of a robot (the paper gives no units)
BATCH = 100  # steps per send_columns, at most ...
FLUSH_S = 10.0  # ... and at most this many seconds of wall time


def blueprint() -> rrb.Blueprint:
    trail = rrb.VisibleTimeRanges([rrb.VisibleTimeRange("sim_time", start=rrb.TimeRangeBoundary.infinite(),
                                                        end=rrb.TimeRangeBoundary.cursor_relative())])
    series = [rrb.TimeSeriesView(origin=f"/{o}", name=o) for o in ("errors", "formation", "inputs", "mpc", "bus")]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial2DView(origin="/map", name="formation map", overrides={"map/trail": trail}),
                         rrb.TextLogView(origin="/events", name="events"), row_shares=[5, 1]),
            rrb.Vertical(*series),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class Recording:
    """A Rerun recording being written to `path`. add() one step at a time, in order; every
    BATCH steps (and at close) the rows go out as columns."""

    SERIES = ("errors/dx", "errors/dy", "errors/dtheta", "errors/l", "errors/eta", "formation/l", "formation/eta",
              "formation/l_setpoint", "formation/eta_setpoint", "inputs/v", "inputs/w", "inputs/v_limits",
              "inputs/w_limits", "mpc/cost", "mpc/solve_ms", "bus/latency_ms")

    def __init__(self, scenario: Scenario, path: str, recording_id: str):
        self.scenario = scenario
        self.ids = tuple(r.id for r in scenario.robots)
        self.index = {rid: n for n, rid in enumerate(self.ids)}
        robots = scenario.robots
        self.followers = np.array([n for n, r in enumerate(robots) if r.leader is not None], dtype=int)
        self.leaders = np.array([self.index[robots[n].leader] for n in self.followers], dtype=int)
        self.slot = np.array([robots[n].setpoint.cartesian for n in self.followers], dtype=np.float64).reshape(-1, 2)
        self.setpoints = np.array([(robots[n].setpoint.l, robots[n].setpoint.eta) for n in self.followers]).reshape(-1, 2)
        limited = [r.limits for r in robots if r.limits is not None]
        self.limits = None if not limited else (
            (min(b.v_min for b in limited), max(b.v_max for b in limited)), (min(b.w_min for b in limited), max(b.w_max for b in limited)))
        self.horizon = max(scenario.plan_length(rid) for rid in self.ids) + 1  # cmd, then the plan
        rr.init("formation-fleet", recording_id=recording_id)
        rr.save(path, default_blueprint=blueprint())
        self._log_static()
        self._rows: list[dict] = []
        self._flushed_at = time.monotonic()

    def _log_static(self) -> None:
        names = {"errors": "{q} {f}", "formation": "{q} {f}"}
        followers = [self.ids[n] for n in self.followers]
        for entity in self.SERIES:
            group, quantity = entity.split("/")
            if entity.endswith("_limits"):
                q = quantity[0]
                rr.log(entity, rr.SeriesLines(names=[f"{q} min", f"{q} max"], colors=[(200, 60, 60)] * 2, widths=0.5), static=True)
            elif entity.endswith("_setpoint"):
                q = quantity.split("_")[0]
                rr.log(entity, rr.SeriesLines(names=[f"{q}^d {f}" for f in followers], widths=0.5), static=True)
            elif group in names:
                rr.log(entity, rr.SeriesLines(names=[f"{quantity} {f}" for f in followers]), static=True)
            else:
                label = {"cost": "J*", "solve_ms": "solve ms", "latency_ms": "cmd latency ms"}.get(quantity, quantity)
                rr.log(entity, rr.SeriesLines(names=[f"{label} {r}" for r in self.ids]), static=True)
        rr.log("map/robots", rr.Arrows2D.from_fields(labels=list(self.ids), radii=0.4), static=True)
        rr.log("map/bodies", rr.Ellipses2D.from_fields(line_radii=0.3), static=True)
        rr.log("map/trail", rr.Points2D.from_fields(colors=[(120, 120, 120)]), static=True)
        rr.log("map/predicted", rr.LineStrips2D.from_fields(colors=[(250, 120, 200)]), static=True)
        rr.log("map/edges", rr.LineStrips2D.from_fields(colors=[(90, 90, 90)]), static=True)
        rr.log("map/slots", rr.Points2D.from_fields(labels=[f"slot {f}" for f in followers], radii=1.0, colors=[(250, 200, 0)]),
               static=True)

    def event(self, text: str, level: str = "INFO") -> None:
        rr.log("events", rr.TextLog(text, level=level))

    # ------------------------------------------------------------ rows
    def add(self, k: int, wall_ns: int, poses: np.ndarray, decisions: list, latency_ms: dict[str, float]) -> None:
        """Step k: poses (N, 3); decisions: each robot's Decision of step k or None."""
        nan = math.nan
        n = len(self.ids)
        u = np.array([d.u if d is not None else (nan, nan) for d in decisions], dtype=np.float64).reshape(n, 2)
        plans = np.full((n, self.horizon, 2), 0.0)
        for j, d in enumerate(decisions):
            if d is not None:
                plan = np.vstack([u[j:j + 1], d.plan])
                plans[j, :len(plan)] = plan
                plans[j, len(plan):] = plan[-1]  # a shorter plan: its path ends there
        have = np.array([d is not None for d in decisions])
        path = fleet_rollout(self.scenario.dt, self.horizon, n)(poses, plans)[:, :, :2]
        predicted = np.concatenate([poses[:, None, :2], path], axis=1)[have]  # no decision: nothing predicted
        errors = np.full((len(self.followers), 5), nan)
        for row, j in enumerate(self.followers):
            d = decisions[j]
            if d is not None and d.errors is not None:
                errors[row] = [d.errors[q] for q in ("dx", "dy", "dtheta", "l", "eta")]
        leader = poses[self.leaders]
        c, s = np.cos(leader[:, 2]), np.sin(leader[:, 2])
        slots = leader[:, :2] + np.stack([c * self.slot[:, 0] - s * self.slot[:, 1], s * self.slot[:, 0] + c * self.slot[:, 1]], axis=1)
        modes = [d.mode if d is not None else ("script" if self.scenario.robots[j].leader is None else None)
                 for j, d in enumerate(decisions)]
        scalar = lambda values: np.array(values, dtype=np.float64)  # noqa: E731
        self._rows.append({
            "t": k * self.scenario.dt, "wall_ns": wall_ns, "positions": poses[:, :2].copy(),
            "headings": np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], axis=1) * RADIUS,
            "colours": np.array([MODE_COLOURS.get(m, MODE_COLOURS[None]) for m in modes], dtype=np.uint8),
            "predicted": predicted, "edges": np.stack([leader[:, :2], poses[self.followers, :2]], axis=1), "slots": slots,
            "errors/dx": errors[:, 0], "errors/dy": errors[:, 1], "errors/dtheta": errors[:, 2], "errors/l": errors[:, 3],
            "errors/eta": errors[:, 4], "formation/l": self.setpoints[:, 0] - errors[:, 3],
            "formation/eta": self.setpoints[:, 1] - errors[:, 4], "formation/l_setpoint": self.setpoints[:, 0],
            "formation/eta_setpoint": self.setpoints[:, 1], "inputs/v": u[:, 0], "inputs/w": u[:, 1],
            "inputs/v_limits": scalar(self.limits[0] if self.limits else (nan, nan)),
            "inputs/w_limits": scalar(self.limits[1] if self.limits else (nan, nan)),
            "mpc/cost": scalar([nan if d is None or d.cost is None else d.cost for d in decisions]),
            "mpc/solve_ms": scalar([nan if d is None or d.solve_ms is None else d.solve_ms for d in decisions]),
            "bus/latency_ms": scalar([latency_ms.get(rid, nan) for rid in self.ids]),
        })
        if len(self._rows) >= BATCH or time.monotonic() - self._flushed_at >= FLUSH_S:
            self.flush()

    def flush(self) -> None:
        rows, self._rows = self._rows, []
        self._flushed_at = time.monotonic()
        if not rows:
            return
        sim = np.array([r["t"] for r in rows])
        wall = np.array([r["wall_ns"] for r in rows], dtype=np.float64) * 1e-9

        def stacked(name: str) -> tuple[np.ndarray, np.ndarray]:
            values = [r[name] for r in rows]
            return np.concatenate(values), np.array([len(v) for v in values])

        def send(entity: str, columns, lengths: np.ndarray) -> None:
            """Rows with nothing in them (no robot had a plan at step K, say) are left out."""
            keep = lengths > 0
            if keep.any():
                times = [rr.TimeColumn("sim_time", duration=sim[keep]), rr.TimeColumn("wall_time", timestamp=wall[keep])]
                rr.send_columns(entity, indexes=times, columns=columns.partition(lengths[keep]))

        positions, n = stacked("positions")
        colours = stacked("colours")[0]
        send("map/robots", rr.Arrows2D.columns(origins=positions, vectors=stacked("headings")[0], colors=colours), n)
        send("map/bodies", rr.Ellipses2D.columns(centers=positions, half_sizes=np.full_like(positions, RADIUS), colors=colours), n)
        send("map/trail", rr.Points2D.columns(positions=positions, radii=np.full(len(positions), 0.4)), n)
        strips, n = stacked("predicted")
        send("map/predicted", rr.LineStrips2D.columns(strips=strips, radii=np.full(len(strips), 0.25)), n)
        edges, n = stacked("edges")
        send("map/edges", rr.LineStrips2D.columns(strips=edges, radii=np.full(len(edges), 0.15)), n)
        slots, n = stacked("slots")
        send("map/slots", rr.Points2D.columns(positions=slots), n)
        for entity in self.SERIES:
            values, n = stacked(entity)
            send(entity, rr.Scalars.columns(scalars=values), n)

    def close(self) -> None:
        try:
            self.flush()
        finally:
            rr.disconnect()
