"""The frame path's core: encodings, backbone, head, geometry, heatmap, picks, grasps, drawing,
panels, pipeline; no rclpy."""
