"""The recording's events (world/recording/milestones.py): milestones once, mode switches per robot."""

from types import SimpleNamespace

import numpy as np

from world.recording.milestones import STREAK, Milestones


def decision(mode: str, **fields) -> SimpleNamespace:
    return SimpleNamespace(mode=mode, avoid=fields.get("avoid", "off"), near=fields.get("near", ()),
                           clearance=fields.get("clearance"), rejected=fields.get("rejected", {}))


def run(steps: list[list[str | None]], pairs=None) -> Milestones:
    """Robot "1" the root (script), the others followers; None: no decision that step."""
    m = Milestones(("1", "2", "3"), np.array([True, False, False]))
    for k, modes in enumerate(steps):
        decisions = [None if mode is None else decision(mode) for mode in modes]
        m.step(k * 0.1, [("script" if j == 0 else None) if mode is None else mode for j, mode in enumerate(modes)], decisions,
               (pairs or {}).get(k, []))
    return m


def texts(m: Milestones) -> list[str]:
    return [text for _, text, _ in m.events]


def test_each_robot_enters_x_f_once_and_all_in_is_said_once():
    m = run([["script", "mpc", "mpc"], ["script", "terminal", "mpc"], ["script", "mpc", "terminal"],
             ["script", "terminal", "terminal"], ["script", "mpc", "terminal"], ["script", "terminal", "terminal"]])
    assert texts(m) == ["robot 2 enters X_f", "robot 3 enters X_f", "all 2 followers in X_f", "all 2 followers in X_f"]
    assert [(rid, text) for rid, _, text, _ in m.switches][:3] == [("2", "mpc -> terminal"), ("2", "terminal -> mpc"),
                                                                 ("3", "mpc -> terminal")]


def test_a_flickering_mode_is_one_streak_milestone_and_every_switch_per_robot():
    relaxed = [["script", "relaxed", "mpc"]] * (STREAK + 3)
    flicker = [["script", "relaxed" if k % 2 else "mpc", "mpc"] for k in range(20)]
    assert texts(run(relaxed)) == [f"robot 2: relaxed for {STREAK} steps in a row"]
    m = run(flicker)
    assert texts(m) == []  # never STREAK in a row
    assert len([s for s in m.switches if s[0] == "2"]) == 19  # every switch, in modes/2


def test_a_silent_robot_is_one_event_per_streak_and_its_return_says_how_long():
    m = run([["script", "mpc", "mpc"], ["script", None, "mpc"], ["script", None, "mpc"], ["script", None, "mpc"],
             ["script", "mpc", "mpc"], ["script", None, "mpc"]])
    assert texts(m) == ["robot 2: no decision (lost or late)", "robot 2: deciding again (mpc) after 3 steps without",
                        "robot 2: no decision (lost or late)"]


def test_a_pair_too_close_is_said_at_the_start_of_each_streak():
    close = {1: [(1, 2, -0.5)], 2: [(1, 2, -0.7)], 4: [(1, 2, -0.1)]}
    m = run([["script", "mpc", "mpc"]] * 5, pairs=close)
    assert texts(m) == ["robots 2 and 3 closer than their safety distance (by 0.50)",
                        "robots 2 and 3 closer than their safety distance (by 0.10)"]
