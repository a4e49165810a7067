"""affordance: human-aligned grasp affordance heatmaps from a frozen DINOv2 and a
Bradley-Terry preference head. The core (backbone, head, heatmap, data, training,
evaluation) imports without rclpy; the node and the bag tools are thin doors over
``pipeline.Pipeline.process_frame``."""

__version__ = "0.1.0"
