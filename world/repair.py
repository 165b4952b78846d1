"""Repair on loss ([supervision] on_lost = "reparent"): the change the world makes when a robot
has been gone for `supervision.rejoin_within`, and the one it makes when that robot comes back.

The rule: the lost robot's first follower (in the order of [[robots]]) takes its place: its
leader and its set point. The lost robot's other followers follow that one, with their own set
points. So a chain 1-2-3-4-5 that loses 3 becomes 1-2-4-5 with 4 in 3's slot and 5 in 4's old
place relative to it: the chain closes up, every robot behind the gap moves up one slot, and the
graph stays a tree (a robot only ever takes a leader from above it). A lost robot with no
followers needs no repair; its body is held still by the world (it is avoided like any robot).

With a spare (`spare = true`: a follower outside the formation, trailing where the scenario
puts it; nobody follows it): the first spare in [[robots]] that is alive takes the lost robot's
place, its leader and set point, and is a spare no more; the lost robot's followers follow it
with their own set points, so the formation is whole again. A lost spare needs no repair.

A lost root is not repaired: the followers have no route of their own, and driving the root's
script from another robot's pose would take the formation where nobody asked. The world stops its
formation instead (world/process.py: every robot of it held still, an event) until the root is
back.

A robot that comes back rejoins at its old slot: the robots the repair moved get back the
leaders and set points they had before it, unless a later change has moved them since (then
they stay, and the returning robot simply has no followers). Where a spare took its place, the
spare keeps it and the returning robot becomes the spare, trailing where the spare was.
"""

from __future__ import annotations

from protocol.scenario import Scenario
from protocol.scenario.changes import Change


def _fields(scenario: Scenario, robot_id: str) -> dict:
    robot = scenario.robot(robot_id)
    return {"leader": robot.leader, "setpoint": list(robot.setpoint.cartesian)}


def repair(scenario: Scenario, lost: str, at: int, alive=None) -> Change | None:
    """The change that closes the formation round `lost` at step `at`, or None (a root, a spare,
    or no followers and no spare). alive: the robots that can take a slot (default all)."""
    robot = scenario.robot(lost)
    followers = [r.id for r in scenario.robots if r.leader == lost]
    if robot.leader is None or robot.spare:
        return None
    spare = next((r.id for r in scenario.robots if r.spare and r.id != lost and (alive is None or r.id in alive)), None)
    if spare is not None:
        robots = {spare: {**_fields(scenario, lost), "spare": False}}
        robots.update({f: {"leader": spare} for f in followers if f != spare})
        return Change(at=at, robots=robots, kind="repair", origin="supervision", note=f"robot {lost} lost; spare {spare} takes its slot")
    if not followers:
        return None
    first, *others = followers
    robots = {first: _fields(scenario, lost)}
    for other in others:
        robots[other] = {"leader": first}
    return Change(at=at, robots=robots, kind="repair", origin="supervision", note=f"robot {lost} lost")


def rejoin(before: Scenario, now: Scenario, repaired: Change, at: int, robot_id: str) -> Change | None:
    """The change that gives `repaired`'s robots back their places of `before` (the scenario
    before the repair), for those the scenario in effect `now` still has as the repair left them;
    where a spare took its place, `robot_id` becomes the spare (where the spare was)."""
    spare = next((rid for rid, fields in repaired.robots.items() if fields.get("spare") is False), None)
    if spare is not None:
        back = {robot_id: {**_fields(before, spare), "spare": True}}
        return Change(at=at, robots=back, kind="repair", origin="supervision", note=f"robot {robot_id} back: it is the spare now")
    back = {}
    for rid, fields in repaired.robots.items():
        robot = now.robot(rid)
        still = robot.leader == fields["leader"] and ("setpoint" not in fields or list(robot.setpoint.cartesian) == fields["setpoint"])
        if still:
            back[rid] = _fields(before, rid)
    if not back:
        return None
    return Change(at=at, robots=back, kind="repair", origin="supervision", note=f"robot {robot_id} back: it rejoins at its slot")
