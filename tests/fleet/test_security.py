"""Access control on by default: per-run credentials, deny by default (launch/security/access.py).

Each test has a positive control in the same run, so that it cannot pass vacuously."""

from __future__ import annotations

import json
import os
import stat
import time

import msgpack
import numpy as np
import pytest
import zenoh

from protocol.bus import client_session
from protocol.keys import Keys
from tests.badinput import template
from tests.fleet.support import FleetUnderTest, session_as
from tests.support import assert_bit_identical, reference_run

LONG = ("--set", "scenario.duration=100.0")  # 500 lockstep steps: time to act during the run


class Tap:
    """A session that records every payload and liveliness key it sees on the run."""

    def __init__(self, session, keys: Keys):
        self.payloads, self.tokens = [], []
        session.declare_subscriber(keys.everything, lambda s: self.payloads.append((str(s.key_expr), s.payload.to_bytes())))
        session.liveliness().declare_subscriber(keys.prefix + "/alive/**", lambda s: self.tokens.append(str(s.key_expr)), history=True)

    def saw(self, payload: bytes) -> bool:
        return any(p == payload for _, p in self.payloads)


def test_credentials_are_private_and_required(tmp_path):
    with FleetUnderTest(tmp_path, "paper-c-chain5", *LONG) as fleet:
        fleet.wait_step(5)
        endpoint = fleet.info["router"]
        for path in [*(tmp_path / "security").iterdir(), tmp_path / "observer.json5"]:
            assert stat.S_IMODE(os.stat(path).st_mode) == 0o600, path
        with session_as(tmp_path, "observer", endpoint):  # positive control: valid credentials connect
            pass
        with pytest.raises(zenoh.ZError):
            client_session(endpoint, timeout=1.0).close()  # no credentials (1 s of retries: it never gets in)
        user, _ = json.loads((tmp_path / "security" / "robot-2.json").read_text()).values()
        with pytest.raises(zenoh.ZError):
            client_session(endpoint, (user, "not-the-password"), timeout=1.0).close()
        rc, err = fleet.finish()
    assert rc == 0, err[-2000:]


def test_a_robot_cannot_put_on_another_robots_keys_or_poses_or_declare_its_token(tmp_path):
    with FleetUnderTest(tmp_path, "paper-c-chain5", *LONG) as fleet:
        fleet.wait_step(20)
        keys, endpoint = Keys(fleet.info["run"]), fleet.info["router"]
        with session_as(tmp_path, "robot-3", endpoint) as watcher, session_as(tmp_path, "robot-2", endpoint) as robot2:
            tap = Tap(watcher, keys)
            time.sleep(0.3)
            forged = []
            for k in range(fleet.step + 1, fleet.step + 40):  # valid messages: they would change the run if delivered
                decision = {**template("decision", "3", k, 6), "stamp_ns": time.time_ns(), "plan": np.full((6, 2), 50.0).tobytes()}
                pose = {**template("pose", "4", k, 0), "stamp_ns": time.time_ns(), "measured": {"3": [0.0, 0.0, 0.0]}}
                forged += [(keys.decision("3"), msgpack.packb(decision)), (keys.pose("4"), msgpack.packb(pose))]
            for key, payload in forged:
                robot2.put(key, payload)
            forged_token = robot2.liveliness().declare_token(keys.alive("robot", "3", "forged"))
            control = b"robot 2 on its own decision key"
            robot2.put(keys.decision("2"), control)  # allowed: delivered (and rejected as garbage)
            own_token = robot2.liveliness().declare_token(keys.alive("robot", "2", "control"))
            time.sleep(1.0)
            assert tap.saw(control) and keys.alive("robot", "2", "control") in tap.tokens  # positive controls
            assert not any(tap.saw(payload) for _, payload in forged)
            assert keys.alive("robot", "3", "forged") not in tap.tokens
            forged_token.undeclare()
            own_token.undeclare()
        rc, err = fleet.finish()
    assert rc == 0, err[-2000:]
    _, _, reference = reference_run("paper-c-chain5", ("scenario.duration=100.0",))
    assert_bit_identical(fleet.summary, reference)  # the run's result is unchanged


def test_the_observer_receives_everything_and_can_put_nothing(tmp_path):
    with FleetUnderTest(tmp_path, "paper-c-chain5", *LONG) as fleet:
        fleet.wait_step(5)
        keys, endpoint = Keys(fleet.info["run"]), fleet.info["router"]
        with zenoh.open(zenoh.Config.from_file(str(tmp_path / "observer.json5"))) as observer, \
                session_as(tmp_path, "robot-4", endpoint) as receiver, session_as(tmp_path, "world", endpoint) as world:
            observed, received = Tap(observer, keys), Tap(receiver, keys)
            time.sleep(1.0)
            families = {keys.parse(k)[0] for k, _ in observed.payloads if keys.parse(k)}
            assert families >= {"pose", "poses", "decision"}, families
            assert any("/alive/robot/" in t for t in observed.tokens) and any("/alive/world/" in t for t in observed.tokens)
            attempt = b"an observer's put"
            for key in (keys.decision("2"), keys.pose("2"), keys.poses, keys.clock, keys.decision("4")):
                observer.put(key, attempt)
            token = observer.liveliness().declare_token(keys.alive("robot", "5", "observer"))
            control = b"the world's put"
            world.put(keys.pose("1"), control)  # positive control: the world may put poses
            time.sleep(1.0)
            assert received.saw(control)
            assert not received.saw(attempt)
            assert keys.alive("robot", "5", "observer") not in received.tokens
            token.undeclare()
        rc, err = fleet.finish()
    assert rc == 0, err[-2000:]


def test_tls_listener_refuses_a_client_without_a_valid_certificate(tmp_path):
    from launch.security.tls import make_tls

    with FleetUnderTest(tmp_path, "paper-c-chain5", "--tls", *LONG) as fleet:
        fleet.wait_step(5)
        endpoint = fleet.info["router"]
        assert endpoint.startswith("tls/127.0.0.1:")
        tls_dir = tmp_path / "tls"
        credentials = json.loads((tmp_path / "security" / "observer.json").read_text())
        auth = (credentials["user"], credentials["password"])
        valid = {"root_ca_certificate": str(tls_dir / "ca.pem"), "connect_certificate": str(tls_dir / "client.pem"),
                 "connect_private_key": str(tls_dir / "client.key"), "enable_mtls": True}
        with client_session(endpoint, auth, valid):  # positive control: the run's client certificate
            pass
        with pytest.raises(zenoh.ZError):
            client_session(endpoint, auth, {"root_ca_certificate": str(tls_dir / "ca.pem")}, timeout=1.0).close()  # no certificate
        stranger = make_tls(tmp_path / "stranger").client_config()
        with pytest.raises(zenoh.ZError):  # a certificate from another CA
            client_session(endpoint, auth, {**stranger, "root_ca_certificate": str(tls_dir / "ca.pem")}, timeout=1.0).close()
        with pytest.raises(zenoh.ZError):  # and no TLS at all
            client_session(endpoint.replace("tls/", "tcp/"), auth, timeout=1.0).close()
        rc, err = fleet.finish()
    assert rc == 0, err[-2000:]
    assert stat.S_IMODE(os.stat(tmp_path / "tls" / "client.key").st_mode) == 0o600


def test_a_second_robot_3_with_robot_3s_credentials_is_refused_and_sends_nothing(tmp_path):
    import subprocess

    import msgpack

    from tests.support import FLEET, scenario_path

    # 60 steps at twice the wall clock's rate (6 s): the second one's start and its 1-s claim wait fit in with room
    with FleetUnderTest(tmp_path, "paper-c-chain5", "--mode", "realtime", "--rtf", "2", "--set", "scenario.duration=12.0") as fleet:
        fleet.wait_step(5)
        keys, endpoint = Keys(fleet.info["run"]), fleet.info["router"]
        steps: list[int] = []
        with session_as(tmp_path, "observer", endpoint) as watcher:
            watcher.declare_subscriber(keys.decision("3"), lambda s: steps.append(msgpack.unpackb(s.payload.to_bytes())["k"]))
            second = subprocess.run([*FLEET, "agent", str(scenario_path("paper-c-chain5")), "--connect",
                                     endpoint, "--run", fleet.info["run"], "--robot", "3", "--mode", "realtime", "--auth",
                                     str(tmp_path / "security" / "robot-3.json")], capture_output=True, text=True, timeout=60)
            rc, err = fleet.finish()
            seen = list(steps)
    assert rc == 0, err[-2000:]
    assert second.returncode == 2, second.stderr[-2000:]
    lines = second.stderr.strip().splitlines()
    assert lines[-1].startswith("fleet agent: robot 3 is running already (instance ") and f"-{fleet.pid('agent-3')}-" in lines[-1], lines
    assert len(seen) > 20 and len(seen) == len(set(seen)), "a step of robot 3 was decided twice"  # one decision per step
    assert "3" not in fleet.summary["lost_robots"]
    assert "second instance" not in (tmp_path / "world.log").read_text()
