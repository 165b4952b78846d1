"""What a run's Rerun recording holds, and how it is written: a batch of steps at a time, in
columns (`rr.send_columns`), one call per entity per batch. Only the recorder uses this.

Every robot has one colour everywhere (map, root's frame and plots: palette.robot_colours: its
own up to 12 robots, by depth in its formation beyond); the ring around a robot is the colour of
its mode. The layout is blueprint.py's. Entities (each archetype carries the whole fleet at once;
robots in the scenario's order):
  map                      translated by minus the robots' mean position at every step: the
                           world view follows the fleet (blueprint.py)
  map/obstacles            the scenario's obstacles (grey circles), static
  map/routes               each waypoint root's path, planned round the obstacles (agents/routes.py), static
  map/robots, map/bodies   an arrow per robot in a ring (as the paper draws robots; the ring is its
                           safety circle, of radius safety.radius), labelled up to 12 robots
  map/dots                 a dot per robot of a fixed size on screen, so a robot shows at any zoom
  map/labels               beyond 12 robots, the labels that can be read: the roots, every k-th
                           robot (about LABELS of them) and the WORST robots by position error
                           (with it), chosen again at every step
  map/trail                each robot's position at every step (the view shows all steps up to
                           the time cursor: the trails), in dots of a fixed size on screen
  map/predicted            each robot's predicted path: its cmd u(k) then its plan, on the model
  map/edges, map/slots     formation edges leader -> follower; each follower's desired slot
  frame/...                the same (robots, bodies, dots, labels, predicted, slots) in the root's
                           frame, where the slots stand still and each robot's convergence shows
  errors/position          |(dx, dy)| of (3), per follower;  errors/heading: dtheta (rad)
  formation/{l,eta} and formation/{l,eta}_setpoint   actual value and set point per follower
  inputs/{v,w} and inputs/{v,w}_limits              applied inputs and the bounds of U
  mpc/cost (J*), mpc/log10_cost, mpc/solve_ms, bus/latency_ms (each command from its send stamp
                           to the world), safety/separation, avoid/clearance
  fleet/...                the fleet at a glance, one value or two per step: position and heading
                           error (median, worst), the share of followers in X_f, of robots at each
                           bound of U, of robots without a decision, the closest separation, solve
                           time and latency (median, worst)
  events                   milestones (milestones.py), on the sim_time timeline
  modes/<robot>            each robot's mode switches and avoidance states
Timelines: sim_time (the step's t; the blueprint opens on it) and wall_time.

Parts: a long run is written as several files ([recording] part_minutes: run.rrd, then
run.part1.rrd, ...), all with one recording id, so `rerun run*.rrd` shows them as one
recording, and each with the static entities. The SDK holds an index of every chunk of a file
until that file is closed (for its footer; ~4 KB of native memory per chunk here): a new part is
what returns it. The blueprint goes into run.rrd only, and once into run.rbl beside it (`rerun
run.rbl run.part3.rrd` opens a later part alone with it): every blueprint sent to a file sink
keeps ~1.4 MB of the SDK's memory for good (docs/recording.md, measured).

Live: with a live view (live.py), every batch also goes to its server, as one stream over all the
parts, and a batch goes out at least every LIVE_FLUSH_S, so that a viewer lags the run by about that.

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

from agents.routes import route_path
from protocol.scenario import Scenario
from protocol.scenario.model import SAFETY_RADIUS
from world.model import fleet_rollout
from world.recording.blueprint import blueprint
from world.recording.milestones import Milestones
from world.recording.palette import DISTINCT, robot_colours

MODE_COLOURS = {
    "script": (160, 160, 160), "feedback": (150, 90, 200), "mpc": (40, 110, 230), "terminal": (40, 170, 80),
    "relaxed": (240, 150, 30), "fallback": (220, 40, 40), "singular": (0, 0, 0), None: (200, 200, 200),
}
APPLICATION = "formation-fleet"  # rerun's application id: a blueprint applies to the recordings of its id
RADIUS = 3.0  # drawn size of a robot (the paper gives no units)
DOT = 4.0  # UI points: a robot's dot on the maps, whatever the zoom
TRAIL = 1.5  # UI points: a trail's dots
LABELS = 8  # beyond DISTINCT robots, about this many labelled besides the roots and the worst
WORST = 3  # robots labelled with their position error, at every step
NEUTRAL = (120, 120, 120)  # bounds of U and set points: not a robot's colour
BATCH = 100  # steps per send_columns, at most ...
FLUSH_S = 10.0  # ... and at most this many seconds of wall time
LIVE_FLUSH_S = 1.0  # ... or this many, when a live view is watching (more chunks: docs/recording.md, Live view)
AVOID_COLOURS = {"active": (255, 170, 0), "relaxed": (230, 20, 20)}  # a robot's ring while it gives way / intrudes
FLEET_SERIES = {  # entity: (series names, colours)
    "fleet/position_error": (("median", "worst"), ((31, 119, 180), (214, 39, 40))),
    "fleet/heading_error": (("median |dtheta|", "worst |dtheta|"), ((31, 119, 180), (214, 39, 40))),
    "fleet/in_terminal_set": (("in X_f",), ((44, 160, 44),)),
    "fleet/at_bound": (("v at v_min", "v at v_max", "w at w_min", "w at w_max"),
                       ((23, 190, 207), (31, 119, 180), (255, 127, 14), (214, 39, 40))),
    "fleet/no_decision": (("no decision (lost or late)",), ((214, 39, 40),)),
    "fleet/closest": (("closest robot or obstacle",), ((148, 103, 189),)),
    "fleet/solve_ms": (("median", "worst"), ((31, 119, 180), (214, 39, 40))),
    "fleet/latency_ms": (("median", "worst"), ((31, 119, 180), (214, 39, 40))),
}


class Recording:
    """A Rerun recording being written to `path`. add() one step at a time, in order; every
    BATCH steps (and at close) the rows go out as columns."""

    SERIES = ("errors/position", "errors/heading", "formation/l", "formation/eta", "formation/l_setpoint",
              "formation/eta_setpoint", "inputs/v", "inputs/w", "inputs/v_limits", "inputs/w_limits", "mpc/cost",
              "mpc/log10_cost", "mpc/solve_ms", "bus/latency_ms", "safety/separation", "avoid/clearance", *FLEET_SERIES)

    def __init__(self, scenario: Scenario, path: str, recording_id: str, live: str | None = None):
        self.scenario = scenario
        self.live = live  # the live view's server (live.py): every batch goes there too
        self.path, self.parts = path, [path]
        self.ids = tuple(r.id for r in scenario.robots)
        self.index = {rid: n for n, rid in enumerate(self.ids)}
        robots = scenario.robots
        self.colours = robot_colours(scenario)
        self.root = self.index[scenario.graph.roots[0]]
        self.is_root = np.array([r.leader is None for r in robots])
        self.followers = np.flatnonzero(~self.is_root)
        self.adopt(scenario)
        limited = [r.limits for r in robots if r.limits is not None]
        self.limits = None if not limited else (
            (min(b.v_min for b in limited), max(b.v_max for b in limited)), (min(b.w_min for b in limited), max(b.w_max for b in limited)))
        nan = math.nan  # each robot's own bounds of U, for the share of robots at a bound
        self._bounds = np.array([(b.v_min, b.v_max, b.w_min, b.w_max) if b else (nan,) * 4 for b in (r.limits for r in robots)])
        self.horizon = max(scenario.plan_length(rid) for rid in self.ids) + 1  # cmd, then the plan
        self.rings = np.repeat([[r.safety_radius] for r in robots], 2, axis=1)  # (N, 2): each robot's safety circle
        self._radius = np.array([r.safety_radius for r in robots])
        # line widths and dot sizes in scene units, tuned for the default safety radius (3: the
        # paper's units); a scenario in metres (ROS 2 robots, radius 0.15) gets them in proportion
        self.unit = float(np.median(self._radius)) / SAFETY_RADIUS
        self._obstacles = np.array([(*o.center, o.radius) for o in scenario.obstacles]).reshape(-1, 3)
        self.few = len(self.ids) <= DISTINCT  # every robot labelled; beyond, the labels that can be read
        every = max(1, math.ceil(len(self.ids) / LABELS))
        kth = np.arange(len(self.ids)) % every == every - 1
        self._labelled = np.flatnonzero(self.is_root | (kth & (not self.few)))
        self.milestones = Milestones(self.ids, self.is_root)
        self._last_t = 0.0
        rr.init(APPLICATION, recording_id=recording_id)
        rr.set_sinks(*self._sinks(path), default_blueprint=blueprint(scenario))
        self._log_static()
        self._rows: list[dict] = []
        self._flushed_at = time.monotonic()

    def adopt(self, scenario: Scenario) -> None:
        """Each follower's leader, slot and set point from the scenario in effect (a change:
        protocol/scenario/changes.py; a change keeps the roots roots and the followers followers)."""
        robots = scenario.robots
        self.leaders = np.array([self.index[robots[n].leader] for n in self.followers], dtype=int)
        self.slot = np.array([robots[n].setpoint.cartesian for n in self.followers], dtype=np.float64).reshape(-1, 2)
        self.setpoints = np.array([(robots[n].setpoint.l, robots[n].setpoint.eta) for n in self.followers]).reshape(-1, 2)

    def _log_static(self) -> None:
        followers = [self.ids[n] for n in self.followers]
        follower_colours = self.colours[self.followers]
        for entity in self.SERIES:
            quantity = entity.split("/")[1]
            if entity in FLEET_SERIES:
                names, colours = FLEET_SERIES[entity]
                rr.log(entity, rr.SeriesLines(names=list(names), colors=list(colours)), static=True)
            elif entity.endswith("_limits"):
                q = quantity[0]
                rr.log(entity, rr.SeriesLines(names=[f"{q} min", f"{q} max"], colors=[NEUTRAL] * 2, widths=1.0), static=True)
            elif entity.endswith("_setpoint"):
                q = quantity.split("_")[0]
                rr.log(entity, rr.SeriesLines(names=[f"{q}^d {f}" for f in followers], colors=[NEUTRAL] * len(followers),
                                              widths=1.5), static=True)
            elif entity.startswith(("errors/", "formation/")):
                rr.log(entity, rr.SeriesLines(names=[f"robot {f}" for f in followers], colors=follower_colours), static=True)
            else:
                rr.log(entity, rr.SeriesLines(names=[f"robot {r}" for r in self.ids], colors=self.colours), static=True)
        for group in ("map", "frame"):  # up to DISTINCT robots every label in the root's frame; the world's view is wide
            rr.log(f"{group}/robots", rr.Arrows2D.from_fields(labels=list(self.ids), colors=self.colours, radii=0.4 * self.unit,
                                                              show_labels=self.few and group == "frame"), static=True)
            rr.log(f"{group}/bodies", rr.Ellipses2D.from_fields(line_radii=0.35 * self.unit), static=True)
            rr.log(f"{group}/dots", rr.Points2D.from_fields(colors=self.colours, radii=rr.Radius.ui_points(DOT)), static=True)
            rr.log(f"{group}/labels", rr.Points2D.from_fields(radii=rr.Radius.ui_points(0.5), show_labels=True), static=True)
            rr.log(f"{group}/predicted", rr.LineStrips2D.from_fields(colors=self.colours, radii=0.2 * self.unit), static=True)
            rr.log(f"{group}/slots", rr.Points2D.from_fields(colors=follower_colours, radii=0.9 * self.unit), static=True)
        rr.log("map/trail", rr.Points2D.from_fields(colors=self.colours, radii=rr.Radius.ui_points(TRAIL)), static=True)
        obstacles = self.scenario.obstacles
        if obstacles:
            rr.log("map/obstacles", rr.Ellipses2D(centers=[o.center for o in obstacles], half_sizes=[(o.radius, o.radius) for o in obstacles],
                                                  colors=[(90, 90, 90)] * len(obstacles), line_radii=0.5 * self.unit,
                                                  labels=[f"obstacle {m}" for m in range(len(obstacles))]), static=True)
        rr.log("map/edges", rr.LineStrips2D.from_fields(colors=[(90, 90, 90)], radii=0.15 * self.unit), static=True)
        routes = [(n, route_path(r.pose, r.route, obstacles))
                  for n, r in enumerate(self.scenario.robots) if r.route is not None]
        if routes:  # a waypoint root's path (planned round the obstacles, agents/routes.py), thin, in its colour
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
        rr.set_sinks(*self._sinks(path))  # the old file gets its footer (no blueprint: see the module's doc)
        self.parts.append(path)
        self._log_static()
        self.event(f"part {len(self.parts) - 1} of the recording: steps from {k} (the earlier ones in "
                   f"{self.parts[-2].rsplit('/', 1)[-1]})", t=k * self.scenario.dt)
        return path

    def _sinks(self, path: str) -> tuple:
        """The file being written, and the live view's server if the run is served live (a client
        sink: it reconnects to the same server at every part, and what the server serves stays whole)."""
        return (rr.FileSink(path), *([rr.GrpcSink(self.live)] if self.live else []))

    def event(self, text: str, level: str = "INFO", t: float | None = None) -> None:
        """An event at sim time t (default: the newest step added), written with the next batch."""
        self.milestones.events.append((self._last_t if t is None else t, text, level))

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
        modes = [d.mode if d is not None else ("script" if self.is_root[j] else None) for j, d in enumerate(decisions)]
        separation, pairs = self._separation(poses)
        if k < self.scenario.steps:  # the final poses carry no decisions
            self.milestones.step(t, modes, decisions, pairs)
        position_error = np.hypot(errors[:, 0], errors[:, 1])
        cost = self._values(decisions, "cost")
        solve_ms = self._values(decisions, "solve_ms")
        latency = np.array([latency_ms.get(rid, nan) for rid in self.ids], dtype=np.float64)
        labelled, texts = self._labels(position_error)
        frame = self._to_root_frame(poses)
        heading = lambda theta: np.stack([np.cos(theta), np.sin(theta)], axis=1) * RADIUS  # noqa: E731
        scalar = lambda values: np.array(values, dtype=np.float64)  # noqa: E731
        self._rows.append({
            "t": t, "wall_ns": wall_ns, "positions": poses[:, :2].copy(), "headings": heading(poses[:, 2]),
            "follow": np.array([[*-poses[:, :2].mean(axis=0), 0.0]]),  # the world view's origin: the fleet's centre
            "mode_colours": np.array([AVOID_COLOURS.get(getattr(d, "avoid", None)) or MODE_COLOURS.get(m, MODE_COLOURS[None])
                                      for m, d in zip(modes, decisions)], dtype=np.uint8),
            "labels": poses[labelled, :2], "frame_labels": frame(poses[labelled, :2]), "label_texts": texts,
            "label_colours": self.colours[labelled],
            "predicted": predicted[have], "edges": np.stack([leader[:, :2], poses[self.followers, :2]], axis=1), "slots": slots,
            "frame_positions": frame(poses[:, :2]), "frame_headings": heading(poses[:, 2] - poses[self.root, 2]),
            "frame_predicted": frame(predicted[have].reshape(-1, 2)).reshape(-1, self.horizon + 1, 2), "frame_slots": frame(slots),
            "errors/position": position_error, "errors/heading": errors[:, 2],
            "formation/l": self.setpoints[:, 0] - errors[:, 3], "formation/eta": self.setpoints[:, 1] - errors[:, 4],
            "formation/l_setpoint": self.setpoints[:, 0], "formation/eta_setpoint": self.setpoints[:, 1],
            "inputs/v": u[:, 0], "inputs/w": u[:, 1],
            "inputs/v_limits": scalar(self.limits[0] if self.limits else (nan, nan)),
            "inputs/w_limits": scalar(self.limits[1] if self.limits else (nan, nan)),
            "mpc/cost": cost, "mpc/log10_cost": np.log10(np.where(cost > 0, cost, nan)),
            "mpc/solve_ms": solve_ms, "bus/latency_ms": latency,
            "safety/separation": separation, "avoid/clearance": self._values(decisions, "clearance"),
            **self._fleet(modes, u, position_error, np.abs(errors[:, 2]), separation, solve_ms, latency, have, final=k >= self.scenario.steps),
        })
        if len(self._rows) >= BATCH or time.monotonic() - self._flushed_at >= (LIVE_FLUSH_S if self.live else FLUSH_S):
            self.flush()

    @staticmethod
    def _values(decisions: list, name: str) -> np.ndarray:
        """(N,): a Decision field per robot, NaN where there is none."""
        return np.array([math.nan if d is None or getattr(d, name) is None else getattr(d, name) for d in decisions], dtype=np.float64)

    def _labels(self, position_error: np.ndarray) -> tuple[np.ndarray, list[str]]:
        """Beyond DISTINCT robots: the indices and texts of the labels shown at this step (the
        roots, every k-th robot and the WORST followers by position error, with it)."""
        if self.few:  # the roots, for the world's view
            return self._labelled, [self.ids[j] for j in self._labelled]
        finite = np.flatnonzero(np.isfinite(position_error))
        worst = self.followers[finite[np.argsort(position_error[finite])[::-1][:WORST]]]
        error = dict(zip(self.followers, position_error))
        shown = np.union1d(self._labelled, worst)
        return shown, [f"{self.ids[j]}: {error[j]:.1f}" if j in worst else self.ids[j] for j in shown]

    def _fleet(self, modes, u, position_error, heading_error, separation, solve_ms, latency, have, final: bool) -> dict:
        """The fleet/ values of one step (the final poses, which carry no decisions, have no shares)."""
        def median_worst(values: np.ndarray) -> np.ndarray:
            values = values[np.isfinite(values)]
            return np.array([np.median(values), values.max()]) if len(values) else np.full(2, math.nan)

        share = lambda mask, among: float(mask[among].mean()) if among.any() else math.nan  # noqa: E731
        followers = ~self.is_root
        deciding = have & np.isfinite(self._bounds[:, 0])
        width = np.abs(self._bounds[:, [1, 1, 3, 3]] - self._bounds[:, [0, 0, 2, 2]])
        at = np.abs(u[:, [0, 0, 1, 1]] - self._bounds) <= 1e-3 * width
        finite = separation[np.isfinite(separation)]
        if final:
            followers = np.zeros_like(followers)
        return {
            "fleet/position_error": median_worst(position_error), "fleet/heading_error": median_worst(heading_error),
            "fleet/in_terminal_set": np.array([share(np.array([m == "terminal" for m in modes]), followers)]),
            "fleet/at_bound": np.array([share(at[:, b], deciding) for b in range(4)]),
            "fleet/no_decision": np.array([share(~have, followers)]),
            "fleet/closest": np.array([finite.min() if len(finite) else math.nan]),
            "fleet/solve_ms": median_worst(solve_ms), "fleet/latency_ms": median_worst(latency),
        }

    def _separation(self, poses: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int, float]]]:
        """Per robot: the distance to the nearest other robot or obstacle minus their safety
        distance; and the pairs of robots closer than their safety distance, (i, j, gap), i < j."""
        xy = poses[:, :2]
        gap = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1)) - (self._radius[:, None] + self._radius[None, :])
        np.fill_diagonal(gap, np.inf)
        close = np.argwhere(np.triu(gap < 0, 1))
        pairs = [(int(i), int(j), float(gap[i, j])) for i, j in close]
        nearest = gap.min(axis=1) if len(xy) > 1 else np.full(len(xy), np.inf)
        if len(self._obstacles):
            to_obstacles = np.hypot(*(xy[:, None, :] - self._obstacles[None, :, :2]).transpose(2, 0, 1))
            nearest = np.minimum(nearest, (to_obstacles - self._obstacles[None, :, 2] - self._radius[:, None]).min(axis=1))
        return np.where(np.isfinite(nearest), nearest, np.nan), pairs

    def _to_root_frame(self, poses: np.ndarray):
        x0, y0, theta = poses[self.root]
        c, s = math.cos(theta), math.sin(theta)
        rotation = np.array([[c, s], [-s, c]])
        return lambda points: (np.asarray(points) - (x0, y0)) @ rotation.T

    def flush(self) -> None:
        rows, self._rows = self._rows, []
        events, self.milestones.events = self.milestones.events, []
        switches, self.milestones.switches = self.milestones.switches, []
        self._flushed_at = time.monotonic()
        if events:
            rr.send_columns("events", indexes=[rr.TimeColumn("sim_time", duration=[e[0] for e in events])],
                            columns=rr.TextLog.columns(text=[e[1] for e in events], level=[e[2] for e in events]))
        for rid in dict.fromkeys(s[0] for s in switches):
            mine = [s for s in switches if s[0] == rid]
            rr.send_columns(f"modes/{rid}", indexes=[rr.TimeColumn("sim_time", duration=[s[1] for s in mine])],
                            columns=rr.TextLog.columns(text=[s[2] for s in mine], level=[s[3] for s in mine]))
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
            send(f"{group}/dots", rr.Points2D.columns(positions=positions), n)
            labels, n_labels = stacked(f"{prefix}labels")
            if group == "map" or not self.few:  # (up to DISTINCT robots the root's frame labels every arrow)
                send(f"{group}/labels", rr.Points2D.columns(positions=labels, labels=[t for r in rows for t in r["label_texts"]],
                                                            colors=stacked("label_colours")[0]), n_labels)
            strips, n = stacked(f"{prefix}predicted")
            send(f"{group}/predicted", rr.LineStrips2D.columns(strips=strips), n)
            slots, n = stacked(f"{prefix}slots")
            send(f"{group}/slots", rr.Points2D.columns(positions=slots), n)
        follow, n = stacked("follow")
        send("map", rr.Transform3D.columns(translation=follow), n)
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
