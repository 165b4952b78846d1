"""`fleet agent --robot ID`: one robot in its own OS process, wired to Zenoh.

Per step k (the Algorithm's step, see agents/dualmode.py):
  receive Pose(k) from the world: q_j(k) and the leader's q_i(k), measured (step 1a)
  have the leader's plan u_hat_i(.; k), from the Decision it sent during k-1 (zeros at k = 0)
  decide with the robot's controller         -> publish one Decision: u_j(k) for the world,
                                                u_hat_j(.; k+1) for j's followers (2d), and
                                                telemetry (mode, J*, solve time, errors, ...)
Only what arrives over Zenoh is used. Lockstep waits for every input of step k, so a run is
deterministic. A step costs the robot one wake-up: its Pose comes through a callback, while its
leader's Decisions and the clock wait in FIFO channels (no interpreter work on Zenoh's thread,
no wake-up) until the Pose has come; only if the leader's plan is not in yet (it normally is:
in lockstep the world waits for it before publishing the Pose) does the robot look again,
every POLL seconds, until it comes or its wait is over.

Real time: the robot waits for its leader's plan at most `wait` seconds (wall) after its own
pose. Then it uses the last plan it has, shifted to step k with its last input held as the
tail (the leader's terminal input cannot be computed here): leader_plan "shifted". After H
such steps in a row the last plan is used up: the robot is in degraded mode (leader_plan
"lost"), holding the last input it knew while it keeps measuring its leader, until its
leader's plans come back. Stale messages are rejected ("stale"), never applied: a pose that
came in more than three control periods before it is handled (both times on this host's
clock), and a leader's decision for a step more than three steps before the newest pose this
robot has (the world's step clock). No sender's stamp is compared with this host's clock, so
hosts need not agree on the time.

Only one process may be robot j: before it declares its liveliness token the agent looks for
a live instance of robot j (on any host, through the routers) and, if one stays for a second,
exits with DuplicateRobot (exit 2) before it has sent anything; two that start at once both
declare, see each other, and the one whose instance id sorts later leaves.

Collision avoidance (agents/avoidance.py): the world's Pose carries the poses of the robots
within this one's sensing reach (sensing range plus a lead). The agent subscribes to the
decisions of those of them it gives way to (protocol/scenario: Scenario.gives_way_to): those in
reach at the start before it declares its token, the others as they come into reach; a robot out
of reach for FORGET_STEPS steps is unsubscribed. So it receives their plans, not the whole
fleet's traffic. The robots within the sensing range are its neighbours: the plans of those it
gives way to are waited for like the leader's (lockstep) or shifted when late (real time), the
others stand where they are measured, exactly as the in-process runner (launch/analysis/runner.py)
hands them to the controller. The lead is what lets a subscription declared
when a robot comes into reach be in place before that robot's plan is needed.

Changes (protocol/scenario/changes.py): every Pose carries the run's list of changes. A change
is learned from the first pose that has it: the robot subscribes at once to a new leader's
decisions (the change takes effect LEAD_STEPS or more steps later, so the leader's plan of the
step before is in), and a worker thread applies it to the scenario and builds the new
controller, which can take seconds where the new set point's problem is not compiled yet. At
the change's step, before deciding, the robot switches to the changed scenario, its new leader
and, if the change restarts it, the new controller (a waypoint route from its pose then).

The world's liveliness token is watched: when it vanishes (world killed, router gone, or the
network cut between this host and the world's) the robot stops commanding (no poses come)
and waits: in real time for `supervision.rejoin_within` seconds, for the world to come back
(a cut link that returns), then it goes on from the newest pose; in lockstep, or when the
wait is over, it exits with an error.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import zenoh

from agents.avoidance import Neighbour, in_range
from agents.factory import build_controller
from agents.first_plans import predicted
from agents.geometry import formation_errors
from agents.plans import initial_plan
from agents.types import Observation
from protocol.bus import APPEARED, VANISHED, DelayLine, FaultyLink, Inbox, Rejections, Tap
from protocol.keys import WORLD, Keys
from protocol.lifecycle import instance_id, settle_memory
from protocol.messages import Decision, MessageError, Pose, decode, encode, now_ns
from protocol.scenario import Scenario, ScenarioError
from protocol.scenario.changes import Change, apply, restarted


class AgentAbort(RuntimeError):
    pass


class DuplicateRobot(RuntimeError):
    """Another process is robot j already (its instance id is in the message)."""


class Agent:
    AHEAD = 10  # steps: messages stamped further in the future are not kept
    WORLD_GRACE = 0.25  # s: the world's "done" may arrive just after its token vanishes
    CLAIM_WAIT = 1.0  # s: a dead instance's token vanishes when its router sees the link close
    STALE_STEPS = 3  # a leader's decision this many steps behind the newest pose is stale
    POLL = 0.002  # s: how often to look for a leader's plan that is not in when the pose is
    FORGET_STEPS = 20  # a robot out of sensing reach this long is unsubscribed from

    def __init__(self, *, scenario: Scenario, robot_id: str, keys: Keys, session: zenoh.Session, log: logging.Logger,
                 mode: str = "lockstep", rtf: float = 1.0, timeout: float = 60.0):
        self.scenario, self.robot_id, self.keys, self.session, self.log = scenario, robot_id, keys, session, log
        self.mode, self.timeout = mode, timeout
        period = scenario.dt / rtf
        self.wait = 0.5 * period
        self.max_age_ns = int(self.STALE_STEPS * period * 1e9)
        self.world_grace = max(self.WORLD_GRACE, scenario.supervision.rejoin_within if mode == "realtime" else 0.0)
        self.world_losses = 0
        self.scenario_at_start = scenario
        self.robot = scenario.robot(robot_id)
        self.leader = self.robot.leader
        self.controller = build_controller(scenario, robot_id)
        self.leader_plan_length = scenario.plan_length(self.leader) if self.leader else None
        self.avoid = self.robot.avoid
        self.gives_way = frozenset(scenario.gives_way_to(robot_id)) if self.avoid else frozenset()
        self.ignored = scenario.ignored_by(robot_id)
        self.watched: dict[str, int] = {}  # robots whose decisions this one subscribes to for avoidance -> last step in reach
        self.plans: dict[str, dict[int, np.ndarray]] = {}  # the neighbours' plans, by the first step a plan covers
        self.neighbour_shifted = 0  # neighbours' plans used shifted (late or missing)
        self.plan_lengths = {r.id: scenario.plan_length(r.id) for r in scenario.robots}  # looked up per message and step
        self.radii = {r.id: r.safety_radius for r in scenario.robots}
        self.ever_watched: set[str] = set()
        self.rejections = Rejections(log)
        self.inbox = Inbox(self.rejections)  # the robot's Pose and the world's liveliness: they wake the loop
        self.tap = Tap(self.rejections)  # the leader's decisions and the clock: read when the loop is awake
        self.k = 0  # the step this robot acts on next
        self.poses: dict[int, Pose] = {}
        self.leader_plans: dict[int, np.ndarray] = {}  # by the first step a plan covers
        self.finished: str | None = None  # "done" or "abort: ..."
        self.world_vanished_at: float | None = None
        self.shifted_in_a_row = 0
        self.controller_s = 0.0  # wall time in the controller
        self.stalls = {s.step: s.seconds for s in scenario.faults.stalls if s.robot == robot_id}
        self._pose_seen_at: float | None = None
        self._links: dict[str, FaultyLink] = {}
        self.initial_leader = self.leader
        self.known: list[Change] = []  # the run's changes, as the poses carry them
        self._built: list[tuple[Scenario, object] | None] = []  # per known change: the scenario after it, a prebuilt controller
        self._built_ready = threading.Condition()
        self._builder: threading.Thread | None = None
        self.applied = 0  # changes in effect

    # ------------------------------------------------------------ bus
    def _declare(self):
        keys, rid = self.keys, self.robot_id
        self.inbox.subscribe(self.session, keys.pose(rid))
        self.inbox.watch_liveliness(self.session, keys.alive_role("world"))
        self.tap.subscribe(self.session, keys.clock)
        if self.leader:
            self.tap.subscribe(self.session, keys.decision(self.leader))
        if self.avoid:  # the robots in reach at the start: subscribed before the world can start
            q = self.robot.pose
            start = {r.id: r.pose for r in self.scenario.robots if r.id in self.gives_way}
            for other in in_range(q, start, self.scenario.sensing_reach(rid)):
                self._watch(other, 0)
        self.pub = self.session.declare_publisher(keys.decision(rid), congestion_control=zenoh.CongestionControl.BLOCK)
        faults = self.scenario.faults
        links = {f: faults.link(f) for f in ("pose", "plan") if faults.link(f)}
        if links:
            rng = np.random.default_rng([faults.seed, *map(ord, rid)])
            delay_line = DelayLine() if any(link.delay for link in links.values()) else None
            self._links = {f: FaultyLink(link, rng, self.inbox, delay_line) for f, link in links.items()}

    def _watch(self, other: str, k: int) -> None:
        if other != self.leader:
            if other not in self.plans:  # (a leader to come has its plans collected here already)
                self.tap.subscribe(self.session, self.keys.decision(other))
                self.plans[other] = {}
            self.ever_watched.add(other)
            self.watched[other] = k

    def _unwatch_stale(self, k: int) -> None:
        for other in [o for o, seen in self.watched.items() if k - seen > self.FORGET_STEPS]:
            del self.watched[other]
            if other not in self._leaders_to_come():
                self.tap.unsubscribe(self.keys.decision(other))
                del self.plans[other]

    def _handle(self, item) -> None:
        key, payload, received_ns = item
        if payload is APPEARED or payload is VANISHED:
            if self.keys.parse_alive(key) is not None:
                self._world_token(payload is APPEARED)
            return
        parsed = self.keys.parse(key)
        if parsed is None:
            return
        family, subject = parsed
        try:
            if family == "clock":
                clock = decode(payload, expect="clock", subject=WORLD)
                if clock.phase in ("done", "abort"):
                    self.finished = clock.phase if clock.phase == "done" else f"abort: {clock.detail}"
            elif family == "pose" and subject == self.robot_id:
                if "pose" in self._links and not self._links["pose"].admit(item):
                    return
                pose = decode(payload, expect="pose", subject=subject)
                self._fresh_pose(pose, received_ns)
                self._learn(pose.changes)
                leader = self._leader_at(pose.k)
                if leader and leader not in pose.measured:
                    raise MessageError("value", f"a pose of step {pose.k} without the leader's measured pose")
                self._check_pose_step(pose)
                self.poses[pose.k] = pose
            elif family == "decision" and subject == self.leader:
                if "plan" in self._links and not self._links["plan"].admit(item):
                    return
                decision = decode(payload, expect="decision", subject=subject, rows=self.leader_plan_length)
                self._fresh_plan(decision)
                k = decision.k + 1  # the plan's first step
                self._check_step(k, k >= self.k and k not in self.leader_plans)
                self.leader_plans[k] = decision.plan
            elif family == "decision" and subject in self.plans:
                decision = decode(payload, expect="decision", subject=subject, rows=self.plan_lengths[subject])
                self._fresh_plan(decision)
                k = decision.k + 1
                self._check_step(k, k >= self.k and k not in self.plans[subject])
                self.plans[subject][k] = decision.plan
        except MessageError as error:
            self.rejections.add(error, key)

    # ------------------------------------------------------------ changes
    def _learn(self, changes: tuple[Change, ...]) -> None:
        """Take the changes not known yet: subscribe to new leaders now, build in the background."""
        if len(changes) <= len(self.known):
            return
        for change in changes[len(self.known):]:
            self.known.append(change)
            self._built.append(None)
            leader = change.robots.get(self.robot_id, {}).get("leader")
            if leader and leader != self.leader and leader not in self.plans:
                self.tap.subscribe(self.session, self.keys.decision(leader))
                self.plans[leader] = {}
        if self._builder is None or not self._builder.is_alive():
            self._builder = threading.Thread(target=self._build, name="changes", daemon=True)
            self._builder.start()

    def _build(self) -> None:
        """Worker: apply the known changes in order; prebuild this robot's controller where a
        change restarts it (not a waypoint route: that starts from the pose at the change)."""
        while True:
            with self._built_ready:
                todo = next((n for n, b in enumerate(self._built) if b is None), None)
                if todo is None:
                    return
                before = self._built[todo - 1][0] if todo else self.scenario_at_start
                change = self.known[todo]
            try:
                after = apply(before, change)
                robot = after.robot(self.robot_id)
                controller = (build_controller(after, self.robot_id)
                              if self.robot_id in restarted(before, after, change) and robot.controller != "waypoints" else None)
                built = (after, controller)
            except ScenarioError as error:  # the world checked it: this robot cannot make it (a different scenario file?)
                self.log.error("change %d cannot be made here: %s", todo + 1, error)
                built = (before, None)
            with self._built_ready:
                self._built[todo] = built
                self._built_ready.notify_all()

    def _leader_at(self, k: int) -> str | None:
        leader = self.initial_leader
        for change in self.known:
            if change.at <= k and "leader" in change.robots.get(self.robot_id, {}):
                leader = change.robots[self.robot_id]["leader"]
        return leader

    def _leaders_to_come(self) -> set[str]:
        return {c.robots[self.robot_id]["leader"] for c in self.known[self.applied:] if "leader" in c.robots.get(self.robot_id, {})}

    def _take_effect(self, k: int, pose) -> None:
        """Before deciding step k: switch to every known change whose step has come."""
        while self.applied < len(self.known) and self.known[self.applied].at <= k:
            n = self.applied
            waited = time.monotonic()
            with self._built_ready:
                while self._built[n] is None:
                    self._built_ready.wait(0.5)
            if (waited := time.monotonic() - waited) > 0.05:
                self.log.warning("change %d: waited %.2f s for its controller to be built", n + 1, waited)
            before = self.scenario
            after, controller = self._built[n]
            self.applied += 1
            if after is before:
                continue
            change = self.known[n]
            self.scenario, self.robot = after, after.robot(self.robot_id)
            if self.robot_id in restarted(before, after, change):
                self.controller = controller if controller is not None else build_controller(after, self.robot_id, pose=np.array(pose.pose))
            old, self.leader = self.leader, self.robot.leader
            if self.leader != old:
                if old is not None:
                    if old in self.watched:
                        self.plans[old] = self.leader_plans
                    else:
                        self.tap.unsubscribe(self.keys.decision(old))
                self.leader_plans = self.plans.pop(self.leader, {})  # collected since the change was learned
                self.watched.pop(self.leader, None)
                self.leader_plan_length = after.plan_length(self.leader) if self.leader else None
                self.shifted_in_a_row = 0
            if self.avoid:
                self.gives_way = frozenset(after.gives_way_to(self.robot_id))
                self.ignored = after.ignored_by(self.robot_id)
            self.log.info("step %d: change %d in effect (%s)", k, n + 1, change.kind)

    def _fresh_pose(self, pose, received_ns: int) -> None:
        """Real time: reject a pose that came in more than max_age ago (this host's clock, at
        both ends: the Inbox stamps what it receives), e.g. one queued while this robot hung."""
        if self.mode == "realtime" and (waited := time.time_ns() - received_ns) > self.max_age_ns:
            raise MessageError("stale", f"step {pose.k} pose came in {waited / 1e6:.0f} ms ago")

    def _fresh_plan(self, decision) -> None:
        """Real time: reject a leader's decision for a step STALE_STEPS or more before the newest
        pose this robot has: the world's step clock, not the leader's wall clock."""
        newest = max(self.poses, default=self.k)
        if self.mode == "realtime" and newest - decision.k > self.STALE_STEPS:
            raise MessageError("stale", f"step {decision.k} decision while the world is at step {newest}")

    def _world_token(self, appeared: bool) -> None:
        if appeared and self.world_vanished_at is not None:
            self.log.warning("the world's liveliness token is back after %.2f s", time.monotonic() - self.world_vanished_at)
            self.world_vanished_at = None
        elif not appeared and self.world_vanished_at is None:
            self.world_losses += 1
            self.world_vanished_at = time.monotonic()
            if self.world_grace > self.WORLD_GRACE:
                self.log.warning("the world's liveliness token vanished: waiting up to %.1f s for it to come back", self.world_grace)

    def _check_step(self, k: int, ok: bool) -> None:
        """The past, a replay or a duplicate; or more than AHEAD steps beyond the newest pose."""
        newest = max(self.k, max(self.poses, default=self.k))
        if self.mode == "realtime" and self.k == 0 and not self.poses:
            newest = self.scenario.steps  # a robot (re)started mid-run does not know the step yet
        if not ok or k > newest + self.AHEAD:
            raise MessageError("step", f"message for step {k} while robot {self.robot_id} is at step {self.k}")

    def _check_pose_step(self, pose) -> None:
        """Lockstep: the next steps only. Real time: any later step of the run, so that a robot
        that hung or was restarted catches up (the pose has passed the age check already, so
        it is the world's current one)."""
        ok = self.k <= pose.k <= self.scenario.steps and pose.k not in self.poses
        if self.mode == "lockstep" or not ok:
            self._check_step(pose.k, ok)

    # ------------------------------------------------------------ run
    def _live_instances(self) -> set[str]:
        replies = self.session.liveliness().get(self.keys.alive("robot", self.robot_id, "*"), timeout=2.0)
        found = set()
        for reply in replies:
            if reply.ok is not None and (parsed := self.keys.parse_alive(str(reply.ok.key_expr))) is not None:
                found.add(parsed[2])
        return found

    def check_alone(self) -> None:
        """Raise DuplicateRobot if another instance of robot j stays live for CLAIM_WAIT."""
        deadline = time.monotonic() + self.CLAIM_WAIT
        while live := self._live_instances():
            if time.monotonic() > deadline:
                raise DuplicateRobot(f"robot {self.robot_id} is running already (instance {', '.join(sorted(live))}): "
                                     "refusing to be a second one")
            time.sleep(0.1)

    def claim(self):
        """Declare this process robot j's only live instance (its liveliness token), or raise
        DuplicateRobot. Called after check_alone() and after the subscriptions are declared (the
        world publishes step 0 once every token is up: a subscription declared later could miss
        it); nothing has been sent by then."""
        own = instance_id()
        token = self.session.liveliness().declare_token(self.keys.alive("robot", self.robot_id, own))
        earlier = sorted(i for i in self._live_instances() if i != own and i < own)
        if earlier:  # we started at the same moment as another: the earlier id stays
            token.undeclare()
            raise DuplicateRobot(f"robot {self.robot_id} started twice at once; instance {earlier[0]} stays, {own} leaves")
        return token

    def run(self) -> str:
        self.check_alone()
        self._declare()
        token = self.claim()
        try:
            return self._loop()
        finally:
            token.undeclare()
            self.log.info("cpu %.3f s; %.3f s (wall) in the controller over %d steps; rejected %s%s",
                          time.process_time(), self.controller_s, self.k, self.rejections.nonzero(),
                          f"; avoidance: subscribed to the decisions of [{', '.join(sorted(self.ever_watched))}], "
                          f"their plans used shifted {self.neighbour_shifted} times" if self.avoid else "")

    def _loop(self) -> str:
        settle_memory()
        last_progress = time.monotonic()
        while True:
            item = self.inbox.get(self._timeout())
            while item is not None:
                self._handle(item)
                item = self.inbox.get(0)
            for item in self.tap.drain():
                self._handle(item)
            if self.finished is None and self.scenario.steps in self.poses:
                self.finished = "done"  # the world's final pose: its "done" follows, there is nothing left to decide
            if self.finished is not None:
                return self.finished
            if self.world_vanished_at is not None and time.monotonic() - self.world_vanished_at > self.world_grace:
                return (f"abort: the world's liveliness token vanished (world or router lost, or the network cut) "
                        f"and did not come back within {self.world_grace:.2f} s")
            stepped = False
            while self._try_step():  # every step that is ready (after a stall of the world, two can be)
                stepped = True
            if stepped:
                last_progress = time.monotonic()
            elif time.monotonic() - last_progress > self.timeout:
                raise AgentAbort(f"no progress at step {self.k} for {self.timeout:.0f} s")

    def _timeout(self) -> float:
        """How long to wait for the next wake-up: POLL while the pose is in but the leader's plan
        is not (it waits in the tap), until the world-loss grace runs out, else long (a pose, a
        liveliness change or a stop ends the wait)."""
        now = time.monotonic()
        waits = [1.0]
        if self._pose_seen_at is not None:
            waits.append(self.POLL)
        if self.world_vanished_at is not None:
            waits.append(self.world_vanished_at + self.world_grace - now)
        return max(0.0, min(waits))

    def _try_step(self) -> bool:
        newest = max(self.poses, default=-1)
        if self.mode == "realtime" and newest > self.k:
            # it fell behind (it hung, or the world published two steps at once after a stall of
            # its own): a command for an older step would come after the world integrated it, so
            # act on the newest pose
            self.k, self._pose_seen_at = newest, None
        if self.k not in self.poses:
            return False
        if self.k >= self.scenario.steps:
            return False  # the world's final pose: nothing to decide
        k, pose = self.k, self.poses[self.k]
        self._take_effect(k, pose)
        if self._pose_seen_at is None:
            self._pose_seen_at = time.monotonic()
        leader_pose = np.array(pose.measured[self.leader]) if self.leader else None
        leader_plan, plan_source = self._leader_plan(k)
        near = self._neighbours(k, pose) if self.avoid and not (self.leader and leader_plan is None) else ()
        if (self.leader and leader_plan is None) or near is None:
            newer = [s for s in self.poses if s > k]
            overdue = time.monotonic() - self._pose_seen_at > self.wait
            if self.mode == "realtime" and newer and overdue:  # this step cannot complete: move on to the newest pose
                self.k, self._pose_seen_at = max(newer), None
            return False  # still waiting for the leader or a neighbour
        if k in self.stalls:
            time.sleep(self.stalls.pop(k))  # test double: a control loop that hangs inside a step
        q_j = np.array(pose.pose)
        started = time.perf_counter()
        obs = Observation(k=k, pose=q_j, leader_pose=leader_pose, leader_plan=leader_plan, neighbours=near,
                          relied_on=self.scenario.relied_on(self.robot_id, pose.pose, pose.measured))
        decision = self.controller.step(obs)
        step_ms = (time.perf_counter() - started) * 1e3
        self.controller_s += step_ms * 1e-3
        self._publish(k, q_j, obs, decision, plan_source, step_ms)
        self.k += 1
        self._pose_seen_at = None
        self._forget_before(self.k - 1)
        return True

    def _forget_before(self, k: int) -> None:
        """Drop what is older than step k, keeping the newest plan: it may be all there is."""
        for old in [s for s in self.poses if s < k]:
            del self.poses[old]
        for plans in (self.leader_plans, *self.plans.values()):
            newest = max(plans, default=None)
            for old in [s for s in plans if s < k and s != newest]:
                del plans[old]

    def _neighbours(self, k: int, pose) -> tuple[Neighbour, ...] | None:
        """The robots within this one's sensing range, nearest first, with the plans u_hat(.; k)
        of those it gives way to and zeros (standing) for the others (as launch/analysis/runner.py's
        `neighbours`); None to keep waiting for a plan (lockstep, or real time until `wait` is
        over: then the last one shifted). Also keeps the subscriptions to the robots in reach."""
        measured = pose.measured
        for other in measured:
            if other in self.gives_way:
                self._watch(other, k)
        self._unwatch_stale(k)
        out = []
        for n in in_range(pose.pose, measured, self.avoid.range, exclude=self.robot_id):
            if n in self.ignored:
                continue  # it gives way to this robot ([safety] prioritised)
            plans = self.leader_plans if n == self.leader else self.plans.get(n)
            if k == 0:
                plan = predicted(self.scenario, self.avoid, n) if n in self.gives_way else initial_plan(self.plan_lengths[n])
            else:
                plan = initial_plan(self.plan_lengths[n]) if plans is None else plans.get(k)
            if plan is None:
                if not (self.mode == "realtime" and time.monotonic() - self._pose_seen_at > self.wait):
                    return None
                self.neighbour_shifted += 1
                plan = self._shifted(plans, k, self.plan_lengths[n])
            out.append(Neighbour(n, np.array(measured[n]), plan, self.radii[n]))
        return tuple(out)

    def _leader_plan(self, k: int) -> tuple[np.ndarray | None, str]:
        """(u_hat_i(.; k), its source), or (None, "") to keep waiting."""
        if not self.leader:
            return None, "none"
        if k == 0:
            return initial_plan(self.leader_plan_length), "zeros"
        plan = self.leader_plans.get(k)
        if plan is not None:
            self.shifted_in_a_row = 0
            return plan, "received"
        overdue = self.mode == "realtime" and time.monotonic() - self._pose_seen_at > self.wait
        if not overdue:
            return None, ""
        self.shifted_in_a_row += 1
        return self._shifted_plan(k), "shifted" if self.shifted_in_a_row <= self.leader_plan_length else "lost"

    def _shifted_plan(self, k: int) -> np.ndarray:
        return self._shifted(self.leader_plans, k, self.leader_plan_length)

    @staticmethod
    def _shifted(plans: dict[int, np.ndarray], k: int, length: int) -> np.ndarray:
        """The last plan advanced to step k, its last input held; zeros before any plan."""
        older = [s for s in plans if s < k]
        if not older:
            return initial_plan(length)
        start = max(older)
        plan = plans[start]
        shift = min(k - start, len(plan))
        return np.vstack([plan[shift:], np.repeat(plan[-1:], shift, axis=0)])

    def _publish(self, k, q_j, obs, decision, plan_source, step_ms) -> None:
        errors = None
        if self.leader:
            errors = formation_errors(obs.leader_pose, q_j, self.robot.setpoint.cartesian, self.robot.setpoint.polar)
        message = Decision(
            k=k, t=k * self.scenario.dt, sender=self.robot_id, stamp_ns=now_ns(), u=tuple(map(float, decision.u)),
            plan=decision.plan, mode=decision.mode, cost=decision.cost, solve_ms=decision.solve_ms,
            status=decision.status[:256], errors=errors, leader_plan=plan_source, step_ms=step_ms, cpu_s=time.process_time(),
            rejected=self.rejections.nonzero(), avoid=decision.avoid,
            clearance=decision.clearance if decision.clearance is not None and np.isfinite(decision.clearance) else None,
            near=tuple(n.id for n in obs.neighbours[: self.avoid.neighbours]) if self.avoid else (),
        )
        self.pub.put(encode(message))
