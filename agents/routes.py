"""A waypoint root's path planned round the scenario's obstacles: the shortest polyline through
the given waypoints, in order, that keeps `clearance` from every obstacle's edge.

Why: the root's MPC sees H steps ahead (30 units at H = 6, v = 25, dt = 0.2), so an obstacle on
its route, or two obstacles closer than a robot's width across it, is a local minimum the
distance constraints cannot get it out of: in random obstacle fields (docs/avoidance.md) the
root stopped in front of such an obstacle in 123 of 200 fields, and the chain with it. The
obstacles are static and every process reads them from the scenario, so the path is planned
once, before the run, from the same numbers everywhere (bit-identical runs stay so).

Method: a visibility graph over circumscribed polygons. Each obstacle grows to a disc of
radius R = r_o + clearance, drawn as a regular SIDES-gon circumscribed about the disc (its
edges touch the disc from outside); the polygons' corners outside every other disc are the
graph's nodes, with the leg's two ends; two nodes are joined when the segment between them
keeps at least R from every centre, weighted by its length; Dijkstra gives the leg. The path
is within a factor 1 / cos(pi / SIDES) (0.8 % at 24 sides) of the shortest path round the
discs themselves.

- A waypoint inside a grown disc, other than the last, is left out: the path goes from the one
  before to the one after round the obstacle (the waypoint is the scenario's wish, the
  clearance the robot's need). Moved radially out to the disc's edge instead (as before), the
  path made a hairpin to that point and back, sometimes into a pocket between obstacles whose
  only way out was the way in: in random fields the root stood there for good (seed 7 field
  23, seed 1 field 53 without the restarts; docs/avoidance.md). The last waypoint, the goal, is
  moved radially out to the disc's edge; if it is then inside another disc, the scenario is
  refused.
- A start inside a grown disc (a robot placed near an obstacle, a route given mid-run)
  shrinks that disc to the start's distance for this route: the robot drives out the way it
  can, and the rest of the route keeps what clearance is left.
- No way through (the obstacles wall the goal off) raises RouteError.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

SIDES = 24
INSIDE_TOL = 1e-9  # a segment touching a disc (a polygon's own edge) counts as outside


class RouteError(ValueError):
    pass


def planned_path(points, obstacles, clearance: float) -> np.ndarray:
    """points: (M, 2), the start then the waypoints; obstacles: objects with .center, .radius.
    The planned polyline, (P, 2), from points[0] through the waypoints (those inside the grown
    obstacles left out, the last moved out) to the last; points themselves when there is nothing
    to avoid."""
    points = np.asarray(points, dtype=np.float64)
    if clearance <= 0 or not obstacles:
        return points
    centres = np.array([o.center for o in obstacles], dtype=np.float64)
    radii = np.array([o.radius for o in obstacles], dtype=np.float64) + clearance
    start = points[0]
    radii = np.minimum(radii, np.hypot(*(start - centres).T))  # a start inside a disc: that disc shrinks
    goals = _reachable(points[1:], centres, radii)
    corners = _corners(centres, radii)
    path = [start]
    for goal in goals:
        path.extend(_leg(path[-1], goal, corners, centres, radii)[1:])
    return np.array(path)


def route_path(start, route, obstacles=()) -> np.ndarray:
    """The path a waypoint root's target moves along (agents/waypoints.py: Route, VirtualTarget):
    its start and the route's waypoints, planned round the obstacles when route.clearance > 0."""
    return planned_path([tuple(map(float, start[:2])), *route.waypoints], obstacles, route.clearance)


def _reachable(waypoints: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> list[np.ndarray]:
    goals = []
    for n, p in enumerate(waypoints):
        last = n == len(waypoints) - 1
        if not last and np.any(np.hypot(*(p - centres).T) < radii):
            continue  # inside a grown disc: left out, the path goes round
        for c, r in zip(centres, radii):
            d = math.hypot(*(p - c))
            if d < r:
                p = c + (p - c) / d * r if d > 0 else c + np.array([r, 0.0])
        if np.all(np.hypot(*(p - centres).T) >= radii * (1 - INSIDE_TOL)):
            goals.append(p)
        elif n == len(waypoints) - 1:
            raise RouteError(f"the last waypoint {_point(waypoints[-1])} lies among obstacles closer together than the clearance allows")
    return goals


def _point(p) -> str:
    return f"({p[0]:.6g}, {p[1]:.6g})"


def _corners(centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    angles = 2 * np.pi * np.arange(SIDES) / SIDES
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1) / math.cos(math.pi / SIDES)
    corners = (centres[:, None, :] + radii[:, None, None] * ring[None]).reshape(-1, 2)
    outside = np.all(np.hypot(*(corners[:, None, :] - centres[None]).transpose(2, 0, 1)) >= radii[None] * (1 - INSIDE_TOL), axis=1)
    return corners[outside]


def _clear(a: np.ndarray, b: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) booleans: the segment a_i -> b_j keeps at least R from every centre."""
    ab = b[None, :, :] - a[:, None, :]  # (A, B, 2)
    ac = centres[None, None, :, :] - a[:, None, None, :]  # (A, 1, C, 2)
    length2 = np.maximum(np.einsum("abk,abk->ab", ab, ab), 1e-300)[:, :, None]
    t = np.clip(np.einsum("abck,abk->abc", ac, ab) / length2, 0.0, 1.0)  # (A, B, C)
    nearest = a[:, None, None, :] + t[..., None] * ab[:, :, None, :]
    distance = np.hypot(*(nearest - centres[None, None]).transpose(3, 0, 1, 2))
    return np.all(distance >= radii[None, None] * (1 - INSIDE_TOL), axis=2)


def _leg(a: np.ndarray, b: np.ndarray, corners: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> list[np.ndarray]:
    """The shortest path a -> b on the visibility graph (Dijkstra), its nodes in order."""
    nodes = np.vstack([a, b, corners])
    visible = _clear(nodes, nodes, centres, radii)
    length = np.hypot(*(nodes[None] - nodes[:, None]).transpose(2, 0, 1))
    best, before, done = np.full(len(nodes), np.inf), np.full(len(nodes), -1), np.zeros(len(nodes), bool)
    best[0], queue = 0.0, [(0.0, 0)]
    while queue:
        cost, n = heapq.heappop(queue)
        if done[n]:
            continue
        done[n] = True
        if n == 1:
            break
        for m in np.flatnonzero(visible[n] & ~done):
            if cost + length[n, m] < best[m]:
                best[m], before[m] = cost + length[n, m], n
                heapq.heappush(queue, (best[m], int(m)))
    if not done[1]:
        raise RouteError(f"no way from {_point(a)} to {_point(b)} keeps the clearance from every obstacle")
    path, n = [], 1
    while n != -1:
        path.append(nodes[n])
        n = before[n]
    return path[::-1]
