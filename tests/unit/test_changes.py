"""Changes to a running formation (protocol/scenario/changes.py), in process: a reshape and a
route taking effect at their step, every bad change refused naming its field, and the repair
rule of on_lost = "reparent" (world/repair.py)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from launch.analysis.runner import run_in_process
from launch.analysis.summary import build_summary
from protocol.scenario import ScenarioError, load_raw, parse
from protocol.scenario.changes import Change, apply, check_step, read_change, restarted
from tests.support import scenario_path
from world.repair import rejoin, repair

WEDGE = {"2": {"setpoint": [-20.0, 12.0]}, "3": {"leader": "1", "setpoint": [-20.0, -12.0]},
         "4": {"leader": "2", "setpoint": [-20.0, 12.0]}, "5": {"leader": "3", "setpoint": [-20.0, -12.0]}}


def chain(duration: float = 60.0, changes=None) -> dict:
    raw = load_raw(scenario_path("paper-c-chain5"))
    raw["scenario"]["duration"] = duration
    if changes is not None:
        raw["change"] = changes
    return raw


def test_a_reshape_takes_effect_at_its_step_and_the_wedge_forms():
    """Chain to wedge at step 150 ([[change]] of the scenario): before it every robot as in the
    chain alone, bit for bit; from it the new leaders, and every restarted follower in X_f again."""
    scenario = parse(chain(changes=[{"step": 150, "robots": WEDGE}]))
    assert [c.at for c in scenario.changes] == [150] and scenario.changes[0].kind == "reshape"
    record = run_in_process(scenario)
    plain = run_in_process(parse(chain()))
    assert record.inputs[:150].tobytes() == plain.inputs[:150].tobytes()
    assert record.inputs[150:].tobytes() != plain.inputs[150:].tobytes()
    summary = build_summary(scenario, record, mode="in-process")
    assert {rid: summary["robots"][rid]["leader"] for rid in "2345"} == {"2": "1", "3": "1", "4": "2", "5": "3"}
    (row,) = summary["changes"]
    assert row["step"] == 150 and row["restarted"] == ["2", "3", "4", "5"] and row["origin"] == "scenario"
    assert row["steps_to_x_f"] is not None and row["steps_to_x_f"] <= 30, row
    for rid in "2345":  # the wedge holds at the end (the chain criteria of position error)
        error = summary["robots"][rid]["final_error"]
        assert np.hypot(error["dx"], error["dy"]) < 0.5, (rid, error)
    assert summary["robots"]["5"]["lyapunov_violations"] == 0


def test_a_route_counts_its_script_from_its_step():
    scenario = parse(chain(duration=20.0, changes=[{"step": 40, "robots": {"1": {"script": [[25.0, 0.1, 2.0], [35.0, 0.0, 30.0]]}}}]))
    assert scenario.changes[0].kind == "route"
    record = run_in_process(scenario)
    root = record.inputs[:, 0]
    assert (root[:40] == [30.0, 0.0]).all()
    assert (root[40:50] == [25.0, 0.1]).all() and (root[50:] == [35.0, 0.0]).all()  # 2 s at dt = 0.2 = 10 steps


@pytest.mark.parametrize("robots, field", [
    ({"2": {"leader": "5"}}, "robots"),  # a cycle 2 -> 5 -> 4 -> 3 -> 2
    ({"9": {"leader": "1"}}, "robots.9"),  # no such robot
    ({"3": {"leader": "9"}}, "robots"),  # no such leader
    ({"3": {"setpoint": [5.0, 0.0]}}, "robots.3.setpoint"),  # ahead of its leader
    ({"3": {"pose": [0.0, 0.0, 0.0]}}, "robots.3.pose"),  # not a field a change may touch
    ({"3": {"script": [[30.0, 0.0, 5.0]]}}, "robots.3"),  # a follower has no route
    ({"1": {"script": [[90.0, 0.0, 5.0]]}}, "robots.1.script[0]"),  # outside U
    ({"1": {"leader": "2"}}, "robots.1.leader"),  # a scripted root cannot follow
])
def test_a_bad_change_is_refused_naming_its_field(robots, field):
    scenario = parse(chain())
    kind = "route" if any("script" in f for f in robots.values()) else "reshape"
    with pytest.raises(ScenarioError) as error:
        apply(scenario, read_change({"robots": robots}, at=100, kind=kind))
    assert error.value.field == field, str(error.value)
    with pytest.raises(ScenarioError) as error:  # and the same in a scenario's [[change]], refused before anything starts
        parse(chain(changes=[{"step": 100, "robots": robots}]))
    assert error.value.field == f"change[0].{field}", str(error.value)


def test_a_change_that_would_change_a_plan_length_is_refused():
    raw = chain()
    raw["robots"][4].update(controller="tracking")  # robot 5: the tracking law alone, its plans 1 step long
    with pytest.raises(ScenarioError, match="plan length") as error:
        apply(parse(raw), read_change({"robots": {"5": {"leader": "3", "setpoint": [-20.0, 10.0]},
                                                  "4": {"leader": "5"}}}, at=100, kind="reshape"))
    assert error.value.field == "robots.4.leader"


def test_steps_of_changes_are_checked():
    scenario = parse(chain())
    for steps, field in (([100, 100], "change[1].step"), ([0], "change[0].step"), ([300], "change[0].step")):
        with pytest.raises(ScenarioError) as error:
            parse(chain(changes=[{"step": s, "robots": {"2": {"setpoint": [-20.0, 1.0]}}} for s in steps]))
        assert error.value.field == field
    change = Change(at=52, robots={"2": {"setpoint": [-20.0, 1.0]}})
    check_step(change, scenario, now=47)
    with pytest.raises(ScenarioError, match="too soon"):
        check_step(change, scenario, now=48)
    with pytest.raises(ScenarioError, match="after the run's last step"):
        check_step(Change(at=300, robots=change.robots), scenario, now=100)


def test_the_repair_closes_the_chain_round_a_lost_robot_and_gives_its_place_back():
    scenario = parse(chain())
    fixed = repair(scenario, "3", 80)
    assert fixed.robots == {"4": {"leader": "2", "setpoint": [-20.0, 0.0]}} and fixed.kind == "repair" and fixed.at == 80
    after = apply(scenario, fixed)
    assert after.robot("4").leader == "2" and after.robot("5").leader == "4" and after.graph.followers_of("3") == ()
    assert restarted(scenario, after, fixed) == ("4", "5")
    back = rejoin(scenario, after, fixed, 120, "3")
    assert back.robots == {"4": {"leader": "3", "setpoint": [-20.0, 0.0]}}
    assert apply(after, back).robot("4").leader == "3"
    assert repair(scenario, "1", 80) is None and repair(scenario, "5", 80) is None  # a root; a robot no one follows
    wedge = apply(scenario, read_change({"robots": WEDGE}, at=10, kind="reshape"))
    wedge = apply(wedge, read_change({"robots": {"4": {"leader": "3", "setpoint": [-20.0, 12.0]}}}, at=20, kind="reshape"))
    fixed = repair(wedge, "3", 80)  # 3 led 4 and 5: 4 (first in [[robots]]) takes its slot, 5 follows 4
    assert fixed.robots == {"4": {"leader": "1", "setpoint": [-20.0, -12.0]}, "5": {"leader": "4"}}
    later = apply(apply(wedge, fixed), read_change({"robots": {"5": {"leader": "2", "setpoint": [-40.0, 12.0]}}}, at=90, kind="reshape"))
    assert rejoin(wedge, later, fixed, 120, "3").robots == {"4": {"leader": "3", "setpoint": [-20.0, 12.0]}}  # 5 was moved since


def test_changes_leave_the_scenario_they_change_untouched():
    raw = chain()
    scenario = parse(copy.deepcopy(raw))
    apply(scenario, read_change({"robots": WEDGE}, at=10, kind="reshape"))
    assert scenario.raw == raw and scenario.robot("3").leader == "2"


def _with_spare(raw: dict) -> dict:
    raw["robots"].append({"id": "6", "pose": [-46.0, 29.0, 0.15], "leader": "2", "setpoint": [-20.0, 25.0],
                          "controller": "dual-mode", "spare": True})
    return raw


def test_a_spare_takes_a_lost_robots_slot_and_the_robot_back_becomes_the_spare():
    scenario = parse(_with_spare(chain()))
    assert scenario.robot("6").spare and not scenario.robot("3").spare
    fixed = repair(scenario, "3", 80)
    assert fixed.robots == {"6": {"leader": "2", "setpoint": [-20.0, 0.0], "spare": False}, "4": {"leader": "6"}}, fixed.robots
    after = apply(scenario, fixed)
    assert not after.robot("6").spare and after.robot("4").leader == "6" and after.graph.followers_of("3") == ()
    assert repair(scenario, "3", 80, alive={"1", "2", "4", "5"}).robots == {"4": {"leader": "2", "setpoint": [-20.0, 0.0]}}  # the spare is gone too
    back = rejoin(scenario, after, fixed, 120, "3")
    assert back.robots == {"3": {"leader": "2", "setpoint": [-20.0, 25.0], "spare": True}}
    again = apply(after, back)
    assert again.robot("3").spare and again.robot("3").setpoint.cartesian == (-20.0, 25.0)
    assert repair(scenario, "6", 80) is None  # a lost spare: nothing to repair
    # the spare follows the lost robot itself: it takes that robot's place, and does not follow itself
    leading = apply(scenario, read_change({"robots": {"6": {"leader": "3", "setpoint": [-20.0, 25.0]}}}, at=10, kind="reshape"))
    assert repair(leading, "3", 80).robots == {"6": {"leader": "2", "setpoint": [-20.0, 0.0], "spare": False}, "4": {"leader": "6"}}


def test_a_spare_is_a_follower_nobody_follows():
    raw = _with_spare(chain())
    raw["robots"][4]["leader"] = "6"
    with pytest.raises(ScenarioError, match="is a spare") as error:
        parse(raw)
    assert error.value.field == "robots.5.leader"
    raw = chain()
    raw["robots"][0]["spare"] = True
    with pytest.raises(ScenarioError) as error:
        parse(raw)
    assert error.value.field == "robots.1.spare"
