"""Host keys, the sealed launcher <-> daemon channel, and the command line of several hosts
(bad input exits 2 with one line naming what is wrong, before anything starts)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from launch.cli import main
from launch.hosts.daemon import HostDaemon
from launch.hosts.keys import FROM_HOST, TO_HOST, SealError, load_key, load_keys, make_keys
from tests.support import scenario_path

CHAIN = str(scenario_path("paper-c-chain5"))


@pytest.fixture
def keys(tmp_path):
    make_keys(tmp_path / "keys", ["B", "C"])
    return tmp_path / "keys"


def test_host_keys_are_private_and_kept(keys):
    for path in keys.iterdir():
        if path.name != "fleet-ca.pem":
            assert stat.S_IMODE(os.stat(path).st_mode) == 0o600, path
    assert stat.S_IMODE(os.stat(keys).st_mode) == 0o700
    before = (keys / "B.host").read_text()
    assert make_keys(keys, ["B", "D"]) == [keys / "D.host"]  # an existing host's key is kept
    assert (keys / "B.host").read_text() == before


def test_a_sealed_message_opens_only_with_its_hosts_key_and_direction(keys):
    b, c = load_keys(keys, ["B", "C"]).values()
    sealed = b.seal(TO_HOST, {"run": "r", "seq": 1, "op": "ping", "secret": "robot-3's password"})
    assert b.open(TO_HOST, sealed)["secret"] == "robot-3's password"  # positive control
    assert b"password" not in sealed
    with pytest.raises(SealError):
        c.open(TO_HOST, sealed)  # another host's key
    with pytest.raises(SealError):
        b.open(FROM_HOST, sealed)  # a request replayed as a report
    tampered = bytearray(sealed)
    tampered[-3] ^= 1
    with pytest.raises(SealError):
        b.open(TO_HOST, bytes(tampered))
    with pytest.raises(SealError):
        b.open(TO_HOST, b"\x93\x01\x02")
    assert b.zenoh_password != c.zenoh_password


class _Pub:
    def __init__(self):
        self.sent = []

    def put(self, payload):
        self.sent.append(payload)


def test_the_daemon_counts_and_drops_bad_requests_and_answers_good_ones(keys, tmp_path):
    import logging

    key = load_key(keys / "B.host")
    daemon = HostDaemon(name="B", key=key, connect="tcp/127.0.0.1:1", work=tmp_path / "work", log=logging.getLogger("t"))
    daemon.pub = _Pub()
    ping = key.seal(TO_HOST, {"run": "r1", "seq": 1, "op": "ping"})
    daemon._request(ping)
    assert len(daemon.pub.sent) == 1 and key.open(FROM_HOST, daemon.pub.sent[0])["re"] == 1  # positive control
    daemon._request(ping)  # a copy of a request already handled: ignored (the channel moving between sessions delivers such)
    daemon._request(b"garbage")
    daemon._request(load_key(keys / "C.host").seal(TO_HOST, {"run": "r1", "seq": 2, "op": "ping"}))  # C's key
    daemon._request(key.seal(TO_HOST, {"run": "r1", "seq": 3}))  # no op
    daemon._request(key.seal(TO_HOST, {"run": "r1", "seq": 0, "op": "ping"}))  # older than the last: a replay
    assert daemon.rejected == 4 and len(daemon.pub.sent) == 1
    daemon._request(key.seal(TO_HOST, {"run": "r1", "seq": 4, "op": "start", "name": "x", "args": [], "fork": True}))
    reply = key.open(FROM_HOST, daemon.pub.sent[-1])
    assert "no run r1 open" in reply["error"]  # a request out of turn is answered with an error, not obeyed


BAD_RUNS = {
    "placement without --listen": (["--place", "B=3"], "--listen ENDPOINT is needed"),
    "an unknown robot placed": (["--place", "B=3,9", "--listen", "tcp/198.18.0.10:7447"], "--place.B: unknown robot '9'"),
    "a robot placed twice": (["--place", "B=3", "--place", "C=3", "--listen", "tcp/198.18.0.10:7447"], "--place.C"),
    "no = in --place": (["--place", "B", "--listen", "tcp/198.18.0.10:7447"], "--place B: must be HOST=ID,ID"),
    "a bad --listen": (["--place", "B=3", "--listen", "198.18.0.10:7447"], "--listen '198.18.0.10:7447' must be"),
    "tcp --listen with --tls": (["--place", "B=3", "--listen", "tcp/198.18.0.10:7447", "--tls"], "must be tls/"),
    "insecure placement": (["--place", "B=3", "--listen", "tcp/198.18.0.10:7447", "--insecure"], "--insecure cannot place"),
}


@pytest.mark.parametrize("case", sorted(BAD_RUNS))
def test_bad_placement_exits_2_with_one_line_before_anything_starts(case, tmp_path, capsys, monkeypatch):
    import launch.local.fleet

    args, expected = BAD_RUNS[case]
    started = []
    monkeypatch.setattr(launch.local.fleet, "run_fleet", lambda **kw: started.append(kw) or 0)
    assert main(["run", CHAIN, "--run-dir", str(tmp_path / "run"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err
    assert not started and not (tmp_path / "run").exists()


def test_a_missing_host_key_exits_2_naming_the_file(tmp_path, capsys, keys):
    code = main(["run", CHAIN, "--run-dir", str(tmp_path / "run"), "--place", "Z=3", "--listen", "tcp/127.0.0.1:7447",
                 "--keys", str(keys), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith(f"fleet run: {keys / 'Z.host'}: no such host key file"), err
    assert not (tmp_path / "run").exists()


def test_fleet_host_and_fleet_keys_refuse_bad_arguments(tmp_path, capsys, keys):
    assert main(["host", "--name", "B", "--key", str(keys / "C.host"), "--connect", "tcp/127.0.0.1:7447"]) == 2
    assert "is host 'C''s key, not 'B''s" in capsys.readouterr().err
    assert main(["host", "--name", "B", "--key", str(tmp_path / "none.host"), "--connect", "tcp/127.0.0.1:7447"]) == 2
    assert "no such host key file" in capsys.readouterr().err
    assert main(["host", "--name", "B", "--key", str(keys / "B.host"), "--connect", "127.0.0.1"]) == 2
    assert "--connect '127.0.0.1' must be" in capsys.readouterr().err
    assert main(["keys", "B/1", "--dir", str(tmp_path / "k2")]) == 2
    assert "host name 'B/1'" in capsys.readouterr().err
    Path(tmp_path / "bad.host").write_text("{}")
    assert main(["host", "--name", "B", "--key", str(tmp_path / "bad.host"), "--connect", "tcp/127.0.0.1:7447"]) == 2
    assert "not a host key file" in capsys.readouterr().err


class _Session:
    """Enough of a Zenoh session for RemoteHost to declare its publisher and subscribers on."""

    def declare_publisher(self, key):
        return None

    def declare_subscriber(self, key, callback, **options):
        return None

    def liveliness(self):
        return self


def test_a_daemon_moving_its_channel_is_no_outage_whichever_token_arrives_first_but_a_vanished_one_is(keys):
    import logging

    from launch.hosts.remote import RemoteHost

    host = RemoteHost("B", load_key(keys / "B.host"), _Session(), "run", logging.getLogger("test"))
    host._events = [("token", (True, "old"))]
    host.poll()
    assert host.reachable and host.unreachable == []
    host._events = [("token", (False, "old")), ("token", (True, "new"))]  # the move, the old token's end seen first
    host.poll()
    assert host.reachable and host.unreachable == []
    host._events = [("token", (False, "new"))]  # a cut link: an outage, open until the token returns
    host.poll()
    assert not host.reachable and len(host.unreachable) == 1 and host.unreachable[0][1] is None
    host._events = [("token", (True, "new"))]
    host.poll()
    assert host.reachable and host.unreachable[0][1] is not None
