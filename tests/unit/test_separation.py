"""Separation: the summary's distances between robots and to obstacles, and the steps closer
than the safety distance (the sum of the safety radii). crossing-formations with avoidance off is
the positive control: its two formations drive through each other (tests/unit/test_avoidance.py has
the runs with avoidance on)."""

from __future__ import annotations

import numpy as np

from launch.analysis.runner import RunRecord
from launch.analysis.summary import separation
from protocol.scenario import parse
from tests.support import reference_run

OFF = "defaults.safety.avoid=false"


def test_two_formations_that_cross_come_closer_than_the_safety_distance():
    _, _, summary = reference_run("crossing-formations", (OFF,))
    pairs = {tuple(p["between"]): p for p in summary["unsafe_pairs"]}
    assert ("robot a1", "robot b1") in pairs, summary["unsafe_pairs"]
    assert all(p["min_distance"] < p["safety_distance"] == 6.0 for p in pairs.values())
    assert summary["robots"]["a1"]["separation"]["steps_unsafe"]["robot b1"] > 0


def test_the_chain_keeps_its_robots_apart():
    _, _, summary = reference_run("paper-c-chain5")
    assert summary["unsafe_pairs"] == []
    nearest = min(d for r in summary["robots"].values() for d in r["separation"]["min_distance"].values())
    assert 6.0 < nearest < 30.0, nearest  # positive control: the distances are real ones (slots are 20 apart)


def test_distances_to_robots_and_obstacles_are_exact_on_a_made_up_record():
    scenario = parse({"scenario": {"name": "t", "dt": 1.0, "duration": 2.0},
                      "robots": [{"id": "p", "pose": [0.0, 0.0, 0.0], "controller": "script", "script": [[1.0, 0.0, 2.0]],
                                  "safety": {"radius": 1.0}},
                                 {"id": "q", "pose": [10.0, 0.0, 0.0], "controller": "script", "script": [[1.0, 0.0, 2.0]]}],
                      "obstacles": [{"center": [0.0, 5.0], "radius": 2.0}]})
    poses = np.array([[[0, 0, 0], [10, 0, 0]], [[0, 2.5, 0], [3, 0, 0]], [[0, 4, 0], [8, 0, 0]]], dtype=float)
    record = RunRecord(robot_ids=("p", "q"), poses=poses, inputs=np.zeros((2, 2, 2)))
    per_robot, pairs = separation(scenario, record)
    p = per_robot["p"]
    assert p["min_distance"] == {"robot q": 3.905125, "obstacle 0": 1.0}  # |(0, 2.5) - (3, 0)|; |(0, 4) - (0, 5)| - 0
    assert p["steps_unsafe"] == {"robot q": 1, "obstacle 0": 2}  # p keeps 1 + 3 = 4 from q, 1 + 2 = 3 from the obstacle
    assert [pair["between"] for pair in pairs] == [["robot p", "obstacle 0"], ["robot p", "robot q"]]  # nearest first; q stays 5.8 >= 5 from it
