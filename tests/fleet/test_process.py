"""Processes of our own, stopped by PID: the stop watchdogs of protocol.lifecycle, and a client
that waits for its router. The watchdogs: a process whose unwinding hangs is ended anyway,
whether the hang leaves the GIL free (a Python thread exits it with 128 + signum) or holds it
(the kernel ends it with SIGALRM, after faulthandler wrote every thread's stack)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from tests.support import ROOT

CHILD = """
import ctypes, sys, time
from protocol.lifecycle import Stop, install_stop_handlers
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


def test_a_client_waits_for_a_router_that_starts_after_it_and_gives_up_on_none():
    import subprocess
    import sys
    import time

    import zenoh

    from launch.local.supervisor import free_port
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
