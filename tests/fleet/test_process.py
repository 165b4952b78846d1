"""Processes of our own, stopped by PID: the stop watchdogs of protocol.lifecycle, and a client
that waits for its router. The watchdogs: a process whose unwinding hangs is ended anyway,
whether the hang leaves the GIL free (a Python thread exits it with 128 + signum) or holds it
(the kernel ends it with SIGALRM, after faulthandler wrote every thread's stack)."""

from __future__ import annotations

import platform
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


SLEEPER = """
import signal, sys, threading, time
from protocol.lifecycle import Stop, install_stop_handlers
install_stop_handlers(deadline=0.3)
other = threading.Thread(target=time.sleep, args=(60,), daemon=True)
other.start()

def signal_other():  # on a line from the test: SIGTERM to `other` alone, as the kernel may pick it for a process's signal
    sys.stdin.readline()
    signal.pthread_kill(other.ident, signal.SIGTERM)

threading.Thread(target=signal_other, daemon=True).start()
print(threading.get_native_id(), other.native_id, flush=True)
try:
    time.sleep(3600)  # one long wait, as the router's
except Stop:
    sys.exit(130)
"""


TGKILL = {"x86_64": 234, "aarch64": 131, "riscv64": 131, "armv7l": 268}  # tgkill's syscall number per machine


def _tgkill_call():
    """libc's tgkill (glibc >= 2.30, any machine), else the raw syscall where its number is known
    here, else None. Python itself has no tgkill (signal.pthread_kill signals this process's own
    threads only)."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if hasattr(libc, "tgkill"):
        return libc.tgkill
    if platform.machine() in TGKILL:
        return lambda pid, tid, sig: libc.syscall(TGKILL[platform.machine()], pid, tid, sig)
    return None


TGKILL_CALL = _tgkill_call()
NO_TGKILL = (f"neither libc's tgkill (glibc >= 2.30) nor tgkill's syscall number for {platform.machine()} "
             f"(known here: {', '.join(TGKILL)})")


def tgkill(pid: int, tid: int, sig: int) -> None:
    """Send `sig` to one thread of `pid`: what the kernel does with a signal sent to the process
    when it picks that thread (any thread that does not block the signal may be picked)."""
    import ctypes
    import os

    if TGKILL_CALL(pid, tid, sig) != 0:
        raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))


def test_a_stop_signal_taken_by_another_thread_still_stops_a_main_thread_in_a_long_wait():
    # Python runs handlers in the main thread only: without the relay the signal would wait for
    # the end of the sleep (3600 s), the hang at close seen once of a router over hosts.
    child = subprocess.Popen([sys.executable, "-c", SLEEPER], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        main_tid, other_tid = map(int, child.stdout.readline().split())
        assert main_tid == child.pid and other_tid != child.pid
        _, err = child.communicate("go\n", timeout=10)  # the child signals its thread `other` itself (signal.pthread_kill)
        assert child.returncode == 130, (child.returncode, err)  # the handler ran, in the main thread
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


def test_a_router_stops_whichever_of_its_threads_the_signal_reaches():
    import os

    from launch.local.supervisor import free_port
    from protocol.lifecycle import STOP_EXIT_CODES

    if TGKILL_CALL is None:
        pytest.skip(NO_TGKILL)
    router = subprocess.Popen([sys.executable, "-m", "launch.cli", "router", "--listen", f"tcp/127.0.0.1:{free_port()}"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert router.stdout.readline().startswith("router listening"), router.stderr.read()
        threads = {int(t): open(f"/proc/{router.pid}/task/{t}/comm").read().strip() for t in os.listdir(f"/proc/{router.pid}/task")}
        zenoh_threads = [t for t, name in threads.items() if t != router.pid and not name.startswith("python")]
        assert len(zenoh_threads) >= 2, threads  # Zenoh's runtime ("app-0", "net-0", ...): threads that block no signal
        tgkill(router.pid, zenoh_threads[-1], signal.SIGTERM)
        sent = time.monotonic()
        _, err = router.communicate(timeout=10)
        assert router.returncode in STOP_EXIT_CODES and "unwinding" not in err, (router.returncode, threads, err)
        assert time.monotonic() - sent < 2.0  # the supervisor's grace for a router
    finally:
        if router.poll() is None:
            router.kill()
            router.wait()
