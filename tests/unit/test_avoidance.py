"""Collision avoidance in process: the distance constraints and the scenarios that need them.

(a) crossing-formations: two chains crossing at right angles behind waypoint roots;
(b) obstacle-field: a chain behind an avoiding waypoint root through obstacles;
(c) wedge7-scattered: a seven-robot wedge forming from scattered starts.
Each with avoidance switched off (the positive control: a pair comes closer than the safety
distance) and on (no pair does, and the formation re-forms). tests/fleet/test_avoidance.py runs
them in lockstep over Zenoh (bit-identical to the in-process run) and in real time.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.avoidance import AvoidParams, Neighbour, Slots, by_approach, in_range
from agents.formation import SetPoint
from agents.mpc import FormationOCP, MPCParams
from agents.types import InputBounds
from protocol.scenario import load
from tests.support import reference_run, scenario_path

SCENARIOS = ("crossing-formations", "obstacle-field", "wedge7-scattered")
OFF = ("defaults.safety.avoid=false",)


def test_in_range_is_nearest_first_with_ties_by_id():
    others = {"b": (3.0, 4.0, 0.0), "a": (0.0, 5.0, 0.0), "c": (1.0, 1.0, 0.0), "far": (100.0, 0.0, 0.0), "me": (0.0, 0.0, 0.0)}
    assert in_range((0.0, 0.0), others, 5.0, exclude="me") == ["c", "a", "b"]


def test_where_slots_are_short_the_robots_heading_for_this_one_take_them_not_the_nearest_now():
    """j stands at the origin; "away" is nearest and drives off, "toward" is farther and comes at
    j, "across" passes 8 in front of j's path (j drives at 10 along x), "far" stays far."""
    plan = np.array([[10.0, 0.0]] * 5)
    others = (Neighbour("away", np.array([6.0, -6.0, -math.pi / 2]), np.array([[30.0, 0.0]] * 5), 3.0),
              Neighbour("toward", np.array([30.0, 0.0, math.pi]), np.array([[20.0, 0.0]] * 5), 3.0),
              Neighbour("across", np.array([8.0, -20.0, math.pi / 2]), np.array([[20.0, 0.0]] * 5), 3.0),
              Neighbour("far", np.array([40.0, 30.0, 0.0]), np.zeros((5, 2)), 3.0))
    assert [n.id for n in by_approach(np.zeros(3), plan, others, 0.2)] == ["toward", "across", "away", "far"]


def test_the_constraint_is_the_distance_minus_the_radii_and_margin_and_empty_slots_never_bind():
    bounds = InputBounds(0.0, 50.0, -1.0, 1.0)
    params = MPCParams(horizon=3, Q=(1.0, 1.0, 10.0), R=(0.001, 0.01), bounds=bounds, avoid=AvoidParams(range=40.0, margin=1.0))
    ocp = FormationOCP(dt=0.2, setpoint=SetPoint.from_cartesian(-20.0, 0.0), params=params)
    slots = Slots(params.avoid, 3, 3.0)
    standing = np.zeros((3, 2))
    neighbour = Neighbour("n", np.array([10.0, 0.0, 0.0]), standing, 2.0)
    filled, used = slots.fill((0.0, 0.0), (neighbour,))
    p = ocp.parameters(np.zeros(3), np.array([20.0, 0.0, 0.0]), standing, filled)
    assert used == 1
    assert ocp.evaluate(standing, p)[3] == pytest.approx(10.0 - (3.0 + 2.0 + 1.0))  # both stand still
    toward = np.array([[10.0, 0.0]] * 3)  # j drives 2 per step toward n: 10 - 6 = 4 after 3 steps, minus 6
    assert ocp.evaluate(toward, p)[3] == pytest.approx(4.0 - 6.0)
    empty, none = slots.fill((0.0, 0.0), ())
    assert none == 0 and ocp.evaluate(toward, ocp.parameters(np.zeros(3), np.array([20.0, 0.0, 0.0]), standing, empty))[3] > 1e5


def test_with_nothing_in_range_the_problem_is_the_papers():
    """Avoidance on, every robot out of range: the chain's commands are the plain problem's."""
    _, plain, _ = reference_run("paper-c-chain5")
    _, avoiding, summary = reference_run("paper-c-chain5", ("defaults.safety.avoid=true", "defaults.safety.range=0.5",
                                                            "defaults.safety.accept_short_range=true"))
    assert all(r["avoidance"]["steps"] == {"off": avoiding.steps} for r in list(summary["robots"].values())[1:])
    assert np.abs(avoiding.inputs - plain.inputs).max() < 1e-6


def _reformed(scenario, summary):
    """The chain criteria of the paper's experiment C, for every follower at the end."""
    for rid, robot in summary["robots"].items():
        if robot["leader"] is None:
            continue
        err = robot["final_error"]
        assert math.hypot(err["dx"], err["dy"]) <= 0.5 and abs(err["dtheta"]) <= 0.05, (rid, err)
        assert robot["input_bound_violations"] == 0 and robot["mode_steps"].get("fallback", 0) == 0, (rid, robot["mode_steps"])
        assert robot["first_terminal_step"] is not None and robot["mode_steps"].get("terminal", 0) > 0, rid


@pytest.mark.parametrize("name", SCENARIOS)
def test_without_avoidance_a_pair_comes_closer_than_the_safety_distance(name):
    _, _, summary = reference_run(name, OFF)
    assert summary["unsafe_pairs"], name
    assert all(r["avoidance"] is None for r in summary["robots"].values())


@pytest.mark.parametrize("name", SCENARIOS)
def test_with_avoidance_no_pair_comes_closer_and_the_formation_reforms(name):
    scenario, _, summary = reference_run(name)
    assert summary["unsafe_pairs"] == [], summary["unsafe_pairs"]
    _reformed(scenario, summary)
    busy = sum(r["avoidance"]["steps"].get("active", 0) for r in summary["robots"].values() if r["avoidance"])
    assert busy > 0  # the constraints did bind: the scenario exercises them


def test_a_robot_in_its_terminal_region_leaves_it_when_its_terminal_path_runs_into_an_obstacle():
    from launch.analysis.runner import run_in_process

    scenario = load(scenario_path("obstacle-field"))
    left = []

    def inspect(k, controllers, decisions):
        left.extend((k, d) for d in decisions if d.status.startswith("left X_f"))

    record = run_in_process(scenario, inspect=inspect)
    assert left, "no robot left terminal mode"
    assert all(d.mode != "terminal" and d.clearance >= -1e-3 for _, d in left)
    assert "terminal" in {m for step in record.modes for m in step}


def test_a_sensing_range_shorter_than_an_escape_needs_is_refused_naming_the_field():
    from agents.avoidance import needed_range
    from protocol.scenario import ScenarioError

    # the escape, by hand: at 50 turning at 0.3 rad per unit time, 7 to the side takes 0.97 (the
    # arc's 47.7 ahead, the other's 48.4), simulated at dt = 0.2: 1.0; plus two steps of closing at 100
    escape = needed_range(v_min=15.0, v_max=50.0, w_max=0.3, dt=0.2, clearance=7.0, other_speed=50.0)
    assert escape.manoeuvre == "turn" and escape.time == pytest.approx(1.0) and 130.0 < escape.range < 145.0
    slower = needed_range(v_min=15.0, v_max=50.0, w_max=0.3, dt=0.2, clearance=7.0, other_speed=30.0)
    assert slower.range < escape.range  # a slower oncoming robot needs less warning
    assert needed_range(v_min=15.0, v_max=50.0, w_max=0.0, dt=0.2, clearance=7.0, other_speed=50.0).range == np.inf  # no turn, no escape
    path = scenario_path("crossing-formations")
    assert load(path).robot("a1").avoid.range >= escape.range  # the shipped scenario meets it
    with pytest.raises(ScenarioError) as error:
        load(path, ["defaults.safety.range=40.0"])
    assert error.value.field == "defaults.safety.range" and "set range >= 140" in str(error.value)
    with pytest.raises(ScenarioError) as error:
        load(path, ["robots.b2.safety.range=40.0"])
    assert error.value.field == "robots.b2.safety.range"
    assert load(path, ["defaults.safety.range=40.0", "defaults.safety.accept_short_range=true"]).robot("a1").avoid.range == 40.0


def test_an_encounter_at_90_degrees_is_the_shipped_crossing():
    from launch.analysis.encounters import encounter
    from protocol.scenario import load_raw

    raw = load_raw(scenario_path("crossing-formations"))
    turned = encounter(raw, angle=90.0)
    for before, after in zip(raw["robots"], turned["robots"]):
        assert after["pose"] == pytest.approx(before["pose"], abs=1e-9), before["id"]


@pytest.mark.parametrize("angle", [180.0, 115.0])
@pytest.mark.parametrize("lone", ["a", "b"])
def test_a_single_robot_meeting_a_formation_keeps_every_pair_apart_and_the_formation_re_forms(lone, angle):
    """`fleet encounters crossing-formations --lone a|b`: one chain's root alone, head-on and at
    115 degrees to the other chain, ranked before it (a) or after (b); with avoidance off (the
    positive control) a pair comes closer than the safety distance."""
    from launch.analysis.encounters import encounter, run_encounter
    from protocol.scenario import load_raw

    raw = load_raw(scenario_path("crossing-formations"))
    tables = encounter(raw, angle=angle, offset=1.0, lone=lone)
    assert sorted(r["id"] for r in tables["robots"]) == {"a": ["a1", "b1", "b2", "b3"], "b": ["a1", "a2", "a3", "b1"]}[lone]
    held = run_encounter(tables)
    assert held["unsafe_pairs"] == 0 and held["reformed"] and held["min_ratio"] >= 1.0, held
    tables["defaults"]["safety"]["avoid"] = False
    assert run_encounter(tables)["unsafe_pairs"] > 0


def test_an_encounter_says_when_its_chain_re_formed_and_which_followers_stand_for_good():
    """The shipped obstacle field re-forms and stays so from some time on; the same record with
    robot 4 held for the last 5 s away from its slot (and robot 5 following it) reports both not
    re-formed, and the one held, not robot 5 still driving, as standing."""
    import copy

    from launch.analysis.encounters import STANDING_S, reformed_at, reformed_steps, standing_at_end

    scenario, record, _ = reference_run("obstacle-field")
    followers = [r.id for r in scenario.robots if r.leader is not None]
    within = {rid: reformed_steps(scenario, record, rid) for rid in followers}
    at = reformed_at(within, scenario.dt)
    assert all(ok[-1] for ok in within.values()) and 0.0 < at < scenario.duration
    k = int(round(at / scenario.dt))
    assert all(ok[k:].all() for ok in within.values()) and not all(ok[k - 1] for ok in within.values())
    assert not any(standing_at_end(scenario, record, rid) for rid in followers)

    held = copy.deepcopy(record)
    j = record.robot_ids.index("4")
    last = int(round(STANDING_S / scenario.dt))
    held.poses[-last - 1:, j] = held.poses[-last - 1, j] + np.array([0.0, 30.0, 0.0])  # 30 off its slot, standing
    within = {rid: reformed_steps(scenario, held, rid) for rid in followers}
    assert not within["4"][-1] and not within["5"][-1] and reformed_at(within, scenario.dt) is None
    assert standing_at_end(scenario, held, "4") and not standing_at_end(scenario, held, "5")


def test_a_gap_closed_to_the_distance_constraints_is_filled_and_a_wider_one_is_not():
    from agents.avoidance import closed_gaps
    from protocol.scenario.model import Obstacle

    a, b, far = Obstacle((0.0, 0.0), 10.0), Obstacle((27.8, 0.0), 10.0), Obstacle((0.0, 40.0), 10.0)  # edges 7.8 and 20 apart
    (disc,) = closed_gaps((a, b, far), 8.0)
    assert disc.center == pytest.approx((13.9, 0.0)) and disc.radius == pytest.approx(3.9)  # touching both edges
    assert closed_gaps((a, b, far), 7.8) == () and closed_gaps((a, far), 8.0) == ()


def test_a_root_drawn_towards_a_gap_closed_to_its_constraints_does_not_drive_in_and_stand():
    """Random field 119 of `fleet encounters obstacle-field` (seed 3): the root's path turns north
    by 1.45 rad round an obstacle while its target's plan runs straight on into the gap between two
    obstacles 7.81 apart at their edges, open to a robot of radius 3 but closed to its distance
    constraints (2 x (3 + 1) = 8). The root drove in and stood at its required distance from both
    for good, the chain behind it. With such gaps filled by a disc among the obstacles each robot
    avoids (agents/avoidance.py: closed_gaps), it goes round, and every follower re-forms."""
    import agents.avoidance
    from launch.analysis.encounters import FieldDraw, obstacle_field, run_encounter, timed_as_shipped
    from protocol.scenario import load_raw

    raw = load_raw(scenario_path("obstacle-field"))
    field = timed_as_shipped(raw, obstacle_field(raw, np.random.default_rng(np.random.SeedSequence(3).spawn(120)[119]), FieldDraw()))
    held = run_encounter(field)
    assert held["reformed"] and held["unsafe_pairs"] == 0, held
    with pytest.MonkeyPatch.context() as patched:
        patched.setattr(agents.avoidance, "closed_gaps", lambda obstacles, width: ())
        stuck = run_encounter(field)
    assert stuck["standing"] == ["2", "3", "4", "5"], stuck


def test_a_random_field_runs_as_long_after_its_target_arrives_as_the_scenario_does():
    """`fleet encounters obstacle-field` judges a field's chain as long after its root's target
    reaches the end of its path as the shipped scenario is judged after its own: a field whose
    path round the obstacles is longer runs longer, so the chain is not judged before its
    target has arrived (random field 191 of seed 1: 2.8 s longer)."""
    from agents.waypoints import VirtualTarget
    from launch.analysis.encounters import FieldDraw, obstacle_field, timed_as_shipped
    from protocol.scenario import load_raw, parse

    def steps_after_arrival(tables: dict) -> int:
        scenario = parse(tables)
        root = next(r for r in scenario.robots if r.route is not None)
        target = VirtualTarget(root.pose, root.route, scenario.dt, scenario.obstacles)
        k = 0
        while target.s < target.total:
            target.advance(target.pose()[:2])  # never waiting for its root
            k += 1
        return scenario.steps - k

    raw = load_raw(scenario_path("obstacle-field"))
    assert timed_as_shipped(raw, raw)["scenario"]["duration"] == raw["scenario"]["duration"]
    shipped = steps_after_arrival(raw)
    for t in (191, 0):
        field = obstacle_field(raw, np.random.default_rng(np.random.SeedSequence(1).spawn(t + 1)[t]), FieldDraw())
        timed = timed_as_shipped(raw, field)
        assert steps_after_arrival(field) < shipped
        assert shipped <= steps_after_arrival(timed) <= shipped + 1, t
    assert timed_as_shipped(raw, obstacle_field(raw, np.random.default_rng(np.random.SeedSequence(1).spawn(192)[191]),
                                                FieldDraw()))["scenario"]["duration"] > raw["scenario"]["duration"] + 2.5


def _first_plans(name: str, value: str, *extra: str):
    from agents.first_plans import predicted

    scenario = load(scenario_path(name), [f'defaults.safety.first_plans="{value}"', *extra])
    avoid = next(r.avoid for r in scenario.robots if r.avoid is not None)
    return scenario, {r.id: predicted(scenario, avoid, r.id) for r in scenario.robots}


def test_first_plans_predict_scripts_routes_and_slots_from_the_scenario_and_the_default_stays_the_scripts():
    """[safety] first_plans: at step 0 a scripted root by its script (every setting but "zeros"); with
    "estimated" a waypoint root driving its route at its speed and a follower on its slot behind a
    root on a straight keeping its slot (the root's speed, no turn); by default, anything but a
    script standing (the Algorithm's zeros)."""
    on_slot = "robots.2.pose=[-20.0, 15.0, 0.0]"  # wedge7-scattered's robot 2 on its slot [-20, 15] behind the root at (0, 0)
    scenario, estimated = _first_plans("wedge7-scattered", "estimated", on_slot)
    script = np.array([[s.v, s.w] for s in scenario.robot("1").script])[0]
    assert np.allclose(estimated["1"], script) and len(estimated["1"]) == scenario.plan_length("1")
    assert np.allclose(estimated["2"], [script[0], 0.0], atol=1e-9), estimated["2"]  # on its slot: its leader's motion
    assert np.abs(estimated["4"]).max() > 0 and (np.abs(estimated["4"]) <= [50.0, 1.0]).all()  # moving, within U
    _, default = _first_plans("wedge7-scattered", "scripts", on_slot)
    assert np.allclose(default["1"], script) and all(not default[r].any() for r in "234567")
    _, zeros = _first_plans("wedge7-scattered", "zeros")
    assert not any(plan.any() for plan in zeros.values())
    scenario, crossing = _first_plans("crossing-formations", "estimated")
    root = scenario.robot("a1")  # a waypoint root starting on its route's first leg, heading along it
    assert np.allclose(crossing["a1"], [root.route.speed, 0.0], atol=1e-9), crossing["a1"]


def test_first_plans_of_another_kind_are_refused_naming_the_field():
    from protocol.scenario import ScenarioError

    with pytest.raises(ScenarioError) as error:
        load(scenario_path("crossing-formations"), ['defaults.safety.first_plans="guess"'])
    assert error.value.field == "defaults.safety.first_plans" and "'scripts', 'estimated', 'zeros'" in str(error.value)
