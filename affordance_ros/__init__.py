"""affordance: human-aligned grasp affordance heatmaps from a frozen DINOv2 and a
Bradley-Terry preference head. The core (backbone, head, heatmap, data, training,
evaluation) imports without rclpy; the node, the bag tools and the CLI are thin doors over
one frame path, ``pipeline.Pipeline.infer`` then ``Pipeline.finish``."""

__version__ = "0.1.0"
