"""The ROS 2 door: messages, the frame stages, the node, its scheduler and diagnostics."""
