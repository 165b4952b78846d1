"""A fleet over three simulated hosts (network namespaces: launch/hosts/simulated.py): A runs the
launcher, the world and the recorder, B and C run robots through their own routers. Every test
checks that nothing was left running in any namespace and that every namespace is gone."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.fleet.support import read_events, verify_recording
from tests.hosts.support import FLEET, ROOT, HostedFleet, need_namespaces
from tests.support import assert_bit_identical, reference_run, scenario_path

PROBE = [sys.executable, "-m", "tests.hosts.probe"]  # run with cwd=ROOT
CHAIN = str(scenario_path("paper-c-chain5"))
CHAIN_PLACEMENT = {"B": "3", "C": "4,5"}
REALTIME = ("--mode", "realtime", "--set", "scenario.dt=0.1")
FASTER = (*REALTIME, "--rtf", "2")  # 50 ms a step, where a test's figures are not about the wall clock's step


@pytest.fixture(autouse=True)
def namespaces():
    need_namespaces()


@pytest.mark.parametrize("transport, placement", [("tcp", CHAIN_PLACEMENT), ("tls", CHAIN_PLACEMENT),
                                                  ("tcp", {"B": "world,recorder,3", "C": "4,5"})],
                         ids=["tcp", "tls", "world-and-recorder-on-B"])
def test_the_chain_over_three_hosts_in_lockstep_is_bit_identical_to_the_in_process_run(tmp_path, transport, placement):
    with HostedFleet(tmp_path, CHAIN, placement, tls=transport == "tls") as fleet:
        rc = fleet.finish()
    fleet.assert_clean()
    assert rc == 0, fleet.err[-3000:]
    on_b = "world, recorder, robot 3" if "world" in placement["B"] else "robot 3"
    assert f"B: {on_b}" in fleet.err and "C: robot 4, robot 5" in fleet.err  # where each piece ran
    summary = fleet.summary
    for host in placement:  # each daemon moved its channel to its host's router at once (its new token seen)
        assert "not seen on the launcher's router" not in (tmp_path / f"daemon-{host}.log").read_text(), host
    assert "did not answer" not in fleet.err  # every host's reply to 'close' came (it was lost in 1 of 3 runs)
    assert_bit_identical(summary, reference_run("paper-c-chain5")[2])
    assert summary["processes"]["agent-3"]["host"] == "B" and summary["processes"]["agent-5"]["host"] == "C"
    assert summary["hosts"]["B"]["pieces"] == placement["B"].split(",") and summary["hosts"]["B"]["unreachable_s"] == []
    assert "done" in (fleet.run_dir / "agent-4.log").read_text()  # the remote log came back
    if "recorder" in placement["B"]:
        recording = next(fleet.work("B").glob("*/run.rrd"))
        assert f"recording: on host B, {recording}" in fleet.out
        assert verify_recording(recording).returncode == 0
    assert not list(fleet.work("B").glob("*/security")), "host B's credentials were not deleted"


def _wedge9(tmp_path: Path) -> Path:
    """wedge7-sbc with two more robots (a tree of nine), and host clocks that disagree."""
    text = scenario_path("wedge7-sbc").read_text().replace('name = "wedge7-sbc"', 'name = "wedge9-sbc"')
    text += """
[[robots]]
id = "8"
pose = [-83.0, 63.0, 0.0]
leader = "6"
setpoint = [-20.0, 15.0]
controller = "dual-mode"

[[robots]]
id = "9"
pose = [-77.0, -57.0, 0.0]
leader = "7"
setpoint = [-20.0, -15.0]
controller = "dual-mode"

[faults.clock_offset]
"4" = 5.0
"6" = 5.0
"7" = -5.0
"9" = -5.0
"""
    path = tmp_path / "wedge9.toml"
    path.write_text(text)
    return path


def test_nine_robots_over_three_hosts_in_real_time_with_disagreeing_clocks_miss_no_command(tmp_path):
    """dt = 0.1; the stamps of robots 4 and 6 (host B) are 5 s ahead, those of 7 and 9 (host C)
    5 s behind: ages are judged on the world's step clock and each host's own clock only."""
    path = _wedge9(tmp_path)
    with HostedFleet(tmp_path, str(path), {"B": "4,5,6", "C": "7,8,9"}, "--mode", "realtime",
                     "--set", "scenario.dt=0.1", "--set", "scenario.duration=12.0") as fleet:
        rc = fleet.finish()
    fleet.assert_clean()
    assert rc == 0, fleet.err[-3000:]
    summary = fleet.summary
    assert sum(summary["late_commands"].values()) == 0, summary["late_commands"]
    assert sum(summary["missing_commands"].values()) == 0, summary["missing_commands"]
    for rid in "23456789":
        robot = summary["robots"][rid]
        assert robot["leader_inputs"].get("received", 0) == 119, (rid, robot["leader_inputs"])  # every plan, none stale
        assert not summary["rejected_messages"].get(rid), (rid, summary["rejected_messages"][rid])
    shifted = [line for rid in "4679" for line in (fleet.run_dir / f"agent-{rid}.log").read_text().splitlines()
               if "clock_offset" in line]
    assert len(shifted) == 4, shifted  # positive control: the offsets were in force


def _lost_and_back(fleet: HostedFleet, at_ns: int) -> float:
    """Seconds from `at_ns` to the world noticing robot 3's loss."""
    lost = fleet.timing["lost"]["3"]
    return (lost["noticed_ns"] - at_ns) / 1e9


def test_a_cut_link_loses_its_robots_within_a_second_and_they_rejoin_when_it_returns(tmp_path):
    # at twice the wall clock's rate: cut at 6 s of sim time for 2 s of the wall clock's (4 of sim time)
    with HostedFleet(tmp_path, CHAIN, CHAIN_PLACEMENT, *FASTER, "--set", "scenario.duration=25.0") as fleet:
        fleet.wait_started()
        time.sleep(3.0)
        cut_ns = time.time_ns()
        fleet.net.cut("B")
        time.sleep(2.0)
        fleet.net.restore("B")
        rc = fleet.finish()
    fleet.assert_clean()
    summary = fleet.summary
    assert rc == 0, fleet.err[-3000:]
    assert _lost_and_back(fleet, cut_ns) < 1.0
    assert "3" in summary["lost_robots"] and "3" in summary["rejoined_robots"], (summary["lost_robots"], summary["rejoined_robots"])
    back_after = (summary["rejoined_robots"]["3"] - summary["lost_robots"]["3"]) * 0.1 / 2  # s of the wall clock
    assert 1.5 < back_after < 5.0, back_after
    away = summary["hosts"]["B"]["unreachable_s"]
    assert len(away) == 1 and away[0][1] is not None and 1.0 < away[0][1] - away[0][0] < 5.0, away
    sources = {run[2] for run in summary["robots"]["4"]["leader_input_runs"]}
    assert "shifted" in sources, summary["robots"]["4"]["leader_input_runs"]  # robot 4 (host C) lost its leader's plans ...
    assert summary["robots"]["4"]["leader_input_runs"][-1][2] == "received"  # ... and has them again
    for rid in ("2", "3", "4", "5"):  # everyone back in formation by the end
        error = summary["robots"][rid]["final_error"]
        assert abs(error["l"]) < 0.5 and abs(error["eta"]) < 0.05, (rid, error)
    # host A's robots never noticed: no step of robot 2's without telemetry while host B was away (from robot 3's
    # first missing step to its return). Outside it, a step every robot missed is the machine's own stall, not the cut:
    # a fresh clone at 15 % steal had all five miss steps 133-134, 30 steps after the rejoin, with 70-100 ms stolen of 50
    trace = np.load(fleet.run_dir / "trace.npz", allow_pickle=True)
    missing = {str(rid): {k for k, row in enumerate(trace["modes"]) if str(row[n]) == "missing"} for n, rid in enumerate(trace["robot_ids"])}
    away_steps = range(min(missing["3"]), summary["rejoined_robots"]["3"] + 1)
    assert not missing["2"] & set(away_steps), (sorted(missing["2"]), away_steps)
    events = read_events(fleet.run_dir / "run.rrd")
    assert any(e.startswith("robot 3 lost: its liveliness token vanished") for e in events), events
    assert any(e.startswith("robot 3 back (instance B-") for e in events), events


def test_a_host_cut_for_longer_than_rejoin_within_is_repaired_round_by_a_world_on_another_host(tmp_path):
    """on_lost = "reparent", the world on host C: first an operator's route from host A (its
    query crosses to the world's host and is answered), then host B (robot 3) cut for 2 s with
    rejoin_within 0.5 s. Robot 4 (host C) is re-parented to robot 2 (host A) within rejoin_within
    and the lead; robot 3, which lost the world for longer than it waits, exits; the chain
    1-2-4-5 re-forms and the run exits 0."""
    route = tmp_path / "route.toml"
    route.write_text("[robots.1]\nscript = [[30.0, 0.0, 30.0]]\n")  # straight on, as before: only the path of the query is new
    # 30 s: the cut comes after this test's own `fleet ctl` processes, whose start takes seconds of wall time when the
    # machine is loaded (a fresh clone at 10 % steal: the route at step 92, the loss at 115, the repair at 156, and
    # of a run of 20 s the 44 steps left did not bring robot 4 the 20 to its new slot: 1.6 off)
    args = (*FASTER, "--set", "scenario.duration=30.0", "--set", "robots.1.script=[[30.0, 0.0, 30.0]]",
            "--set", "supervision.on_lost='reparent'", "--set", "supervision.rejoin_within=0.5")
    with HostedFleet(tmp_path, CHAIN, {"B": "3", "C": "world,4,5"}, *args) as fleet:
        fleet.run_info()

        def ctl(*what) -> subprocess.CompletedProcess:
            process = fleet.net.popen("A", [*FLEET, "ctl", str(fleet.run_dir), *map(str, what)], stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True, cwd=ROOT)
            out, err = process.communicate(timeout=60)
            return subprocess.CompletedProcess(process.args, process.returncode, out, err)

        deadline = time.monotonic() + 90
        while ctl("status").returncode != 0:  # the world's poses are out: the run is under way
            assert time.monotonic() < deadline and fleet.launcher.poll() is None, "the run did not start"
        routed = ctl("route", route)
        assert routed.returncode == 0 and "change 1 accepted" in routed.stdout, routed.stderr
        time.sleep(2.0)
        fleet.net.cut("B")
        time.sleep(2.0)
        fleet.net.restore("B")
        rc = fleet.finish()
    fleet.assert_clean()
    assert rc == 0, fleet.err[-3000:]
    summary = fleet.summary
    operator, row = summary["changes"]
    assert operator["kind"] == "route" and operator["origin"] == "operator", operator
    assert row["kind"] == "repair" and row["robots"] == {"4": {"leader": "2", "setpoint": [-20.0, 0.0]}}, row
    assert row["step"] - summary["lost_robots"]["3"] <= 10 + 30 + 3, (row, summary["lost_robots"])  # rejoin_within, the lead, a margin
    assert summary["robots"]["4"]["leader"] == "2" and "3" not in summary["rejoined_robots"]
    for rid in ("2", "4", "5"):
        error = summary["robots"][rid]["final_error"]
        assert abs(error["dx"]) < 0.5 and abs(error["dy"]) < 0.5, (rid, error)


def test_a_recorder_cut_off_for_a_while_names_the_steps_its_recording_lacks(tmp_path):
    with HostedFleet(tmp_path, CHAIN, {"B": "recorder", "C": "4,5"}, *REALTIME, "--set", "scenario.duration=9.0") as fleet:
        started = fleet.wait_started()
        time.sleep(3.0)
        cut_at = time.time() - started
        fleet.net.cut("B")
        time.sleep(1.5)
        fleet.net.restore("B")
        rc = fleet.finish()
    fleet.assert_clean()
    assert rc == 0, fleet.err[-3000:]  # the run did not need its recorder during the cut
    recording = fleet.summary["recording"]
    assert recording["reported"] and recording["steps_without_poses"] > 0, recording
    assert recording["steps_with_poses"] + recording["steps_without_poses"] == 91, recording  # steps 0..90, each one or the other
    for first, last in recording["missing"]:  # the steps it lacks are those of the cut (give or take the link's buffers)
        assert cut_at - 1.0 < first * 0.1 and last * 0.1 < cut_at + 1.5 + 2.0, (cut_at, recording["missing"])
    runs = ", ".join(f"{a}-{b}" if a != b else str(a) for a, b in recording["missing"])
    assert f"never received ({runs})" in fleet.out
    events = read_events(next(fleet.work("B").glob("*/run.rrd")))
    named = [e for e in events if e.startswith("no poses of step")]
    assert len(named) == len(recording["missing"]), events


def test_every_process_on_a_host_killed_at_once_loses_its_robots_and_they_are_reported_as_not_rejoining(tmp_path):
    # 25 s: the run ends 5 s after the root's first turn, on its straight (mid-turn a follower of
    # the slot-tracking law sits 1.7 off its slot, docs/paper.md)
    with HostedFleet(tmp_path, CHAIN, CHAIN_PLACEMENT, *FASTER, "--set", "scenario.duration=25.0") as fleet:
        fleet.wait_started()
        time.sleep(2.0)
        killed_ns = time.time_ns()
        killed = fleet.net.kill_all("B")
        rc = fleet.finish()
    fleet.assert_clean()
    assert killed, "nothing ran on host B"
    summary = fleet.summary
    assert rc == 1, fleet.err[-3000:]  # a host's pieces ended unreported: the run is not clean
    assert _lost_and_back(fleet, killed_ns) < 1.0
    assert "3" in summary["lost_robots"] and "3" not in summary["rejoined_robots"]
    assert summary["processes"]["agent-3"]["exit"] == "not reported (host B unreachable)"
    assert summary["hosts"]["B"]["unreachable_s"][-1][1] is None
    assert summary["robots"]["4"]["leader_input_runs"][-1][2] == "lost"  # degraded mode behind the lost robot
    error = summary["robots"]["2"]["final_error"]
    assert abs(error["l"]) < 0.5 and abs(error["eta"]) < 0.05, error  # host A's follower kept formation ...
    assert summary["robots"]["2"]["missing_telemetry"] == 0  # ... and never missed a step
    assert summary["complete"]  # every pose and command of the run came in
    events = read_events(fleet.run_dir / "run.rrd")
    assert any(e.startswith("robot 3 lost") for e in events) and not any(e.startswith("robot 3 back") for e in events), events


def _probe(fleet: HostedFleet, host: str, *args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    process = fleet.net.popen(host, [*PROBE, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    out, err = process.communicate(timeout=timeout)
    return subprocess.CompletedProcess(process.args, process.returncode, out, err)


def test_stolen_credentials_put_nothing_on_another_robots_keys_and_a_duplicate_robot_is_refused(tmp_path):
    with HostedFleet(tmp_path, CHAIN, CHAIN_PLACEMENT, "--mode", "realtime", "--set", "scenario.duration=20.0") as fleet:
        fleet.wait_started()
        info = fleet.run_info()
        run = info["run"]
        stolen = next(fleet.work("B").glob("*/security/robot-3.json"))  # robot 3's credentials, taken from host B
        assert stat.S_IMODE(stolen.stat().st_mode) == 0o600 and stat.S_IMODE(stolen.parent.stat().st_mode) == 0o700
        assert sorted(p.name for p in stolen.parent.glob("*.json")) == ["robot-3.json"]  # B got its own pieces' only
        assert sorted(p.name for p in next(fleet.work("C").glob("*/security")).glob("*.json")) == ["robot-4.json", "robot-5.json"]
        # a second robot 3 on host B, with robot 3's credentials, is refused (started first: on a slow machine the
        # probes below can take longer than the run, and a robot 3 started after the run has nobody to be a duplicate of)
        duplicate = fleet.net.popen("B", [*FLEET, "agent", str(next(fleet.work("B").glob("*/scenario.toml"))), "--connect",
                                          fleet.host_router("B"), "--run", run, "--robot", "3", "--mode", "realtime",
                                          "--auth", str(stolen)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        observer = fleet.run_dir / "security" / "observer.json"
        tap_out = tmp_path / "tap.json"
        tap = fleet.net.popen("A", [*PROBE, "tap", info["router"], str(observer), run, "14", str(tap_out)], cwd=ROOT)
        time.sleep(1.5)
        # on host C, robot 3's credentials get into no router: C's knows only robots 4 and 5, A's only its own pieces
        assert _probe(fleet, "C", "connect", fleet.host_router("C"), str(stolen)).returncode == 3
        assert _probe(fleet, "C", "connect", fleet.listen, str(stolen)).returncode == 3
        assert _probe(fleet, "C", "connect", fleet.host_router("C"),
                      str(next(fleet.work("C").glob("*/security/robot-4.json")))).returncode == 0  # positive control
        # on host B they get in, but B's router passes only robot 3's own keys
        forged = _probe(fleet, "B", "forge", fleet.host_router("B"), str(stolen), run, "4", "3")
        assert forged.returncode == 0, forged.stderr[-2000:]
        _, duplicate_err = duplicate.communicate(timeout=30)
        tap.wait(timeout=30)
        rc = fleet.finish()
    fleet.assert_clean()
    assert rc == 0, fleet.err[-3000:]
    seen = json.loads(tap_out.read_text())
    assert seen["marked"] > 0, seen  # positive control: robot 3's puts on its own key got through to host A
    assert seen["forged"] == 0, seen
    assert not any("/robot/4/forged" in token for token in seen["tokens"]), seen["tokens"]
    assert duplicate.returncode == 2, duplicate_err[-2000:]
    assert "robot 3 is running already (instance B-" in duplicate_err, duplicate_err[-500:]
    summary = fleet.summary
    assert "3" not in summary["lost_robots"]
    assert summary["robots"]["4"]["leader_input_runs"][-1][2] == "received"
