"""The formation as RViz draws it, in the fleet's fixed frame (metres): each robot's predicted
plan as a nav_msgs/Path, and one visualization_msgs/MarkerArray per step with, per robot, an
arrow at its pose, its id, its safety ring (a translucent disc of the safety radius), and (a follower) its slot: where its set point
puts it behind its leader, with a line from the robot to it."""

from __future__ import annotations

from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Path
from visualization_msgs.msg import Marker, MarkerArray

from world.ros2.odometry import quaternion

PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
           (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))


def _pose(target, x: float, y: float, theta: float) -> None:
    target.position.x, target.position.y, target.position.z = float(x), float(y), 0.0
    qx, qy, qz, qw = quaternion(theta)
    target.orientation.x, target.orientation.y, target.orientation.z, target.orientation.w = qx, qy, qz, qw


def path(frame: str, stamp, poses) -> Path:
    """poses: (x, y, theta) in metres, the robot's predicted poses from the next step on."""
    message = Path()
    message.header.frame_id, message.header.stamp = frame, stamp
    for x, y, theta in poses:
        entry = PoseStamped()
        entry.header = message.header
        _pose(entry.pose, x, y, theta)
        message.poses.append(entry)
    return message


def _marker(frame: str, stamp, ns: str, ident: int, kind: int, color, alpha: float = 1.0) -> Marker:
    marker = Marker()
    marker.header.frame_id, marker.header.stamp = frame, stamp
    marker.ns, marker.id, marker.type, marker.action = ns, ident, kind, Marker.ADD
    marker.pose.orientation.w = 1.0
    marker.color.r, marker.color.g, marker.color.b = color
    marker.color.a = alpha
    return marker


def markers(frame: str, stamp, robots) -> MarkerArray:
    """robots: (index, id, (x, y, theta) m, safety radius m, slot (x, y) m or None)."""
    array = MarkerArray()
    for n, rid, (x, y, theta), radius, slot in robots:
        color = PALETTE[n % len(PALETTE)]
        arrow = _marker(frame, stamp, "robots", n, Marker.ARROW, color)
        _pose(arrow.pose, x, y, theta)
        arrow.scale.x, arrow.scale.y, arrow.scale.z = 1.5 * radius, 0.4 * radius, 0.4 * radius
        label = _marker(frame, stamp, "ids", n, Marker.TEXT_VIEW_FACING, (1.0, 1.0, 1.0))
        _pose(label.pose, x, y + 1.3 * radius, 0.0)
        label.scale.z, label.text = 0.8 * radius, rid
        ring = _marker(frame, stamp, "safety", n, Marker.CYLINDER, color, 0.25)  # a flat disc: one marker, no points
        _pose(ring.pose, x, y, 0.0)
        ring.scale.x = ring.scale.y = 2.0 * radius
        ring.scale.z = 0.01
        array.markers += [arrow, label, ring]
        if slot is not None:
            target = _marker(frame, stamp, "slots", n, Marker.SPHERE, color, 0.5)
            _pose(target.pose, slot[0], slot[1], 0.0)
            target.scale.x = target.scale.y = target.scale.z = 0.3 * radius
            link = _marker(frame, stamp, "slot_links", n, Marker.LINE_LIST, color, 0.5)
            link.scale.x = 0.03 * radius
            link.points = [Point(x=x, y=y, z=0.0), Point(x=float(slot[0]), y=float(slot[1]), z=0.0)]
            array.markers += [target, link]
    return array
