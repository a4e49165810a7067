"""The frame path's core: encodings, backbone, head, geometry, heatmap, pipeline; no rclpy."""
