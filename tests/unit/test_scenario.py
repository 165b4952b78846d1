"""Scenario files: strict loading, overrides, `fleet check` and `fleet run --in-process`."""

import copy
import json
import tomllib

import pytest

from launch.cli import main
from protocol.scenario import ScenarioError, dumps, load, parse
from tests.support import SCENARIOS, scenario_path

SHIPPED = sorted(p.stem for p in SCENARIOS.glob("*.toml"))


def test_the_paper_scenarios_are_shipped():
    assert set(SHIPPED) >= {"paper-a-track-stop-reverse", "paper-b-reverse-robust", "paper-b-reverse-sbc", "paper-c-chain5"}


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenario_checks_and_runs_briefly(name, tmp_path, capsys):
    assert main(["check", str(scenario_path(name))]) == 0
    out = tmp_path / "s.json"
    assert main(["run", str(scenario_path(name)), "--in-process", "--quiet", "--set", "scenario.duration=2.0", "--summary", str(out)]) == 0
    summary = json.loads(out.read_text())
    assert summary["scenario"] == name and summary["mode"] == "in-process"
    assert summary["sim_time"] == pytest.approx(2.0)
    assert "robot" in capsys.readouterr().out  # the human-readable table


def test_summary_schema(tmp_path):
    out = tmp_path / "s.json"
    assert main(["run", str(scenario_path("paper-c-chain5")), "--in-process", "--quiet", "--set", "scenario.duration=3.0", "--summary", str(out)]) == 0
    summary = json.loads(out.read_text())
    assert {"scenario", "mode", "dt", "steps", "sim_time", "wall_time", "robots"} <= summary.keys()
    keys = {"leader", "controller", "final_pose", "final_error", "segment_end_errors", "first_terminal_step",
            "mode_steps", "input_bound_violations", "lyapunov_violations", "solve_ms", "cmd_sha256"}
    for rid, robot in summary["robots"].items():
        assert keys <= robot.keys(), rid
        assert len(robot["final_pose"]) == 3 and len(robot["cmd_sha256"]) == 64
    assert summary["robots"]["1"]["leader"] is None and summary["robots"]["1"]["final_error"] is None
    assert set(summary["robots"]["2"]["final_error"]) == {"dx", "dy", "dtheta", "l", "eta"}
    assert set(summary["robots"]["2"]["solve_ms"]) == {"median", "p99", "max"}


def test_runs_are_deterministic():
    from launch.analysis.runner import run_in_process
    from launch.analysis.summary import cmd_sha256

    scenario = load(scenario_path("paper-c-chain5"), ["scenario.duration=4.0"])
    a, b = run_in_process(scenario), run_in_process(scenario)
    assert [cmd_sha256(a.inputs[:, n]) for n in range(5)] == [cmd_sha256(b.inputs[:, n]) for n in range(5)]


def _raw(name="paper-c-chain5"):
    return tomllib.loads(scenario_path(name).read_text())


def _robot(raw, rid):
    return next(r for r in raw["robots"] if r["id"] == rid)


BAD = {
    "unknown top-level key": (lambda r: r.update(extra=1), "extra"),
    "unknown robot key": (lambda r: _robot(r, "2").update(colour="red"), "robots.2.colour"),
    "unknown mpc key": (lambda r: r["defaults"]["mpc"].update(horizon=6), "defaults.mpc.horizon"),
    "wrong type": (lambda r: r["scenario"].update(dt="fast"), "scenario.dt"),
    "bool for a number": (lambda r: r["defaults"]["mpc"].update(H=True), "defaults.mpc.H"),
    "dt <= 0": (lambda r: r["scenario"].update(dt=0.0), "scenario.dt"),
    "negative duration": (lambda r: r["scenario"].update(duration=-1.0), "scenario.duration"),
    "H < 1": (lambda r: r["defaults"]["mpc"].update(H=0), "defaults.mpc.H"),
    "Q not positive": (lambda r: r["defaults"]["mpc"].update(Q=[1.0, 0.0, 1.0]), "defaults.mpc.Q"),
    "bounds reversed": (lambda r: r["defaults"]["limits"].update(v=[50.0, 15.0]), "defaults.limits.v"),
    "cycle": (lambda r: (_robot(r, "1").update(controller="dual-mode", leader="5", setpoint=[-20.0, 0.0]), _robot(r, "1").pop("script")), "robots"),
    "two leaders": (lambda r: r["robots"].append({**copy.deepcopy(_robot(r, "3")), "leader": "1"}), "robots"),
    "id not a key chunk": (lambda r: _robot(r, "5").update(id="5/x"), "robots[4].id"),
    "duplicate id": (lambda r: r["robots"].append(copy.deepcopy(_robot(r, "5"))), "robots"),
    "unknown leader": (lambda r: _robot(r, "3").update(leader="9"), "robots"),
    "setpoint ahead": (lambda r: _robot(r, "2").update(setpoint=[5.0, 0.0]), "robots.2.setpoint"),
    "eta out of range": (lambda r: (_robot(r, "2").pop("setpoint"), _robot(r, "2").update(polar_setpoint=[20.0, 0.5])), "robots.2.polar_setpoint"),
    "l not positive": (lambda r: (_robot(r, "2").pop("setpoint"), _robot(r, "2").update(polar_setpoint=[0.0, 3.14])), "robots.2.polar_setpoint"),
    "missing pose": (lambda r: _robot(r, "4").pop("pose"), "robots.4.pose"),
    "pose too short": (lambda r: _robot(r, "4").update(pose=[0.0, 0.0]), "robots.4.pose"),
    "unknown controller": (lambda r: _robot(r, "4").update(controller="pid"), "robots.4.controller"),
    "unknown terminal law": (lambda r: r["defaults"]["mpc"].update(terminal="lqr"), "defaults.mpc.terminal"),
    "drop not a probability": (lambda r: r.update(faults={"links": {"plan": {"drop": 1.5}}}), "faults.links.plan.drop"),
    "unknown key family": (lambda r: r.update(faults={"links": {"plans": {"drop": 0.1}}}), "faults.links.plans"),
    "unknown restart policy": (lambda r: r.update(supervision={"restart": "always"}), "supervision.restart"),
    "script outside U": (lambda r: _robot(r, "1").update(script=[[60.0, 0.0, 5.0]]), "robots.1.script[0]"),
    "safety radius <= 0": (lambda r: _robot(r, "3").update(safety={"radius": 0.0}), "robots.3.safety.radius"),
    "unknown safety key": (lambda r: r["defaults"].update(safety={"sensing": 5.0}), "defaults.safety.sensing"),
    "avoid not a boolean": (lambda r: r["defaults"].update(safety={"avoid": "yes", "range": 50.0}), "defaults.safety.avoid"),
    "avoid without a range": (lambda r: _robot(r, "3").update(safety={"avoid": True}), "robots.3.safety.range"),
    "sensing range <= 0": (lambda r: r["defaults"].update(safety={"avoid": True, "range": 0.0}), "defaults.safety.range"),
    "safety margin < 0": (lambda r: r["defaults"].update(safety={"avoid": True, "range": 50.0, "margin": -1.0}), "defaults.safety.margin"),
    "waypoints on a follower": (lambda r: _robot(r, "3").update(waypoints=[[0.0, 0.0]]), "robots.3.waypoints"),
    "waypoint root without speed": (lambda r: _robot(r, "1").update(controller="waypoints", waypoints=[[100.0, 0.0]], script=None) or
                                    _robot(r, "1").pop("script"), "robots.1.speed"),
    "waypoint speed outside U": (lambda r: _robot(r, "1").update(controller="waypoints", waypoints=[[100.0, 0.0]], speed=80.0) or
                                 _robot(r, "1").pop("script"), "robots.1.speed"),
    "waypoint not a point": (lambda r: _robot(r, "1").update(controller="waypoints", waypoints=[[100.0]], speed=30.0) or
                             _robot(r, "1").pop("script"), "robots.1.waypoints[0]"),
    "a waypoint robot with a leader": (lambda r: _robot(r, "3").update(controller="waypoints"), "robots.3.leader"),
    "obstacle radius <= 0": (lambda r: r.update(obstacles=[{"center": [0.0, 0.0], "radius": -1.0}]), "obstacles[0].radius"),
    "obstacle center short": (lambda r: r.update(obstacles=[{"center": [0.0], "radius": 1.0}]), "obstacles[0].center"),
    "unknown obstacle key": (lambda r: r.update(obstacles=[{"center": [0.0, 0.0], "radius": 1.0, "height": 2.0}]), "obstacles[0].height"),
    "rejoin_within < 0": (lambda r: r.update(supervision={"rejoin_within": -1.0}), "supervision.rejoin_within"),
    "recording part < 0": (lambda r: r.update(recording={"part_minutes": -1.0}), "recording.part_minutes"),
    "unknown recording key": (lambda r: r.update(recording={"parts": 3}), "recording.parts"),
    "ignore_stop of no piece": (lambda r: r.update(faults={"ignore_stop": ["world"]}), "faults.ignore_stop"),
    "clock offset of no piece": (lambda r: r.update(faults={"clock_offset": {"9": 1.0}}), "faults.clock_offset.9"),
    "clock offset not a number": (lambda r: r.update(faults={"clock_offset": {"3": "late"}}), "faults.clock_offset.3"),
    "placement of an unknown robot": (lambda r: r.update(placement={"B": ["3", "9"]}), "placement.B"),
    "a robot placed twice": (lambda r: r.update(placement={"B": ["3"], "C": ["3"]}), "placement.C"),
    "placement not a list": (lambda r: r.update(placement={"B": "3"}), "placement.B"),
    "host name not a key chunk": (lambda r: r.update(placement={"B/x": ["3"]}), "placement.B/x"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scenario_is_rejected_naming_the_field(case, tmp_path, capsys):
    mutate, field = BAD[case]
    raw = _raw()
    mutate(raw)
    with pytest.raises(ScenarioError) as error:
        parse(raw)
    assert str(error.value).startswith(field), str(error.value)


@pytest.mark.parametrize("case", sorted(BAD))
def test_fleet_run_rejects_a_bad_scenario_before_starting_anything(case, tmp_path, monkeypatch, capsys):
    import launch.local.fleet

    mutate, field = BAD[case]
    raw = _raw()
    mutate(raw)
    path = tmp_path / "bad.toml"
    path.write_text(dumps(raw))
    started = []
    monkeypatch.setattr(launch.local.fleet, "run_fleet", lambda **kw: started.append(kw) or 0)
    assert main(["run", str(path), "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"scenario error: {field}"), err
    assert not started and not (tmp_path / "run").exists()


def test_dumps_round_trips_the_shipped_scenarios():
    for name in SHIPPED:
        raw = _raw(name)
        assert tomllib.loads(dumps(raw)) == raw, name


def test_robot_ids_are_interned_so_decoded_message_keys_do_not_churn_the_interned_table():
    """msgpack interns every map key it decodes; a key equal to an interned string alive in the
    process is replaced by it, any other one enters CPython's interned-string table and leaves it
    again, and the table fills with dead entries until it resizes (docs/performance.md, Soak)."""
    import sys

    import msgpack

    from bench.bench_fleet import chain_scenario

    scenario = parse(tomllib.loads(dumps(chain_scenario(12, 1.0))))  # ids "1" to "12", as a TOML file gives them
    for robot in scenario.robots:
        assert sys.intern(robot.id) is robot.id
        assert robot.leader is None or sys.intern(robot.leader) is robot.leader
    decoded = msgpack.unpackb(msgpack.packb({r.id: 0.0 for r in scenario.robots}), raw=False, strict_map_key=True)
    assert [key for key in decoded] == [r.id for r in scenario.robots]
    assert all(key is robot.id for key, robot in zip(decoded, scenario.robots))  # the scenario's own strings


def test_not_toml_and_missing_file_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario\n")
    assert main(["check", str(bad)]) == 2
    assert main(["check", str(tmp_path / "nope.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "not valid TOML" in err[0] and "no such file" in err[1]


def test_overrides():
    scenario = load(scenario_path("paper-c-chain5"), ["scenario.dt=0.1", "defaults.mpc.H=8", "robots.3.pose=[1, 2, 0.5]"])
    assert scenario.dt == 0.1
    assert scenario.robot("2").mpc.horizon == 8
    assert scenario.robot("3").pose == (1.0, 2.0, 0.5)
    with pytest.raises(ScenarioError, match="^robots.9"):
        load(scenario_path("paper-c-chain5"), ["robots.9.pose=[0, 0, 0]"])
    with pytest.raises(ScenarioError, match="^defaults.mpc.horizon"):
        load(scenario_path("paper-c-chain5"), ["defaults.mpc.horizon=8"])
