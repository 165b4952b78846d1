"""Thin Zenoh helpers shared by the processes: configurations, an inbox, rejection counting.

Traps this module avoids (measured on these machines, see README "Architecture"):
- subscriber callbacks run on Zenoh's threads and a slow one delays every other subscriber:
  `Inbox` callbacks only stash (key, payload, receive time) for the main loop;
- payloads above `MAX_PAYLOAD` are counted and dropped in the callback, never copied;
- multicast scouting is off; every session names its endpoints explicitly.
"""

from __future__ import annotations

import json
import logging
import queue
import time

import zenoh

from protocol.messages import MAX_PAYLOAD, REASONS, MessageError


def zenoh_config(*, mode: str, connect: list[str] | tuple[str, ...] = (), listen: list[str] | tuple[str, ...] = ()) -> zenoh.Config:
    """A Zenoh configuration: mode "router", "client" or "peer", explicit endpoints, no multicast."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return config


def client_session(connect: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(mode="client", connect=[connect]))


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


class Inbox:
    """Every subscription of a process feeds one queue; the main loop reads it."""

    def __init__(self, rejections: Rejections):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._rejections = rejections
        self._subscribers = []

    def subscribe(self, session: zenoh.Session, key: str) -> None:
        self._subscribers.append(session.declare_subscriber(key, self._callback))

    def _callback(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if len(sample.payload) > MAX_PAYLOAD:
            self._queue.put((key, None, time.time_ns()))  # counted by the main loop, never copied
            return
        self._queue.put((key, sample.payload.to_bytes(), time.time_ns()))

    def get(self, timeout: float | None):
        """(key, payload or None if oversized, receive time ns), or None after `timeout` seconds."""
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None
