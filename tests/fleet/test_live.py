"""Live operations: the live view (world/recording/live.py), a run served live while it goes, a
client attached mid-run, the recording file whole beside it, and `fleet view`'s answers; `fleet
ctl RUN_DIR status` on a running fleet and on one that has ended."""

import json
import subprocess
import time
from pathlib import Path

from rerun.chunk import RrdReader

from launch.local.supervisor import free_port
from tests.fleet.support import FleetUnderTest, assert_none_left, assert_recording_closed, read_events, verify_recording
from tests.support import FLEET, scenario_path
from world.recording.live import save_command

ENTITY = "/map/robots"  # logged at every step


def parts_of(run_dir: Path, n: int) -> list[Path]:
    return [run_dir / "run.rrd", *(run_dir / f"run.part{k}.rrd" for k in range(1, n))]


def test_a_run_in_parts_served_live_is_whole_in_its_files_and_to_a_client_attached_mid_run(tmp_path):
    run_dir, saved = tmp_path / "run", tmp_path / "client.rrd"
    # 150 steps of dt 0.2 at 4x wall-clock rate (7.5 s), in parts of 45 steps (recording.part_minutes 0.15)
    args = ("--mode", "realtime", "--rtf", "4", "--live", "--set", "recording.part_minutes=0.15", "--set", "scenario.duration=30.0")
    client = None
    try:
        with FleetUnderTest(run_dir, "paper-c-chain5", *args) as fleet:
            url = fleet.info["live"]
            assert url.startswith("rerun+http://127.0.0.1:")
            fleet.wait_step(60)  # in the second part
            attached = fleet.step
            client = subprocess.Popen(save_command(url, saved, free_port()), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            status = subprocess.run([*FLEET, "ctl", str(run_dir), "status"], capture_output=True, text=True, timeout=60)
            out, err = fleet.launcher.communicate(timeout=120)
        assert fleet.launcher.returncode == 0, err[-2000:]
        time.sleep(1.0)  # what the server sent last, written
    finally:
        if client is not None:
            client.terminate()
            client.wait(10)
        assert_none_left(run_dir)
    # fleet ctl status, mid-run
    assert status.returncode == 0, status.stderr
    lines = status.stdout.splitlines()
    assert "5 of 5 robots alive" in lines[0], lines[0]
    table = {line.split()[0]: line.split() for line in lines[2:]}
    assert list(table) == ["1", "2", "3", "4", "5"], status.stdout
    assert table["1"][1:4] == ["-", "yes", "script"] and all(table[r][2] == "yes" for r in table), status.stdout
    assert all(table[r][1] == str(int(r) - 1) for r in ("2", "3", "4", "5")), status.stdout  # each one's leader
    assert all(int(table[r][-1]) >= attached for r in table), status.stdout  # decisions of now, not of the start
    ended = subprocess.run([*FLEET, "ctl", str(run_dir), "status"], capture_output=True, text=True, timeout=60)
    assert ended.returncode == 1 and "the run has ended" in ended.stderr, ended.stderr
    # the files: every step once, each part with its static entities
    summary = json.loads((run_dir / "summary.json").read_text())
    assert not summary["processes"]["live"]["failed"], summary["processes"]["live"]
    assert_recording_closed(run_dir)
    parts = parts_of(run_dir, 4)
    assert sorted(run_dir.glob("*.rrd")) == sorted(parts)  # the final poses (step 150) stay in the last part
    assert summary["recording"]["parts"] == 4 and "and 3 more parts" in out
    assert (run_dir / "run.rbl").exists()  # the blueprint, for a part opened alone
    seen = []
    for n, path in enumerate(parts):
        assert verify_recording(path).returncode == 0, path  # closed, with its footer
        steps, static = set(), set()
        for chunk in RrdReader(path).stream():
            batch = chunk.to_record_batch()
            if "sim_time" in batch.schema.names:
                if chunk.entity_path == ENTITY:
                    steps |= {round(t.total_seconds() / 0.2) for t in batch.column("sim_time").to_pylist()}
            else:
                static.add(chunk.entity_path)
        assert {"/map/robots", "/errors/position", "/inputs/w_limits"} <= static, (path, static)  # names, colours, limits
        assert steps == set(range(45 * n, 45 * (n + 1) if n < 3 else 151)), (path, min(steps), max(steps))
        seen += steps
    assert sorted(seen) == list(range(151))
    assert "the recording goes on in run.part1.rrd from step 45" in read_events(parts[0])
    # the live view: one stream over the parts, every step after the client attached, and (kept by
    # the server) the ones before
    received = []
    for chunk in RrdReader(saved).stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == ENTITY and "sim_time" in batch.schema.names:  # (not the static names and colours)
            received += [round(t.total_seconds() / 0.2) for t in batch.column("sim_time").to_pylist()]
    assert 45 < attached and set(range(attached + 1, 151)) <= set(received)
    assert sorted(received) == list(range(151))


def test_fleet_view_and_ctl_answer_for_no_run_a_run_not_served_live_and_one_ended(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    missing = subprocess.run([*FLEET, "view", str(tmp_path / "nowhere")], capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "not a run directory" in missing.stderr
    (run_dir / "run.json").write_text(json.dumps({"run": "r", "live": None}) + "\n")
    plain = subprocess.run([*FLEET, "view", str(run_dir)], capture_output=True, text=True, timeout=60)
    assert plain.returncode == 2 and "not served live" in plain.stderr
    (run_dir / "run.json").write_text(json.dumps({"run": "r", "live": f"rerun+http://127.0.0.1:{free_port()}/proxy"}) + "\n")
    ended = subprocess.run([*FLEET, "view", str(run_dir)], capture_output=True, text=True, timeout=60)
    assert ended.returncode == 1 and "the run has ended" in ended.stderr
    no_run = subprocess.run([*FLEET, "ctl", str(tmp_path / "nowhere"), "status"], capture_output=True, text=True, timeout=60)
    assert no_run.returncode == 2 and "not a run directory" in no_run.stderr


def test_live_is_refused_where_it_cannot_be_served(tmp_path):
    for args in (("--in-process", "--live"), ("--view", "--place", "h1=recorder", "--listen", "tcp/127.0.0.1:7447")):
        result = subprocess.run([*FLEET, "run", str(scenario_path("paper-c-chain5")), "--run-dir", str(tmp_path / "r"), *args],
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, (args, result.stderr)
        assert not (tmp_path / "r").exists()  # nothing started
