"""The launcher's side of a fleet over several hosts: one `RemoteHost` per host daemon
(launch/hosts/daemon.py), used by the supervisor as it uses the spawner (fork, poll, exits, stop).

A host is reachable while its daemon's liveliness token is there. When the token vanishes
(the daemon died, or the network is cut) its pieces stay "running" for the launcher (it cannot
know), the time is noted (`unreachable`), and nothing is waited for from it; when the token
comes back (a cut link that returns) the reports it held arrive. A host still unreachable
when the run ends has its pieces reported as "not reported (host unreachable)".
"""

from __future__ import annotations

import statistics
import threading
import time
from pathlib import Path

import zenoh

from launch.hosts.keys import FROM_HOST, TO_HOST, HostKey, SealError
from launch.local.supervisor import Forked
from protocol.keys import HostKeys


class RemoteHost:
    CONNECT_TIMEOUT = 30.0  # s for a host's daemon to join the run's router
    REPLY_TIMEOUT = 30.0

    def __init__(self, name: str, key: HostKey, session: zenoh.Session, run_id: str, log):
        self.name, self.key, self.run_id, self.log = name, key, run_id, log
        self.keys = HostKeys(name)
        self.exits: dict[int, dict] = {}
        self.logs: dict[int, Path] = {}
        self.unreachable: list[list[float | None]] = []  # [monotonic since, until or None]
        self.rejected = 0
        self._replies: dict[int, dict] = {}
        self._seq = 0
        self._last_in = 0
        self._closing = False
        self._live: set[str] = set()
        self._events: list = []
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._pub = session.declare_publisher(self.keys.request)
        self._subs = [session.declare_subscriber(self.keys.report, self._stash),
                      session.liveliness().declare_subscriber(self.keys.alive_any, self._stash_token, history=True)]

    def _stash(self, sample) -> None:
        with self._lock:
            self._events.append(("report", sample.payload.to_bytes()))
        self._wake.set()

    def _stash_token(self, sample) -> None:
        with self._lock:
            self._events.append(("token", (sample.kind == zenoh.SampleKind.PUT, str(sample.key_expr))))

    @property
    def reachable(self) -> bool:
        return bool(self._live)

    def poll(self) -> None:
        with self._lock:
            events, self._events = self._events, []
        was = self.reachable
        for kind, value in events:
            if kind == "token":
                if not self._closing:  # closing, the daemon moves its channel back to its own session: not an outage
                    appeared, instance = value
                    (self._live.add if appeared else self._live.discard)(instance)
                continue
            try:
                message = self.key.open(FROM_HOST, value)
                if message.get("run") != self.run_id or not isinstance(message.get("seq"), int) or message["seq"] <= self._last_in:
                    raise SealError("a report of another run, replayed or out of order")
            except SealError as error:
                self.rejected += 1
                self.log.warning("rejected a report from host %s: %s", self.name, error)
                continue
            self._last_in = message["seq"]
            if "exit" in message:
                self.exits[message["exit"]] = message
                path = self.logs.get(message["exit"])
                if path is not None and message.get("log"):
                    path.write_text(message["log"])
            elif "re" in message:
                self._replies[message["re"]] = message
        self._note_reachability(was)

    def _note_reachability(self, was: bool) -> None:
        """Judged over a poll's events together: moving its channel to its host's router, the
        daemon declares a new token and drops the old, and the two may arrive in either order
        (a zero-length "outage" of host B, [1.307, 1.307] s, in one lockstep run over TLS)."""
        if was and not self.reachable:
            self.unreachable.append([time.monotonic(), None])
            self.log.warning("host %s unreachable (its daemon's token vanished)", self.name)
        elif not was and self.reachable and self.unreachable and self.unreachable[-1][1] is None:
            self.unreachable[-1][1] = time.monotonic()
            self.log.warning("host %s reachable again after %.2f s", self.name, self.unreachable[-1][1] - self.unreachable[-1][0])

    def request(self, op: str, timeout: float | None = None, **fields) -> dict:
        self._seq += 1
        seq = self._seq
        self._pub.put(self.key.seal(TO_HOST, {"run": self.run_id, "seq": seq, "op": op, **fields}))
        deadline = time.monotonic() + (self.REPLY_TIMEOUT if timeout is None else timeout)
        while seq not in self._replies:
            if time.monotonic() > deadline:
                raise RuntimeError(f"host {self.name} did not answer {op!r} in time")
            self._wake.wait(0.05)
            self._wake.clear()
            self.poll()
        reply = self._replies.pop(seq)
        if "error" in reply:
            raise RuntimeError(f"host {self.name}: {op} failed: {reply['error']}")
        return reply

    def wait_connected(self, endpoint: str) -> None:
        deadline = time.monotonic() + self.CONNECT_TIMEOUT
        while not self.reachable:
            if time.monotonic() > deadline:
                raise RuntimeError(f"host {self.name} did not join within {self.CONNECT_TIMEOUT:.0f} s: is `fleet host --name "
                                   f"{self.name} --connect {endpoint} --key {self.name}.host` running there?")
            time.sleep(0.05)
            self.poll()

    def round_trip_ms(self, count: int = 20) -> float:
        """Median round trip of a sealed request through the launcher's router, in ms."""
        times = []
        for _ in range(count):
            started = time.perf_counter()
            self.request("ping")
            times.append((time.perf_counter() - started) * 1e3)
        return statistics.median(times)

    def fork(self, name: str, args: list[str], log_path: Path, fork: bool = True) -> Forked:
        pid = self.request("start", name=name, args=list(args), fork=fork)["pid"]
        self.logs[pid] = log_path
        log_path.write_text(f"(on host {self.name}, pid {pid}: this file gets the log's tail when it ends)\n")
        return Forked(pid)

    def stop(self, pids: list[int], grace: float) -> None:
        if self.reachable and not self._closing:  # (once closed, its daemon has stopped everything of the run, and the session may be gone)
            try:
                self.request("stop", timeout=grace + 10.0, pids=list(pids), grace=grace)
            except RuntimeError as error:
                self.log.warning("%s", error)

    def close(self) -> None:
        self._closing = True
        if self.reachable:
            try:
                self.request("close", timeout=15.0)
            except RuntimeError as error:
                self.log.warning("%s", error)
        for subscriber in self._subs:
            subscriber.undeclare()

    def unreachable_s(self, origin: float) -> list[list[float | None]]:
        """The intervals the host was unreachable, in seconds since `origin` (monotonic)."""
        return [[round(a - origin, 3), None if b is None else round(b - origin, 3)] for a, b in self.unreachable]


def host_files(scenario_path: str, security, run_id: str, host: str, pieces: list[str], uplink: str, *,
               tls_dir: Path | None, world_here: bool) -> tuple[dict, dict[str, str]]:
    """(router configuration, files) that host `host` gets in its "open" request: the scenario
    file, its router's configuration and dictionary, the credentials of its pieces only, and the
    run's TLS files if any (relative paths under the host's run directory)."""
    from launch.security.access import host_router

    tls = None
    files = {"scenario.toml": Path(scenario_path).read_text()}
    if tls_dir is not None:
        for name in ("ca.pem", "router.pem", "router.key", "client.pem", "client.key"):
            files[f"security/tls/{name}"] = (tls_dir / name).read_text()
        tls = {"root_ca_certificate": "{dir}/tls/ca.pem", "listen_certificate": "{dir}/tls/router.pem",
               "listen_private_key": "{dir}/tls/router.key", "connect_certificate": "{dir}/tls/client.pem",
               "connect_private_key": "{dir}/tls/client.key", "enable_mtls": True}
    config, credentials = host_router(security, run_id, host, pieces, uplink, tls=tls, stamps=world_here)
    files.update({f"security/{name}": text for name, text in credentials.items()})
    return config, files
