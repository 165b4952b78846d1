"""`fleet host --name B --key B.host --connect ENDPOINT [--work DIR]`: host B's daemon.

It joins the launcher's router at ENDPOINT as the Zenoh user `host-B` (password from its host
key; mutual TLS with the key's certificate when ENDPOINT is tls/...), retrying until a run's
router is there, and serves one run at a time over the sealed channel (launch/hosts/keys.py,
keys in protocol/keys.py HostKeys):

    open   the run's files (scenario, the credentials of B's pieces, TLS files) into
           WORK/<run>/ (0700; files 0600); start B's own router (`fleet router`, on a free
           loopback port, joined to the launcher's router) and the spawner
    start  a piece (`fleet agent ...`, `fleet world ...`), forked by the spawner; its args name
           "{scenario}", "{connect}" (B's router) and "{dir}", filled in here
    stop   pieces by PID (SIGTERM, a grace, SIGKILL), as the launcher's own supervisor does
    close  everything of the run, in the launcher's order (pieces, spawner, router); the
           credentials are deleted, the logs stay
    ping   answered at once (the launcher measures the channel's round trip)

and reports each piece's exit (code, CPU, peak memory and its log's tail). Once a run is open
the channel moves from the daemon's own session to one through the host's router (the host
then has a single link to the launcher's router: `_through_host_router` says why), and back
when the run is closed. It declares a liveliness token; when the launcher's token is gone for LAUNCHER_GRACE seconds (the launcher
died, or the network stays cut) it closes the run by itself. A request that does not open
(wrong key, tampered, replayed) is counted and dropped.
"""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

import zenoh

from launch.hosts.keys import FROM_HOST, TO_HOST, HostKey, SealError
from launch.local.supervisor import Supervisor, free_port, wait_for_port
from launch.security.access import write_private
from protocol.bus import zenoh_config
from protocol.keys import HostKeys
from protocol.lifecycle import HOST_ENV, instance_id

LOG_TAIL = 32 * 1024  # bytes of a piece's log sent back with its exit


def _fill(value, names: dict[str, str]):
    """The value with every "{name}" replaced, in strings, lists and dicts."""
    if isinstance(value, str):
        for name, text in names.items():
            value = value.replace("{" + name + "}", text)
        return value
    if isinstance(value, list):
        return [_fill(v, names) for v in value]
    if isinstance(value, dict):
        return {k: _fill(v, names) for k, v in value.items()}
    return value


class HostedRun:
    def __init__(self, run_id: str, directory: Path):
        self.run_id, self.directory = run_id, directory
        self.supervisor = Supervisor(directory)
        self.endpoint = ""
        self.reported: set[int] = set()
        self.launcher_gone_at: float | None = None


class HostDaemon:
    LAUNCHER_GRACE = 10.0  # s without the launcher's token before the run's pieces are stopped

    def __init__(self, *, name: str, key: HostKey, connect: str, work: Path, log):
        import os

        self.name, self.key, self.connect, self.work, self.log = name, key, connect, work, log
        self.keys = HostKeys(name)
        self.run: HostedRun | None = None
        self.rejected = 0
        self._seq_out = 0
        self._deferred: list[dict] | None = None  # reports held while the channel moves back (_close)
        self._last_seq: dict[str, int] = {}
        self._handled: dict[str, set[int]] = {}
        self._launchers: set[str] = set()
        self._events: list = []
        self._lock = threading.Lock()
        self._wake = threading.Event()
        os.environ[HOST_ENV] = name  # the pieces' instance ids name this host
        work.mkdir(mode=0o700, parents=True, exist_ok=True)

    # ------------------------------------------------------------ session
    def _tls(self) -> dict | None:
        if not self.connect.startswith("tls/"):
            return None
        files = {"ca.pem": self.key.ca_pem, "host.pem": self.key.cert_pem, "host.key": self.key.key_pem}
        for file_name, text in files.items():
            write_private(self.work / file_name, text)
        return {"root_ca_certificate": str(self.work / "ca.pem"), "connect_certificate": str(self.work / "host.pem"),
                "connect_private_key": str(self.work / "host.key"), "enable_mtls": True}

    def _open_session(self) -> zenoh.Session:
        """Joined to the launcher's router; until one is there, try again (quietly) forever. Once
        joined, Zenoh itself reconnects after a cut or when the next run's router comes up."""
        auth = (self.key.zenoh_user, self.key.zenoh_password)
        tls = self._tls()
        said = False
        while True:
            try:
                config = zenoh_config(mode="client", connect=[self.connect], auth=auth, tls=tls)
                config.insert_json5("connect/timeout_ms", "5000")
                config.insert_json5("connect/retry", json.dumps({"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}))
                config.insert_json5("transport/link/tx/lease", "500")
                config.insert_json5("transport/link/tx/keep_alive", "4")
                return zenoh.open(config)
            except zenoh.ZError:
                if not said:
                    self.log.info("waiting for a launcher's router at %s", self.connect)
                    print(f"host {self.name}: waiting for a launcher's router at {self.connect}", flush=True)
                    said = True

    def _attach(self, session: zenoh.Session) -> list:
        """The channel on `session`: requests and the launcher's tokens in, reports out, this
        daemon's token (returned: the declarations to hold; dropped, they would be undeclared)."""
        self._token_key = self.keys.alive(instance_id())
        held = [session.declare_subscriber(self.keys.request, self._stash),
                session.liveliness().declare_subscriber(HostKeys.LAUNCHER_ANY, self._stash_token, history=True),
                session.liveliness().declare_token(self._token_key)]
        self.pub = session.declare_publisher(self.keys.report)
        return held

    def _through_host_router(self) -> None:
        """During a run the channel goes through this host's router, so that the host has one
        link to the launcher's router: with a second one (this daemon's own session), a cut
        network stalled the launcher's router's forwarding to everyone until the link came back
        (in about one cut of three; Zenoh 1.10, measured in network namespaces)."""
        auth = (self.key.zenoh_user, self.key.zenoh_password)
        config = zenoh_config(mode="client", connect=[self.run.endpoint], auth=auth,
                              tls=self._tls() if self.run.endpoint.startswith("tls/") else None)
        local = zenoh.open(config)
        deadline = time.monotonic() + 10.0
        while not any(reply.ok is not None for reply in local.liveliness().get(HostKeys.LAUNCHER_ANY, timeout=0.5)):
            if time.monotonic() > deadline:  # the host's router has not reached the launcher's: stay on our own session
                self.log.warning("the launcher is not visible through this host's router; the channel stays direct")
                local.close()
                self._stay_direct = True
                return
            time.sleep(0.05)
        held = self._attach(local)
        deadline = time.monotonic() + 5.0  # the new token seen on the launcher's router before the old one goes
        while not any(r.ok is not None for r in self._direct.liveliness().get(self._token_key, timeout=0.5)):
            if time.monotonic() > deadline:
                self.log.warning("this daemon's new token was not seen on the launcher's router within 5 s; moving anyway")
                break
            time.sleep(0.02)
        for declaration in self._held:
            declaration.undeclare()
        self._direct.close()
        self._direct, self._local, self._held = None, local, held

    def serve(self) -> None:
        self._direct, self._local, self._stay_direct = self._open_session(), None, False
        self._held = self._attach(self._direct)
        self.log.info("host %s joined %s", self.name, self.connect)
        print(f"host {self.name}: joined {self.connect}", flush=True)
        try:
            while True:
                self._wake.wait(0.05)  # a request or a token wakes it; exits are looked for every 50 ms
                self._wake.clear()
                with self._lock:
                    events, self._events = self._events, []
                for kind, value in events:
                    if kind == "request":
                        self._request(value)
                    else:
                        appeared, instance = value
                        (self._launchers.add if appeared else self._launchers.discard)(instance)
                self._watch()
                if self.run is not None and self._direct is not None and not self._stay_direct:
                    self._through_host_router()
                elif self.run is None:
                    self._stay_direct = False
                if self.run is None and self._direct is None:  # the run is closed, and its router with it
                    self._local.close()
                    self._local, self._launchers = None, set()
                    self._direct = self._open_session()
                    self._held = self._attach(self._direct)
                    deferred, self._deferred = self._deferred or [], None
                    for message in deferred:  # the last run's reports and its close reply
                        self._say(message)
        finally:
            if self.run is not None:
                self._close("the daemon stops")
            for session in (self._local, self._direct):
                if session is not None:
                    session.close()

    def _stash(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._events.append(("request", sample.payload.to_bytes()))
        self._wake.set()

    def _stash_token(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._events.append(("token", (sample.kind == zenoh.SampleKind.PUT, str(sample.key_expr))))
        self._wake.set()

    def _say(self, message: dict) -> None:
        if self._deferred is not None:  # held for the daemon's own session (_close)
            self._deferred.append(message)
            return
        self._seq_out += 1
        self.pub.put(self.key.seal(FROM_HOST, {**message, "seq": self._seq_out, "host": self.name}))

    # ------------------------------------------------------------ requests
    def _request(self, payload: bytes) -> None:
        try:
            message = self.key.open(TO_HOST, payload)
            run_id, seq, op = message["run"], message["seq"], message["op"]
            if seq in self._handled.get(run_id, ()):
                return  # a copy (while the channel moves to the host's router, both sessions hear it)
            if not isinstance(seq, int) or seq <= self._last_seq.get(run_id, 0):
                raise SealError(f"request {seq!r} of run {run_id!r} replayed or out of order")
        except (SealError, KeyError, TypeError) as error:
            self.rejected += 1
            self.log.warning("rejected a request (%d so far): %s", self.rejected, error)
            return
        self._last_seq[run_id] = seq
        handled = self._handled.setdefault(run_id, set())
        handled.add(seq)
        if len(handled) > 64:
            handled.discard(min(handled))
        reply = {"run": run_id, "re": seq}
        try:
            if op == "ping":
                pass
            elif op == "open":
                reply["endpoint"] = self._open(run_id, message)
                reply["directory"] = str(self.run.directory)
            elif self.run is None or self.run.run_id != run_id:
                raise RuntimeError(f"host {self.name} has no run {run_id} open")
            elif op == "start":
                child = self.run.supervisor.start(message["name"], self._args(message["args"]), fork=message["fork"])
                reply["pid"] = child.pid
            elif op == "stop":
                self._stop([c for c in self.run.supervisor.children if c.pid in set(message["pids"])], message["grace"])
            elif op == "close":
                self._close("the launcher closed the run", reply=reply)
                return
            else:
                raise RuntimeError(f"unknown request {op!r}")
        except Exception as error:  # noqa: BLE001 (any failure goes back to the launcher, named)
            self.log.error("%s failed: %s", op, error)
            reply["error"] = f"{type(error).__name__}: {error}"
        self._say(reply)

    def _open(self, run_id: str, message: dict) -> str:
        if self.run is not None:
            if self.run.run_id == run_id:
                return self.run.endpoint
            raise RuntimeError(f"host {self.name} serves run {self.run.run_id} already")
        directory = self.work / run_id
        directory.mkdir(mode=0o700, parents=True)
        run = HostedRun(run_id, directory)
        (directory / "security").mkdir(mode=0o700)
        for relative, text in message["files"].items():
            path = directory / relative
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            write_private(path, text)
        scheme = "tls" if message["tls"] else "tcp"
        port = free_port()
        run.endpoint = f"{scheme}/127.0.0.1:{port}"
        config = _fill(message["router"], {"dir": str(directory / "security"), "listen": run.endpoint})
        write_private(directory / "security" / "router.json5", json.dumps(config, indent=1) + "\n")
        self.run = run
        run.supervisor.start("router", ["router", "--listen", run.endpoint, "--config", str(directory / "security" / "router.json5")])
        if not wait_for_port(port, 20.0):
            raise RuntimeError(f"host {self.name}'s router did not open {run.endpoint}")
        if message["spawn"]:
            run.supervisor.start_spawner(str(directory / "scenario.toml"), list(message["overrides"]))
        self.log.info("run %s open: router %s", run_id, run.endpoint)
        print(f"host {self.name}: run {run_id}, router {run.endpoint}", flush=True)
        return run.endpoint

    def _args(self, args: list[str]) -> list[str]:
        return _fill(list(args), {"scenario": str(self.run.directory / "scenario.toml"), "connect": self.run.endpoint,
                                  "dir": str(self.run.directory / "security"), "run": str(self.run.directory)})

    def _stop(self, children, grace: float) -> None:
        self.run.supervisor.stop(children, grace=grace)
        self._report_exits()

    def _close(self, why: str, reply: dict | None = None) -> None:
        """Stop the run's pieces, report their exits and answer `reply`; then stop the router.
        While the channel goes through the host's router, the reports and the reply wait until it
        is back on this daemon's own session (`serve`): put just before the router stopped, the
        reply was lost in 2 of 6 runs measured, and the launcher waited out its 15 s for it."""
        run = self.run
        if reply is not None and self._direct is None:
            self._deferred = []
        children = run.supervisor.children
        pieces = [c for c in children if c.name not in ("router", "spawner", "recorder")]
        run.supervisor.stop(pieces, grace=1.5)
        run.supervisor.stop([c for c in children if c.name in ("recorder", "spawner")], grace=1.5)
        self._report_exits()
        if reply is not None:
            self._say(reply)
        run.supervisor.stop([c for c in children if c.name == "router"], grace=1.2)
        shutil.rmtree(run.directory / "security", ignore_errors=True)
        self.log.info("run %s closed: %s", run.run_id, why)
        print(f"host {self.name}: run {run.run_id} closed ({why})", flush=True)
        self.run = None

    # ------------------------------------------------------------ watching
    def _report_exits(self) -> None:
        run = self.run
        for child in run.supervisor.children:
            if child.name == "router" or child.pid in run.reported or run.supervisor.poll(child) is None:
                continue
            run.reported.add(child.pid)
            try:
                tail = child.log_path.read_bytes()[-LOG_TAIL:].decode(errors="replace")
            except OSError:
                tail = ""
            self._say({"run": run.run_id, "exit": child.pid, "name": child.name, "code": child.returncode,
                       "cpu_s": child.cpu_s, "maxrss_mb": child.maxrss_mb, "killed": child.killed, "log": tail})

    def _watch(self) -> None:
        run = self.run
        if run is None:
            return
        self._report_exits()
        if self._launchers:
            run.launcher_gone_at = None
        elif run.launcher_gone_at is None:
            run.launcher_gone_at = time.monotonic()
        elif time.monotonic() - run.launcher_gone_at > self.LAUNCHER_GRACE:
            self._close(f"no launcher for {self.LAUNCHER_GRACE:.0f} s")


def run_host(*, name: str, key_path: Path, connect: str, work: Path | None, log) -> int:
    from launch.hosts.keys import load_key

    key = load_key(key_path)
    if key.host != name:
        raise ValueError(f"{key_path} is host {key.host!r}'s key, not {name!r}'s")
    work = work or Path.home() / ".local" / "state" / "formation-fleet" / "host" / name
    HostDaemon(name=name, key=key, connect=connect, work=work, log=log).serve()
    return 0
