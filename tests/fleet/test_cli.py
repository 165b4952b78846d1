"""The `fleet` command as a user runs it, in a process of its own: exit codes, one-line errors,
and what its imports load."""

from __future__ import annotations

import subprocess

from tests.support import FLEET, scenario_path


def test_bad_file_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(scenario_path("paper-c-chain5").read_text().replace("H = 6", "H = 0"))
    for command in (["check"], ["run", "--in-process"]):
        result = subprocess.run([*FLEET, command[0], str(bad), *command[1:]],
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 2, result
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "defaults.mpc.H" in lines[0], result.stderr
        assert result.stdout == ""


def test_fleet_figures_of_a_directory_that_is_not_a_run_exits_2(tmp_path):
    result = subprocess.run([*FLEET, "figures", str(tmp_path)], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2 and "not a run directory" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_a_ros2_plant_refuses_what_real_robots_cannot_do_with_one_line(tmp_path):
    for args, said in [(["run", "turtlebot-chain5", "--mode", "lockstep"], "real time only"),
                       (["run", "turtlebot-chain5", "--rtf", "2"], "--rtf must be 1"),
                       (["run", "paper-c-chain5", "--ros2-sim"], "--ros2-sim needs"),
                       (["ros2-sim", "paper-c-chain5"], 'no [plant] kind = "ros2"'),
                       (["ros2-sim", "turtlebot-chain5", "--robot", "9"], "--robot '9'")]:
        result = subprocess.run([*FLEET, *args, "--run-dir", str(tmp_path / "x")] if args[0] == "run" else [*FLEET, *args],
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 2 and said in result.stderr, (args, result.stderr)
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert not (tmp_path / "x").exists()  # nothing started


def test_shipped_scenarios_are_listed_and_found_by_name():
    listed = subprocess.run([*FLEET, "list"], capture_output=True, text=True, timeout=60)
    assert listed.returncode == 0
    names = [line.split()[0] for line in listed.stdout.splitlines()]
    assert {"paper-a-track-stop-reverse", "paper-b-reverse-robust", "paper-b-reverse-sbc", "paper-c-chain5",
            "wedge7-sbc"} <= set(names)
    check = subprocess.run([*FLEET, "check", "paper-c-chain5"], capture_output=True, text=True,
                           timeout=60)
    assert check.returncode == 0 and "ok (5 robots" in check.stdout
    missing = subprocess.run([*FLEET, "run", "no-such-scenario"], capture_output=True, text=True,
                             timeout=60)
    assert missing.returncode == 2 and "no-such-scenario" in missing.stderr
    assert len(missing.stderr.strip().splitlines()) == 1


def test_control_code_imports_neither_zenoh_nor_rerun():
    code = (
        "import sys; import agents.dualmode, agents.terminal, agents.script, agents.factory, protocol.scenario, "
        "launch.analysis.runner, launch.analysis.summary, launch.cli, world.model; "
        "bad = [m for m in ('zenoh', 'rerun') if m in sys.modules]; sys.exit(1 if bad else 0)"
    )
    assert subprocess.run([FLEET[0], "-c", code], timeout=120).returncode == 0


def test_check_prints_a_waypoint_roots_route_planned_round_the_obstacles():
    result = subprocess.run([*FLEET, "check", "obstacle-field"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "robot 1: route planned round the obstacles, 8 from their edges: 11 points" in result.stdout
    given = subprocess.run([*FLEET, "check", "obstacle-field", "--set", "defaults.safety.route_clearance=0"],
                           capture_output=True, text=True, timeout=60)
    assert given.returncode == 0 and "route planned" not in given.stdout
