"""Key expressions and messages: round trips, and strict rejection of everything else."""

from __future__ import annotations

import dataclasses
import math
import signal

import msgpack
import numpy as np
import pytest

from protocol.keys import Keys
from protocol.messages import MAX_PAYLOAD, Clock, Decision, MessageError, Pose, Poses, RecordReport, decode, encode, now_ns
from protocol.scenario.changes import Change

ERRORS = {"dx": 0.1, "dy": -0.2, "dtheta": 0.01, "l": 0.3, "eta": -0.02}
PLAN = np.array([(30.0 + m, 0.1 * m) for m in range(6)])
SAMPLES = {  # (message, key subject, rows)
    "pose": (Pose(k=3, t=0.6, sender="world", stamp_ns=now_ns(), robot="2", pose=(1.0, -2.5, 0.3), u_applied=(30.0, 0.1),
                  measured={"1": (21.0, -2.0, 0.25)},
                  changes=(Change(at=10, robots={"2": {"leader": "1", "setpoint": [-20.0, 5.0]}}, origin="operator"),)), "2", None),
    "poses": (Poses(k=3, t=0.6, sender="world", stamp_ns=now_ns(), poses=np.arange(15.0).reshape(5, 3) / 7,
                    applied=np.arange(10.0).reshape(5, 2) / 3, cmd_latency_ms={"1": 0.4, "2": 0.5}), "world", 5),
    "decision": (Decision(k=3, t=0.6, sender="2", stamp_ns=now_ns(), u=(30.0, -0.3), plan=PLAN, mode="mpc", cost=1.5,
                          solve_ms=0.3, status="converged", errors=ERRORS, leader_plan="received", step_ms=0.5, cpu_s=1.0,
                          rejected={"msgpack": 2}), "2", 6),
    "clock": (Clock(k=0, t=0.0, sender="world", stamp_ns=now_ns(), phase="start", steps=300, late={}, missing={}, rejected={},
                    lost={}, rejoined={}, detail=""), "world", None),
    "record": (RecordReport(k=300, t=30.0, sender="recorder", stamp_ns=now_ns(), logged=292, missing=((32, 37), (40, 41))),
               "recorder", None),
}


def fields_of(message) -> dict:
    """A message's fields, arrays as their exact bytes and shape (so == compares bits)."""
    return {f.name: (v.shape, v.tobytes()) if isinstance(v, np.ndarray) else v
            for f in dataclasses.fields(message) for v in [getattr(message, f.name)]}


@pytest.mark.parametrize("family", sorted(SAMPLES))
def test_round_trip_is_exact(family):
    message, subject, rows = SAMPLES[family]
    decoded = decode(encode(message), expect=family, subject=subject, rows=rows)
    assert type(decoded) is type(message) and fields_of(decoded) == fields_of(message)


def test_floats_travel_as_float64():
    x = 0.1 + 0.2  # not representable in float32
    message, _, _ = SAMPLES["decision"]
    plan = np.full((6, 2), x)
    decoded = decode(encode(dataclasses.replace(message, u=(x, math.pi), plan=plan)), expect="decision", subject="2", rows=6)
    assert decoded.u == (x, math.pi) and decoded.plan.tobytes() == plan.tobytes()


def _body(family):
    message, _, _ = SAMPLES[family]
    return msgpack.unpackb(encode(message))


def _reason(payload, family="decision", subject="2", rows=6):
    with pytest.raises(MessageError) as error:
        decode(payload, expect=family, subject=subject, rows=rows)
    return error.value.reason


def test_rejections_by_reason():
    pack = msgpack.packb
    good = _body("decision")
    plan = good["plan"]
    assert _reason(b"") == "msgpack"
    assert _reason(b"\xc1\x00\xff") == "msgpack"
    assert _reason(encode(SAMPLES["decision"][0])[:-5]) == "msgpack"  # truncated
    assert _reason(b"x" * (MAX_PAYLOAD + 1)) == "size"
    assert _reason(pack([1, 2, 3])) == "structure"
    assert _reason(pack(42)) == "structure"
    assert _reason(pack({**good, "v": 1})) == "schema"
    assert _reason(pack({**good, "type": "pose"})) == "type"
    assert _reason(pack({k: v for k, v in good.items() if k != "stamp_ns"})) == "fields"
    assert _reason(pack({**good, "extra": 1})) == "fields"
    assert _reason(pack({**good, "k": "3"})) == "value"
    assert _reason(pack({**good, "k": True})) == "value"
    assert _reason(pack({**good, "k": -1})) == "value"
    assert _reason(pack({**good, "u": [30, 0.1]})) == "value"  # integers are not float64
    assert _reason(pack({**good, "u": [float("nan"), 0.1]})) == "finite"
    assert _reason(pack({**good, "u": [30.0]})) == "shape"
    assert _reason(pack({**good, "plan": [[30.0, 0.1]] * 6})) == "value"  # a plan is float64 bytes
    assert _reason(pack({**good, "plan": np.full((6, 2), np.nan).tobytes()})) == "finite"
    assert _reason(pack({**good, "plan": np.full((6, 2), np.inf).tobytes()})) == "finite"
    assert _reason(pack({**good, "plan": plan[:-16]})) == "shape"  # H = 5
    assert _reason(pack({**good, "plan": plan + plan[:8]})) == "shape"
    assert _reason(pack(good), subject="3") == "sender"
    assert _reason(pack({**good, "mode": "cruise"})) == "value"
    assert _reason(pack({**good, "errors": {**ERRORS, "dz": 0.0}})) == "value"
    assert _reason(msgpack.packb({**good, "t": msgpack.ExtType(1, b"x")})) == "value"
    record = _body("record")
    for bad, reason in ((["32-37"], "shape"), ([[37, 32]], "value"), ([[1, 2, 3]], "shape"), ({"32": 37}, "value")):
        assert _reason(pack({**record, "missing": bad}), family="record", subject="recorder", rows=None) == reason, bad
    assert _reason(pack({**record, "sender": "world"}), family="record", subject="recorder", rows=None) == "sender"
    poses = _body("poses")
    assert _reason(pack({**poses, "poses": poses["poses"][:-8]}), family="poses", subject="world", rows=5) == "shape"
    assert _reason(pack({**poses, "cmd_latency_ms": {"1": float("inf")}}), family="poses", subject="world", rows=5) == "finite"


def test_world_messages_must_come_from_the_world_about_the_key_robot():
    pose = _body("pose")
    assert _reason(msgpack.packb(pose), family="pose", subject="3", rows=None) == "sender"  # about robot 2, on robot 3's key
    assert _reason(msgpack.packb({**pose, "sender": "2"}), family="pose", subject="2", rows=None) == "sender"
    assert _reason(msgpack.packb({**_body("poses"), "sender": "2"}), family="poses", subject="world", rows=5) == "sender"
    assert _reason(msgpack.packb({**pose, "measured": {"1": [0.0, 0.0]}}), family="pose", subject="2", rows=None) == "shape"


def test_keys():
    keys = Keys("run-1")
    assert keys.pose("2") == "fleet/run-1/world/pose/2"
    assert keys.decision("2") == "fleet/run-1/robot/2/decision"
    assert keys.parse("fleet/run-1/robot/2/decision") == ("decision", "2")
    assert keys.parse("fleet/run-1/world/pose/7") == ("pose", "7")
    assert keys.parse("fleet/run-1/world/poses") == ("poses", "world")
    assert keys.parse("fleet/run-1/world/clock") == ("clock", "world")
    assert keys.parse(keys.record_report) == ("record", "recorder")
    assert keys.parse("fleet/run-2/robot/2/decision") is None  # another run
    assert keys.parse("fleet/run-1/robot/2/secret") is None
    assert keys.parse_alive("fleet/run-1/alive/robot/2/abc123") == ("robot", "2", "abc123")
    with pytest.raises(ValueError):
        Keys("bad/run")


def test_a_stop_that_lands_inside_decoding_is_not_taken_for_a_bad_message(monkeypatch):
    # decode() turns every msgpack error into MessageError("msgpack"); a stop signal whose
    # handler runs at that moment must still stop the process (Stop is a BaseException)
    import msgpack

    from protocol.lifecycle import Stop
    from protocol.messages import decode

    def interrupted(*args, **kwargs):
        raise Stop(signal.SIGINT)

    monkeypatch.setattr(msgpack, "unpackb", interrupted)
    with pytest.raises(Stop):
        decode(b"\x80", expect="pose", subject="1")


def test_a_pose_with_a_bad_change_is_rejected():
    good = _body("pose")
    change = good["changes"][0]
    for bad in ({**change, "at": "10"}, {**change, "kind": "teleport"}, {**change, "robots": {"2": {"pose": [0.0, 0.0, 0.0]}}},
                {**change, "extra": 1}, "reshape"):
        assert _reason(msgpack.packb({**good, "changes": [bad]}), "pose", "2", None) == "value", bad
    assert _reason(msgpack.packb({**good, "changes": [change] * 33}), "pose", "2", None) == "value"  # more than a run may have
