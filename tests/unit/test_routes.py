"""Obstacle fields: a waypoint root's path planned round the obstacles (agents/routes.py) keeps
its clearance, goes round a gap too narrow for it, moves a waypoint out of an obstacle, refuses a
goal walled off, and ends the deadlock of a root stopped in front of two obstacles on its route;
and the emergency manoeuvres (agents/dualmode.py): a follower whose plan intrudes brakes, one whose
next step would reach the robot ahead as it stands brakes, one in a root's way escapes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.routes import RouteError, planned_path
from launch.analysis.runner import run_in_process
from launch.analysis.summary import build_summary
from protocol.scenario import ScenarioError, load, load_raw, parse
from protocol.scenario.model import Obstacle
from tests.support import run_summarised, scenario_path


def _closest_approach(path: np.ndarray, obstacles) -> float:
    """The smallest distance from the polyline to an obstacle's edge, sampled every 0.01."""
    points = np.vstack([np.linspace(a, b, max(2, int(math.dist(a, b) / 0.01))) for a, b in zip(path, path[1:])])
    return min(float(np.hypot(*(points - o.center).T).min()) - o.radius for o in obstacles)


def _length(path: np.ndarray) -> float:
    return float(np.hypot(*np.diff(path, axis=0).T).sum())


def test_without_obstacles_or_clearance_the_route_is_as_given():
    points = [(0.0, 0.0), (50.0, 0.0), (100.0, 20.0)]
    assert np.array_equal(planned_path(points, (), 8.0), np.array(points))
    assert np.array_equal(planned_path(points, (Obstacle((50.0, 0.0), 5.0),), 0.0), np.array(points))


def test_an_obstacle_on_the_route_is_passed_at_the_clearance_and_not_much_further():
    obstacle = Obstacle((50.0, 0.0), 10.0)
    path = planned_path([(0.0, 0.0), (100.0, 0.0)], (obstacle,), 8.0)
    assert _closest_approach(path, (obstacle,)) >= 8.0 - 1e-6
    # the shortest way round a disc of 18: two tangents and an arc, 103.9 + ...; the polygon is within 1 %
    R = 18.0
    tangent = math.sqrt(50.0**2 - R**2)
    shortest = 2 * tangent + R * (math.pi - 2 * math.acos(R / 50.0))
    assert shortest <= _length(path) <= 1.01 * shortest
    assert tuple(path[0]) == (0.0, 0.0) and tuple(path[-1]) == (100.0, 0.0)


def test_a_gap_narrower_than_the_clearance_is_gone_round_not_through():
    # edges 7.7 apart across the route: a robot of radius 3 with margin 1 needs 8 (the deadlock traced in docs/avoidance.md)
    pair = (Obstacle((50.0, 14.85), 11.0), Obstacle((50.0, -14.85), 11.0))
    path = planned_path([(0.0, 0.0), (100.0, 0.0)], pair, 8.0)
    assert _closest_approach(path, pair) >= 8.0 - 1e-6
    assert np.abs(path[:, 1]).max() > 14.85 + 11.0  # round the outside of one of them


def test_a_waypoint_inside_an_obstacle_is_left_out_and_a_goal_inside_one_moved_out_to_the_clearance():
    obstacle = Obstacle((50.0, 0.0), 10.0)
    path = planned_path([(0.0, 0.0), (52.0, 3.0), (100.0, 0.0)], (obstacle,), 8.0)
    assert _closest_approach(path, (obstacle,)) >= 8.0 - 1e-6
    assert np.allclose(path, planned_path([(0.0, 0.0), (100.0, 0.0)], (obstacle,), 8.0))  # as if it were not there
    moved = np.array([50.0, 0.0]) + 18.0 * np.array([2.0, 3.0]) / math.hypot(2.0, 3.0)
    goal = planned_path([(0.0, 0.0), (52.0, 3.0)], (obstacle,), 8.0)
    assert np.allclose(goal[-1], moved)  # the goal pushed radially to the clearance


def test_a_root_does_not_drive_into_a_pocket_to_reach_a_waypoint_inside_an_obstacle():
    """Random field 23 of `fleet encounters obstacle-field` (seed 7): the waypoint (280, 65) lies
    inside an obstacle's clearance. Moved out to it, it lay in a pocket between three obstacles
    whose gaps (14.7, 15.9) are closed at the clearance of 8 from each edge, and the path went in
    and back: the root turned round in the pocket and stood there for good, the chain behind it.
    Left out, the path goes round, and every follower re-forms with no pair too close."""
    from launch.analysis.encounters import FieldDraw, obstacle_field, run_encounter, timed_as_shipped

    raw = load_raw(scenario_path("obstacle-field"))
    field = timed_as_shipped(raw, obstacle_field(raw, np.random.default_rng(np.random.SeedSequence(7).spawn(24)[23]), FieldDraw()))
    scenario = parse(field)
    root = scenario.robot("1")
    path = planned_path([root.pose[:2], *root.route.waypoints], scenario.obstacles, root.route.clearance)
    turns = np.abs(np.angle(np.exp(1j * np.diff(np.arctan2(*np.diff(path, axis=0).T[::-1])))))
    assert turns.max() < 2.0, turns.max()  # no hairpin
    result = run_encounter(field)
    assert result["reformed"] and result["unsafe_pairs"] == 0, result


def test_a_goal_walled_off_is_refused_and_the_scenario_names_the_waypoints():
    ring = tuple(Obstacle((100.0 + 20.0 * math.cos(a), 20.0 * math.sin(a)), 6.0) for a in np.linspace(0, 2 * math.pi, 12, endpoint=False))
    with pytest.raises(RouteError):
        planned_path([(0.0, 0.0), (100.0, 0.0)], ring, 8.0)
    raw = load_raw(scenario_path("obstacle-field"))
    raw["obstacles"] = [{"center": list(o.center), "radius": o.radius} for o in ring]
    raw["robots"][0]["waypoints"] = [[100.0, 0.0]]
    with pytest.raises(ScenarioError) as error:
        parse(raw)
    assert error.value.field == "robots.1.waypoints" and "route_clearance" in str(error.value)
    raw["defaults"]["safety"]["route_clearance"] = 0.0  # as given: the distance constraints alone
    assert parse(raw).robot("1").route.clearance == 0.0


def test_route_clearance_defaults_to_twice_the_safety_radius_and_margin_with_avoidance_and_0_without():
    path = scenario_path("obstacle-field")
    assert load(path).robot("1").route.clearance == 2 * (3.0 + 1.0)
    assert load(path, ["defaults.safety.avoid=false"]).robot("1").route.clearance == 0.0
    with pytest.raises(ScenarioError) as error:
        load(path, ["defaults.safety.route_clearance=-1"])
    assert error.value.field == "defaults.safety.route_clearance"


def test_a_root_no_longer_stops_in_front_of_obstacles_across_its_route():
    """Random field 2 of `fleet encounters obstacle-field` (seed 1): two obstacles 7.7 apart at
    the edges across the route. With the waypoints as given the root stops there at 11 s (5 steps
    standing; the chain was once left 400 behind, now it catches up). With the planned path the
    root never stands, every follower re-forms and no pair comes too close."""
    field = [((193.97, -5.40), 10.95), ((347.92, 73.94), 11.09), ((259.99, 31.16), 11.54), ((362.54, 45.85), 9.86),
             ((261.30, 60.64), 10.30), ((120.40, -20.30), 10.61)]
    raw = load_raw(scenario_path("obstacle-field"))
    raw["obstacles"] = [{"center": list(c), "radius": r} for c, r in field]
    raw["defaults"]["safety"]["route_clearance"] = 0.0
    given = run_summarised(parse(raw))[1]
    assert (given.inputs[:, 0, 0] < 1e-3).sum() > 0  # the root stands before the gap
    del raw["defaults"]["safety"]["route_clearance"]
    _, planned, summary = run_summarised(parse(raw))
    assert (planned.inputs[:, 0, 0] < 1e-3).sum() == 0 and summary["unsafe_pairs"] == []
    for rid, robot in summary["robots"].items():
        if robot["leader"] is not None:
            err = robot["final_error"]
            assert math.hypot(err["dx"], err["dy"]) <= 0.5 and abs(err["dtheta"]) <= 0.05, (rid, err)
    assert planned.poses[-1, 0, 0] > 600.0  # the root reached its route's last leg


def test_a_follower_whose_plan_intrudes_brakes_instead_of_driving_into_the_robot_ahead():
    """Random field 12 of `fleet encounters obstacle-field` (seed 1): without the emergency
    manoeuvres robots 4 and 5 come 3.53 apart among the obstacles (safety distance 6; 27 of the
    200 fields of seed 1 have such a pair). With them (the default) every pair and obstacle keeps
    its distance, and the steps it braked say so. (Traced first on field 106, before waypoints
    inside an obstacle were left out: robot 5's solved plan predicted an intrusion and drove on
    at 50 into robot 4, stopped 9 ahead.)"""
    from launch.analysis.encounters import FieldDraw, obstacle_field, timed_as_shipped

    raw = load_raw(scenario_path("obstacle-field"))
    raw = timed_as_shipped(raw, obstacle_field(raw, np.random.default_rng(np.random.SeedSequence(1).spawn(13)[12]), FieldDraw()))
    raw["defaults"]["safety"]["brake"] = False
    _, _, driven = run_summarised(parse(raw))
    assert driven["unsafe_pairs"] and driven["unsafe_pairs"][0]["between"] == ["robot 4", "robot 5"], driven["unsafe_pairs"]
    del raw["defaults"]["safety"]["brake"]
    scenario = parse(raw)
    braked = []
    record = run_in_process(scenario, inspect=lambda k, controllers, decisions: braked.extend(
        (k, d) for d in decisions if "braking" in d.status))
    assert braked and all(d.avoid in ("active", "relaxed") and d.u[0] == 0.0 for _, d in braked)
    summary = build_summary(scenario, record, mode="in-process")
    assert summary["unsafe_pairs"] == [], summary["unsafe_pairs"]


def test_a_follower_brakes_where_its_next_step_would_reach_the_robot_ahead_as_it_stands():
    """Random field 4 (seed 1): robot 2 slowed from 50 to 1.2 over six steps, each time away from
    the plan it had sent the step before (28.7 sent for the last, 1.2 applied). Robot 3 used those
    plans, one step old, and came 3.05 from robot 2 (safety distance 6). The one-step guard
    (agents/dualmode.py) brakes where the next step would end within the distance of where a robot
    stands now; with it no pair or obstacle comes under its distance, and the steps it braked say so."""
    field = [((311.4221085903298, 60.45394467912273), 13.910255307369656), ((372.85014346808475, 54.94232278133968), 9.447006518204686),
             ((159.17856343767534, -8.670676096889245), 10.84615090178675), ((343.8339449611722, 45.13690292692951), 8.70674750947597),
             ((450.30085628018463, 60.174221233890705), 11.346407796723314), ((410.2212201695075, 49.52700028766608), 14.394953302100486)]
    raw = load_raw(scenario_path("obstacle-field"))
    raw["obstacles"] = [{"center": list(c), "radius": r} for c, r in field]
    scenario = parse(raw)
    guarded = []
    record = run_in_process(scenario, inspect=lambda k, controllers, decisions: guarded.extend(
        d for d in decisions if "braking (its next step" in d.status))
    summary = build_summary(scenario, record, mode="in-process")
    assert summary["unsafe_pairs"] == [], summary["unsafe_pairs"]
    assert guarded and all(d.avoid in ("active", "relaxed") and d.u[0] == 0.0 for d in guarded)


def test_a_robot_in_a_scripted_roots_way_escapes_at_top_speed():
    """wedge7-scattered's Monte Carlo trial 83 (seed 1): robot 2 starts 7.0 from the root, beside
    its path, and the root drives at it at 30. The solver's plan (16.7, w = 1 from the Algorithm's
    zeros) left it 5.74 from the root at step 1 (safety distance 6). Of the emergency manoeuvres,
    top speed turning away keeps the most distance: with it no pair comes under the safety distance."""
    starts = {"2": [6.3702137865321085, 2.862858866951896, 0.5589604350766905],
              "3": [-3.1907451831272624, 8.019936083285529, -0.3172358423638313],
              "4": [-21.508264234744786, 21.112949687461555, -0.3319694095649338],
              "5": [-45.361197021169446, -4.524927822646017, 0.049846193944636075],
              "6": [-61.593180097412024, 52.2209443859757, -0.27422989509430423],
              "7": [-57.893552329406226, -63.79617035645748, -0.4164887060152809]}
    raw = load_raw(scenario_path("wedge7-scattered"))
    for robot in raw["robots"]:
        robot["pose"] = starts.get(robot["id"], robot["pose"])
    scenario = parse(raw)
    first = {}
    record = run_in_process(scenario, inspect=lambda k, controllers, decisions: first.setdefault(k, decisions))
    summary = build_summary(scenario, record, mode="in-process")
    assert summary["unsafe_pairs"] == [], summary["unsafe_pairs"]
    escaped = [d for d in first[0] if d.status.startswith("escaping")]
    assert escaped and all(d.u[0] == scenario.robot("2").limits.v_max for d in escaped)


def test_a_robot_that_cannot_stop_brakes_while_turning_away_in_an_obtuse_crossing():
    """crossing-formations' random encounter 181 (seed 1; 127 degrees): b3, which gives way to a3
    and cannot go slower than 15, drove at 15 then at 50 and came 5.58 from a3 (safety distance 6)
    with straight braking and the escapes. Braking at 15 while turning at w's bound keeps it clear."""
    from launch.analysis.encounters import encounter

    raw = load_raw(scenario_path("crossing-formations"))
    scenario = parse(encounter(raw, angle=127.33238220639234, offset=1.2790920964202375, speed=27.727116731213886))
    turning = []
    record = run_in_process(scenario, inspect=lambda k, controllers, decisions: turning.extend(
        d for d in decisions if d.status.startswith("braking") and d.u[0] == 15.0 and abs(d.u[1]) == 0.3))
    summary = build_summary(scenario, record, mode="in-process")
    assert summary["unsafe_pairs"] == [], summary["unsafe_pairs"]
    assert turning


def test_a_robot_others_rely_on_keeps_near_the_plan_it_sent_in_a_shallow_merge():
    """crossing-formations' random encounter 56 (seed 1; 4 degrees, the chains nearly alongside):
    b1-b3 avoid a3's predicted path, the plan a3 sent a step before. a3's MPC dropped its speed
    from the 35.8 it had sent to 15, and b3, 12 behind and unable to go slower than 15, came 5.55
    from it. With a3's input kept within a quarter of U's widths (8.75, 0.15) of the plan it sent
    while they are in range ([safety] compatible, the default), no pair comes under the safety
    distance, and every input of a robot relied on (its MPC's and its terminal law's) keeps within
    them of what it had sent, up to the QP's tolerance (agents/sqp.py: QP_PRIMAL_TOL)."""
    from launch.analysis.encounters import encounter

    raw = load_raw(scenario_path("crossing-formations"))
    scenario = parse(encounter(raw, angle=4.223265397293949, offset=-9.820149393581335, speed=32.95033431646461))
    a3 = scenario.robot("a3")
    assert a3.avoid.compatible == (8.75, 0.15) and scenario.relying_on("a3") == {"b1", "b2", "b3"}
    ids = [r.id for r in scenario.robots]
    steps = []
    record = run_in_process(scenario, inspect=lambda k, controllers, decisions: steps.append(decisions))
    summary = build_summary(scenario, record, mode="in-process")
    assert summary["unsafe_pairs"] == [], summary["unsafe_pairs"]
    changes = {}  # every robot relied on, every step but the emergency manoeuvres, terminal mode included
    for k in range(1, len(steps)):
        poses = {rid: record.poses[k, n] for n, rid in enumerate(ids)}
        for n, rid in enumerate(ids):
            decision = steps[k][n]
            if scenario.relied_on(rid, poses[rid], poses) and "braking" not in decision.status and "escaping" not in decision.status:
                changes.setdefault(rid, []).append(np.abs(decision.u - steps[k - 1][n].plan[0]))
    assert len(changes["a3"]) >= 5
    for rid, seen in changes.items():  # a2's step 6 came out 8.82 with daqp's default tolerance; its step 7 (terminal) 15.4
        assert np.all(np.max(seen, axis=0) <= np.array(a3.avoid.compatible) + 1e-6), (rid, np.max(seen, axis=0))
    off = parse(encounter(load_raw(scenario_path("crossing-formations"), ["defaults.safety.compatible=false"]),
                          angle=4.223265397293949, offset=-9.820149393581335, speed=32.95033431646461))
    assert build_summary(off, run_in_process(off), mode="in-process")["unsafe_pairs"]  # the positive control


def test_a_robot_standing_before_an_obstacle_turns_away_and_the_chain_reforms(monkeypatch):
    """Random field 78 of `fleet encounters obstacle-field` (seed 1): the root came to stand before
    an obstacle at its required distance (0.98 outside its safety radius, the margin 1), its
    target round it, and the MPC's linearised problem kept it there (turning raises the heading
    error before driving lowers the rest), the chain behind it. Solved again from guesses that
    turn on the spot and then drive (the root first at step 72), it gets round, and every
    follower re-forms with no pair too close; without the restarts the root and every follower
    stand there for good. (Fields 93 and 53, on which this was traced before, re-form without the
    restarts since the one-step rule's margin from plans and since waypoints inside an obstacle
    are left out.)"""
    from agents.dualmode import MPCController
    from launch.analysis.encounters import FieldDraw, obstacle_field

    raw = load_raw(scenario_path("obstacle-field"))
    scenario = parse(obstacle_field(raw, np.random.default_rng(np.random.SeedSequence(1).spawn(79)[78]), FieldDraw()))
    restarted = []
    record = run_in_process(scenario, inspect=lambda k, controllers, decisions: restarted.extend(
        k for d in decisions if "restarted turning" in d.status))
    summary = build_summary(scenario, record, mode="in-process")
    assert restarted and summary["unsafe_pairs"] == []
    for rid, robot in summary["robots"].items():
        if robot["leader"] is not None:
            err = robot["final_error"]
            assert math.hypot(err["dx"], err["dy"]) <= 0.5 and abs(err["dtheta"]) <= 0.05, (rid, err)
    with monkeypatch.context() as patched:
        patched.setattr(MPCController, "_stalled", lambda self, result: False)
        stuck = run_in_process(scenario)
    def driven(run):  # over the last 5 s, per robot
        return np.hypot(*np.diff(run.poses[-26:, :, :2], axis=0).T).sum(axis=1)
    assert (driven(record) > 100.0).all() and (driven(stuck) < 1.0).all(), (driven(record), driven(stuck))


def test_a_follower_far_behind_goes_round_an_obstacle_instead_of_standing_before_it():
    """Random field 151 of `fleet encounters obstacle-field` (seed 1): robot 2, hundreds behind its
    slot, stood before an obstacle for good, its solved plan intruding by 15.5 each step and braked.
    The terminal constraint was out of reach, and its slack was freed together with the distance
    constraints', whose penalty (1e5 per unit) the tracking cost outweighed. Freed one at a time
    (agents/sqp.py), the distance constraints stay hard, and every follower re-forms, no pair too
    close. (Where the solver's plan still intrudes the plan sent is kept if it does not,
    agents/dualmode.py; it was applied here until the one-step rule's margin from plans, and is
    no longer needed here.)"""
    from launch.analysis.encounters import FieldDraw, obstacle_field

    raw = load_raw(scenario_path("obstacle-field"))
    scenario = parse(obstacle_field(raw, np.random.default_rng(np.random.SeedSequence(1).spawn(152)[151]), FieldDraw()))
    summary = build_summary(scenario, run_in_process(scenario), mode="in-process")
    assert summary["unsafe_pairs"] == [], summary["unsafe_pairs"]
    for rid, robot in summary["robots"].items():
        if robot["leader"] is not None:
            err = robot["final_error"]
            assert math.hypot(err["dx"], err["dy"]) <= 0.5 and abs(err["dtheta"]) <= 0.05, (rid, err)


def test_a_follower_keeps_a_step_clear_of_where_the_plan_of_a_robot_it_gives_way_to_puts_it():
    """Random field 139 of `fleet encounters obstacle-field` (seed 5): robot 3, giving way to robot
    2's plan, which stood, drove off at 50 at step 79 as robot 2 drove off too (13.8), and they
    came 6.28 apart (7 required, safety distance 6). The one-step rule keeping its next step
    compatible's dv x dt more than the required distance from where robot 2's plan puts robot 2 a
    step on (agents/dualmode.py), no robot comes within another's margin or an obstacle's, and
    every follower re-forms. (Traced first on field 65 of seed 1, where robot 3 swerved into an
    obstacle's margin and stood there for good; since waypoints inside an obstacle are left out
    that field re-forms either way.)"""
    from agents.avoidance import Slots
    from launch.analysis.encounters import FieldDraw, obstacle_field, run_encounter, timed_as_shipped

    raw = load_raw(scenario_path("obstacle-field"))
    field = timed_as_shipped(raw, obstacle_field(raw, np.random.default_rng(np.random.SeedSequence(5).spawn(140)[139]), FieldDraw()))
    held = run_encounter(field)
    assert held["reformed"] and held["unsafe_pairs"] == 0 and held["min_ratio"] >= 7.0 / 6.0 - 1e-9, held
    with pytest.MonkeyPatch.context() as patched:
        patched.setattr(Slots, "next_positions", lambda self, p, neighbours, margins, dt: (np.zeros((0, 2)), np.zeros(0)))
        closer = run_encounter(field)
    assert closer["closest"] == ["2", "3"] and closer["min_distance"] < 6.5, closer
