"""Live operations over loopback: changes at an announced step (a lockstep reshape bit-identical
to the in-process run; an operator's reshape in real time, every bad one refused and a robot's
credentials unable to ask), and repair on loss (on_lost = "reparent": a killed robot's follower
re-parented, and the robot, restarted, given its slot back)."""

from __future__ import annotations

import math
import subprocess

import msgpack
import numpy as np

from launch.analysis.runner import run_in_process
from launch.analysis.summary import build_summary
from protocol.keys import Keys
from protocol.scenario import dumps, load_raw, parse
from protocol.scenario.changes import lead_steps
from tests.fleet.support import FleetUnderTest, assert_no_late_commands, read_events, run_fleet, session_as
from tests.support import FLEET, assert_bit_identical, scenario_path, summary_of

WEDGE = {"2": {"setpoint": [-20.0, 12.0]}, "3": {"leader": "1", "setpoint": [-20.0, -12.0]},
         "4": {"leader": "2", "setpoint": [-20.0, 12.0]}, "5": {"leader": "3", "setpoint": [-20.0, -12.0]}}
REALTIME = ("--mode", "realtime", "--rtf", "2")
FASTER = ("--mode", "realtime", "--rtf", "3")  # 67 ms a step: the chain's robots decide in a few ms
STRAIGHT = ("--set", "robots.1.script=[[30.0, 0.0, 60.0]]")  # the chain re-forms on a straight: the chain criteria apply at the end


def _wedge_file(tmp_path):
    path = tmp_path / "wedge.toml"
    path.write_text("".join(f"[robots.{rid}]\n" + "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in fields.items())
                            for rid, fields in WEDGE.items()))
    return path


def _in_chain_criteria(summary, robots):
    for rid in robots:
        error = summary["robots"][rid]["final_error"]
        assert abs(error["dx"]) <= 0.5 and abs(error["dy"]) <= 0.5 and abs(error["dtheta"]) <= 0.05, (rid, error)


def test_a_lockstep_reshape_is_bit_identical_to_the_in_process_run(tmp_path):
    """Chain to wedge at step 150, as the scenario's [[change]]: the fleet and the in-process
    runner switch at the same step, bit for bit; the change is an event and a summary row.
    (Run first: it compiles the wedge's problems, which the real-time test below then loads.)"""
    raw = load_raw(scenario_path("paper-c-chain5"))
    raw["change"] = [{"step": 150, "robots": WEDGE}]
    path = tmp_path / "chain-to-wedge.toml"
    path.write_text(dumps(raw))
    scenario = parse(raw)
    reference = build_summary(scenario, run_in_process(scenario), mode="in-process")
    result = run_fleet(tmp_path / "run", str(path))
    assert result.returncode == 0, result.stderr[-2000:]
    summary = summary_of(tmp_path / "run")
    assert_bit_identical(summary, reference)
    assert summary["changes"] == reference["changes"] and summary["changes"][0]["steps_to_x_f"] is not None
    events = read_events(tmp_path / "run" / "run.rrd")
    assert any(e.startswith("step 150: change 1 in effect: reshape at step 150") for e in events), events


def test_an_operator_reshapes_a_running_fleet_and_every_bad_change_is_refused(tmp_path):
    bad = {"cycle.toml": '[robots.2]\nleader = "5"\n', "unknown.toml": '[robots.9]\nleader = "1"\n',
           "ahead.toml": "[robots.3]\nsetpoint = [5.0, 0.0]\n", "pose.toml": "[robots.3]\npose = [0.0, 0.0, 0.0]\n",
           "notoml.toml": "[robots.3\n"}
    for name, text in bad.items():
        (tmp_path / name).write_text(text)
    wedge = _wedge_file(tmp_path)
    route = tmp_path / "route.toml"
    route.write_text("[robots.1]\nscript = [[30.0, 0.05, 2.0], [30.0, 0.0, 60.0]]\n")
    run_dir = tmp_path / "run"

    def ctl(*args):
        return subprocess.run([*FLEET, "ctl", str(run_dir), *map(str, args)], capture_output=True, text=True, timeout=60)

    with FleetUnderTest(run_dir, "paper-c-chain5", *REALTIME, "--set", "scenario.duration=30.0", *STRAIGHT) as fleet:
        fleet.wait_step(20)
        at = fleet.step + 40  # ahead of the lead (15 steps here) with room for a slow machine
        accepted = ctl("reshape", wedge, "--at", at)
        assert accepted.returncode == 0 and f"takes effect at step {at}" in accepted.stdout, accepted.stderr
        routed = ctl("route", route, "--at", at + 40)  # the root, once the wedge is formed: a gentle turn, then straight on
        assert routed.returncode == 0 and f"change 2 accepted: takes effect at step {at + 40}" in routed.stdout, routed.stderr
        assert ctl("route", wedge).returncode == 2  # a reshape's fields are not a route
        for name in bad:
            refused = ctl("reshape", tmp_path / name)
            assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1, (name, refused.stderr)
        past = ctl("reshape", wedge, "--at", 3)
        assert past.returncode == 2 and "too soon" in past.stderr, past.stderr
        # a robot's credentials cannot ask: the router does not pass its query on, so no answer comes
        session = session_as(run_dir, "robot-2", fleet.info["router"])
        try:
            request = msgpack.packb({"at": None, "kind": "reshape", "robots": WEDGE})
            assert list(session.get(Keys(fleet.info["run"]).operator_change, payload=request, timeout=2.0)) == []
        finally:
            session.close()
        fleet.wait_step(at + 1)
        status = ctl("status")
        assert status.returncode == 0, status.stderr
        rows = [line.split() for line in status.stdout.splitlines() if line.split() and line.split()[0] in "12345"]
        assert {row[0]: row[1] for row in rows} == {"1": "-", "2": "1", "3": "1", "4": "2", "5": "3"}, status.stdout
        rc, err = fleet.finish()
    assert rc == 0, err[-2000:]
    summary = fleet.summary
    row, routed = summary["changes"]  # the refused ones changed nothing
    assert row["step"] == at and row["origin"] == "operator" and row["robots"] == WEDGE
    assert row["steps_to_x_f"] is not None, row
    assert routed["kind"] == "route" and routed["step"] == at + 40 and routed["restarted"] == ["1"], routed
    root = np.load(run_dir / "trace.npz")["inputs"][:, 0]
    assert (root[at + 40:at + 50] == [30.0, 0.05]).all() and (root[at + 50:] == [30.0, 0.0]).all()  # the new script, from its step
    assert_no_late_commands(summary, run_dir)
    _in_chain_criteria(summary, "2345")


def test_a_lost_robot_is_repaired_round_and_a_lost_root_stops_its_formation(tmp_path):
    """Robot 3 killed: robot 4 takes its slot behind robot 2 within rejoin_within and the
    announcement's lead, and the chain 1-2-4-5 re-forms. Then the root killed: nobody can take
    its route, so its formation is stopped at once, held still in formation. The run exits 0 and
    reports both."""
    args = (*FASTER, "--set", "scenario.duration=30.0", *STRAIGHT, "--set", "supervision.on_lost='reparent'",
            "--set", "supervision.rejoin_within=0.5")
    with FleetUnderTest(tmp_path, "paper-c-chain5", *args) as fleet:
        fleet.wait_step(30)
        fleet.kill("agent-3")
        fleet.wait_step(125)  # the chain re-formed (within the chain criteria from about step 110 here)
        fleet.kill("agent-1")
        rc, err = fleet.finish()
    assert rc == 0, err[-2000:]
    assert "robot 3 was lost: the formation was repaired round it (change 1)" in err, err[-2000:]
    assert "robot 1 was lost: nothing was repaired" in err, err[-2000:]
    summary = fleet.summary
    lost_at = summary["lost_robots"]["3"]
    (row,) = summary["changes"]
    assert row["kind"] == "repair" and row["robots"] == {"4": {"leader": "2", "setpoint": [-20.0, 0.0]}}, row
    scenario = parse(load_raw(scenario_path("paper-c-chain5")))
    within = lead_steps(scenario, "realtime", 3.0) + math.ceil(0.5 * 3.0 / scenario.dt) + 3  # the lead, rejoin_within, a margin
    assert row["step"] - lost_at <= within, (row["step"], lost_at, within)
    assert summary["robots"]["4"]["leader"] == "2" and summary["robots"]["5"]["leader"] == "4"
    assert row["steps_to_x_f"] is not None and row["step"] + row["steps_to_x_f"] < summary["lost_robots"]["1"], row
    inputs = np.load(tmp_path / "trace.npz")["inputs"]
    stopped = summary["lost_robots"]["1"] + 2  # at once: the world's next step
    assert (inputs[stopped:] == 0.0).all(), inputs[stopped:, :, 0]  # every robot of the formation held still
    assert (inputs[stopped - 6:stopped - 3][:, [1, 3, 4], 0] > 0.0).all()  # (and not before: 2, 4, 5 drove on; 3 was lost)
    events = read_events(tmp_path / "run.rrd")
    assert any("robot 1, a root, lost: its formation (1, 2, 3, 4, 5) is stopped" in e for e in events), events
    _in_chain_criteria(summary, "245")  # stopped in formation


def test_a_lost_robot_that_comes_back_rejoins_at_its_slot(tmp_path):
    """Robot 3 killed and, once the repair is in effect, started again by hand (`fleet agent`
    with its own credentials, as an operator brings a robot back): it gets its slot back, robot 4
    follows it again, and the chain 1-2-3-4-5 re-forms. (A restart by the supervisor comes back
    within a step, before anything is lost for good: no repair, tested in test_faults.py.)"""
    sets = ("--set", "scenario.duration=36.0", *STRAIGHT, "--set", "supervision.on_lost='reparent'",
            "--set", "supervision.rejoin_within=0.3")
    with FleetUnderTest(tmp_path, "paper-c-chain5", *REALTIME, *sets) as fleet:
        fleet.wait_step(30)
        fleet.kill("agent-3")
        fleet.wait_step(70)  # the repair in effect (step ~50 here)
        info = fleet.info
        again = subprocess.Popen([*FLEET, "agent", str(scenario_path("paper-c-chain5")), *sets, "--connect", info["router"],
                                  "--run", info["run"], "--robot", "3", "--auth", str(tmp_path / "security" / "robot-3.json"),
                                  *REALTIME], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            rc, err = fleet.finish()
            assert again.wait(30) == 0, again.stderr.read()[-2000:]
        finally:
            if again.poll() is None:
                again.kill()
                again.wait()
    assert rc == 0, err[-2000:]
    summary = fleet.summary
    repaired, back = summary["changes"]
    assert repaired["robots"] == {"4": {"leader": "2", "setpoint": [-20.0, 0.0]}} and repaired["step"] < 70, repaired
    assert back["robots"] == {"4": {"leader": "3", "setpoint": [-20.0, 0.0]}} and back["note"] == "robot 3 back: it rejoins at its slot"
    assert summary["robots"]["4"]["leader"] == "3" and "3" in summary["rejoined_robots"]
    _in_chain_criteria(summary, "2345")


def test_a_spare_takes_a_lost_robots_slot(tmp_path):
    """Robot 6, a spare trailing beside the chain (25 to the left of robot 3's slot), takes robot
    3's slot when robot 3 is lost, and robot 4 follows it: 1-2-6-4-5 in the chain criteria."""
    raw = load_raw(scenario_path("paper-c-chain5"))
    raw["robots"].append({"id": "6", "pose": [-46.0, 29.0, 0.15], "leader": "2", "setpoint": [-20.0, 25.0],
                          "controller": "dual-mode", "spare": True})
    path = tmp_path / "chain5-spare.toml"
    path.write_text(dumps(raw))
    args = (*FASTER, "--set", "scenario.duration=24.0", *STRAIGHT, "--set", "supervision.on_lost='reparent'",
            "--set", "supervision.rejoin_within=0.5")
    with FleetUnderTest(tmp_path / "run", str(path), *args) as fleet:
        fleet.wait_step(30)
        fleet.kill("agent-3")
        rc, err = fleet.finish()
    assert rc == 0, err[-2000:]
    summary = fleet.summary
    (row,) = summary["changes"]
    assert row["robots"] == {"6": {"leader": "2", "setpoint": [-20.0, 0.0], "spare": False}, "4": {"leader": "6"}}, row
    assert row["note"] == "robot 3 lost; spare 6 takes its slot" and row["steps_to_x_f"] is not None, row
    assert summary["robots"]["6"]["leader"] == "2" and summary["robots"]["4"]["leader"] == "6"
    _in_chain_criteria(summary, "2645")
