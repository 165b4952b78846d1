"""The launcher's watch over its children while a run goes: progress on the console, and what to
do when a child ends before the world's "done" (class Watch)."""

from __future__ import annotations

import sys
import time

from launch.local.observer import BusRecord
from launch.local.supervisor import Supervisor
from protocol.lifecycle import STOP_EXIT_CODES
from protocol.scenario import Scenario


class Watch:
    """Follows the run: progress, and what to do when a child ends before the world's "done".

    - the world, the router or the spawner ends: the run is over (failed), unless the world
      exited 0 and its "done" arrives within WORLD_DONE_GRACE (the launcher can lag behind);
    - any process ended by SIGINT/SIGTERM (protocol.lifecycle.STOP_EXIT_CODES) that the launcher
      did not stop: an operator stopped a piece of the fleet, so the whole fleet stops;
    - an agent dies otherwise (killed, crashed): it is restarted if the scenario says
      restart = "on-failure" and fewer than max_restarts happened within `window` seconds;
      otherwise the run goes on without it (the world holds it still in real time; in lockstep
      the world stops the run);
    - the recorder dies: reported; the run goes on (the recording is cut short).
    """

    WORLD_DONE_GRACE = 5.0  # s: how long the world's "done" may trail its exit code 0

    def __init__(self, scenario: Scenario, supervisor: Supervisor, bus: BusRecord, *, mode: str, quiet: bool):
        self.scenario, self.supervisor, self.bus, self.mode, self.quiet = scenario, supervisor, bus, mode, quiet
        self.restarts: dict[str, int] = {}
        self._restart_times: list[float] = []
        self._handled: set[int] = set()

    MEMORY_EVERY = 5.0  # s between samples of the children's resident memory

    def run(self, world) -> str:
        K = self.scenario.steps
        last_print, last_k, last_t = 0.0, 0, time.monotonic()
        last_memory = 0.0
        while not self.bus.done:
            self.bus.pump(0.05)
            if time.monotonic() - last_memory >= self.MEMORY_EVERY:
                self.supervisor.sample_memory()
                last_memory = time.monotonic()
            verdict = self._check_children(world)
            if verdict is not None:
                # the child's last messages may still be on their way: a world that exited 0
                # published "done" first, and a busy launcher can be behind by a second or more
                drain_until = time.monotonic() + (self.WORLD_DONE_GRACE if world.returncode == 0 else 0.1)
                while not self.bus.done and time.monotonic() < drain_until:
                    self.bus.pump(0.05)
                if not self.bus.done:
                    return verdict
            now = time.monotonic()
            if not self.quiet and self.bus.clock is not None and now - last_print > 0.25:
                k = self.bus.progress
                rate = (k - last_k) / (now - last_t) if now > last_t else 0.0
                print(f"\r  step {k}/{K}  t = {k * self.scenario.dt:7.2f}  {rate:7.1f} steps/s", end="", file=sys.stderr, flush=True)
                last_print, last_k, last_t = now, k, now
        if not self.quiet:
            print(file=sys.stderr)
        return self.bus.clock.phase if self.bus.clock.phase == "done" else f"abort: {self.bus.clock.detail}"

    def _check_children(self, world) -> str | None:
        for child in list(self.supervisor.children):
            code = self.supervisor.poll(child)
            if code is None or child.pid in self._handled or child.replaced:
                continue
            self._handled.add(child.pid)
            if code == 0 and child is not world and child.name not in ("router", "spawner"):
                continue  # it saw the world's "done" before the launcher did
            what = f"{child.name} (pid {child.pid}) {child.describe_exit()}"
            if code != 0:  # (a world that exited 0 is a failure only if its "done" never comes)
                print(f"\n{what}; log: {child.log_path}", file=sys.stderr)
            if child is world or child.name in ("router", "spawner"):
                # the agents notice by themselves (the world's token vanishes; the spawner's
                # children die with it): let them exit first, unless they wait for the world to
                # come back (supervision.rejoin_within, real time): then the teardown stops them
                waits = self.mode == "lockstep" or self.scenario.supervision.rejoin_within <= 0.25
                self.supervisor.wait([c for c in self.supervisor.children if c.name.startswith("agent-")], timeout=1.5 if waits else 0.0)
                return f"failed: {what}"
            if code in STOP_EXIT_CODES and not child.stop_requested:
                return f"stopped: {what}"
            if child.name.startswith("agent-") and self._may_restart():
                child.replaced = True
                name = child.name.split(".")[0]
                self.restarts[name] = self.restarts.get(name, 0) + 1
                self.supervisor.start(f"{name}.{self.restarts[name]}", child.args, fork=True)
                print(f"restarted {name} ({self.restarts[name]} so far)", file=sys.stderr)
        return None

    def _may_restart(self) -> bool:
        policy = self.scenario.supervision
        if policy.restart != "on-failure":
            return False
        now = time.monotonic()
        self._restart_times = [t for t in self._restart_times if now - t < policy.window]
        if len(self._restart_times) >= policy.max_restarts:
            print(f"restart limit reached ({policy.max_restarts} in {policy.window:.0f} s): not restarting", file=sys.stderr)
            return False
        self._restart_times.append(now)
        return True
