"""`fleet world`: the plant. It owns the true poses, integrates (1) for every robot with
world.model.step_poses, is the only publisher of poses, and never runs a controller. It is
also the robots' sensor: robot j's Pose carries the pose of its leader, measured at the same
instant as its own (the Algorithm's step 1a "measure or receive"), and, for a robot that avoids
collisions, the poses of the other robots within its sensing reach.

Lockstep (default): publish q(k) for every robot, wait for every robot's Decision(k),
integrate one dt with their commands u(k), repeat. Deterministic: a lockstep run reproduces
the in-process reference bit for bit.

Real time: step 0 waits for every robot's command (a start-up handshake); then step k is
integrated at wall time t0 + (k+1) dt / rtf with each robot's cmd(k) if it is in by then, else
its latest command (zero-order hold). The decisions wait in a FIFO channel that the world reads
once, at the deadline (no wake-up per robot); a cmd(k) that arrives after its step was
integrated counts as late, one that never arrives as missing. (Lockstep reads them as they
come: it waits for the last one.)

The plant (world/plant.py) is what the world drives: by default it integrates (1) itself; with
a scenario's [plant] kind = "ros2" it is the bridge to ROS 2 robots (world/ros2/), real time
only, which forwards each decision as a velocity command as it arrives, holds a missing one
for at most plant.cmd_timeout and then commands zero (an event), and publishes no Pose of a
robot whose odometry is stale (it is commanded zero until its odometry is fresh again).

Robot loss: the world watches every robot's liveliness token (keyed by instance, so a second
process cannot mask a dead one). When a robot's last token vanishes it is lost: in real time
its body is held still (v = w = 0) and the run goes on for everyone else; a new instance of it
(a restart) takes over from the current pose at the next step. In lockstep a lost robot stops
the run (abort): a restarted robot could not get back the messages of the step it missed, and
the run could not stay deterministic.

Changes (protocol/scenario/changes.py): the world holds the run's list of changes, the
scenario's [[change]] and those an operator asks for (a query on operator/change, answered with
the step it takes effect at or the one-line reason it cannot) and, with [supervision] on_lost =
"reparent", the repairs it makes itself (world/repair.py). Every Pose and Poses carries the whole
list, so every robot knows a change before its step and a robot restarted mid-run knows them all;
from a change's step on, the world measures each robot's leader of the changed scenario.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import zenoh

from protocol.bus import APPEARED, VANISHED, DelayLine, FaultyLink, Inbox, Rejections, Tap
from protocol.keys import WORLD, Keys
from protocol.lifecycle import GcWatch, SchedProbe, instance_id, settle_memory
from protocol.messages import Clock, MessageError, Pose, Poses, decode, encode, now_ns
from protocol.scenario import Scenario, ScenarioError
from protocol.scenario.changes import MAX_CHANGES, Change, apply, check_step, lead_steps, read_change
from world.plant import SimulatedPlant
from world.repair import rejoin, repair

PHASES = ("measure", "publish", "commands", "apply")  # of a world step, for its CPU per phase (timing.json)


class WorldAbort(RuntimeError):
    pass


class World:
    def __init__(self, *, scenario: Scenario, keys: Keys, session: zenoh.Session, log: logging.Logger,
                 mode: str = "lockstep", rtf: float = 1.0, expect: tuple[str, ...] = (), timeout: float = 60.0, plant=None):
        self.scenario, self.keys, self.session, self.log = scenario, keys, session, log
        self.plant = plant if plant is not None else SimulatedPlant(scenario)
        if self.plant.realtime_only and mode != "realtime":
            raise ValueError(f"a {scenario.plant.kind} plant runs in real time only (--mode realtime)")
        self.mode, self.rtf, self.timeout = mode, rtf, timeout
        self.ids = tuple(r.id for r in scenario.robots)
        self._index = {rid: n for n, rid in enumerate(self.ids)}
        self.leaders = {r.id: r.leader for r in scenario.robots}
        self.plan_lengths = {rid: scenario.plan_length(rid) for rid in self.ids}
        # collision avoidance: per robot that avoids, (its reach, the indices of the other robots)
        self.sensing = {rid: (reach, np.array([m for m in range(len(self.ids)) if m != n], dtype=np.int64))
                        for n, rid in enumerate(self.ids) if (reach := scenario.sensing_reach(rid)) is not None}
        self.expect = expect  # other roles to wait for before step 0, e.g. ("recorder",)
        self.rejections = Rejections(log)
        self.inbox = Inbox(self.rejections)  # liveliness; and the decisions in lockstep
        self.tap = Tap(self.rejections)  # the decisions in real time, read at each deadline
        self._cmd_link = None  # injected faults on the robots' commands as the world receives them
        if (link := scenario.faults.link("cmd")) is not None:
            rng = np.random.default_rng([scenario.faults.seed, *map(ord, WORLD)])
            self._cmd_link = FaultyLink(link, rng, self.inbox, DelayLine() if link.delay else None)
        self._latency_ms: dict[str, float] = {}  # of the commands applied over the last step
        self.late = {rid: 0 for rid in self.ids}
        self.missing = {rid: 0 for rid in self.ids}
        self._cmds: dict[int, dict[str, tuple[np.ndarray, int, int]]] = {}  # step -> robot -> (u, receive ns, stamp ns)
        self._applied = 0  # steps integrated: 0 .. _applied - 1
        self._overdue: dict[str, set[int]] = {rid: set() for rid in self.ids}  # recent steps integrated without their cmd
        self.overdue_steps: list[int] = []  # every step integrated without a live robot's cmd (late or missing), for timing.json
        self.instances: dict[tuple[str, str], set[str]] = {}  # (role, id) -> live instance ids
        self.lost: dict[str, int] = {}  # robot -> step at which its last token vanished
        self.lost_ns: dict[str, int] = {}
        self.rejoined: dict[str, int] = {}  # robot -> step at which an instance of it came back after a loss
        self._last_cmd_ns = {rid: 0 for rid in self.ids}  # wall ns the robot's last decision came in
        self.silent: set[str] = set()  # robots commanded zero after the plant's command time-out
        self.timeouts = {rid: 0 for rid in self.ids}
        self.duplicates = 0  # tokens of a second instance of a live robot (it refuses to run: agents/process.py)
        self.k = 0
        self.loop_s: float | None = None
        # per step, preallocated (a long run adds no objects): poses out (monotonic ns, wall ns),
        # last cmd in and deadline (real time) (wall ns, or 0), this thread's CPU ns and run-queue
        # wait ns, the machine's steal ms (cumulative)
        # per-step records, written into with np.full (not np.zeros, whose pages the kernel maps only when first written, so
        # that the process's memory crept up by their size over a run: 0.28 MB for 6,000 steps of `trace`)
        self.trace = np.full((scenario.steps, 6), 0, dtype=np.int64)
        self.steal = np.full(scenario.steps, 0.0)
        self.phase_cpu = np.full((scenario.steps, len(PHASES)), 0, dtype=np.int64)  # ns of this thread's CPU per phase of a step
        self.gc = GcWatch()
        self.ready_ns = self.start_ns = 0  # monotonic: every participant up; step 0 published
        self._probe = SchedProbe()
        self._deadline_ns = 0
        # changes: the run's list, the scenario after each, how many are in effect (guarded: operators' queries come on Zenoh's threads)
        self.initial = scenario
        self.lead = lead_steps(scenario, mode, rtf)  # steps between a change's announcement and its step
        self._changes_lock = threading.Lock()
        self.changes: list[Change] = []
        self._after: list[Scenario] = []
        for change in scenario.changes:
            self._accept(change)
        self._effective = self._announced = 0
        self.repairs: dict[str, int] = {}  # lost robot -> index of the change that repaired round it (-1: none could be)
        self._gone: dict[str, int] = {}  # robot -> monotonic ns its last token vanished, while it stays gone
        self.stopped: set[str] = set()  # robots held still: their root is lost (on_lost = "reparent")

    # ------------------------------------------------------------ bus
    def _publishers(self):
        block = zenoh.CongestionControl.BLOCK
        self._pose_pub = {rid: self.session.declare_publisher(self.keys.pose(rid), congestion_control=block) for rid in self.ids}
        self._poses_pub = self.session.declare_publisher(self.keys.poses, congestion_control=block)
        self._clock_pub = self.session.declare_publisher(self.keys.clock, congestion_control=block)

    FINAL_LINGER = 0.2  # s between the final clock message and closing the session

    def _clock(self, k: int, phase: str, detail: str = "") -> None:
        message = Clock(k=k, t=k * self.scenario.dt, sender=WORLD, stamp_ns=now_ns(), phase=phase,
                        steps=self.scenario.steps, late=self.late, missing=self.missing,
                        rejected=self.rejections.nonzero(), lost=self.lost, rejoined=self.rejoined, detail=detail,
                        plant=self.plant_counts())
        self._clock_pub.put(encode(message))
        if phase in ("done", "abort"):
            # the process closes its session next, and a close can drop what is still in Zenoh's
            # transmit queue: once, the final "done" never reached the launcher or the recorder
            # (both had the poses of step K published just before it), and the launcher failed a
            # good run. Give the queue time to drain.
            time.sleep(self.FINAL_LINGER)

    def plant_counts(self) -> dict[str, int]:
        """Events at the plant's boundary by reason (a ROS 2 plant's rejected odometry, its
        command time-outs); none for the simulated plant."""
        counts = dict(self.plant.counts())
        if any(self.timeouts.values()):
            counts["cmd_timeout"] = sum(self.timeouts.values())
        return counts

    def event(self, k: int, detail: str) -> None:
        """Something at the plant's boundary an operator must see: logged, and put on the clock
        key as an "event" (the recorder writes it into the recording)."""
        self.log.warning("step %d: %s", k, detail)
        self._clock(k, "event", detail)
        self.plant.say(detail)

    def _publish_poses(self, k: int, poses: np.ndarray, applied: np.ndarray | None, fresh: np.ndarray) -> None:
        """Each robot's Pose (its own and its leader's, measured now), then one Poses for
        observers. A robot whose own or leader's pose is not fresh (stale odometry) gets none."""
        t = k * self.scenario.dt
        q = {rid: tuple(map(float, poses[n])) for n, rid in enumerate(self.ids)}
        index = self._index
        with self._changes_lock:
            changes = tuple(self.changes)
        for n, rid in enumerate(self.ids):
            u = None if applied is None else (float(applied[n, 0]), float(applied[n, 1]))
            leader = self.leaders[rid]
            if not fresh[n] or (leader and not fresh[index[leader]]):
                continue
            measured = {leader: q[leader]} if leader else {}
            if rid in self.sensing:
                reach, others = self.sensing[rid]
                others = others[fresh[others]]
                near = others[np.hypot(*(poses[others, :2] - poses[n, :2]).T) <= reach] if len(others) else others
                measured.update((self.ids[m], q[self.ids[m]]) for m in near)
            message = Pose(k=k, t=t, sender=WORLD, stamp_ns=now_ns(), robot=rid, pose=q[rid], u_applied=u, measured=measured,
                           changes=changes)
            self._pose_pub[rid].put(encode(message))
        self._poses_pub.put(encode(Poses(k=k, t=t, sender=WORLD, stamp_ns=now_ns(), poses=poses, applied=applied,
                                         cmd_latency_ms=self._latency_ms, changes=changes)))

    def _drain(self, timeout: float, current: int) -> None:
        """Read the inbox for up to `timeout` seconds (returns after the first item), then the tap."""
        item = self.inbox.get(timeout)
        while item is not None:
            self._handle(item, current)
            item = self.inbox.get(0)
        for item in self.tap.drain():
            self._handle(item, current)

    def _handle(self, item, current: int) -> None:
        key, payload, received_ns = item
        if payload is APPEARED or payload is VANISHED:
            self._liveliness(key, payload is APPEARED, received_ns)
            return
        parsed = self.keys.parse(key)
        if parsed is None or parsed[0] != "decision" or parsed[1] not in self.ids:
            return
        if self._cmd_link is not None and not self._cmd_link.admit(item):
            return
        robot = parsed[1]
        try:
            cmd = decode(payload, expect="decision", subject=robot, rows=self.plan_lengths[robot])
            if cmd.k < self._applied:
                if cmd.k in self._overdue[robot]:  # real time: it missed its deadline, and arrives now
                    self._overdue[robot].discard(cmd.k)
                    self.missing[robot] -= 1
                    self.late[robot] += 1
                    if self.late[robot] <= 3:
                        self.log.warning("late cmd from robot %s for step %d (the world is at step %d)", robot, cmd.k, current)
                raise MessageError("step", f"cmd for step {cmd.k}, already integrated")
            if cmd.k > current:
                raise MessageError("step", f"cmd for step {cmd.k} while the world is at step {current}")
            if robot in self._cmds.setdefault(cmd.k, {}):
                raise MessageError("step", f"second cmd for step {cmd.k}")
        except MessageError as error:
            self.rejections.add(error, key)
            return
        self._cmds[cmd.k][robot] = (np.array(cmd.u), received_ns, cmd.stamp_ns)
        self._last_cmd_ns[robot] = received_ns
        if self.plant.forwards and cmd.k == current and self._applied == current and robot not in self.stopped:
            self.plant.command(self._index[robot], self._cmds[cmd.k][robot][0], received_ns)
            if robot in self.silent:
                self.silent.discard(robot)
                self.event(current, f"robot {robot} commands again")
        self.plant.observe(cmd.k, cmd)

    def _liveliness(self, key: str, appeared: bool, received_ns: int) -> None:
        parsed = self.keys.parse_alive(key)
        if parsed is None:
            return
        role, ident, instance = parsed
        live = self.instances.setdefault((role, ident), set())
        if appeared:
            if role == "robot" and not live and ident in self.lost:
                self.rejoined[ident] = self.k
                self.log.warning("robot %s is back (instance %s) at step %d", ident, instance, self.k)
            elif role == "robot" and live and instance not in live:
                self.duplicates += 1  # it sees the live instance's token and exits 2 before it sends anything
                self.log.warning("a second instance %s of robot %s while %s is live", instance, ident, ", ".join(sorted(live)))
            live.add(instance)
            if role == "robot":
                self._gone.pop(ident, None)
        else:
            live.discard(instance)
            if role == "robot" and not live and ident in self.ids and self.k < self.scenario.steps:
                self.lost[ident], self.lost_ns[ident] = self.k, received_ns
                self._gone[ident] = time.monotonic_ns()
                if self.leaders[ident] is None and self.mode == "realtime" and self.scenario.supervision.on_lost == "reparent":
                    # a root: its body is held still from this step on (_wait_realtime), and so, in the same step, its formation
                    self.stopped |= {r.id for r in self.scenario.robots if self.scenario.root_of(r.id) == ident}
                self.log.error("robot %s lost at step %d: its liveliness token vanished", ident, self.k)

    def alive(self, rid: str) -> bool:
        return bool(self.instances.get(("robot", rid)))

    # ------------------------------------------------------------ run
    def wait_for_participants(self) -> None:
        wanted = [("robot", rid) for rid in self.ids] + [(role, role) for role in self.expect]
        deadline = time.monotonic() + self.timeout
        while not all(self.instances.get(w) for w in wanted):
            if time.monotonic() > deadline:
                missing = [w for w in wanted if not self.instances.get(w)]
                raise WorldAbort(f"participants missing after {self.timeout:.0f} s: {missing}")
            self._drain(0.1, 0)
        self.lost.clear()
        self.rejoined.clear()
        self._gone.clear()
        try:
            self.plant.wait_ready(self.timeout)  # a ROS 2 plant: every robot's odometry is in
        except TimeoutError as error:
            raise WorldAbort(str(error)) from None
        self.ready_ns = time.monotonic_ns()
        self.log.info("all %d robots%s are up", len(self.ids), " and " + ", ".join(self.expect) if self.expect else "")

    def run(self) -> np.ndarray:
        self.inbox.watch_liveliness(self.session, self.keys.all_alive)
        if self.mode == "realtime" and not self.plant.forwards:
            self.tap.subscribe(self.session, self.keys.all_decisions)
        else:
            self.inbox.subscribe(self.session, self.keys.all_decisions)
        self._publishers()
        self._queryable = self.session.declare_queryable(self.keys.operator_change, self._on_change)
        token = self.session.liveliness().declare_token(self.keys.alive("world", WORLD, instance_id()))
        try:
            self.wait_for_participants()
            return self._loop()
        finally:
            self.plant.close()  # a ROS 2 plant: every robot commanded to zero, whatever ended the run
            token.undeclare()

    def _loop(self) -> np.ndarray:
        dt, K = self.scenario.dt, self.scenario.steps
        held = np.zeros((len(self.ids), 2))
        applied = None
        settle_memory()
        self._clock(0, "start")
        start = time.monotonic()
        self.start_ns = time.monotonic_ns()
        for k in range(K):
            self.k = k
            self._supervise(k)
            self._take_effect(k)
            c0 = time.thread_time_ns()
            poses, fresh = self.plant.measure(k)
            for detail in self.plant.drain_events():
                self.event(k, detail)
            c1 = time.thread_time_ns()
            self._publish_poses(k, poses, applied, fresh)
            c2 = time.thread_time_ns()
            out_mono, out_wall = time.monotonic_ns(), time.time_ns()
            cpu, wait, steal = self._probe.read()
            deadline_ns = 0
            if self.mode == "realtime" and k == 0:
                # step 0 waits for every robot (their first messages set up Zenoh's routes and
                # warm their controllers), then the wall clock starts
                inputs = self._wait_lockstep(0)
                start = time.monotonic() - dt / self.rtf
            elif self.mode == "lockstep":
                inputs = self._wait_lockstep(k)
            else:
                inputs = self._wait_realtime(k, held, start + (k + 1) * dt / self.rtf, fresh)
                deadline_ns = self._deadline_ns
            c3 = time.thread_time_ns()
            arrivals = [t for _, t, _ in self._cmds.get(k, {}).values()]
            self.trace[k] = (out_mono, out_wall, max(arrivals, default=0), deadline_ns, cpu, wait)
            self.steal[k] = steal
            held = inputs
            applied = inputs
            self._applied = k + 1
            # from the poses going out to each command coming in, both on this host's clock (a
            # sender's stamp is its own host's clock: never compared with ours)
            self._latency_ms = {rid: (recv - out_wall) / 1e6 for rid, (_, recv, _) in self._cmds.pop(k, {}).items()}
            self.plant.apply(k, inputs)
            self.phase_cpu[k] = (c1 - c0, c2 - c1, c3 - c2, time.thread_time_ns() - c3)
        self.k = K
        poses, fresh = self.plant.measure(K)
        self._publish_poses(K, poses, applied, fresh)  # the robots end on it: from here a vanishing token is no loss
        self._finish_counts(K)
        self.loop_s = time.monotonic() - start
        self._clock(K, "done")
        return poses

    # ------------------------------------------------------------ changes
    def _accept(self, change: Change) -> Scenario:
        """Add a change to the run's list (the caller holds the lock or is the only thread);
        raises ScenarioError if it cannot be made on the scenario the changes before it leave."""
        if self.changes and change.at < self.changes[-1].at:
            raise ScenarioError("at", f"step {change.at} is before change {len(self.changes)}'s step {self.changes[-1].at}")
        after = apply(self._after[-1] if self._after else self.initial, change)
        self._append(change, after)
        return after

    def _append(self, change: Change, after: Scenario) -> None:
        if len(self.changes) >= MAX_CHANGES:
            raise ScenarioError("change", f"the run has had {MAX_CHANGES} changes, the most it can")
        self.changes.append(change)
        self._after.append(after)

    def _take_effect(self, k: int) -> None:
        """Announce the changes accepted since the last step, and switch to those whose step is k
        (before the poses of step k go out)."""
        with self._changes_lock:
            new = list(enumerate(self.changes))[self._announced:]
        for n, change in new:
            self.event(k, f"change {n + 1} announced: {change.describe()}")
        self._announced += len(new)
        while self._effective < len(self.changes) and self.changes[self._effective].at <= k:
            with self._changes_lock:
                change, self.scenario = self.changes[self._effective], self._after[self._effective]
            self._effective += 1
            self.leaders = {r.id: r.leader for r in self.scenario.robots}
            self.event(k, f"change {self._effective} in effect: {change.describe()}")

    def _on_change(self, query) -> None:
        """An operator's change (on Zenoh's thread): accepted for a step still ahead, or refused
        with one line; nothing else happens to the run either way."""
        import msgpack

        try:
            try:
                request = msgpack.unpackb(query.payload.to_bytes(), raw=False) if query.payload is not None else None
            except Exception:  # msgpack raises several unrelated types for malformed input
                raise ScenarioError("change", "not a msgpack map") from None
            if not isinstance(request, dict) or set(request) - {"at", "kind", "robots"}:
                raise ScenarioError("change", "must be a map of at, kind, robots")
            kind = request.get("kind")
            if kind not in (None, "reshape", "route"):
                raise ScenarioError("kind", f"must be \"reshape\" or \"route\", got {kind!r}")
            with self._changes_lock:
                now, known = self.k, len(self.changes)
                base = self._after[-1] if self._after else self.initial
                last = self.changes[-1].at if self.changes else 0
            at = request.get("at")
            if at is None:
                at = max(now + self.lead, last)
            if type(at) is not int:
                raise ScenarioError("at", f"must be a step (an integer), got {at!r}")
            change = read_change({"robots": request.get("robots")}, at=at, kind=kind, origin="operator")
            check_step(change, self.scenario, now, self.lead)
            if change.at < last:
                raise ScenarioError("at", f"step {change.at} is before change {known}'s step {last}")
            after = apply(base, change)  # (outside the lock: parsing a new set point takes ~0.5 s, and the poses go on)
            with self._changes_lock:
                if len(self.changes) != known:
                    raise ScenarioError("change", "another change was accepted meanwhile: ask again")
                if self.k > now and change.at < self.k + self.lead:
                    raise ScenarioError("at", f"step {change.at} is too soon: the run is at step {self.k} now")
                self._append(change, after)
                number = len(self.changes)
        except ScenarioError as error:
            self.log.warning("operator change refused: %s", error)
            query.reply_err(msgpack.packb({"refused": str(error)}))
            return
        self.log.warning("operator change %d accepted: %s", number, change.describe())
        query.reply(query.key_expr, msgpack.packb({"change": number, "at": change.at, "t": change.at * self.scenario.dt}))

    def _supervise(self, k: int) -> None:
        """on_lost = "reparent" (real time): repair round a robot gone for rejoin_within, and let
        it back into its slot when it returns; stop the formation of a root that is gone (at once:
        its body stops where it is, and its followers would drive into it) until it is back."""
        if self.scenario.supervision.on_lost != "reparent" or self.mode != "realtime":
            return
        now, within = time.monotonic_ns(), self.scenario.supervision.rejoin_within
        for rid, gone_ns in list(self._gone.items()):
            root = self.leaders[rid] is None
            if rid in self.repairs or (now - gone_ns < within * 1e9 and not root):  # a root's formation stops at once
                continue
            change = repair(self._after[-1] if self._after else self.initial, rid, k + self.lead,
                            alive={r for r in self.ids if self.alive(r)})
            if change is None:
                self.repairs[rid] = -1
                if self.leaders[rid] is None:  # a root: its formation has nowhere to go, and is stopped
                    formation = [r.id for r in self.scenario.robots if self.scenario.root_of(r.id) == rid]
                    self.stopped |= set(formation)
                    self.event(k, f"robot {rid}, a root, lost: its formation ({', '.join(formation)}) "
                                  "is stopped, held still until it is back")
                else:
                    self.event(k, f"robot {rid} lost for {within:g} s: nothing to repair (it leads no robot)")
                continue
            self._try_accept(k, change, rid)
        for rid, index in list(self.repairs.items()):
            if index >= 0 and self.alive(rid):
                del self.repairs[rid]
                repaired = self.changes[index]
                back = rejoin(self._after[index - 1] if index else self.initial, self._after[-1], repaired, k + self.lead, rid)
                if back is not None:
                    self._try_accept(k, back, None)
            elif index < 0 and self.alive(rid):
                del self.repairs[rid]
                if self.stopped and self.leaders[rid] is None:
                    self.stopped -= {r.id for r in self.scenario.robots if self.scenario.root_of(r.id) == rid}
                    self.event(k, f"robot {rid}, a root, is back: its formation goes on")

    def _try_accept(self, k: int, change: Change, lost: str | None) -> None:
        try:
            with self._changes_lock:
                change = Change(at=max(change.at, self.changes[-1].at if self.changes else 0), robots=change.robots,
                                kind=change.kind, origin=change.origin, note=change.note)
                self._accept(change)
                number = len(self.changes)
        except ScenarioError as error:
            self.event(k, f"{change.note}: the repair cannot be made ({error})")
            if lost is not None:
                self.repairs[lost] = -1
            return
        if lost is not None:
            self.repairs[lost] = number - 1

    def timing(self) -> dict:
        """Per-run timing (timing.json), one entry per step k = 0 .. steps-1:
        published_ns   monotonic time the poses of step k were out
        latency_ms     from then to the last cmd(k) received (None if none came)
        slack_ms       real time: deadline minus the last cmd's arrival (negative: late)
        lag_ms         real time: how late the poses went out against the wall-clock schedule
        world_cpu_ms, world_wait_ms, steal_ms: over the step, the world's main thread on a CPU
                       and waiting for one, and the CPU time the host took from this machine
                       (the kernel's run delay: on 6.18 it can count a sleep as a wait, tens of
                       ms at a time; docs/performance.md, Soak)
        phase_cpu_ms   the main thread's CPU in each phase of step k (PHASES): measuring the plant,
                       publishing the poses, waiting for and reading the commands, applying them
        overdue_steps  real time: the steps integrated without some live robot's command (it came late or never)
        ready_ns, start_ns: monotonic times every participant was up and step 0 went out."""
        period_ns = int(self.scenario.dt / self.rtf * 1e9)
        n = int((self.trace[:, 0] > 0).sum())  # steps run
        out, wall, last, deadline, cpu, wait = (self.trace[:n, i] for i in range(6))
        realtime = self.mode == "realtime"

        def deltas(values, scale):
            return [round(float(d) / scale, 3) for d in np.diff(values)] + [None] if n else []
        return {
            "mode": self.mode, "steps": self._applied, "loop_s": self.loop_s,
            "ready_ns": self.ready_ns, "start_ns": self.start_ns,
            "published_ns": out.tolist(),
            "latency_ms": [round((b - a) / 1e6, 4) if b else None for a, b in zip(wall, last)],
            "slack_ms": [round((d - b) / 1e6, 3) if realtime and d and b else None for b, d in zip(last, deadline)],
            "lag_ms": [round((a - (d - period_ns)) / 1e6, 3) if realtime and d else None for a, d in zip(wall, deadline)],
            "world_cpu_ms": deltas(cpu, 1e6), "world_wait_ms": deltas(wait, 1e6), "steal_ms": deltas(self.steal[:n], 1.0),
            "phase_cpu_ms": {phase: np.round(self.phase_cpu[:n, i] / 1e6, 3).tolist() for i, phase in enumerate(PHASES)},
            "overdue_steps": list(self.overdue_steps),
            "gc": {"collections": self.gc.counts, "slow": [{"ns": t, "generation": g, "ms": ms} for t, g, ms in self.gc.slow]},
            "lost": {rid: {"step": k, "noticed_ns": self.lost_ns[rid]} for rid, k in self.lost.items()},
            "plant": self.plant.report(),
        }

    def _wait_lockstep(self, k: int) -> np.ndarray:
        deadline = time.monotonic() + self.timeout
        while len(self._cmds.get(k, {})) < len(self.ids):
            dead = [rid for rid in self.ids if not self.alive(rid) and rid not in self._cmds.get(k, {})]
            if dead:
                detail = f"robots {dead} lost at step {k}: lockstep cannot go on without them"
                self._clock(k, "abort", detail)
                raise WorldAbort(detail)
            if time.monotonic() > deadline:
                missing = sorted(set(self.ids) - set(self._cmds.get(k, {})))
                self._clock(k, "abort", f"no cmd for step {k} from {missing} within {self.timeout:.0f} s")
                raise WorldAbort(f"no cmd for step {k} from robots {missing} within {self.timeout:.0f} s")
            self._drain(0.5 if self.mode == "lockstep" else 0.005, k)  # real time: the decisions wait in the tap
        return np.array([self._cmds[k][rid][0] for rid in self.ids])

    def _wait_realtime(self, k: int, held: np.ndarray, deadline: float, fresh: np.ndarray) -> np.ndarray:
        """Integrate with the commands that are in at the deadline (the inbox meanwhile carries
        only liveliness events; the decisions are read from the tap once, now). A plant that
        forwards commands as they arrive reads them from the inbox instead, one by one. A
        missing command is held (for at most the plant's hold_s since the robot's last one,
        then zero); a robot without a fresh pose, or lost, is commanded zero."""
        self._deadline_ns = time.time_ns() + int((deadline - time.monotonic()) * 1e9)
        while (remaining := deadline - time.monotonic()) > 0:
            item = self.inbox.get(remaining)
            if item is not None:
                self._handle(item, k)
        self._drain(0, k)  # liveliness, then every decision that is in
        got = self._cmds.get(k, {})
        inputs = held.copy()
        hold_ns = None if self.plant.hold_s is None else self.plant.hold_s * 1e9
        now = time.time_ns()
        for n, rid in enumerate(self.ids):
            if rid in self.stopped:
                inputs[n] = 0.0  # its formation's root is lost: stopped where it is
            elif rid in got:
                inputs[n] = got[rid][0]
            elif not self.alive(rid) or not fresh[n]:
                inputs[n] = 0.0  # a lost robot is held still until an instance of it is back
            else:
                self.missing[rid] += 1  # becomes `late` if it still arrives
                self._overdue[rid].add(k)
                if not self.overdue_steps or self.overdue_steps[-1] != k:
                    self.overdue_steps.append(k)
                self._overdue[rid].discard(k - 100)  # a command 10 s late is gone: the set stays small
                if hold_ns is not None and now - self._last_cmd_ns[rid] > hold_ns:
                    inputs[n] = 0.0  # the plant's command time-out: zero, never a stale command
                    if rid not in self.silent:
                        self.silent.add(rid)
                        self.timeouts[rid] += 1
                        self.event(k, f"robot {rid}: no command for {(now - self._last_cmd_ns[rid]) / 1e6:.0f} ms "
                                      f"(time-out {self.plant.hold_s:g} s): commanded zero")
        return inputs

    def _finish_counts(self, K: int) -> None:
        """Real time: give commands still on their way a moment to arrive (and count as late)."""
        if self.mode == "realtime":
            self._drain(0.2, K)
