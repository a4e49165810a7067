"""The ROS 2 door: image encodings, messages, the frame stages, the node and its scheduler."""
