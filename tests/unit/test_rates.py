"""Input-rate limits ([limits] dv, dw; not in the paper): kept by the MPC, the terminal law and its
predictions, counted in the summary, and refused in a script that breaks them."""

from __future__ import annotations

import numpy as np
import pytest

from agents.types import InputBounds
from protocol.scenario import ScenarioError, load
from tests.support import reference_run, scenario_path

RATES = ("defaults.limits.dv=3.0", "defaults.limits.dw=0.1")


def test_the_rate_clip_and_the_count_are_exact():
    U = InputBounds(v_min=15.0, v_max=50.0, w_min=-0.3, w_max=0.3, dv=3.0, dw=0.1)
    assert U.rate_clip(np.array([40.0, -0.3]), np.array([30.0, 0.0])).tolist() == [33.0, -0.1]
    assert U.rate_clip(np.array([14.0, 0.0]), np.array([16.0, 0.0])).tolist() == [15.0, 0.0]  # then U
    assert U.rate_clip(np.array([40.0, -0.3]), None).tolist() == [40.0, -0.3]  # nothing before: U only
    assert U.rate_violations([[30.0, 0.0], [33.0, 0.1], [36.5, 0.1], [36.5, -0.05]]) == 2
    assert InputBounds(15.0, 50.0, -0.3, 0.3).rate_violations([[30.0, 0.0], [50.0, 0.3]]) is None


def test_with_rate_limits_no_robot_of_the_chain_exceeds_them_and_they_bind():
    _, record, summary = reference_run("paper-c-chain5", RATES)
    _, free, _ = reference_run("paper-c-chain5")
    limits = InputBounds(v_min=15.0, v_max=50.0, w_min=-0.3, w_max=0.3, dv=3.0, dw=0.1)
    for rid, robot in summary["robots"].items():
        assert robot["input_rate_violations"] == 0, rid
        assert robot["input_bound_violations"] == 0, rid
    assert sum(limits.rate_violations(free.inputs[:, j]) for j in range(5)) > 10  # the same chain without them
    changes = np.abs(np.diff(record.inputs, axis=0))
    assert np.isclose(changes[:, :, 1], 0.1).sum() > 5  # the limit is reached, so the test is not vacuous
    for rid, robot in summary["robots"].items():
        if robot["leader"] is not None:
            assert robot["smoothness"]["w_jumps"] == 0, rid


def test_a_script_that_breaks_the_rate_limits_is_refused_naming_its_segment():
    with pytest.raises(ScenarioError, match=r"^robots\.1\.script\[1\]: .*limits\.dv / limits\.dw"):
        load(scenario_path("paper-c-chain5"), ["defaults.limits.dw=0.05"])  # the script turns by 0.1 at once


def test_an_infinite_limit_is_no_limit_bit_for_bit():
    """--set defaults.limits.dw=inf gives back the chain without a rate limit (the paper's), the
    same commands as a scenario file without the key."""
    from launch.analysis.runner import run_in_process
    from launch.analysis.summary import cmd_sha256
    from protocol.scenario import load_raw, parse

    raw = load_raw(scenario_path("paper-c-chain5"), ["scenario.duration=6.0"])
    del raw["defaults"]["limits"]["dw"]
    without = parse(raw)
    infinite = load(scenario_path("paper-c-chain5"), ["scenario.duration=6.0", "defaults.limits.dw=inf"])
    limited = load(scenario_path("paper-c-chain5"), ["scenario.duration=6.0"])
    assert infinite.robot("2").limits == without.robot("2").limits and limited.robot("2").limits.dw == 0.15
    runs = [run_in_process(s) for s in (without, infinite, limited)]
    hashes = [[cmd_sha256(r.inputs[:, j]) for j in range(5)] for r in runs]
    assert hashes[0] == hashes[1] and hashes[0] != hashes[2]
