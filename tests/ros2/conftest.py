"""The ROS 2 room: the bridge with real ROS 2 nodes (rclpy), on this machine only.

Every test here runs in a ROS 2 domain of the session's own (ROS_DOMAIN_ID, from the pid), with
discovery kept on this host (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST: Fast DDS's default
discovery multicasts on every interface); the fleet's processes inherit both. Without the ROS
2 wheels (the project's extra `ros2`, which `make test` installs) the room skips and says why."""

from __future__ import annotations

import os

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.pop("ROS_LOCALHOST_ONLY", None)
os.environ["ROS_DOMAIN_ID"] = str(30 + os.getpid() % 70)  # 30-99: clear of the demo's 42 only by chance; per session

try:
    import rclpy  # noqa: F401
    from nav_msgs.msg import Odometry  # noqa: F401
except ImportError as error:  # pragma: no cover (where pip could not install the wheels)
    pytest.skip(f"ROS 2 wheels not installed ({error}); `pip install -e '.[ros2]'` (make test tries)", allow_module_level=True)
