"""`fleet figures RUN_DIR`: the paper's kind of figures from a run directory, as PNG and PDF.

    trajectories   every robot's path, with its outline (a triangle pointing along its heading)
                   at a few instants, in the world frame, equal axes
    errors         per follower: position error |(dx, dy)| of (3) and heading error dtheta
    inputs         per robot: v and w against the bounds of U

From the run's trace.npz (every pose, input and mode, written by `fleet run`) and run.json
(the scenario and overrides the run used). Colours per robot as in the recording
(world/recording/palette.py). The paper gives no units: axes carry none but radians.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from agents.geometry import formation_errors
from launch.analysis.smoothness import jump_steps
from protocol.scenario import ScenarioError, load
from protocol.scenario.changes import in_effect
from world.recording.palette import robot_colours

INSTANTS = 5  # outlines drawn at this many evenly spaced steps
OUTLINE = 0.012  # outline length, as a share of the paths' extent (robots stay visible on long paths)


def load_run(run_dir: Path):
    """(scenario, trace) of a run directory; raises ScenarioError naming what is missing."""
    try:
        info = json.loads((run_dir / "run.json").read_text())
        trace = np.load(run_dir / "trace.npz")
    except FileNotFoundError as error:
        raise ScenarioError(str(run_dir), f"not a run directory ({Path(error.filename).name} missing)") from None
    return load(info["scenario_path"], info.get("overrides", [])), trace


def _outline(ax, pose, colour, size: float) -> None:
    x, y, theta = pose
    c, s = np.cos(theta), np.sin(theta)
    body = np.array([[size, 0.0], [-0.6 * size, 0.45 * size], [-0.6 * size, -0.45 * size], [size, 0.0]])
    points = body @ np.array([[c, s], [-s, c]]) + (x, y)
    ax.fill(points[:, 0], points[:, 1], color=colour, alpha=0.85, linewidth=0.6, edgecolor="black")


def write_figures(run_dir: Path, out: Path | None = None) -> list[Path]:
    """trajectories, errors and inputs (.png and .pdf) of a run directory into `out` (default: it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenario, trace = load_run(run_dir)
    out = out or run_dir
    out.mkdir(parents=True, exist_ok=True)
    ids = [str(x) for x in trace["robot_ids"]]
    run = {"scenario": scenario, "ids": ids, "poses": trace["poses"], "inputs": trace["inputs"],
           "t": np.arange(trace["inputs"].shape[0] + 1) * scenario.dt, "colours": robot_colours(scenario) / 255.0,
           "epochs": _epochs(run_dir, scenario)}
    written = []
    for name, draw in (("trajectories", _trajectories), ("errors", _errors), ("inputs", _inputs)):
        figure = draw(plt, **run)
        figure.tight_layout()
        for ext in ("png", "pdf"):
            path = out / f"{name}.{ext}"
            figure.savefig(path, dpi=130)
            written.append(path)
        plt.close(figure)
    return written


def _epochs(run_dir: Path, scenario) -> list:
    """(first step, scenario in effect) over the run: the run's changes, from its summary (none without one)."""
    from protocol.scenario.changes import Change, epochs

    try:
        rows = json.loads((run_dir / "summary.json").read_text()).get("changes") or []
    except (OSError, ValueError):
        rows = []
    return epochs(scenario, [Change(at=r["step"], robots=r["robots"], kind=r["kind"], origin=r["origin"], note=r["note"]) for r in rows])


def _two_panels(plt, scenario, ylabels, title):
    """Two stacked plots over t, their grid, labels and title; the legend goes on the first."""
    figure, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for ax, label in zip(axes, ylabels):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("t")
    axes[0].set_title(f"{scenario.name}: {title}")
    return figure, axes


def _trajectories(plt, *, scenario, ids, poses, inputs, t, colours, epochs):
    K, dt = inputs.shape[0], scenario.dt
    figure, ax = plt.subplots(figsize=(9, 6))
    extent = float(np.ptp(poses[:, :, :2].reshape(-1, 2), axis=0).max())
    smallest = 2.0 / 3.0 * float(np.median([r.safety_radius for r in scenario.robots]))  # 2 in the paper's units
    for n, rid in enumerate(ids):
        ax.plot(poses[:, n, 0], poses[:, n, 1], color=colours[n], linewidth=1.0, label=f"robot {rid}")
        for k in np.linspace(0, K, INSTANTS).astype(int):
            _outline(ax, poses[k, n], colours[n], max(OUTLINE * extent, smallest))
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(f"{scenario.name}: paths, robots at t = " + ", ".join(f"{k * dt:g}" for k in np.linspace(0, K, INSTANTS).astype(int)))
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    return figure


def _errors(plt, *, scenario, ids, poses, inputs, t, colours, epochs):
    """Each follower's errors against the leader and set point in effect at each step (with
    changes: a dotted line at each change's step; nan where the robot follows nobody)."""
    figure, axes = _two_panels(plt, scenario, ("position error |(dx, dy)|", "heading error dtheta (rad)"), "formation errors")
    for n, rid in enumerate(ids):
        errors = []
        for k in range(len(t)):
            robot = in_effect(epochs, k).robot(rid)
            errors.append({"dx": np.nan, "dy": np.nan, "dtheta": np.nan} if robot.leader is None else
                          formation_errors(poses[k, ids.index(robot.leader)], poses[k, n], robot.setpoint.cartesian, robot.setpoint.polar))
        if all(np.isnan(e["dx"]) for e in errors):
            continue
        axes[0].plot(t, [np.hypot(e["dx"], e["dy"]) for e in errors], color=colours[n], label=f"robot {rid}")
        axes[1].plot(t, [e["dtheta"] for e in errors], color=colours[n])
    for start, _ in epochs[1:]:
        for ax in axes:
            ax.axvline(start * scenario.dt, color="grey", linestyle=":", linewidth=1.0)
    axes[0].set_yscale("symlog", linthresh=1e-2)
    axes[0].legend(fontsize=8, ncol=2)
    return figure


def _inputs(plt, *, scenario, ids, poses, inputs, t, colours, epochs):
    figure, axes = _two_panels(plt, scenario, ("v (dashed: U)", "w (rad per time unit; x: a jump)"), "inputs against U")
    for n, rid in enumerate(ids):
        axes[0].plot(t[:-1], inputs[:, n, 0], color=colours[n], label=f"robot {rid}", linewidth=1.0)
        axes[1].plot(t[:-1], inputs[:, n, 1], color=colours[n], linewidth=1.0)
        jumps = jump_steps(inputs[:, n, 1], scenario.robot(rid).limits)  # more than half of U's width in one step
        axes[1].plot(t[jumps], inputs[jumps, n, 1], linestyle="none", marker="x", markersize=5, color=colours[n])
    limited = [r.limits for r in scenario.robots if r.limits is not None]
    if limited:
        b = limited[0]
        for ax, (low, high) in zip(axes, ((b.v_min, b.v_max), (b.w_min, b.w_max))):
            for bound in (low, high):
                ax.axhline(bound, color="black", linestyle="--", linewidth=0.8)
    axes[0].legend(fontsize=8, ncol=3)
    return figure
