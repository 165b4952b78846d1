"""`fleet montecarlo` in processes: the worker pool (results independent of the worker count) and
the command line (tests/unit/test_stability.py has the in-process studies)."""

from __future__ import annotations

import json
import subprocess

import pytest

from launch.analysis.montecarlo import Draw, run_study
from protocol.scenario import load_raw
from tests.support import FLEET, scenario_path

CHAIN = str(scenario_path("paper-c-chain5"))


def test_results_do_not_depend_on_the_number_of_workers():
    raw = load_raw(CHAIN)
    one = run_study(raw, trials=4, seed=3, draw=Draw(offset=20.0, heading=0.3), workers=1)
    two = run_study(raw, trials=4, seed=3, draw=Draw(offset=20.0, heading=0.3), workers=2)
    assert json.dumps(one, sort_keys=True) == json.dumps(two, sort_keys=True)


def test_montecarlo_command_writes_table_json_and_picture(tmp_path):
    out = tmp_path / "mc"
    result = subprocess.run([*FLEET, "montecarlo", CHAIN, "--trials", "4", "--seed", "2",
                             "--workers", "2", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "Lemma checked" in result.stdout and "converged" in result.stdout
    data = json.loads((out / "montecarlo.json").read_text())
    assert data["trials"] == 4 and len(data["results"]) == 4
    assert {row["robot"] for row in data["summary"]} == {"2", "3", "4", "5"}
    png = (out / "violations.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000  # a drawn figure, not an empty canvas


@pytest.mark.parametrize("args, field", [
    (["--trials", "0"], "--trials"),
    (["--offset", "-1"], "--offset"),
    (["--set", "defaults.mpc.invariance_steps=-1"], "invariance_steps"),
])
def test_montecarlo_bad_input_exits_2_naming_the_field(args, field):
    result = subprocess.run([*FLEET, "montecarlo", CHAIN, *args],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert field in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_encounters_do_not_depend_on_the_number_of_workers_and_the_command_writes_its_files(tmp_path):
    from launch.analysis.encounters import EncounterDraw, run_encounters

    raw = load_raw(scenario_path("crossing-formations"))
    draw = EncounterDraw(angles=(100.0, 180.0), offset=5.0)
    one = run_encounters(raw, trials=4, seed=3, draw=draw, workers=1)
    two = run_encounters(raw, trials=4, seed=3, draw=draw, workers=2)
    assert json.dumps(one, sort_keys=True) == json.dumps(two, sort_keys=True)
    assert all(100.0 <= r["angle"] <= 180.0 and abs(r["offset"]) <= 5.0 for r in one)
    out = tmp_path / "enc"
    result = subprocess.run([*FLEET, "encounters", "crossing-formations", "--trials", "4", "--seed", "3", "--angles", "100", "180",
                             "--offset", "5", "--workers", "2", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert json.loads((out / "encounters.json").read_text())["results"] == one  # the command is the same study
    assert (out / "encounters.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = subprocess.run([*FLEET, "encounters", "paper-c-chain5"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "two waypoint roots" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_encounters_with_the_default_offset_say_which_it_is(tmp_path):
    result = subprocess.run([*FLEET, "encounters", "crossing-formations", "--trials", "1", "--workers", "1", "--angles", "90", "90",
                             "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-1500:]  # (it once failed formatting the offset it was not given)
    assert "lateral offsets up to 10," in result.stdout and (tmp_path / "encounters.json").exists()


def test_obstacle_fields_do_not_depend_on_the_number_of_workers():
    from launch.analysis.encounters import FieldDraw, run_encounters

    raw = load_raw(scenario_path("obstacle-field"))
    one = run_encounters(raw, trials=2, seed=5, draw=FieldDraw(), workers=1)
    two = run_encounters(raw, trials=2, seed=5, draw=FieldDraw(), workers=2)
    assert json.dumps(one, sort_keys=True) == json.dumps(two, sort_keys=True)
    assert all(len(r["obstacles"]) == len(raw["obstacles"]) for r in one)
    assert one[0]["obstacles"] != raw["obstacles"]  # a field of its own
