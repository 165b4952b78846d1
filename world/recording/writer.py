"""What a run's Rerun recording holds, and how it is written: a batch of steps at a time, in
columns (`rr.send_columns`), one call per entity per batch. Only the recorder uses this.

Every robot has one colour everywhere (map, root's frame and plots: `robot_colours`); the ring
around a robot is the colour of its mode. Entities (each archetype carries the whole fleet at
once; robots in the scenario's order):
  map/obstacles            the scenario's obstacles (grey circles), static
  map/robots, map/bodies   an arrow per robot in a ring (as the paper draws robots; the ring is its
                           safety circle, of radius safety.radius), labelled
  map/trail                each robot's position at every step (the view shows all steps up to
                           the time cursor: the trails)
  map/predicted            each robot's predicted path: its cmd u(k) then its plan, on the model
  map/edges, map/slots     formation edges leader -> follower; each follower's desired slot
  frame/...                the same (robots, bodies, predicted, slots) in the root's frame,
                           where the slots stand still and each robot's convergence shows
  errors/position          |(dx, dy)| of (3), per follower;  errors/heading: dtheta (rad)
  formation/{l,eta} and formation/{l,eta}_setpoint   actual value and set point per follower
  inputs/{v,w} and inputs/{v,w}_limits              applied inputs and the bounds of U
  mpc/cost (J*), mpc/solve_ms, bus/latency_ms (each command from its send stamp to the world)
  events          start, mode switches, first entry into X_f, lost and returning robots,
                  rejected messages, the end; on the sim_time timeline
Timelines: sim_time (the step's t; the blueprint opens on it) and wall_time.

Parts: a long run is written as several files ([recording] part_minutes: run.rrd, then
run.part1.rrd, ...), all with one recording id, so `rerun run*.rrd` shows them as one
recording, and each with the static entities. The SDK holds an index of every chunk of a file
until that file is closed (for its footer; ~4 KB of native memory per chunk here): a new part is
what returns it. The blueprint goes into run.rrd only, and once into run.rbl beside it (`rerun
run.rbl run.part3.rrd` opens a later part alone with it): every blueprint sent to a file sink
keeps ~1.4 MB of the SDK's memory for good (docs/recording.md, measured).

Cost (measured, docs/performance.md): one rr.log per entity and step costs 25-850 us from
Python; columns with numpy partition lengths cost ~20 us per entity and step. Memory: every
chunk written adds an entry to the index that rerun keeps for the file's footer (~1-2 KB), so
the recorder writes few, large chunks: a batch is sent every BATCH steps or FLUSH_S seconds,
whichever comes first. A recorder killed with SIGKILL loses the batch it holds.
"""

from __future__ import annotations

import math
import time

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from protocol.scenario import Scenario
from protocol.scenario.model import SAFETY_RADIUS
from world.model import fleet_rollout
from world.recording.palette import robot_colours

MODE_COLOURS = {
    "script": (160, 160, 160), "feedback": (150, 90, 200), "mpc": (40, 110, 230), "terminal": (40, 170, 80),
    "relaxed": (240, 150, 30), "fallback": (220, 40, 40), "singular": (0, 0, 0), None: (200, 200, 200),
}
APPLICATION = "formation-fleet"  # rerun's application id: a blueprint applies to the recordings of its id
RADIUS = 3.0  # drawn size of a robot (the paper gives no units)
BATCH = 100  # steps per send_columns, at most ...
FLUSH_S = 10.0  # ... and at most this many seconds of wall time
LEGEND_MAX = 12  # the first plot shows a legend up to this many robots (beyond, the colours match the map's labels)
PLOTS = (  # (view name, entities): one plot per quantity
    ("position error |(dx, dy)|", ("errors/position",)),
    ("heading error dtheta (rad)", ("errors/heading",)),
    ("l and its set point", ("formation/l", "formation/l_setpoint")),
    ("eta and its set point (rad)", ("formation/eta", "formation/eta_setpoint")),
    ("v and U", ("inputs/v", "inputs/v_limits")),
    ("w and U (rad per time unit)", ("inputs/w", "inputs/w_limits")),
    ("J* (cost of the applied plan)", ("mpc/cost",)),
    ("solve time (ms)", ("mpc/solve_ms",)),
    ("command latency (ms)", ("bus/latency_ms",)),
    ("separation minus safety distance (< 0: too close)", ("safety/separation",)),
)
AVOID_PLOT = ("avoidance: predicted clearance of the plan", ("avoid/clearance",))  # when a robot avoids
AVOID_COLOURS = {"active": (255, 170, 0), "relaxed": (230, 20, 20)}  # a robot's ring while it gives way / intrudes


def nominal_slots(scenario: Scenario) -> np.ndarray:
    """(N, 2): each robot's position on the nominal start (Scenario.slot_poses)."""
    slots = scenario.slot_poses()
    return np.array([slots[r.id][:2] for r in scenario.robots])


def _bounds(points: np.ndarray, margin: float) -> rrb.VisualBounds2D:
    low, high = points.min(axis=0) - margin, points.max(axis=0) + margin
    return rrb.VisualBounds2D(x_range=[float(low[0]), float(high[0])], y_range=[float(low[1]), float(high[1])])


def blueprint(scenario: Scenario) -> rrb.Blueprint:
    """Opens on sim_time: the map in the root's frame (framed on the formation) beside the world
    map (framed on the start, the obstacles and the routes), the events below; one plot per
    quantity on the right."""
    trail = rrb.VisibleTimeRanges([rrb.VisibleTimeRange("sim_time", start=rrb.TimeRangeBoundary.infinite(),
                                                        end=rrb.TimeRangeBoundary.cursor_relative())])
    slots = nominal_slots(scenario)
    root = slots[scenario.robots.index(scenario.robot(scenario.graph.roots[0]))]
    starts = np.array([r.pose[:2] for r in scenario.robots])
    # the world view frames the start, the obstacles and the waypoint roots' routes
    scene = [starts, slots] + [np.array(o.center) + o.radius * np.array([[-1, -1], [1, 1]]) for o in scenario.obstacles]
    scene += [np.array(r.route.waypoints) for r in scenario.robots if r.route is not None]
    unit = float(np.median([r.safety_radius for r in scenario.robots])) / SAFETY_RADIUS  # the margins below: the paper's units
    # one legend (the first plot's): every plot and the map share the robots' colours
    shown = PLOTS + ((AVOID_PLOT,) if any(r.avoid for r in scenario.robots) else ())
    legends = [rrb.PlotLegend("RightTop", visible=n == 0 and len(scenario.robots) <= LEGEND_MAX) for n in range(len(shown))]
    plots = [rrb.TimeSeriesView(origin="/", contents=[f"/{e}" for e in entities], name=name, plot_legend=legend)
             for (name, entities), legend in zip(shown, legends)]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Horizontal(
                    rrb.Spatial2DView(origin="/frame", name="formation in the root's frame",
                                      visual_bounds=_bounds(slots - root, 25.0 * unit)),
                    rrb.Spatial2DView(origin="/map", name="world", overrides={"map/trail": trail},
                                      visual_bounds=_bounds(np.vstack(scene), 40.0 * unit)),
                ),
                rrb.TextLogView(origin="/events", name="events"), row_shares=[3, 1]),
            rrb.Grid(*plots, grid_columns=3),
            column_shares=[1, 1],
        ),
        rrb.TimePanel(timeline="sim_time"),
        collapse_panels=True,
    )


class Recording:
    """A Rerun recording being written to `path`. add() one step at a time, in order; every
    BATCH steps (and at close) the rows go out as columns."""

    SERIES = ("errors/position", "errors/heading", "formation/l", "formation/eta", "formation/l_setpoint",
              "formation/eta_setpoint", "inputs/v", "inputs/w", "inputs/v_limits", "inputs/w_limits", "mpc/cost",
              "mpc/solve_ms", "bus/latency_ms", "safety/separation", "avoid/clearance")

    def __init__(self, scenario: Scenario, path: str, recording_id: str):
        self.scenario = scenario
        self.path, self.parts = path, [path]
        self.ids = tuple(r.id for r in scenario.robots)
        self.index = {rid: n for n, rid in enumerate(self.ids)}
        robots = scenario.robots
        self.colours = robot_colours(len(self.ids))
        self.root = self.index[scenario.graph.roots[0]]
        self.followers = np.array([n for n, r in enumerate(robots) if r.leader is not None], dtype=int)
        self.leaders = np.array([self.index[robots[n].leader] for n in self.followers], dtype=int)
        self.slot = np.array([robots[n].setpoint.cartesian for n in self.followers], dtype=np.float64).reshape(-1, 2)
        self.setpoints = np.array([(robots[n].setpoint.l, robots[n].setpoint.eta) for n in self.followers]).reshape(-1, 2)
        limited = [r.limits for r in robots if r.limits is not None]
        self.limits = None if not limited else (
            (min(b.v_min for b in limited), max(b.v_max for b in limited)), (min(b.w_min for b in limited), max(b.w_max for b in limited)))
        self.horizon = max(scenario.plan_length(rid) for rid in self.ids) + 1  # cmd, then the plan
        self.rings = np.repeat([[r.safety_radius] for r in robots], 2, axis=1)  # (N, 2): each robot's safety circle
        self._radius = np.array([r.safety_radius for r in robots])
        # line widths and dot sizes in scene units, tuned for the default safety radius (3: the
        # paper's units); a scenario in metres (ROS 2 robots, radius 0.15) gets them in proportion
        self.unit = float(np.median(self._radius)) / SAFETY_RADIUS
        self._obstacles = np.array([(*o.center, o.radius) for o in scenario.obstacles]).reshape(-1, 3)
        self._avoid = ["clear"] * len(self.ids)
        self._modes: list = [None] * len(self.ids)
        self._entered: set[int] = set()
        self._rejected = [0] * len(self.ids)
        self._last_t = 0.0
        rr.init(APPLICATION, recording_id=recording_id)
        rr.save(path, default_blueprint=blueprint(scenario))
        self._log_static()
        self._rows: list[dict] = []
        self._events: list[tuple[float, str, str]] = []  # (sim time, text, level), sent with the batch
        self._flushed_at = time.monotonic()

    def _log_static(self) -> None:
        followers = [self.ids[n] for n in self.followers]
        follower_colours = self.colours[self.followers]
        for entity in self.SERIES:
            quantity = entity.split("/")[1]
            if entity.endswith("_limits"):
                q = quantity[0]
                rr.log(entity, rr.SeriesLines(names=[f"{q} min", f"{q} max"], colors=[(200, 60, 60)] * 2, widths=0.5), static=True)
            elif entity.endswith("_setpoint"):
                q = quantity.split("_")[0]
                rr.log(entity, rr.SeriesLines(names=[f"{q}^d {f}" for f in followers], colors=follower_colours, widths=0.5),
                       static=True)
            elif entity.startswith(("errors/", "formation/")):
                rr.log(entity, rr.SeriesLines(names=[f"robot {f}" for f in followers], colors=follower_colours), static=True)
            else:
                rr.log(entity, rr.SeriesLines(names=[f"robot {r}" for r in self.ids], colors=self.colours), static=True)
        for group in ("map", "frame"):
            rr.log(f"{group}/robots", rr.Arrows2D.from_fields(labels=list(self.ids), colors=self.colours, radii=0.4 * self.unit,
                                                              show_labels=True), static=True)
            rr.log(f"{group}/bodies", rr.Ellipses2D.from_fields(line_radii=0.35 * self.unit), static=True)
            rr.log(f"{group}/predicted", rr.LineStrips2D.from_fields(colors=self.colours, radii=0.2 * self.unit), static=True)
            rr.log(f"{group}/slots", rr.Points2D.from_fields(colors=follower_colours, radii=0.9 * self.unit), static=True)
        rr.log("map/trail", rr.Points2D.from_fields(colors=self.colours, radii=0.4 * self.unit), static=True)
        obstacles = self.scenario.obstacles
        if obstacles:
            rr.log("map/obstacles", rr.Ellipses2D(centers=[o.center for o in obstacles], half_sizes=[(o.radius, o.radius) for o in obstacles],
                                                  colors=[(90, 90, 90)] * len(obstacles), line_radii=0.5 * self.unit,
                                                  labels=[f"obstacle {m}" for m in range(len(obstacles))]), static=True)
        rr.log("map/edges", rr.LineStrips2D.from_fields(colors=[(90, 90, 90)], radii=0.15 * self.unit), static=True)
        routes = [(n, [r.pose[:2], *r.route.waypoints]) for n, r in enumerate(self.scenario.robots) if r.route is not None]
        if routes:  # a waypoint root's path, thin, in its colour
            rr.log("map/routes", rr.LineStrips2D([points for _, points in routes], colors=[self.colours[n] for n, _ in routes],
                                                 radii=0.2 * self.unit, labels=[f"route of {self.ids[n]}" for n, _ in routes]), static=True)

    def next_part(self, k: int) -> str:
        """Close the current file (what is held goes out first) and go on in the next part, which
        starts at step k; its path."""
        self.flush()
        stem, dot, suffix = self.path.rpartition(".")
        path = f"{stem}.part{len(self.parts)}.{suffix}" if dot else f"{self.path}.part{len(self.parts)}"
        self.event(f"the recording goes on in {path.rsplit('/', 1)[-1]} from step {k}", t=self._last_t)
        self.flush()
        if len(self.parts) == 1:
            blueprint(self.scenario).save(APPLICATION, f"{stem}.rbl" if dot else f"{self.path}.rbl")
        rr.save(path)  # replaces the file sink: the old file gets its footer (no blueprint: see the module's doc)
        self.parts.append(path)
        self._log_static()
        self.event(f"part {len(self.parts) - 1} of the recording: steps from {k} (the earlier ones in "
                   f"{self.parts[-2].rsplit('/', 1)[-1]})", t=k * self.scenario.dt)
        return path

    def event(self, text: str, level: str = "INFO", t: float | None = None) -> None:
        """An event at sim time t (default: the newest step added), written with the next batch."""
        self._events.append((self._last_t if t is None else t, text, level))

    # ------------------------------------------------------------ rows
    def add(self, k: int, wall_ns: int, poses: np.ndarray, decisions: list, latency_ms: dict[str, float]) -> None:
        """Step k: poses (N, 3); decisions: each robot's Decision of step k or None."""
        nan = math.nan
        n = len(self.ids)
        t = k * self.scenario.dt
        self._last_t = t
        u = np.array([d.u if d is not None else (nan, nan) for d in decisions], dtype=np.float64).reshape(n, 2)
        plans = np.full((n, self.horizon, 2), 0.0)
        for j, d in enumerate(decisions):
            if d is not None:
                plan = np.vstack([u[j:j + 1], d.plan])
                plans[j, :len(plan)] = plan
                plans[j, len(plan):] = plan[-1]  # a shorter plan: its path ends there
        have = np.array([d is not None for d in decisions])
        path = fleet_rollout(self.scenario.dt, self.horizon, n)(poses, plans)[:, :, :2]
        predicted = np.concatenate([poses[:, None, :2], path], axis=1)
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
        if k < self.scenario.steps:  # the final poses carry no decisions
            self._note_events(t, modes, decisions)
        frame = self._to_root_frame(poses)
        heading = lambda theta: np.stack([np.cos(theta), np.sin(theta)], axis=1) * RADIUS  # noqa: E731
        scalar = lambda values: np.array(values, dtype=np.float64)  # noqa: E731
        self._rows.append({
            "t": t, "wall_ns": wall_ns, "positions": poses[:, :2].copy(), "headings": heading(poses[:, 2]),
            "mode_colours": np.array([AVOID_COLOURS.get(getattr(d, "avoid", None)) or MODE_COLOURS.get(m, MODE_COLOURS[None])
                                      for m, d in zip(modes, decisions)], dtype=np.uint8),
            "predicted": predicted[have], "edges": np.stack([leader[:, :2], poses[self.followers, :2]], axis=1), "slots": slots,
            "frame_positions": frame(poses[:, :2]), "frame_headings": heading(poses[:, 2] - poses[self.root, 2]),
            "frame_predicted": frame(predicted[have].reshape(-1, 2)).reshape(-1, self.horizon + 1, 2), "frame_slots": frame(slots),
            "errors/position": np.hypot(errors[:, 0], errors[:, 1]), "errors/heading": errors[:, 2],
            "formation/l": self.setpoints[:, 0] - errors[:, 3], "formation/eta": self.setpoints[:, 1] - errors[:, 4],
            "formation/l_setpoint": self.setpoints[:, 0], "formation/eta_setpoint": self.setpoints[:, 1],
            "inputs/v": u[:, 0], "inputs/w": u[:, 1],
            "inputs/v_limits": scalar(self.limits[0] if self.limits else (nan, nan)),
            "inputs/w_limits": scalar(self.limits[1] if self.limits else (nan, nan)),
            "mpc/cost": scalar([nan if d is None or d.cost is None else d.cost for d in decisions]),
            "mpc/solve_ms": scalar([nan if d is None or d.solve_ms is None else d.solve_ms for d in decisions]),
            "bus/latency_ms": scalar([latency_ms.get(rid, nan) for rid in self.ids]),
            "safety/separation": self._separation(poses),
            "avoid/clearance": scalar([nan if d is None or d.clearance is None else d.clearance for d in decisions]),
        })
        if len(self._rows) >= BATCH or time.monotonic() - self._flushed_at >= FLUSH_S:
            self.flush()

    def _separation(self, poses: np.ndarray) -> np.ndarray:
        """Per robot: the distance to the nearest other robot or obstacle minus their safety distance."""
        xy = poses[:, :2]
        gap = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1)) - (self._radius[:, None] + self._radius[None, :])
        np.fill_diagonal(gap, np.inf)
        nearest = gap.min(axis=1) if len(xy) > 1 else np.full(len(xy), np.inf)
        if len(self._obstacles):
            to_obstacles = np.hypot(*(xy[:, None, :] - self._obstacles[None, :, :2]).transpose(2, 0, 1))
            nearest = np.minimum(nearest, (to_obstacles - self._obstacles[None, :, 2] - self._radius[:, None]).min(axis=1))
        return np.where(np.isfinite(nearest), nearest, np.nan)

    def _to_root_frame(self, poses: np.ndarray):
        x0, y0, theta = poses[self.root]
        c, s = math.cos(theta), math.sin(theta)
        rotation = np.array([[c, s], [-s, c]])
        return lambda points: (np.asarray(points) - (x0, y0)) @ rotation.T

    def _note_events(self, t: float, modes: list, decisions: list) -> None:
        """Mode switches (relaxed and fallback as warnings), first entry into X_f, robots that
        stop or resume deciding, and new rejected messages, per robot."""
        for j, (mode, decision) in enumerate(zip(modes, decisions)):
            rid, before = self.ids[j], self._modes[j]
            if decision is None and before is not None and self.scenario.robots[j].leader is not None:
                self.event(f"robot {rid}: no decision (lost or late)", "WARN", t)
            elif before is None and decision is not None and t > 0:
                self.event(f"robot {rid}: deciding again ({mode})", "INFO", t)
            elif mode != before and before is not None and mode is not None:
                level = "WARN" if mode in ("relaxed", "fallback", "singular") else "INFO"
                self.event(f"robot {rid}: {before} -> {mode}", level, t)
            if mode == "terminal" and j not in self._entered:
                self._entered.add(j)
                self.event(f"robot {rid} enters X_f", "INFO", t)
            if decision is not None:
                self._note_avoidance(t, j, decision)
            if decision is not None and decision.rejected:
                total = sum(decision.rejected.values())
                if total > self._rejected[j]:
                    self.event(f"robot {rid} rejected {total - self._rejected[j]} messages ({decision.rejected})", "WARN", t)
                    self._rejected[j] = total
            self._modes[j] = mode if decision is not None or self.scenario.robots[j].leader is None else None

    def _note_avoidance(self, t: float, j: int, decision) -> None:
        """Avoidance: a robot starts giving way (a distance constraint binds), its plan intrudes
        (relaxed: a warning), or it is clear again."""
        now = "active" if decision.avoid == "active" else "relaxed" if decision.avoid == "relaxed" else "clear"
        before, self._avoid[j] = self._avoid[j], now
        if now == before:
            return
        rid, near = self.ids[j], ", ".join(decision.near) or "obstacles"
        if now == "relaxed":
            self.event(f"robot {rid}: avoidance relaxed, its plan comes {-decision.clearance:.2f} too close (near {near})", "WARN", t)
        elif now == "active":
            self.event(f"robot {rid} gives way (near {near})", "INFO", t)
        else:
            self.event(f"robot {rid}: clear again", "INFO", t)

    def flush(self) -> None:
        rows, self._rows = self._rows, []
        events, self._events = self._events, []
        self._flushed_at = time.monotonic()
        if events:
            rr.send_columns("events", indexes=[rr.TimeColumn("sim_time", duration=[e[0] for e in events])],
                            columns=rr.TextLog.columns(text=[e[1] for e in events], level=[e[2] for e in events]))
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

        rings = stacked("mode_colours")[0]
        for group, prefix in (("map", ""), ("frame", "frame_")):
            positions, n = stacked(f"{prefix}positions")
            send(f"{group}/robots", rr.Arrows2D.columns(origins=positions, vectors=stacked(f"{prefix}headings")[0]), n)
            send(f"{group}/bodies", rr.Ellipses2D.columns(centers=positions, half_sizes=np.tile(self.rings, (len(rows), 1)),
                                                          colors=rings), n)
            strips, n = stacked(f"{prefix}predicted")
            send(f"{group}/predicted", rr.LineStrips2D.columns(strips=strips), n)
            slots, n = stacked(f"{prefix}slots")
            send(f"{group}/slots", rr.Points2D.columns(positions=slots), n)
        positions, n = stacked("positions")
        send("map/trail", rr.Points2D.columns(positions=positions), n)
        edges, n = stacked("edges")
        send("map/edges", rr.LineStrips2D.columns(strips=edges), n)
        for entity in self.SERIES:
            values, n = stacked(entity)
            send(entity, rr.Scalars.columns(scalars=values), n)

    def close(self) -> None:
        try:
            self.flush()
        finally:
            rr.disconnect()
