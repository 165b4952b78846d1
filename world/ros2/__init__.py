"""ROS 2 robots: the only place rclpy and ROS 2 message packages are imported.

    bridge.py    Ros2Plant: the world's plant for ROS 2 robots (odometry in, velocity commands out)
    odometry.py  the gate every odometry message passes, and the frames (pure code)
    rviz.py      the formation for RViz: plans as nav_msgs/Path, robots, slots and rings as markers
    sim.py       `fleet ros2-sim`: simulated ROS 2 robots (the unicycle (1) on cmd_vel, odometry out)
    node.py      an rclpy context of our own; reading by polling (take_all)
    probe.py     a subscriber of the commands, for the benchmarks

The ROS 2 packages are an extra of the project (`pip install -e '.[ros2]'`; `make test` installs
it): nothing else imports this package. docs/ros2.md is the guide.
"""
