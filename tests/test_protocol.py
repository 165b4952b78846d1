"""Key expressions and messages: round trips, and strict rejection of everything else."""

from __future__ import annotations

import math

import msgpack
import pytest

from protocol.keys import Keys
from protocol.messages import (
    MAX_PAYLOAD, Clock, Cmd, MessageError, Plan, Pose, State, Telemetry, decode, encode, now_ns,
)

ERRORS = {"dx": 0.1, "dy": -0.2, "dtheta": 0.01, "l": 0.3, "eta": -0.02}
SAMPLES = {
    "pose": (Pose(k=3, t=0.6, sender="world", stamp_ns=now_ns(), robot="2", pose=(1.0, -2.5, 0.3), u_applied=(30.0, 0.1)), "2"),
    "clock": (Clock(k=0, t=0.0, sender="world", stamp_ns=now_ns(), phase="start", steps=300, late={}, missing={}, rejected={}, lost={}, detail=""), "world"),
    "state": (State(k=3, t=0.6, sender="2", stamp_ns=now_ns(), pose=(1.0, -2.5, 0.3)), "2"),
    "plan": (Plan(k=4, t=0.6, sender="2", stamp_ns=now_ns(), plan=tuple((30.0 + m, 0.1) for m in range(6))), "2"),
    "cmd": (Cmd(k=3, t=0.6, sender="2", stamp_ns=now_ns(), u=(30.0, -0.3)), "2"),
    "telemetry": (Telemetry(k=3, t=0.6, sender="2", stamp_ns=now_ns(), mode="mpc", cost=1.5, solve_ms=0.3, status="converged",
                            errors=ERRORS, leader_plan="received", leader_state="received", step_ms=0.5, cpu_s=1.0,
                            rejected={"msgpack": 2}), "2"),
}


@pytest.mark.parametrize("family", sorted(SAMPLES))
def test_round_trip_is_exact(family):
    message, subject = SAMPLES[family]
    assert decode(encode(message), expect=family, subject=subject, plan_length=6 if family == "plan" else None) == message


def test_floats_travel_as_float64():
    x = 0.1 + 0.2  # not representable in float32
    message = Cmd(k=0, t=0.0, sender="2", stamp_ns=1, u=(x, math.pi))
    assert decode(encode(message), expect="cmd", subject="2").u == (x, math.pi)


def _body(family):
    message, _ = SAMPLES[family]
    return msgpack.unpackb(encode(message))


def _reason(payload, family="plan", subject="2", plan_length=6):
    with pytest.raises(MessageError) as error:
        decode(payload, expect=family, subject=subject, plan_length=plan_length)
    return error.value.reason


def test_rejections_by_reason():
    pack = msgpack.packb
    good = _body("plan")
    assert _reason(b"") == "msgpack"
    assert _reason(b"\xc1\x00\xff") == "msgpack"
    assert _reason(encode(SAMPLES["plan"][0])[:-5]) == "msgpack"  # truncated
    assert _reason(b"x" * (MAX_PAYLOAD + 1)) == "size"
    assert _reason(pack([1, 2, 3])) == "structure"
    assert _reason(pack(42)) == "structure"
    assert _reason(pack({**good, "v": 2})) == "schema"
    assert _reason(pack({**good, "type": "cmd"})) == "type"
    assert _reason(pack({k: v for k, v in good.items() if k != "stamp_ns"})) == "fields"
    assert _reason(pack({**good, "extra": 1})) == "fields"
    assert _reason(pack({**good, "k": "3"})) == "value"
    assert _reason(pack({**good, "k": True})) == "value"
    assert _reason(pack({**good, "k": -1})) == "value"
    assert _reason(pack({**good, "plan": [[30, 0.1]] * 6})) == "value"  # integers are not float64
    assert _reason(pack({**good, "plan": [[float("nan"), 0.1]] * 6})) == "finite"
    assert _reason(pack({**good, "plan": [[float("inf"), 0.1]] * 6})) == "finite"
    assert _reason(pack({**good, "plan": [[30.0, 0.1]] * 5})) == "shape"
    assert _reason(pack({**good, "plan": [[30.0, 0.1, 0.0]] * 6})) == "shape"
    assert _reason(pack({**good, "plan": [[30.0, 0.1]] * 6}), subject="3") == "sender"
    assert _reason(msgpack.packb({**good, "t": msgpack.ExtType(1, b"x")})) == "value"


def test_world_messages_must_come_from_the_world_about_the_key_robot():
    pose = _body("pose")
    assert _reason(msgpack.packb(pose), family="pose", subject="3") == "sender"  # about robot 2, on robot 3's key
    assert _reason(msgpack.packb({**pose, "sender": "2"}), family="pose", subject="2") == "sender"


def test_keys():
    keys = Keys("run-1")
    assert keys.pose("2") == "fleet/run-1/world/pose/2"
    assert keys.robot("2", "plan") == "fleet/run-1/robot/2/plan"
    assert keys.parse("fleet/run-1/robot/2/plan") == ("plan", "2")
    assert keys.parse("fleet/run-1/world/pose/7") == ("pose", "7")
    assert keys.parse("fleet/run-1/world/clock") == ("clock", "world")
    assert keys.parse("fleet/run-2/robot/2/plan") is None  # another run
    assert keys.parse("fleet/run-1/robot/2/secret") is None
    assert keys.parse_alive("fleet/run-1/alive/robot/2/abc123") == ("robot", "2", "abc123")
    with pytest.raises(ValueError):
        Keys("bad/run")


def test_a_client_waits_for_a_router_that_starts_after_it_and_gives_up_on_none():
    import subprocess
    import sys
    import time

    import zenoh

    from launch.supervisor import free_port
    from protocol.bus import client_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    started = time.monotonic()
    with pytest.raises(zenoh.ZError):  # nobody listens: it gives up after its timeout
        client_session(endpoint, timeout=1.0)
    assert time.monotonic() - started >= 1.0
    router = subprocess.Popen(["bash", "-c", f"sleep 1; exec {sys.executable} -m launch.cli router --listen {endpoint}"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with client_session(endpoint, timeout=20.0) as session:  # the router comes up a second later
            assert str(session.zid())
    finally:
        router.terminate()
        router.wait(10)
    assert router.returncode in (143, -15)  # stopped by us, by PID; nothing left
