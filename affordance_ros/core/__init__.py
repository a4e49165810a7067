"""The frame path's core: backbone, head, geometry, heatmap, pipeline; no rclpy."""
