"""Collision avoidance through `fleet run`: lockstep bit-identical to the in-process run (the same
avoidance counts, each agent subscribed only to robots it gives way to), real time with no pair
too close, and the separation the summary and the recording report (tests/unit/test_avoidance.py
has the in-process runs and the constraints)."""

from __future__ import annotations

import numpy as np
import pytest

from launch.local.supervisor import free_port
from protocol.scenario import load
from tests.fleet.support import read_events, read_recording, run_fleet
from tests.support import assert_bit_identical, reference_run, scenario_path, summary_of

SCENARIOS = ("crossing-formations", "obstacle-field", "wedge7-scattered")
OFF = "defaults.safety.avoid=false"


@pytest.mark.parametrize("name", SCENARIOS)
def test_with_avoidance_lockstep_over_zenoh_is_bit_identical_to_in_process(name, tmp_path):
    result = run_fleet(tmp_path, name)
    assert result.returncode == 0, result.stderr[-3000:]
    _, _, reference = reference_run(name)
    summary = summary_of(tmp_path)
    assert_bit_identical(summary, reference)
    for rid, robot in summary["robots"].items():
        assert robot["avoidance"] == reference["robots"][rid]["avoidance"], rid
    assert summary["unsafe_pairs"] == []
    scenario = load(scenario_path(name))
    watched = {}
    for robot in scenario.robots:  # each agent subscribed only to robots it gives way to (beside its leader)
        if robot.avoid is None:
            continue
        line = next(t for t in (tmp_path / f"agent-{robot.id}.log").read_text().splitlines() if "avoidance: subscribed" in t)
        watched[robot.id] = set(filter(None, line.split("subscribed to the decisions of [")[1].split("]")[0].split(", ")))
        assert watched[robot.id] <= set(scenario.gives_way_to(robot.id)) - {robot.leader}, (robot.id, watched[robot.id])
    assert any(watched.values())  # and some did
    if name == "crossing-formations":  # the recording: who gave way, and the separation plot
        frame = read_recording(tmp_path / "run.rrd", free_port())
        events = read_events(tmp_path / "run.rrd")
        assert any(e.startswith("robot b1 gives way (near") and "a1" in e for e in events), events[:20]
        separation = np.concatenate([np.asarray(row.tolist(), dtype=float) for row in frame["/safety/separation:Scalars:scalars"].dropna()])
        assert np.nanmin(separation) >= 0.0 and np.isfinite(separation).any()


@pytest.mark.parametrize("name", SCENARIOS)
def test_with_avoidance_in_real_time_no_pair_comes_closer(name, tmp_path):
    # wedge7-scattered's encounters are those of forming up (in process: avoidance acts up to step 10, 2 s): its first 15 s;
    # obstacle-field's, passing the obstacles (in process every robot's closest approach to each is by step 103): its first 22 s
    short = {"wedge7-scattered": ("--set", "scenario.duration=15.0"), "obstacle-field": ("--set", "scenario.duration=22.0")}.get(name, ())
    result = run_fleet(tmp_path, name, "--mode", "realtime", "--rtf", "2", *short)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = summary_of(tmp_path)
    assert summary["complete"] and summary["outcome"] == "done"
    assert summary["unsafe_pairs"] == [], summary["unsafe_pairs"]


def test_the_crossing_distributed_in_lockstep_reports_the_same_unsafe_pairs_and_draws_the_rings(tmp_path):
    wider = "robots.b2.safety.radius=4.5"  # one robot's larger circle: its pairs keep 7.5 apart, and its ring is drawn so
    result = run_fleet(tmp_path, "crossing-formations", "--set", wider, "--set", OFF)
    assert result.returncode == 0, result.stderr[-3000:]
    _, _, reference = reference_run("crossing-formations", (wider, OFF))
    summary = summary_of(tmp_path)
    assert summary["unsafe_pairs"] == reference["unsafe_pairs"] and summary["unsafe_pairs"]
    b2 = next(p for p in summary["unsafe_pairs"] if "robot b2" in p["between"])
    assert b2["safety_distance"] == 7.5
    assert "closer than the safety distance:" in result.stdout
    frame = read_recording(tmp_path / "run.rrd", free_port())
    sizes = [np.asarray(row.tolist(), dtype=float) for row in frame["/map/bodies:Ellipses2D:half_sizes"].dropna()]
    assert sizes and all(np.allclose(row[:, 0], [3.0, 3.0, 3.0, 3.0, 4.5, 3.0]) for row in sizes)


@pytest.mark.parametrize("angle, offset, first_plans", [(180.0, 2.0, "estimated"), (115.0, 0.0, None)])
def test_head_on_and_obtuse_encounters_keep_every_pair_apart_in_lockstep_bit_identical_to_in_process(tmp_path, angle, offset, first_plans):
    """crossing-formations turned head-on (fleet encounters' geometry, 2 apart across the course),
    with the first plans estimated from the scenario ([safety] first_plans = "estimated": the agents
    predict the waypoint roots and the followers at step 0 as the in-process run does), and turned
    to 115 degrees at the shipped settings: no pair under the safety distance, and the same run
    over Zenoh as in one process."""
    from launch.analysis.encounters import encounter
    from protocol.scenario import dumps, load_raw, parse
    from tests.support import run_summarised

    tables = encounter(load_raw(scenario_path("crossing-formations")), angle=angle, offset=offset)
    if first_plans is not None:
        tables["defaults"]["safety"]["first_plans"] = first_plans
    path = tmp_path / "encounter.toml"
    path.write_text(dumps(tables))
    _, _, reference = run_summarised(parse(tables))
    assert reference["unsafe_pairs"] == []
    result = run_fleet(tmp_path / "run", str(path))
    assert result.returncode == 0, result.stderr[-3000:]
    summary = summary_of(tmp_path / "run")
    assert_bit_identical(summary, reference)
    assert summary["unsafe_pairs"] == []
