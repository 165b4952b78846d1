"""The messages of a run: one frozen dataclass per key family, msgpack on the wire.

    Pose      world -> robot j     world/pose/<j>          q_j(k), the pose of j's leader as measured, u(k-1)
    Poses     world -> observers   world/poses             every robot's q(k) and u(k-1), one message per step
    Decision  robot j -> all       robot/<j>/decision      u_j(k), the plan u_hat_j(.; k+1) (Algorithm step 2d),
                                                            and what j did (mode, J*, solve time, errors, ...)
    Clock     world -> all         world/clock             start, done, abort
    RecordReport  recorder -> launcher  recorder/report    the steps the recording holds, and the steps it has no poses of

Every message carries the schema version `v`, its `type`, the step `k`, the sim time `t`,
the `sender` and `stamp_ns` (the sender's wall clock, time.time_ns(), for latency). Scalars
and short vectors travel as msgpack float64; arrays (plans, the poses of a whole fleet) as
msgpack bin holding little-endian float64, so nothing is rounded on the way: a run over Zenoh
sees the same bits as a run in one process.

`decode` is strict: payload size, msgpack, top-level type, schema version, message type,
exact field set, field types (a float is a float64, an integer an integer, never a bool),
finiteness, shapes (a plan has its sender's H inputs, a fleet array its N rows) and the
sender against the key. Any failure raises `MessageError` with one of `REASONS`, so callers
count rejections by reason; nothing that fails reaches a controller. ("step", a well-formed
message for a step its receiver is not at, and "stale", a message too old when it is handled
in real time, are raised by the receivers, which know the current step and the clock.)

Decoding is written out per type (no generic field tables): it runs for every message a
process receives, and the checks in the common case cost a few microseconds.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import ClassVar

import msgpack
import numpy as np

SCHEMA_VERSION = 6
MAX_PAYLOAD = 64 * 1024  # bytes; the largest real message (the poses of 64 robots) is under 2 KiB
MAX_STEP = 10**9
MAX_ENTRIES = 4096  # entries of a map (robots of a run); the payload limit bounds it too
REASONS = ("size", "msgpack", "structure", "schema", "type", "fields", "value", "finite", "shape", "sender", "step", "stale")
MODES = ("script", "feedback", "mpc", "terminal", "relaxed", "fallback", "singular")
LEADER_PLAN = ("received", "zeros", "shifted", "lost", "none")
AVOID = ("off", "clear", "active", "relaxed")  # agents/dualmode.py
CLOCK_PHASES = ("start", "done", "abort", "event")
ERROR_KEYS = ("dx", "dy", "dtheta", "l", "eta")
WORLD = "world"
RECORDER = "recorder"


class MessageError(ValueError):
    def __init__(self, reason: str, detail: str):
        assert reason in REASONS, reason
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True, eq=False)
class Message:
    TYPE: ClassVar[str] = ""
    k: int
    t: float
    sender: str
    stamp_ns: int


@dataclass(frozen=True, eq=False)
class Pose(Message):
    """World -> robot j, on world/pose/<j>, at the start of step k: its true pose q_j(k), the
    poses of the robots j measures (`measured`: its leader's q_i(k), the Algorithm's step 1a
    "measure or receive"; empty for a root) and u_applied, the command the world integrated
    over [t_{k-1}, t_k) (None at k = 0). With collision avoidance, `measured` also holds every
    other robot within j's sensing reach (protocol/scenario: Scenario.sensing_reach)."""

    TYPE: ClassVar[str] = "pose"
    robot: str
    pose: tuple[float, float, float]
    u_applied: tuple[float, float] | None
    measured: dict[str, tuple[float, float, float]]
    changes: tuple = ()  # every change of the run the world has accepted (protocol/scenario/changes.py: Change), in order


@dataclass(frozen=True, eq=False)
class Poses(Message):
    """World -> observers, on world/poses, once per step (after the robots' own Pose messages):
    `poses` (N, 3) q(k) and `applied` (N, 2) u(k-1) (None at k = 0) of every robot, in the
    scenario's order; cmd_latency_ms: for each command applied over [t_{k-1}, t_k), from its
    sender's stamp to the world receiving it (each host's own clock)."""

    TYPE: ClassVar[str] = "poses"
    poses: np.ndarray
    applied: np.ndarray | None
    cmd_latency_ms: dict[str, float]
    changes: tuple = ()  # as Pose.changes


@dataclass(frozen=True, eq=False)
class Decision(Message):
    """Robot j -> world, j's followers and observers, on robot/<j>/decision, during step k:
    u = u_j(k) for the world; plan = u_hat_j(.; k+1), (H, 2), for j's followers (step 2d); and
    what j did. leader_plan: "received", "zeros" (k = 0), "shifted" (missing or late: the last
    one shifted), "lost" (shifted for more than H steps: degraded mode), "none" (root).
    step_ms: the controller's wall time this step; cpu_s: the process's CPU time so far;
    rejected: bad messages this robot has dropped so far, by reason. avoid, clearance: collision
    avoidance (agents/dualmode.py: "off", "clear", "active", "relaxed"; the smallest predicted
    distance minus the required one); near: the robots in its avoidance slots, nearest first."""

    TYPE: ClassVar[str] = "decision"
    u: tuple[float, float]
    plan: np.ndarray
    mode: str
    cost: float | None
    solve_ms: float | None
    status: str
    errors: dict[str, float] | None
    leader_plan: str
    step_ms: float
    cpu_s: float
    rejected: dict[str, int]
    avoid: str = "off"
    clearance: float | None = None
    near: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class Clock(Message):
    """World -> all, on world/clock: "start" before step 0, then "done" (after the final poses)
    or "abort" (with `detail`). late/missing: per-robot command counts (real-time mode);
    rejected: bad messages the world dropped, by reason; lost: robots whose liveliness token
    vanished, with the step at which the world noticed (the last loss of each); rejoined:
    robots that came back after a loss, with the step (the last return of each); plant: events
    at the plant's boundary by reason (a ROS 2 plant's rejected odometry, command time-outs).
    "event": something at the plant's boundary, said in `detail` (a time-out, bad odometry)."""

    TYPE: ClassVar[str] = "clock"
    phase: str
    steps: int
    late: dict[str, int]
    missing: dict[str, int]
    rejected: dict[str, int]
    lost: dict[str, int]
    rejoined: dict[str, int]
    detail: str
    plant: dict[str, int] = dataclasses.field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class RecordReport(Message):
    """Recorder -> launcher, on recorder/report, once, as the recording closes (k: the last step
    it logged): `logged` steps with the world's poses, and `missing`, the runs of steps
    [first, last] of which it received no poses (its host cut off, say) and which the recording
    therefore lacks; each is also an event in the recording. parts: the files it wrote
    ([recording] part_minutes)."""

    TYPE: ClassVar[str] = "record"
    logged: int
    missing: tuple[tuple[int, int], ...]
    parts: int = 1


TYPES: dict[str, type[Message]] = {c.TYPE: c for c in (Pose, Poses, Decision, Clock, RecordReport)}


_CLOCK_OFFSET_NS = 0  # test double (scenario faults.clock_offset): this process's wall clock is off by this much


def set_clock_offset(seconds: float) -> None:
    """Shift the stamps this process puts on its messages, as if its host's clock were off."""
    global _CLOCK_OFFSET_NS
    _CLOCK_OFFSET_NS = int(seconds * 1e9)


def now_ns() -> int:
    """The sender's wall clock, for `stamp_ns`. Receivers on other hosts must not compare it
    with their own clocks (nothing in the fleet does: ages are judged by steps and by local
    receive times, agents/process.py)."""
    return time.time_ns() + _CLOCK_OFFSET_NS


# ---------------------------------------------------------------- encoding
def _bin(array: np.ndarray) -> bytes:
    return np.ascontiguousarray(array, dtype="<f8").tobytes()


def _floats(values) -> list[float]:
    return [float(x) for x in values]


def encode(message: Message) -> bytes:
    body = {"v": SCHEMA_VERSION, "type": message.TYPE, "k": message.k, "t": float(message.t), "sender": message.sender,
            "stamp_ns": message.stamp_ns}
    if isinstance(message, Pose):
        body.update(robot=message.robot, pose=_floats(message.pose),
                    u_applied=None if message.u_applied is None else _floats(message.u_applied),
                    measured={rid: _floats(q) for rid, q in message.measured.items()}, changes=[c.wire() for c in message.changes])
    elif isinstance(message, Poses):
        body.update(poses=_bin(message.poses), applied=None if message.applied is None else _bin(message.applied),
                    cmd_latency_ms={rid: float(ms) for rid, ms in message.cmd_latency_ms.items()},
                    changes=[c.wire() for c in message.changes])
    elif isinstance(message, Decision):
        body.update(u=_floats(message.u), plan=_bin(message.plan), mode=message.mode,
                    cost=None if message.cost is None else float(message.cost),
                    solve_ms=None if message.solve_ms is None else float(message.solve_ms), status=message.status,
                    errors=None if message.errors is None else {k: float(message.errors[k]) for k in ERROR_KEYS},
                    leader_plan=message.leader_plan, step_ms=float(message.step_ms), cpu_s=float(message.cpu_s),
                    rejected=dict(message.rejected), avoid=message.avoid,
                    clearance=None if message.clearance is None else float(message.clearance), near=list(message.near))
    elif isinstance(message, Clock):
        body.update(phase=message.phase, steps=message.steps, late=dict(message.late), missing=dict(message.missing),
                    rejected=dict(message.rejected), lost=dict(message.lost), rejoined=dict(message.rejoined), detail=message.detail,
                    plant=dict(message.plant))
    elif isinstance(message, RecordReport):
        body.update(logged=message.logged, missing=[[a, b] for a, b in message.missing], parts=message.parts)
    else:
        raise TypeError(type(message))
    return msgpack.packb(body, use_bin_type=True)


# ---------------------------------------------------------------- decoding: field checks
def _float(value, name: str) -> float:
    if type(value) is not float:
        raise MessageError("value", f"{name} must be a float64, got {type(value).__name__}")
    if not math.isfinite(value):
        raise MessageError("finite", f"{name} is {value}")
    return value


def _opt_float(value, name: str) -> float | None:
    return None if value is None else _float(value, name)


def _int(value, name: str, lo: int = 0, hi: int = MAX_STEP) -> int:
    if type(value) is not int:
        raise MessageError("value", f"{name} must be an integer, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise MessageError("value", f"{name} = {value} out of [{lo}, {hi}]")
    return value


def _str(value, name: str, options=None, limit: int = 256) -> str:
    if type(value) is not str or len(value) > limit:
        raise MessageError("value", f"{name} must be a string of at most {limit} characters")
    if options is not None and value not in options:
        raise MessageError("value", f"{name} = {value!r} is not one of {options}")
    return value


def _vector(value, name: str, n: int) -> tuple[float, ...]:
    if type(value) is list and len(value) == n:
        for x in value:
            if type(x) is not float or not math.isfinite(x):
                break
        else:
            return tuple(value)  # the common case, in one pass; the rest says what is wrong
    if type(value) is not list:
        raise MessageError("value", f"{name} must be a list")
    if len(value) != n:
        raise MessageError("shape", f"{name} has {len(value)} entries, expected {n}")
    return tuple(_float(x, f"{name}[{i}]") for i, x in enumerate(value))


def _array(value, name: str, rows: int, cols: int) -> np.ndarray:
    """A (rows, cols) float64 array from msgpack bin (little-endian); read-only."""
    if type(value) is not bytes:
        raise MessageError("value", f"{name} must be bin (little-endian float64), got {type(value).__name__}")
    if len(value) != 8 * rows * cols:
        raise MessageError("shape", f"{name} has {len(value)} bytes, expected {rows} x {cols} float64")
    array = np.frombuffer(value, dtype="<f8")
    if not np.isfinite(array).all():
        raise MessageError("finite", f"{name} has non-finite entries")
    return array.reshape(rows, cols)


def _counts(value, name: str) -> dict[str, int]:
    if type(value) is not dict or len(value) > MAX_ENTRIES:
        raise MessageError("value", f"{name} must be a map of at most {MAX_ENTRIES} entries")
    return {_str(k, f"{name} key", limit=64): _int(v, f"{name}[{k}]") for k, v in value.items()}


def _names(value, name: str) -> tuple[str, ...]:
    if type(value) is not list or len(value) > MAX_ENTRIES:
        raise MessageError("value", f"{name} must be a list of at most {MAX_ENTRIES} names")
    return tuple(_str(x, f"{name}[{i}]", limit=64) for i, x in enumerate(value))


def _errors(value, name: str) -> dict[str, float] | None:
    if value is None:
        return None
    if type(value) is not dict or value.keys() != _ERROR_SET:
        raise MessageError("value", f"{name} must map exactly {ERROR_KEYS}")
    return {k: _float(value[k], f"{name}.{k}") for k in ERROR_KEYS}


def _latencies(value, name: str) -> dict[str, float]:
    if type(value) is not dict or len(value) > MAX_ENTRIES:
        raise MessageError("value", f"{name} must be a map of at most {MAX_ENTRIES} entries")
    return {_str(rid, f"{name} key", limit=64): _float(ms, f"{name}[{rid}]") for rid, ms in value.items()}


def _measured(value, name: str) -> dict[str, tuple[float, float, float]]:
    if type(value) is not dict or len(value) > MAX_ENTRIES:
        raise MessageError("value", f"{name} must be a map of at most {MAX_ENTRIES} entries")
    return {_str(rid, f"{name} key", limit=64): _vector(q, f"{name}[{rid}]", 3) for rid, q in value.items()}


_CHANGES: dict[bytes, object] = {}  # a run has a few changes, and every pose repeats them: decoded once


def _changes(value, name: str) -> tuple:
    from protocol.scenario.changes import MAX_CHANGES, Change
    from protocol.scenario.fields import ScenarioError

    if type(value) is not list or len(value) > MAX_CHANGES:
        raise MessageError("value", f"{name} must be a list of at most {MAX_CHANGES} changes")
    out = []
    for n, item in enumerate(value):
        packed = msgpack.packb(item, use_bin_type=True)
        change = _CHANGES.get(packed)
        if change is None:
            try:
                change = Change.from_wire(item, f"{name}[{n}]")
            except ScenarioError as error:
                raise MessageError("value", str(error)[:200]) from None
            if len(_CHANGES) < 4 * MAX_CHANGES:
                _CHANGES[packed] = change
        out.append(change)
    return tuple(out)


_ERROR_SET = frozenset(ERROR_KEYS)
_COMMON = ("v", "type", "k", "t", "sender", "stamp_ns")
_KEYS = {
    "pose": frozenset((*_COMMON, "robot", "pose", "u_applied", "measured", "changes")),
    "poses": frozenset((*_COMMON, "poses", "applied", "cmd_latency_ms", "changes")),
    "decision": frozenset((*_COMMON, "u", "plan", "mode", "cost", "solve_ms", "status", "errors", "leader_plan", "step_ms",
                           "cpu_s", "rejected", "avoid", "clearance", "near")),
    "clock": frozenset((*_COMMON, "phase", "steps", "late", "missing", "rejected", "lost", "rejoined", "detail", "plant")),
    "record": frozenset((*_COMMON, "logged", "missing", "parts")),
}


def _common(body: dict) -> tuple[int, float, str, int]:
    return (_int(body["k"], "k"), _float(body["t"], "t"), _str(body["sender"], "sender", limit=64),
            _int(body["stamp_ns"], "stamp_ns", 0, 2**63 - 1))


# ---------------------------------------------------------------- decoding: one function per type
def _pose(body: dict, subject: str, rows) -> Pose:
    k, t, sender, stamp = _common(body)
    robot = _str(body["robot"], "robot", limit=64)
    if sender != WORLD or robot != subject:
        raise MessageError("sender", f"a pose from {sender!r} about {robot!r} on the key of {subject!r}")
    applied = body["u_applied"]
    return Pose(k=k, t=t, sender=sender, stamp_ns=stamp, robot=robot, pose=_vector(body["pose"], "pose", 3),
                u_applied=None if applied is None else _vector(applied, "u_applied", 2),
                measured=_measured(body["measured"], "measured"), changes=_changes(body["changes"], "changes"))


def _poses(body: dict, subject: str, rows) -> Poses:
    if rows is None:
        raise ValueError("decoding poses needs the number of robots")
    k, t, sender, stamp = _common(body)
    if sender != WORLD:
        raise MessageError("sender", f"poses from {sender!r}")
    applied = body["applied"]
    return Poses(k=k, t=t, sender=sender, stamp_ns=stamp, poses=_array(body["poses"], "poses", rows, 3),
                 applied=None if applied is None else _array(applied, "applied", rows, 2),
                 cmd_latency_ms=_latencies(body["cmd_latency_ms"], "cmd_latency_ms"), changes=_changes(body["changes"], "changes"))


def _decision(body: dict, subject: str, rows) -> Decision:
    if rows is None:
        raise ValueError("decoding a decision needs its sender's plan length")
    k, t, sender, stamp = _common(body)
    if sender != subject:
        raise MessageError("sender", f"a decision from {sender!r} on the key of {subject!r}")
    return Decision(
        k=k, t=t, sender=sender, stamp_ns=stamp, u=_vector(body["u"], "u", 2), plan=_array(body["plan"], "plan", rows, 2),
        mode=_str(body["mode"], "mode", MODES), cost=_opt_float(body["cost"], "cost"),
        solve_ms=_opt_float(body["solve_ms"], "solve_ms"), status=_str(body["status"], "status"),
        errors=_errors(body["errors"], "errors"), leader_plan=_str(body["leader_plan"], "leader_plan", LEADER_PLAN),
        step_ms=_float(body["step_ms"], "step_ms"), cpu_s=_float(body["cpu_s"], "cpu_s"),
        rejected=_counts(body["rejected"], "rejected"), avoid=_str(body["avoid"], "avoid", AVOID),
        clearance=_opt_float(body["clearance"], "clearance"), near=_names(body["near"], "near"),
    )


def _clock(body: dict, subject: str, rows) -> Clock:
    k, t, sender, stamp = _common(body)
    if sender != WORLD:
        raise MessageError("sender", f"a clock from {sender!r}")
    return Clock(k=k, t=t, sender=sender, stamp_ns=stamp, phase=_str(body["phase"], "phase", CLOCK_PHASES),
                 steps=_int(body["steps"], "steps"), late=_counts(body["late"], "late"),
                 missing=_counts(body["missing"], "missing"), rejected=_counts(body["rejected"], "rejected"),
                 lost=_counts(body["lost"], "lost"), rejoined=_counts(body["rejoined"], "rejoined"), detail=_str(body["detail"], "detail", limit=1024),
                 plant=_counts(body["plant"], "plant"))


def _ranges(value, name: str) -> tuple[tuple[int, int], ...]:
    if type(value) is not list or len(value) > MAX_ENTRIES:
        raise MessageError("value", f"{name} must be a list of at most {MAX_ENTRIES} [first, last] pairs")
    ranges = []
    for item in value:
        if type(item) is not list or len(item) != 2:
            raise MessageError("shape", f"{name} entries must be [first, last]")
        first, last = _int(item[0], name), _int(item[1], name)
        if last < first:
            raise MessageError("value", f"{name} entry [{first}, {last}] ends before it begins")
        ranges.append((first, last))
    return tuple(ranges)


def _record(body: dict, subject: str, rows) -> RecordReport:
    k, t, sender, stamp = _common(body)
    if sender != RECORDER:
        raise MessageError("sender", f"a record report from {sender!r}")
    return RecordReport(k=k, t=t, sender=sender, stamp_ns=stamp, logged=_int(body["logged"], "logged"),
                        missing=_ranges(body["missing"], "missing"), parts=_int(body["parts"], "parts", 1))


_DECODERS = {"pose": _pose, "poses": _poses, "decision": _decision, "clock": _clock, "record": _record}


def decode(payload: bytes, *, expect: str, subject: str, rows: int | None = None) -> Message:
    """Decode a message of type `expect` received on a key whose subject is `subject` (the robot
    of pose and decision keys, "world" for poses and the clock). `rows`: the plan length H of
    the sender of a decision, the number of robots N for poses."""
    if len(payload) > MAX_PAYLOAD:
        raise MessageError("size", f"{len(payload)} bytes > {MAX_PAYLOAD}")
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as error:  # msgpack raises several unrelated types for malformed input
        raise MessageError("msgpack", f"{type(error).__name__}: {error}"[:200]) from None
    if type(body) is not dict:
        raise MessageError("structure", f"top level is {type(body).__name__}, not a map")
    if body.get("v") != SCHEMA_VERSION:
        raise MessageError("schema", f"schema version {body.get('v')!r}, expected {SCHEMA_VERSION}")
    if body.get("type") != expect:
        raise MessageError("type", f"message type {body.get('type')!r}, expected {expect!r}")
    expected = _KEYS[expect]
    if body.keys() != expected:
        missing, extra = sorted(expected - body.keys()), sorted(map(str, body.keys() - expected))
        raise MessageError("fields", f"missing {missing}, unexpected {extra}")
    return _DECODERS[expect](body, subject, rows)
