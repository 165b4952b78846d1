"""Bad payloads of every kind, for the keys of a run (tests only)."""

from __future__ import annotations

import msgpack
import numpy as np

from protocol.messages import MAX_PAYLOAD, Clock, Decision, Pose, Poses, encode

ERRORS = {"dx": 0.0, "dy": 0.0, "dtheta": 0.0, "l": 0.0, "eta": 0.0}
FAR_FUTURE = 10**6  # beyond any receiver's acceptance window


def template(family: str, subject: str, k: int, rows: int):
    """A valid-looking message of `family` about `subject` at step k (as a dict on the wire);
    rows: the plan length of a decision, the number of robots of poses."""
    common = {"k": k, "t": 0.2 * k, "stamp_ns": 1}
    message = {
        "pose": lambda: Pose(**common, sender="world", robot=subject, pose=(0.0, 0.0, 0.0), u_applied=None, measured={}),
        "poses": lambda: Poses(**common, sender="world", poses=np.zeros((rows, 3)), applied=None, cmd_latency_ms={}),
        "clock": lambda: Clock(**common, sender="world", phase="start", steps=1, late={}, missing={}, rejected={}, lost={}, rejoined={}, detail=""),
        "decision": lambda: Decision(**common, sender=subject, u=(30.0, 0.0), plan=np.full((rows, 2), 30.0), mode="mpc", cost=0.0,
                                     solve_ms=0.1, status="", errors=ERRORS, leader_plan="received", step_ms=0.1, cpu_s=0.0,
                                     rejected={}),
    }[family]()
    return msgpack.unpackb(encode(message))


def bad_payloads(rng: np.random.Generator, family: str, subject: str, rows: int) -> list[bytes]:
    """One round of malformed, out-of-range, misaddressed or out-of-time payloads."""
    good = template(family, subject, FAR_FUTURE, rows)

    def with_(**changes):
        return msgpack.packb({**good, **changes})

    payloads = [
        rng.bytes(int(rng.integers(1, 300))),  # random bytes
        encode_truncated(good, rng),  # truncated msgpack
        b"",  # empty
        msgpack.packb([1, 2, 3]), msgpack.packb("pose"), msgpack.packb(7),  # wrong top-level type
        msgpack.packb({k: v for k, v in good.items() if k != "sender"}),  # a missing field
        with_(surplus=1),  # an extra field
        with_(v=99),  # wrong schema version
        with_(k="12"), with_(t=True), with_(sender=5),  # wrong types
        with_(t=float("nan")), with_(t=float("inf")),  # not finite
        with_(k=0), with_(k=FAR_FUTURE),  # from the past (a step 0 long gone), from the future
        with_(sender="intruder") if family == "decision" else with_(sender="robot"),  # sender does not match the key
        b"\x00" * (MAX_PAYLOAD + 1),  # over the limit
    ]
    for name, value in good.items():  # vectors and arrays: NaN, one entry short, one too many
        if isinstance(value, list) and value and isinstance(value[0], float):
            payloads += [with_(**{name: [float("nan")] * len(value)}), with_(**{name: value[:-1]}), with_(**{name: value + value[:1]})]
        elif isinstance(value, bytes) and len(value) >= 8:
            nan = np.full(len(value) // 8, np.nan).tobytes()
            payloads += [with_(**{name: nan}), with_(**{name: value[:-8]}), with_(**{name: value + value[:8]})]
    return payloads


def encode_truncated(good: dict, rng: np.random.Generator) -> bytes:
    data = msgpack.packb(good)
    return data[: int(rng.integers(1, len(data)))]


BIG = [b"\x92" + b"\x00" * (1 << 20), msgpack.packb({"v": 1, "blob": b"\x00" * (2 << 20)})]  # 1 MiB and 2 MiB
