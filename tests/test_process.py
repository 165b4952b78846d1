"""The stop watchdogs of protocol.process: a process whose unwinding hangs is ended anyway,
whether the hang leaves the GIL free (a Python thread exits it with 128 + signum) or holds it
(the kernel ends it with SIGALRM, after faulthandler wrote every thread's stack)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

CHILD = """
import ctypes, sys, time
from protocol.process import Stop, install_stop_handlers
install_stop_handlers(deadline=0.3)
try:
    print("ready", flush=True)  # inside the try: the signal may come at once
    while True:
        time.sleep(0.01)
except Stop:
    hang = sys.argv[1]
    if hang == "none":
        sys.exit(130)
    if hang == "gil-free":
        time.sleep(30)  # releases the GIL
    if hang == "gil-held":
        ctypes.PyDLL(None).sleep(30)  # a native call that keeps the GIL
"""


def run_child(hang: str, sig: int) -> tuple[int, str, float]:
    """(exit code, stderr, seconds from the signal to the end) of CHILD told to hang so."""
    child = subprocess.Popen([sys.executable, "-c", CHILD, hang], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        sent = time.monotonic()
        child.send_signal(sig)
        _, err = child.communicate(timeout=10)
        return child.returncode, err, time.monotonic() - sent
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_clean_stop_exits_at_once(sig):
    code, err, took = run_child("none", sig)
    assert code == 130 and "unwinding" not in err, (code, err)  # no watchdog was needed


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_hang_that_frees_the_gil_ends_at_the_deadline_with_128_plus_signum(sig):
    code, err, took = run_child("gil-free", sig)
    assert code == 128 + sig, (code, err)
    assert f"still unwinding 0.3 s after {signal.Signals(sig).name}" in err
    assert took >= 0.3, took  # not before its deadline


def test_a_hang_that_holds_the_gil_is_ended_by_the_kernel_after_a_stack_dump():
    code, err, took = run_child("gil-held", signal.SIGTERM)
    assert code == -signal.SIGALRM, (code, err)
    assert "still unwinding" not in err  # the Python watchdog could not run
    assert "Timeout (0:00:00.55" in err and "<string>" in err, err  # faulthandler's dump names the hanging frame
    assert took >= 0.8, took  # deadline + BACKSTOP


def test_a_stop_that_lands_inside_decoding_is_not_taken_for_a_bad_message(monkeypatch):
    # decode() turns every msgpack error into MessageError("msgpack"); a stop signal whose
    # handler runs at that moment must still stop the process (Stop is a BaseException)
    import msgpack

    from protocol.messages import decode
    from protocol.process import Stop

    def interrupted(*args, **kwargs):
        raise Stop(signal.SIGINT)

    monkeypatch.setattr(msgpack, "unpackb", interrupted)
    with pytest.raises(Stop):
        decode(b"\x80", expect="pose", subject="1")
