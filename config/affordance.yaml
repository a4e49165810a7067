# Default parameters of the affordance node, and the option defaults of the `affordance` CLI.
# This file is the single source of defaults: the node reads it as ROS parameters, the CLI
# as option defaults. Descriptions and ranges live in affordance_ros/config.py.
/affordance:
  ros__parameters:
    backbone: embedded        # embedded | facebook/dinov2-{small,base,large,giant}[-with-registers] | HF dir
    head: ""                  # safetensors head; empty = DINO feature-norm baseline (warned)
    tasks: ""                 # head-file tasks scored, comma-separated, main first; empty = all
    device: auto              # auto | cpu | cuda | cuda:N
    engine: auto              # auto | torch | onnxruntime (auto: see README, "Engines")
    dtype: auto               # auto | float32 | bfloat16 | float16 | int8 (int8: onnxruntime)
    model_workers: 0          # frames forwarded in parallel; 0 = auto (2 on a bfloat16 CPU, else 1)
    mode: full                # full = whole frame resized; crop = paper (short edge 256, crop 224)
    input_size: 224           # model input side, multiple of 14 (224 -> 16x16 patches)
    top_k: 5                  # grasp points published per frame
    min_separation: 20.0      # minimum pixel distance between top-K picks (0 = none)
    refine_radius: 0.5        # guided-filter radius in patch cells (0 = off); bench/pixel_picks.py
    gripper_max_width: 0.08   # widest gripper opening (m), grasp widths clipped to it (Franka Hand)
    grasp_margin: 0.01        # added to each grasp's measured width (m) so the fingers clear it
    publish_overlay: true     # compute ~/overlay while someone subscribes
    overlay_alpha: 0.5        # heatmap weight in the overlay
    image_reliability: auto   # auto (as the publishers) | best_effort | reliable (image, depth, camera_info)
    use_compressed: false     # subscribe to image/compressed instead of image
    use_depth: false          # subscribe to depth + camera_info and deproject top-K
    depth_slop: 0.05          # max |stamp difference| (s) between a colour and a depth frame
    max_pixels: 16777216      # frames above this many pixels are rejected
    diagnostics_period: 1.0   # seconds between /diagnostics messages
    snapshot_dir: ""          # data directory ~/snapshot writes into; empty = ~/snapshot refuses
    snapshot_object_id: object_01  # <category>_<id> each snapshot adds a view to
    snapshot_split: train     # train | eval: split of a new snapshot object
