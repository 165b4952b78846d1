"""How a run's recording is laid out in Rerun's viewer: the maps, the events, the plots.

Left, the two maps over the events: the formation in the root's frame (where the slots stand
still), and the world following the fleet (its origin at the robots' mean position at the time
cursor: `map` is translated by minus that at every step; framed on where the robots are around
it over the whole run, nominally), so the whole fleet is in view at every time. Right, plots in tabs: "fleet" (the fleet at a glance: median and worst, shares of
robots), "errors" and "control" (one line per robot). The first tab shown is "errors" for up
to DISTINCT robots and "fleet" beyond, where 63 lines per plot cannot be told apart. Plots go
in rows of two (a last row of one spans the width): no empty cells, and each plot wide enough
for its time axis' labels.
"""

from __future__ import annotations

import math

import numpy as np
import rerun.blueprint as rrb
from rerun.blueprint.components import TextLogColumn

from agents.script import ScriptController
from agents.waypoints import VirtualTarget
from protocol.scenario import Scenario
from protocol.scenario.model import SAFETY_RADIUS
from world.model import step_poses
from world.recording.palette import DISTINCT

# (title, entities): short titles with units where the paper has them (angles in rad, times in
# ms; its lengths and times have none)
FLEET_PLOTS = (
    ("position error: median, worst", ("fleet/position_error",)),
    ("heading error (rad): median, worst", ("fleet/heading_error",)),
    ("share of followers in X_f", ("fleet/in_terminal_set",)),
    ("share of robots at a bound of U", ("fleet/at_bound",)),
    ("share of robots without a decision", ("fleet/no_decision",)),
    ("closest separation - safety", ("fleet/closest",)),
    ("solve time (ms): median, worst", ("fleet/solve_ms",)),
    ("command latency (ms): median, worst", ("fleet/latency_ms",)),
)
ERROR_PLOTS = (
    ("position error |(dx, dy)|", ("errors/position",)),
    ("heading error (rad)", ("errors/heading",)),
    ("l and l^d", ("formation/l", "formation/l_setpoint")),
    ("eta and eta^d (rad)", ("formation/eta", "formation/eta_setpoint")),
    ("separation - safety (< 0: too close)", ("safety/separation",)),
)
CONTROL_PLOTS = (
    ("v and U", ("inputs/v", "inputs/v_limits")),
    ("w and U (rad per time unit)", ("inputs/w", "inputs/w_limits")),
    ("log10 J*", ("mpc/log10_cost",)),
    ("solve time (ms)", ("mpc/solve_ms",)),
    ("command latency (ms)", ("bus/latency_ms",)),
)
AVOID_PLOT = ("predicted clearance of the plan", ("avoid/clearance",))  # in "errors", when a robot avoids
LEGEND_PLOT = "v and U"  # the legend goes on a plot that has every robot, the root included
MARGIN = 25.0  # around what a view frames, in the paper's units (scaled with the safety radius)


def _bounds(points: np.ndarray, margin: float) -> rrb.VisualBounds2D:
    """Bounds holding the points with a margin (at least 4% of their extent)."""
    low, high = points.min(axis=0), points.max(axis=0)
    margin = max(margin, 0.04 * float((high - low).max()))
    low, high = low - margin, high + margin
    return rrb.VisualBounds2D(x_range=[float(low[0]), float(high[0])], y_range=[float(low[1]), float(high[1])])


def nominal_slots(scenario: Scenario) -> np.ndarray:
    """(N, 2): each robot's position on the nominal start (Scenario.slot_poses)."""
    slots = scenario.slot_poses()
    return np.array([slots[r.id][:2] for r in scenario.robots])


def root_poses(scenario: Scenario, root: str, steps: np.ndarray) -> np.ndarray:
    """(M, 3): a root's poses at the given steps, as far as the scenario says: its script's inputs
    integrated, or a waypoint root on its route at the route's speed."""
    robot = scenario.robot(root)
    if robot.route is not None:
        target = VirtualTarget(robot.pose, robot.route, scenario.dt)
        poses = []
        for k in steps:
            target.s = min(robot.route.speed * k * scenario.dt, target.total)
            poses.append(target.pose() if k > 0 else np.array(robot.pose, dtype=np.float64))
        return np.array(poses)
    script = ScriptController(robot.script, dt=scenario.dt, horizon=1)
    pose, poses = np.array([robot.pose], dtype=np.float64), {}
    wanted = set(int(k) for k in steps)
    for k in range(int(steps.max()) + 1):
        if k in wanted:
            poses[k] = pose[0].copy()
        pose = step_poses(pose, script.input_at(k)[None, :], scenario.dt)
    return np.array([poses[int(k)] for k in steps])


def nominal_positions(scenario: Scenario, samples: int = 100) -> np.ndarray:
    """(M, N, 2): every robot's nominal position at M instants of the run: each formation's
    nominal slots carried along its root's path (the first instant: the actual starts)."""
    slots = nominal_slots(scenario)
    steps = np.unique(np.linspace(0, scenario.steps, samples + 1).round().astype(int))
    out = np.empty((len(steps), len(slots), 2))
    for root in scenario.graph.roots:
        members = [n for n, r in enumerate(scenario.robots) if scenario.root_of(r.id) == root]
        x0, y0, theta0 = scenario.robot(root).pose
        c, s = math.cos(theta0), math.sin(theta0)
        offsets = (slots[members] - (x0, y0)) @ np.array([[c, -s], [s, c]])  # in the root's frame at the start
        for m, (x, y, theta) in enumerate(root_poses(scenario, root, steps)):
            c, s = math.cos(theta), math.sin(theta)
            out[m, members] = offsets @ np.array([[c, s], [-s, c]]) + (x, y)
    out[0] = [r.pose[:2] for r in scenario.robots]
    return out


def follow_extent(scenario: Scenario) -> np.ndarray:
    """(P, 2): where the robots are relative to the fleet's centre (the mean of their positions,
    the origin of the world view, which follows it) at any instant of the run, nominally."""
    positions = nominal_positions(scenario)
    return (positions - positions.mean(axis=1, keepdims=True)).reshape(-1, 2)


def _rows(views: list, name: str) -> rrb.Vertical:
    """Views in rows of two; an odd last one spans its row."""
    return rrb.Vertical(*[rrb.Horizontal(*views[n:n + 2]) for n in range(0, len(views), 2)], name=name)


def _plot(name: str, entities: tuple[str, ...], legend: bool = False) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(origin="/", contents=[f"/{e}" for e in entities], name=name,
                              plot_legend=rrb.PlotLegend("RightTop", visible=legend))


def blueprint(scenario: Scenario) -> rrb.Blueprint:
    """Opens on sim_time; see the module's doc."""
    trail = rrb.VisibleTimeRanges([rrb.VisibleTimeRange("sim_time", start=rrb.TimeRangeBoundary.infinite(),
                                                        end=rrb.TimeRangeBoundary.cursor_relative())])
    slots = nominal_slots(scenario)
    root = slots[scenario.robots.index(scenario.robot(scenario.graph.roots[0]))]
    unit = float(np.median([r.safety_radius for r in scenario.robots])) / SAFETY_RADIUS  # the margins: the paper's units
    few = len(scenario.robots) <= DISTINCT
    errors = ERROR_PLOTS + ((AVOID_PLOT,) if any(r.avoid for r in scenario.robots) else ())
    control = [_plot(name, entities, legend=few and name == LEGEND_PLOT) for name, entities in CONTROL_PLOTS]
    control.append(rrb.TextLogView(origin="/modes", name="mode switches per robot"))
    plots = rrb.Tabs(_rows([_plot(name, entities, legend=True) for name, entities in FLEET_PLOTS], "fleet"),
                     _rows([_plot(name, entities) for name, entities in errors], "errors"),
                     _rows(control, "control"), active_tab=1 if few else 0)
    events = rrb.TextLogView(origin="/events", name="events", columns=rrb.archetypes.TextLogColumns(
        text_log_columns=[TextLogColumn("LogLevel"), TextLogColumn("Body"), TextLogColumn("EntityPath", visible=False)]))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Horizontal(
                    rrb.Spatial2DView(origin="/frame", name="formation in the root's frame",
                                      visual_bounds=_bounds(slots - root, MARGIN * unit)),
                    rrb.Spatial2DView(origin="/", contents="/map/**", name="world, following the fleet", overrides={"map/trail": trail},
                                      visual_bounds=_bounds(follow_extent(scenario), MARGIN * unit)),
                ),
                events, row_shares=[3, 2]),
            plots,
            column_shares=[1, 1],
        ),
        rrb.TimePanel(timeline="sim_time", state="collapsed"),
        collapse_panels=True,
    )
