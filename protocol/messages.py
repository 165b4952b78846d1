"""The messages of a run: one frozen dataclass per key family, msgpack on the wire.

Every message carries the schema version, its type, the step k, the sim time t, the sender
and stamp_ns (the sender's wall clock, time.time_ns(), for latency). Numbers travel as
float64, so nothing is rounded on the way: a run over Zenoh sees the same bits as a run in
one process.

`decode` is strict: payload size, msgpack, top-level type, schema version, message type,
exact field set, field types, finiteness, shapes and the sender against the key. Any
failure raises `MessageError` with one of `REASONS`, so callers can count rejections by
reason; nothing that fails reaches a controller. ("step", a well-formed message for a step its receiver is not at: from
the past, a replay, or the future; and "stale", a message too old when it is handled in real
time, are raised by the receivers, which know the current step and the clock.)
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import msgpack

SCHEMA_VERSION = 1
MAX_PAYLOAD = 64 * 1024  # bytes; the largest real message (telemetry) is well under 1 KiB
MAX_STEP = 10**9
REASONS = ("size", "msgpack", "structure", "schema", "type", "fields", "value", "finite", "shape", "sender", "step", "stale")
MODES = ("script", "feedback", "mpc", "terminal", "relaxed", "fallback", "singular")
CLOCK_PHASES = ("start", "step", "done", "abort")
ERROR_KEYS = ("dx", "dy", "dtheta", "l", "eta")


class MessageError(ValueError):
    def __init__(self, reason: str, detail: str):
        assert reason in REASONS, reason
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class Message:
    TYPE: ClassVar[str] = ""
    k: int
    t: float
    sender: str
    stamp_ns: int


@dataclass(frozen=True)
class Pose(Message):
    """The true pose q(k) of `robot`. World -> all, on world/pose/<robot>, at the start of step k.
    u_applied: the command the world integrated over [t_{k-1}, t_k) (None at k = 0)."""

    TYPE: ClassVar[str] = "pose"
    robot: str
    pose: tuple[float, float, float]
    u_applied: tuple[float, float] | None


@dataclass(frozen=True)
class Clock(Message):
    """World -> all, on world/clock: "start" before step 0, then "done" (after the final poses)
    or "abort" (with `detail`). late/missing: per-robot command counts (real-time mode);
    rejected: bad messages the world dropped, by reason; lost: robots whose liveliness token
    vanished, with the step at which the world noticed (the last loss of each). Progress within a run is the poses' k.
    ("step" is reserved for a per-step clock.)"""

    TYPE: ClassVar[str] = "clock"
    phase: str
    steps: int
    late: dict[str, int]
    missing: dict[str, int]
    rejected: dict[str, int]
    lost: dict[str, int]
    detail: str


@dataclass(frozen=True)
class State(Message):
    """q_j(k) as robot j measured it. Robot j -> its followers, on robot/<j>/state, during step k
    (the "measure or receive" of step 1a)."""

    TYPE: ClassVar[str] = "state"
    pose: tuple[float, float, float]


@dataclass(frozen=True)
class Plan(Message):
    """u_hat_j(.; k): H inputs starting at step k (= this message's k). Robot j -> its followers,
    on robot/<j>/plan, sent during step k-1 (Algorithm step 2d)."""

    TYPE: ClassVar[str] = "plan"
    plan: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class Cmd(Message):
    """u_j(k) = [v, w]. Robot j -> world, on robot/<j>/cmd, during step k."""

    TYPE: ClassVar[str] = "cmd"
    u: tuple[float, float]


@dataclass(frozen=True)
class Telemetry(Message):
    """What robot j did at step k. Robot j -> observers, on robot/<j>/telemetry.
    leader_plan: "received", "zeros" (k = 0), "shifted" (stale or missing, last one shifted),
    "lost" (shifted for more than H steps: degraded mode), "none" (root). leader_state: "received", "predicted", "none". step_ms: the controller's wall
    time this step; cpu_s: the process's CPU time so far; rejected: bad messages this robot has
    dropped so far, by reason."""

    TYPE: ClassVar[str] = "telemetry"
    mode: str
    cost: float | None
    solve_ms: float | None
    status: str
    errors: dict[str, float] | None
    leader_plan: str
    leader_state: str
    step_ms: float
    cpu_s: float
    rejected: dict[str, int]


TYPES: dict[str, type[Message]] = {c.TYPE: c for c in (Pose, Clock, State, Plan, Cmd, Telemetry)}


def now_ns() -> int:
    return time.time_ns()


# ---------------------------------------------------------------- encoding
def _wire(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_wire(v) for v in value]
    if isinstance(value, dict):
        return {k: _wire(v) for k, v in value.items()}
    if hasattr(value, "item"):  # numpy scalars
        return value.item()
    return value


def encode(message: Message) -> bytes:
    body = {"v": SCHEMA_VERSION, "type": message.TYPE}
    for f in fields(message):
        body[f.name] = _wire(getattr(message, f.name))
    return msgpack.packb(body, use_bin_type=True)


# ---------------------------------------------------------------- decoding
def _float(value, name):
    if type(value) is not float:
        raise MessageError("value", f"{name} must be a float64, got {type(value).__name__}")
    if not math.isfinite(value):
        raise MessageError("finite", f"{name} is {value}")
    return value


def _int(value, name, lo=0, hi=MAX_STEP):
    if type(value) is not int:
        raise MessageError("value", f"{name} must be an integer, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise MessageError("value", f"{name} = {value} out of [{lo}, {hi}]")
    return value


def _str(value, name, options=None, limit=256):
    if type(value) is not str or len(value) > limit:
        raise MessageError("value", f"{name} must be a string of at most {limit} characters")
    if options is not None and value not in options:
        raise MessageError("value", f"{name} = {value!r} is not one of {options}")
    return value


def _vector(value, name, n):
    if type(value) is list and len(value) == n and all(type(x) is float for x in value) and all(map(math.isfinite, value)):
        return tuple(value)  # the common case, checked in one pass; the rest says what is wrong
    if type(value) is not list:
        raise MessageError("value", f"{name} must be a list")
    if len(value) != n:
        raise MessageError("shape", f"{name} has {len(value)} entries, expected {n}")
    return tuple(_float(x, f"{name}[{i}]") for i, x in enumerate(value))


def _optional(check):
    return lambda value, name: None if value is None else check(value, name)


def _counts(value, name, limit=64):
    if type(value) is not dict or len(value) > limit:
        raise MessageError("value", f"{name} must be a map of at most {limit} entries")
    return {_str(k, f"{name} key", limit=64): _int(v, f"{name}[{k}]") for k, v in value.items()}


def _errors(value, name):
    if type(value) is not dict or sorted(value) != sorted(ERROR_KEYS):
        raise MessageError("value", f"{name} must map exactly {ERROR_KEYS}")
    return {k: _float(value[k], f"{name}.{k}") for k in ERROR_KEYS}


def _plan(value, name, length):
    if type(value) is not list:
        raise MessageError("value", f"{name} must be a list")
    if length is not None and len(value) != length:
        raise MessageError("shape", f"{name} has {len(value)} inputs, expected H = {length}")
    if not 1 <= len(value) <= 1000:
        raise MessageError("shape", f"{name} has {len(value)} inputs")
    return tuple(_vector(u, f"{name}[{m}]", 2) for m, u in enumerate(value))


_COMMON = {
    "k": lambda v, n: _int(v, n),
    "t": _float,
    "sender": lambda v, n: _str(v, n, limit=64),
    "stamp_ns": lambda v, n: _int(v, n, 0, 2**63 - 1),
}
_FIELDS = {
    "pose": {"robot": lambda v, n: _str(v, n, limit=64), "pose": lambda v, n: _vector(v, n, 3),
             "u_applied": _optional(lambda v, n: _vector(v, n, 2))},
    "clock": {"phase": lambda v, n: _str(v, n, CLOCK_PHASES), "steps": lambda v, n: _int(v, n),
              "late": _counts, "missing": _counts, "rejected": _counts, "lost": _counts, "detail": lambda v, n: _str(v, n, limit=1024)},
    "state": {"pose": lambda v, n: _vector(v, n, 3)},
    "plan": {},  # checked with its expected length below
    "cmd": {"u": lambda v, n: _vector(v, n, 2)},
    "telemetry": {"mode": lambda v, n: _str(v, n, MODES), "cost": _optional(_float), "solve_ms": _optional(_float),
                  "status": lambda v, n: _str(v, n, limit=256), "errors": _optional(_errors),
                  "leader_plan": lambda v, n: _str(v, n, ("received", "zeros", "shifted", "lost", "none")),
                  "leader_state": lambda v, n: _str(v, n, ("received", "predicted", "none")),
                  "step_ms": _float, "cpu_s": _float, "rejected": _counts},
}


def decode(payload: bytes, *, expect: str, subject: str, plan_length: int | None = None) -> Message:
    """Decode a message of type `expect` received on a key whose subject is `subject` (the
    robot of pose/state/plan/cmd/telemetry keys, "world" for the clock)."""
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
    spec = {**_COMMON, **_FIELDS[expect]}
    names = set(spec) | ({"plan"} if expect == "plan" else set())
    got = set(body) - {"v", "type"}
    if got != names:
        missing, extra = sorted(names - got), sorted(map(str, got - names))
        raise MessageError("fields", f"missing {missing}, unexpected {extra}")
    values = {name: check(body[name], name) for name, check in spec.items()}
    if expect == "plan":
        values["plan"] = _plan(body["plan"], "plan", plan_length)
    message = TYPES[expect](**values)
    owner = message.robot if expect == "pose" else message.sender
    sender_ok = (message.sender == "world" and owner == subject) if expect in ("pose", "clock") else (message.sender == subject)
    if not sender_ok:
        raise MessageError("sender", f"sender {message.sender!r} (about {owner!r}) on a key of {subject!r}")
    return message
