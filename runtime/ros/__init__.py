"""ROS 2: messages in and out (no rclpy needed), bags written, the reloc-ros node (docs/ros.md)."""
