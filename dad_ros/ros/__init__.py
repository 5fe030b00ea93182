"""The ROS 2 edge of dad_ros: the only package that imports rclpy and message packages."""
