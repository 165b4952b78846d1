"""Thin Zenoh helpers shared by the processes: configurations, sessions, an inbox for the hot
path, a tap for observers, rejection counting, injected link faults.

Traps this module avoids (measured on these machines, see docs/performance.md):
- a slow callback delays every other subscriber of its session: `Inbox` callbacks only stash
  (key, payload, receive time) for the main loop, and observers (`Tap`) take no callback at all;
- Zenoh runs a Python callback on a thread of its own per subscriber unless told otherwise
  (one more wake-up per message): `Inbox` callbacks run on Zenoh's receiving thread;
- payloads above `MAX_PAYLOAD` are counted and dropped unread, never copied;
- multicast scouting is off; every session names its endpoints explicitly.
"""

from __future__ import annotations

import heapq
import json
import logging
import queue
import threading
import time

import zenoh

from protocol.keys import Keys
from protocol.messages import MAX_PAYLOAD, REASONS, Message, MessageError, decode


def zenoh_config(*, mode: str, connect: list[str] | tuple[str, ...] = (), listen: list[str] | tuple[str, ...] = (),
                 auth: tuple[str, str] | None = None, tls: dict | None = None, base: str | None = None) -> zenoh.Config:
    """A Zenoh configuration: mode "router", "client" or "peer", explicit endpoints, no multicast;
    `auth` = (user, password) for user-password authentication; `tls` the transport/link/tls
    section (certificates for mutual TLS); `base` a json5 file to start from."""
    config = zenoh.Config.from_file(base) if base else zenoh.Config()
    if auth is not None:
        config.insert_json5("transport/auth/usrpwd", json.dumps({"user": auth[0], "password": auth[1]}))
    if tls is not None:
        config.insert_json5("transport/link/tls", json.dumps(tls))
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/shared_memory/enabled", "false")  # messages are small: no shared memory, no watchdog thread
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return config


ConnectError = zenoh.ZError  # what client_session raises when it cannot connect in time

CONNECT_TIMEOUT_S = 10.0  # a client keeps trying this long: the router may start after it, or be busy


def client_session(connect: str, auth: tuple[str, str] | None = None, tls: dict | None = None,
                   timeout: float = CONNECT_TIMEOUT_S) -> zenoh.Session:
    """A client session of the router at `connect`, retrying (every 0.1 s, backing off to 0.5 s)
    for up to `timeout` seconds; then zenoh.ZError "Unable to connect". A wrong password or
    certificate looks like an unreachable router."""
    config = zenoh_config(mode="client", connect=[connect], auth=auth, tls=tls)
    config.insert_json5("connect/timeout_ms", json.dumps(int(timeout * 1000)))
    config.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}))
    return zenoh.open(config)


def observer_session(config: str | None, router: str, timeout: float = CONNECT_TIMEOUT_S) -> zenoh.Session:
    """A session of a run's router as its observer: `config` is the run's observer.json5 (its
    credentials, subscribe-only), None for an --insecure run (plain client of `router`);
    ConnectError after `timeout` seconds if the router is not there."""
    if config is None:
        return client_session(router, timeout=timeout)
    base = zenoh.Config.from_file(config)
    base.insert_json5("connect/timeout_ms", json.dumps(int(timeout * 1000)))
    return zenoh.open(base)


def router_session(listen: list[str], base: str | None = None) -> zenoh.Session:
    """A Zenoh router (a session in router mode) listening on `listen`; `base`: a json5
    configuration (authentication, access control) to which the endpoints are added."""
    return zenoh.open(zenoh_config(mode="router", listen=listen, base=base))


class Rejections:
    """Counts bad messages by reason and logs them, rate-limited: the first few of each reason,
    then at most one summary line per `interval` seconds."""

    FIRST = 3

    def __init__(self, log: logging.Logger, interval: float = 5.0):
        self.counts = {reason: 0 for reason in REASONS}
        self._log, self._interval = log, interval
        self._last_summary = 0.0

    def add(self, error: MessageError, key: str) -> None:
        self.counts[error.reason] += 1
        if self.counts[error.reason] <= self.FIRST:
            self._log.warning("rejected a message on %s: %s", key, str(error)[:200])
        elif time.monotonic() - self._last_summary >= self._interval:
            self._last_summary = time.monotonic()
            self._log.warning("rejected messages so far: %s", self.nonzero())

    def nonzero(self) -> dict[str, int]:
        return {r: n for r, n in self.counts.items() if n}


APPEARED = object()  # Inbox payloads of liveliness events
VANISHED = object()


def _direct(callback):
    """A subscriber callback that runs on Zenoh's receiving thread itself. Zenoh's default for a
    Python callback is one Python thread per subscriber, fed by a channel (one more thread
    wake-up per message). Callbacks given here only stash what they receive, so running them in
    place is safe. (Measured on a 64-robot fleet, the two cost the same within the noise:
    docs/performance.md.)"""
    return zenoh.handlers.Callback(callback, indirect=False)


class Inbox:
    """Every subscription of a process feeds one queue; the main loop reads it (the hot path of
    the world and the agents: it wakes once per message, with no thread in between)."""

    def __init__(self, rejections: Rejections):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._rejections = rejections
        self._subscribers = []

    def subscribe(self, session: zenoh.Session, key: str) -> None:
        self._subscribers.append(session.declare_subscriber(key, _direct(self._callback)))

    def unsubscribe_all(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers.clear()

    def watch_liveliness(self, session: zenoh.Session, key: str) -> None:
        """Liveliness tokens under `key`: items (token key, APPEARED or VANISHED, time ns);
        tokens already present are reported too."""
        def callback(sample: zenoh.Sample) -> None:
            marker = APPEARED if sample.kind == zenoh.SampleKind.PUT else VANISHED
            self._queue.put((str(sample.key_expr), marker, time.time_ns()))

        self._subscribers.append(session.liveliness().declare_subscriber(key, _direct(callback), history=True))

    def _callback(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if len(sample.payload) > MAX_PAYLOAD:
            self._queue.put((key, None, time.time_ns()))  # counted by the main loop, never copied
            return
        self._queue.put((key, sample.payload.to_bytes(), time.time_ns()))

    def put(self, item) -> None:
        """Hand the main loop an item from elsewhere (a delayed message of a faulty link)."""
        self._queue.put(item)

    def get(self, timeout: float | None):
        """(key, payload bytes or a liveliness marker, receive time ns), or None after `timeout`
        seconds. Oversized payloads are counted as rejected ("size") here and skipped."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                item = self._queue.get(timeout=remaining)
            except queue.Empty:
                return None
            if item[1] is not None:
                return item
            self._rejections.add(MessageError("size", f"payload over {MAX_PAYLOAD} bytes, dropped unread"), item[0])


class Tap:
    """The subscriptions of an observer (launcher, recorder), off the critical path: Zenoh's
    threads put samples into bounded FIFO channels without taking the GIL, and the observer
    drains them when it is ready, many at a time (no wake-up per message; a busy observer
    never holds a Zenoh thread waiting for the GIL). CAPACITY samples per subscription are
    minutes of a 64-robot fleet: beyond that the channel would block Zenoh's thread."""

    CAPACITY = 1 << 18

    def __init__(self, rejections: Rejections):
        self._rejections = rejections
        self._subscribers: dict[str, object] = {}

    def subscribe(self, session: zenoh.Session, key: str) -> None:
        if key not in self._subscribers:
            self._subscribers[key] = session.declare_subscriber(key, zenoh.handlers.FifoChannel(self.CAPACITY))

    def unsubscribe(self, key: str) -> None:
        """Undeclare the subscription to `key` (what it received and nobody drained is dropped)."""
        subscriber = self._subscribers.pop(key, None)
        if subscriber is not None:
            subscriber.undeclare()

    @property
    def keys(self) -> frozenset[str]:
        return frozenset(self._subscribers)

    def drain(self, limit: int = 100_000):
        """Everything received so far: (key, payload bytes, router time ns) in arrival order per
        subscription. The time is the router's clock when it took the message in (Zenoh routers
        stamp what they forward), or now if the sample has no stamp. Oversized payloads are
        counted as rejected ("size") and skipped, never copied."""
        for subscriber in list(self._subscribers.values()):
            for _ in range(limit):
                sample = subscriber.try_recv()
                if sample is None:
                    break
                key = str(sample.key_expr)
                if len(sample.payload) > MAX_PAYLOAD:
                    self._rejections.add(MessageError("size", f"payload over {MAX_PAYLOAD} bytes, dropped unread"), key)
                    continue
                stamp = sample.timestamp
                yield key, sample.payload.to_bytes(), (stamp.get_time_as_ntp64().as_nanos() if stamp is not None else time.time_ns())


def decode_observed(keys: Keys, robot_ids, key: str, payload: bytes, rows: dict[str, int],
                   rejections: Rejections | None = None):
    """For observers of a whole run (launcher, recorder): (family, subject, message) of a data
    message on one of the run's keys about one of its robots, None for any other key. A bad
    message raises MessageError, or with `rejections` is counted there and gives None.
    rows: "poses" -> N, robot -> its plan length."""
    parsed = keys.parse(key)
    if parsed is None:
        return None
    family, subject = parsed
    if family in ("pose", "decision") and subject not in robot_ids:
        return None
    try:
        message: Message = decode(payload, expect=family, subject=subject, rows=rows.get(family if family == "poses" else subject))
    except MessageError as error:
        if rejections is None:
            raise
        rejections.add(error, key)
        return None
    return family, subject, message


class DelayLine:
    """Sends callables at a later time from one thread (link delay injection)."""

    def __init__(self):
        self._heap: list = []
        self._lock = threading.Condition()
        self._count = 0
        self.failed = 0  # sends that raised (the session closing, say)
        threading.Thread(target=self._run, name="delay-line", daemon=True).start()

    def later(self, delay: float, send) -> None:
        with self._lock:
            self._count += 1
            heapq.heappush(self._heap, (time.monotonic() + delay, self._count, send))
            self._lock.notify()

    def _run(self) -> None:
        while True:
            with self._lock:
                while not self._heap or self._heap[0][0] > time.monotonic():
                    self._lock.wait(None if not self._heap else max(0.0, self._heap[0][0] - time.monotonic()))
                _, _, send = heapq.heappop(self._heap)
            try:
                send()
            except Exception:  # zenoh raises its own error types; a delayed message is best effort
                self.failed += 1


class Delayed(bytes):
    """A payload that a faulty link held back and delivers now (it is not faulted again)."""


class FaultyLink:
    """Injected faults on one incoming link (scenario [faults.links.<family>]), applied by the
    receiver to what it received: each message is dropped with probability `drop`, else
    delivered `delay` seconds late (back into the inbox). Seeded; counts what it dropped."""

    def __init__(self, link, rng, inbox: Inbox, delay_line: DelayLine | None):
        self._link, self._rng, self._inbox, self._delay_line = link, rng, inbox, delay_line
        self.dropped = 0

    def admit(self, item) -> bool:
        """True if the item is to be handled now."""
        key, payload, _ = item
        if type(payload) is Delayed:
            return True
        if self._link.drop and self._rng.random() < self._link.drop:
            self.dropped += 1
            return False
        if self._link.delay and self._delay_line is not None:
            self._delay_line.later(self._link.delay, lambda: self._inbox.put((key, Delayed(payload), time.time_ns())))
            return False
        return True
