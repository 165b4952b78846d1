"""What every process of the fleet shares: logging to stderr, signals that unwind, an instance id."""

from __future__ import annotations

import logging
import os
import secrets
import signal
import sys


class Stop(Exception):
    """Raised in the main thread by SIGINT or SIGTERM, so `with zenoh.open(...)` blocks unwind
    (Zenoh's callback threads would otherwise keep a process alive at exit)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def install_stop_handlers() -> None:
    def handler(signum, frame):
        raise Stop(signum)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def process_logger(name: str) -> logging.Logger:
    log = logging.getLogger(name)
    if not log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(f"%(asctime)s {name}[{os.getpid()}] %(levelname)s %(message)s"))
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        log.propagate = False
    return log


PARENT_ENV = "FLEET_PARENT_PID"


def die_with_parent() -> None:
    """Under the launcher (which sets FLEET_PARENT_PID), ask Linux to send SIGTERM to this
    process if the launcher dies, so no child outlives it even after a SIGKILL."""
    parent = os.environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes

    PR_SET_PDEATHSIG = 1
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != int(parent):  # the launcher died before prctl took effect
        sys.exit(1)


def instance_id() -> str:
    """A random id for this process's liveliness token: a second process with the same role
    and id gets another token key and cannot mask this one."""
    return secrets.token_hex(6)
