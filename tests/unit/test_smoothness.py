"""The measures of drivable inputs and of string stability (launch/analysis/smoothness.py): exact on
made-up inputs, and defined as their docstring says on a run."""

from __future__ import annotations

import numpy as np
import pytest

from agents.geometry import cartesian_error
from agents.types import InputBounds
from launch.analysis.montecarlo import format_table, run_trial, table
from launch.analysis.smoothness import first_manoeuvre, input_measures, jump_steps, string_gains
from launch.analysis.summary import format_summary
from protocol.scenario import load_raw
from tests.support import reference_run, scenario_path

U = InputBounds(v_min=15.0, v_max=50.0, w_min=-0.3, w_max=0.3)  # width 0.6 in w: a jump is more than 0.3


def test_the_input_measures_are_exact_on_made_up_inputs():
    w = [0.0, 0.3, -0.3, -0.3, 0.1]  # changes 0.3 (not more than half the width), 0.6, 0, 0.4
    v = [20.0, 22.0, 21.0, 21.0, 25.0]
    inputs = np.column_stack([v, w])
    modes = ["mpc", "mpc", "terminal", "terminal", "mpc"]
    m = input_measures(inputs, modes, U, dt=0.2)
    assert jump_steps(np.array(w), U).tolist() == [2, 4]
    assert m["w_jumps"] == 2 and m["w_jumps_terminal"] == 1
    assert m["w_sign_changes"] == 2  # 0.3 -> -0.3 and -0.3 -> 0.1; 0 -> 0.3 is no change of sign
    assert m["tv_w_per_time"] == pytest.approx((0.3 + 0.6 + 0.0 + 0.4) / (5 * 0.2), rel=1e-12)
    assert m["tv_v_per_time"] == pytest.approx((2.0 + 1.0 + 0.0 + 4.0) / (5 * 0.2), rel=1e-12)
    unbounded = input_measures(inputs, modes, None, dt=0.2)
    assert unbounded["w_jumps"] is None and unbounded["w_jumps_terminal"] is None and unbounded["w_sign_changes"] == 2


def test_the_string_gain_is_each_followers_peak_error_after_the_roots_first_turn_over_the_first_followers():
    scenario, record, summary = reference_run("paper-c-chain5")
    start = first_manoeuvre(scenario, "1")
    assert start == 50  # the script's first turn begins at t = 10 (dt = 0.2)
    gains = string_gains(scenario, record.poses, record.robot_ids)
    ids = record.robot_ids

    def peak(rid):
        robot = scenario.robot(rid)
        i, j = ids.index(robot.leader), ids.index(rid)
        return max(np.hypot(*cartesian_error(record.poses[k, i], record.poses[k, j], robot.setpoint.cartesian)[:2])
                   for k in range(start, record.steps + 1))

    for rid in ("2", "3", "4", "5"):
        assert gains[rid]["peak_error"] == pytest.approx(peak(rid), rel=1e-12)
        assert gains[rid]["string_gain"] == pytest.approx(peak(rid) / peak("2"), rel=1e-12)
    assert gains["2"]["string_gain"] == 1.0
    worst = max(("3", "4", "5"), key=lambda r: gains[r]["string_gain"])
    assert summary["string_gain"] == {"max": gains[worst]["string_gain"], "robot": worst}
    assert summary["robots"]["3"]["string"] == gains["3"] and "smoothness" in summary["robots"]["3"]
    table_text = format_summary(summary)
    assert "w jumps/TV" in table_text and f"max {gains[worst]['string_gain']:.2f} (robot {worst})" in table_text


def test_a_run_stopped_before_the_first_manoeuvre_has_no_string_gain_and_still_a_summary():
    scenario, record, _ = reference_run("paper-c-chain5")
    short = string_gains(scenario, record.poses[:40], record.robot_ids)  # stopped at step 39, the turn is at 50
    assert all(g["peak_error"] is None and g["string_gain"] is None and g["from_step"] == 50 for g in short.values())
    stopped = input_measures(record.inputs[:1, 1], ["mpc"], U, dt=0.2)  # one step: nothing to vary yet
    assert stopped["w_jumps"] == 0 and stopped["tv_w_per_time"] == 0.0


def test_no_string_gain_behind_a_root_that_is_not_scripted():
    scenario, record, summary = reference_run("obstacle-field")  # a waypoint root
    assert summary["string_gain"] is None
    assert all(r["string"]["string_gain"] is None for r in summary["robots"].values() if "string" in r)


def test_a_script_that_never_changes_has_no_manoeuvre():
    scenario, _, summary = reference_run("paper-b-reverse-robust")  # one segment, the leader backing at -17.5
    assert first_manoeuvre(scenario, "i") is None
    assert summary["string_gain"] is None and summary["robots"]["j"]["string"]["string_gain"] is None


def test_fleet_montecarlo_reports_the_measures_per_follower():
    raw = load_raw(scenario_path("paper-c-chain5"), ["scenario.duration=20.0"])
    rows = table([{"trial": 0, "robots": run_trial(raw)}])
    by_robot = {r["robot"]: r for r in rows}
    for key in ("tv_v_per_time", "tv_w_per_time", "w_jumps", "w_sign_changes", "string_gain"):
        assert by_robot["3"][key] is not None and set(by_robot["3"][key]) == {"median", "max"}, key
    assert by_robot["2"]["string_gain"] == {"median": 1.0, "max": 1.0}
    assert "string gain" in format_table(rows).splitlines()[0]
