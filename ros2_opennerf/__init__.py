"""ros2-opennerf's ROS side: the rclpy node, bag tools and the ``opennerf`` command. The algorithm is in
:mod:`opennerf_core`; message conversion in :mod:`msg_adapters`."""
