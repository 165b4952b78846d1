"""Simulated hosts on one machine, in Linux network namespaces (the tests of several hosts and
`make demo-hosts`; needs root and iproute2).

    with SimulatedHosts(["A", "B", "C"]) as net:
        net.address("B")                 # 198.18.0.2
        net.popen("B", [...])            # a process on host B
        net.cut("B"); net.restore("B")   # B's link down / up

Every host is a namespace of its own (never the root namespace), with its loopback and one
veth link whose other end is in a bridge namespace of its own; addresses (198.18.0.0/24, of the
benchmarking range 198.18.0.0/15 that RFC 2544 sets aside for tests) exist
only on those links, so no packet can leave the machine. On exit, or if setting up fails,
every process still in a namespace is killed (and named in `left_running`), and every
namespace is deleted, which deletes its links.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

SUBNET = "198.18.0"


def available() -> str | None:
    """None if simulated hosts can be made here, else why not."""
    if os.geteuid() != 0:
        return "network namespaces need root (CI runs as root)"
    if shutil.which("ip") is None:
        return "iproute2's `ip` is not installed"
    probe = f"fl{os.getpid()}probe"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


class SimulatedHosts:
    def __init__(self, hosts: list[str], prefix: str | None = None):
        self.hosts = list(hosts)
        self.prefix = prefix or f"fl{os.getpid()}"
        self.bridge = f"{self.prefix}-br"
        self.left_running: dict[str, list[int]] = {}
        self._made: list[str] = []
        self._processes: list[subprocess.Popen] = []

    def namespace(self, host: str) -> str:
        return f"{self.prefix}-{host}"

    def address(self, host: str) -> str:
        return f"{SUBNET}.{self.hosts.index(host) + 1}"

    def __enter__(self) -> "SimulatedHosts":
        try:
            self._add(self.bridge)
            _ip("-n", self.bridge, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.bridge, "link", "set", "br0", "up")
            for host in self.hosts:
                ns = self.namespace(host)
                self._add(ns)
                _ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", f"v-{host}", "netns", self.bridge)
                _ip("-n", self.bridge, "link", "set", f"v-{host}", "master", "br0", "up")
                _ip("-n", ns, "addr", "add", f"{self.address(host)}/24", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _add(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self._made.append(ns)
        _ip("-n", ns, "link", "set", "lo", "up")

    def popen(self, host: str, command: list[str], **kwargs) -> subprocess.Popen:
        """A process on `host` (its pid is the command's: `ip netns exec` execs it)."""
        process = subprocess.Popen(["ip", "netns", "exec", self.namespace(host), *command], **kwargs)
        self._processes.append(process)
        return process

    def pids(self, host: str) -> list[int]:
        out = subprocess.run(["ip", "netns", "pids", self.namespace(host)], capture_output=True, text=True).stdout
        return [int(p) for p in out.split()]

    def kill_all(self, host: str, sig: int = signal.SIGKILL) -> list[int]:
        """Every process on the host at once."""
        pids = self.pids(host)
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        return pids

    def cut(self, host: str) -> None:
        _ip("-n", self.bridge, "link", "set", f"v-{host}", "down")

    def restore(self, host: str) -> None:
        _ip("-n", self.bridge, "link", "set", f"v-{host}", "up")

    def __exit__(self, *exc) -> bool:
        for ns in self._made:
            pids = [int(p) for p in subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()]
            if pids:
                self.left_running[ns] = pids
                for pid in pids:
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
        for process in self._processes:
            try:
                process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                process.kill()
        deadline = time.monotonic() + 5
        for ns in reversed(self._made):
            while subprocess.run(["ip", "netns", "del", ns], capture_output=True).returncode != 0 and time.monotonic() < deadline:
                time.sleep(0.1)
        self._made.clear()
        return False

    def remaining(self) -> list[str]:
        """Namespaces of this prefix that still exist (none, after exit)."""
        out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        return [line.split()[0] for line in out.splitlines() if line.startswith(self.prefix + "-")]


def demo(run_dir: Path, mode: str = "lockstep") -> int:
    """`make demo-hosts`: paper-c-chain5 over hosts A (launcher, world, recorder, robots 1-2),
    B (robot 3) and C (robots 4-5), each in its own namespace, as a user would run it: host keys,
    a `fleet host` daemon on B and C, `fleet run --place ... --listen ...` on A."""
    import sys

    why = available()
    if why is not None:
        print(f"demo-hosts: {why}", file=sys.stderr)
        return 2
    fleet = [sys.executable, "-m", "launch.cli"]
    run_dir = run_dir.resolve()
    shutil.rmtree(run_dir, ignore_errors=True)
    keys = run_dir.parent / f"{run_dir.name}-keys"
    subprocess.run([*fleet, "keys", "B", "C", "--dir", str(keys)], check=True)
    with SimulatedHosts(["A", "B", "C"]) as net:
        listen = f"tcp/{net.address('A')}:7447"
        daemons = []
        for host in ("B", "C"):
            log = open(run_dir.parent / f"{run_dir.name}-daemon-{host}.log", "w")
            daemons.append(net.popen(host, [*fleet, "host", "--name", host, "--key", str(keys / f"{host}.host"), "--connect", listen,
                                            "--work", str(run_dir.parent / f"{run_dir.name}-work-{host}")], stdout=log, stderr=subprocess.STDOUT))
        print(f"hosts: A {net.address('A')} (launcher, world, recorder), B {net.address('B')}, C {net.address('C')}; "
              f"`fleet host` daemons on B and C joined to {listen}", flush=True)
        launcher = net.popen("A", [*fleet, "run", "paper-c-chain5", "--mode", mode, "--run-dir", str(run_dir), "--quiet",
                                   "--place", "B=3", "--place", "C=4,5", "--listen", listen, "--keys", str(keys)])
        code = launcher.wait()
        for daemon in daemons:
            daemon.send_signal(signal.SIGTERM)
        for daemon in daemons:
            daemon.wait(timeout=20)
    if net.left_running or net.remaining():
        print(f"demo-hosts: left behind: {net.left_running} {net.remaining()}", file=sys.stderr)
        return 1
    return code


if __name__ == "__main__":
    import argparse
    import sys

    parser = argparse.ArgumentParser(description="paper-c-chain5 over three simulated hosts (network namespaces; root)")
    parser.add_argument("--run-dir", type=Path, default=Path("runs/demo-hosts"))
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    arguments = parser.parse_args()
    sys.exit(demo(arguments.run_dir, arguments.mode))
