"""Shared helpers: scenario paths and cached reference runs (each scenario is run once per session)."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest

from launch.runner import run_in_process
from launch.scenario import load, parse
from launch.summary import build_summary

SCENARIOS = Path(__file__).resolve().parent.parent / "launch" / "scenarios"


def scenario_path(name: str) -> Path:
    return SCENARIOS / f"{name}.toml"


@functools.lru_cache(maxsize=None)
def reference_run(name: str, overrides: tuple[str, ...] = ()):
    """(scenario, record, summary) of the in-process reference run of a shipped scenario."""
    scenario = load(scenario_path(name), list(overrides))
    record = run_in_process(scenario)
    return scenario, record, build_summary(scenario, record, mode="in-process")


def two_robot_raw(*, follower: dict, script=((20.0, 0.0, 30.0),), dt=0.05, duration=30.0, defaults=None) -> dict:
    """Raw scenario tables for a scripted leader "i" at the origin and one follower "j"."""
    return {
        "scenario": {"name": "test", "dt": dt, "duration": duration},
        "defaults": defaults or {},
        "robots": [
            {"id": "i", "pose": [0.0, 0.0, 0.0], "controller": "script", "script": [list(s) for s in script]},
            {"id": "j", "leader": "i", **follower},
        ],
    }


@pytest.fixture
def run_raw():
    def run(raw: dict):
        scenario = parse(raw)
        record = run_in_process(scenario)
        return scenario, record, build_summary(scenario, record, mode="in-process")

    return run


@pytest.fixture(scope="session")
def chain_run(tmp_path_factory):
    """paper-c-chain5 through `fleet run` in lockstep, once for every test that reads its run directory."""
    from fleet_helpers import run_fleet

    run_dir = tmp_path_factory.mktemp("chain")
    result = run_fleet(run_dir, "paper-c-chain5")
    assert result.returncode == 0, result.stderr[-3000:]
    return run_dir
