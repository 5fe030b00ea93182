"""The node's pipeline without ROS: its settings, the keyframe gate, and the recognizer.

`node_config` holds `NodeConfig` (every vpr_node parameter), `assemble` the composition root
(settings -> a ready recognizer), `recognizer` the `PlaceRecognizer` (frame -> descriptor ->
candidates -> verified loop -> insert), and `replay`
drives it over recorded sources offline (`dad_ros eval --loops`). `dad_ros.ros` adapts it to
rclpy; nothing here imports ROS.
"""
