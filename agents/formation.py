"""Formation control graph, Definitions 2.1 and 2.2.

G = (V, E, F): robots are vertices, an edge (i, j) means "j follows i", and every follower j
has exactly one set point F_ij^d. Definition 2.2 makes G a directed acyclic graph in which
each follower has one leader; the fleet needs a root (a robot with no leader) to move it.

A set point is given either Cartesian, [dx, dy] in the leader's frame with dx <= 0, or
polar, [l, eta] with l > 0 and eta in [pi/2, 3 pi/2]; both forms are kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from agents.geometry import cartesian_to_polar, polar_to_cartesian


class FormationError(ValueError):
    """An invalid formation graph or set point; the message names the robot or edge."""


@dataclass(frozen=True)
class SetPoint:
    """One edge's set point in both forms: Cartesian [dx, dy] and polar [l, eta]."""

    dx: float
    dy: float
    l: float
    eta: float

    @property
    def cartesian(self) -> tuple[float, float]:
        return (self.dx, self.dy)

    @property
    def polar(self) -> tuple[float, float]:
        return (self.l, self.eta)

    @classmethod
    def from_cartesian(cls, dx: float, dy: float, *, where: str = "setpoint") -> "SetPoint":
        if not (math.isfinite(dx) and math.isfinite(dy)):
            raise FormationError(f"{where}: [dx, dy] must be finite, got [{dx}, {dy}]")
        if dx > 0:
            raise FormationError(f"{where}: dx must be <= 0 (follower behind its leader), got {dx}")
        if dx == 0 and dy == 0:
            raise FormationError(f"{where}: [dx, dy] = [0, 0] puts the follower on its leader")
        l, eta = cartesian_to_polar(dx, dy)
        return cls(dx=float(dx), dy=float(dy), l=l, eta=eta)

    @classmethod
    def from_polar(cls, l: float, eta: float, *, where: str = "setpoint") -> "SetPoint":
        if not (math.isfinite(l) and math.isfinite(eta)):
            raise FormationError(f"{where}: [l, eta] must be finite, got [{l}, {eta}]")
        if l <= 0:
            raise FormationError(f"{where}: l must be > 0, got {l}")
        if not (math.pi / 2 <= eta <= 3 * math.pi / 2):
            raise FormationError(f"{where}: eta must be in [pi/2, 3pi/2], got {eta}")
        dx, dy = polar_to_cartesian(l, eta)
        return cls(dx=min(dx, 0.0), dy=dy, l=float(l), eta=float(eta))


@dataclass(frozen=True)
class Edge:
    leader: str
    follower: str
    setpoint: SetPoint


@dataclass(frozen=True)
class FormationGraph:
    """A validated formation control graph; build it with `FormationGraph.build`."""

    robots: tuple[str, ...]
    edges: tuple[Edge, ...]

    @classmethod
    def build(cls, robots: list[str] | tuple[str, ...], edges: list[Edge] | tuple[Edge, ...]) -> "FormationGraph":
        robots = tuple(robots)
        seen: set[str] = set()
        for rid in robots:
            if rid in seen:
                raise FormationError(f"robot {rid!r}: duplicate robot id")
            seen.add(rid)
        leader_of: dict[str, str] = {}
        for e in edges:
            name = f"edge {e.leader!r} -> {e.follower!r}"
            for rid in (e.leader, e.follower):
                if rid not in seen:
                    raise FormationError(f"{name}: unknown robot id {rid!r}")
            if e.leader == e.follower:
                raise FormationError(f"{name}: a robot cannot follow itself")
            if e.follower in leader_of:
                raise FormationError(
                    f"{name}: robot {e.follower!r} already follows {leader_of[e.follower]!r} (one leader per follower)"
                )
            leader_of[e.follower] = e.leader
        roots = [r for r in robots if r not in leader_of]
        if not roots:
            raise FormationError("formation: no root robot (every robot has a leader, so the graph has a cycle)")
        for start in robots:  # with one leader each, a cycle shows as a revisit walking up
            path, node = [start], start
            while node in leader_of:
                node = leader_of[node]
                if node in path:
                    cycle = " -> ".join(path[path.index(node):] + [node])
                    raise FormationError(f"formation: cycle {cycle}")
                path.append(node)
        return cls(robots=robots, edges=tuple(edges))

    def leader_of(self, robot: str) -> str | None:
        return next((e.leader for e in self.edges if e.follower == robot), None)

    def followers_of(self, robot: str) -> tuple[str, ...]:
        return tuple(e.follower for e in self.edges if e.leader == robot)

    @property
    def roots(self) -> tuple[str, ...]:
        return tuple(r for r in self.robots if self.leader_of(r) is None)
