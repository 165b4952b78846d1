"""What every process of the fleet shares: logging to stderr, signals that unwind, an instance id."""

from __future__ import annotations

import logging
import os
import secrets
import signal
import socket
import sys


class Stop(BaseException):
    """Raised in the main thread by SIGINT or SIGTERM, so `with zenoh.open(...)` blocks unwind
    (Zenoh's callback threads would otherwise keep a process alive at exit). A BaseException,
    like KeyboardInterrupt, so that no `except Exception` (such as decode's, around msgpack)
    can swallow it."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopFlag:
    """A stop signal remembered for a main loop to act on (see install_stop_handlers' on_stop)."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def __call__(self, signum: int) -> None:
        self.signum = signum

    def check(self) -> None:
        """Raise Stop if a stop signal has come."""
        if self.signum is not None:
            raise Stop(self.signum)


STOP_EXIT_CODES = (
    128 + signal.SIGINT, 128 + signal.SIGTERM,  # its stop handler ran (or the Python watchdog)
    -signal.SIGINT, -signal.SIGTERM,  # stopped while starting, before the handlers (launch.cli)
    -signal.SIGALRM,  # the stop watchdog's kernel backstop: its unwinding hung
)  # return codes of a process that a stop signal ended

STOP_DEADLINE = 1.0  # s: after a stop signal a process is gone by then, whatever Zenoh's close does
BACKSTOP = 0.5  # s after the deadline: the kernel ends the process (SIGALRM) if Python could not


def install_stop_handlers(deadline: float = STOP_DEADLINE, on_stop=None) -> None:
    """SIGINT/SIGTERM raise Stop in the main thread (so `with` blocks unwind and files close),
    or, with `on_stop`, call on_stop(signum) and let the main loop wind down (for code that runs
    inside libraries which swallow exceptions, such as rerun's logging).

    Either way the stop arms three watchdogs, in case unwinding hangs (closing a Zenoh session
    whose router is gone can take long):
      deadline             a Python thread says so on stderr and exits with 128 + signum;
      deadline + 0.25 s    faulthandler (a C thread: it needs no GIL) writes every thread's
                           stack to stderr, for the log, should the process still be there;
      deadline + 0.5 s     SIGALRM, left at its default action, ends the process from the
                           kernel even if a native call holds the GIL forever.
    An exit by SIGALRM therefore always means "stopped, and its unwinding hung".

    A stop signal sent to the process may be delivered to any of its threads that does not block
    it (Zenoh's and rerun's native threads block none), and a Python handler runs only when the
    main thread next runs bytecode: a main thread asleep in a long wait would never see it (the
    router's sleep(3600) did exactly that: its log ended at "router listening" and it was killed
    after its grace). So the signal also writes its number to a wakeup pipe, and a relay thread
    sends it on to the main thread, whose wait it interrupts; the handler acts once."""
    import faulthandler
    import threading

    stopping = threading.Event()

    def expire(signum: int) -> None:
        print(f"{os.path.basename(sys.argv[0])}[{os.getpid()}]: still unwinding {deadline:.1f} s after "
              f"{signal.Signals(signum).name}: exiting now", file=sys.stderr, flush=True)
        os._exit(128 + signum)

    def handler(signum, frame):
        if stopping.is_set():  # the relay's copy of a signal the main thread already had
            return
        stopping.set()
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # one stop is enough: a second one must not
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # interrupt the unwinding (a recording closing)
        watchdog = threading.Timer(deadline, expire, args=(signum,))
        watchdog.daemon = True
        watchdog.start()
        faulthandler.dump_traceback_later(deadline + BACKSTOP / 2, exit=False, file=sys.stderr)
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        signal.setitimer(signal.ITIMER_REAL, deadline + BACKSTOP)
        if on_stop is not None:
            on_stop(signum)
            return
        raise Stop(signum)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    _relay_to_main_thread((signal.SIGINT, signal.SIGTERM))


def _relay_to_main_thread(signums: tuple[int, ...]) -> None:
    """Send each of `signums` that the process receives on to the main thread (see
    install_stop_handlers), through the wakeup pipe that CPython's C handler writes to in
    whichever thread the kernel chose. Once per process."""
    import threading

    if getattr(_relay_to_main_thread, "started", False):
        return
    read_end, write_end = os.pipe()
    os.set_blocking(write_end, False)
    signal.set_wakeup_fd(write_end, warn_on_full_buffer=False)
    main = threading.main_thread().ident

    def relay() -> None:
        while True:
            for signum in os.read(read_end, 64):
                if signum in signums:
                    signal.pthread_kill(main, signum)

    threading.Thread(target=relay, name="signal-relay", daemon=True).start()
    _relay_to_main_thread.started = True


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


HOST_ENV = "FLEET_HOST"  # the host's name in a fleet over several hosts (set by `fleet host` for its pieces)


def host_name() -> str:
    """This host's name as the fleet knows it: FLEET_HOST, else the machine's host name."""
    name = os.environ.get(HOST_ENV) or socket.gethostname() or "host"
    return "".join(ch if ch.isalnum() or ch in "-_" else "-" for ch in name)[:32]


def instance_id() -> str:
    """An id for this process's liveliness token: host, pid and a random part, so a second
    process with the same role and id gets another token key and cannot mask this one, and a
    refused duplicate can be told where the live one runs."""
    return f"{host_name()}-{os.getpid()}-{secrets.token_hex(3)}"


class SchedProbe:
    """Where a thread's wall time went, from the kernel (Linux): its CPU time and its time
    waiting for a CPU (/proc/thread-self/schedstat, ns), and the CPU time the hypervisor took
    from this machine (the "steal" column of /proc/stat, summed over CPUs, ms). Read once per
    step by the world, so that a late step says whether it computed, waited for a CPU, or lost
    the CPU to the host. Zeros where /proc has no such files."""

    def __init__(self) -> None:
        try:
            self._thread = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
            self._stat = os.open("/proc/stat", os.O_RDONLY)
        except OSError:
            self._thread = self._stat = None
        self._tick_ms = 1000.0 / os.sysconf("SC_CLK_TCK")

    def read(self) -> tuple[int, int, float]:
        """(cpu ns, run-queue wait ns, steal ms), cumulative."""
        if self._thread is None:
            return 0, 0, 0.0
        cpu, wait, _ = os.pread(self._thread, 128, 0).split()
        fields = os.pread(self._stat, 256, 0).split(b"\n", 1)[0].split()
        return int(cpu), int(wait), int(fields[8]) * self._tick_ms


class GcWatch:
    """Times the interpreter's garbage collections (gc.callbacks): the number of each generation
    and every collection of at least `slow_ms`, as (monotonic ns, generation, ms)."""

    def __init__(self, slow_ms: float = 2.0):
        import gc

        self.counts = [0, 0, 0]
        self.slow: list[tuple[int, int, float]] = []
        self._slow_ns, self._started = int(slow_ms * 1e6), 0
        gc.callbacks.append(self._callback)

    def _callback(self, phase: str, info: dict) -> None:
        import time

        if phase == "start":
            self._started = time.monotonic_ns()
            return
        generation = info["generation"]
        self.counts[generation] += 1
        took = time.monotonic_ns() - self._started
        if took >= self._slow_ns and len(self.slow) < 10_000:
            self.slow.append((self._started, generation, round(took / 1e6, 3)))


def settle_memory(*, collect: bool = False) -> None:
    """After start-up: move every object made so far to the collector's permanent generation
    (gc.freeze), so the collections of a long run never walk the imported modules and the
    built controllers again (a full collection took 20-50 ms mid-run before, and made a step
    late: docs/performance.md). `collect` first (the spawner does, before it forks)."""
    import gc

    if collect:
        gc.collect()
    gc.freeze()
