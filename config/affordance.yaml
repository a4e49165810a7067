# Default parameters of the affordance node, and the option defaults of the `affordance` CLI.
# This file is the single source of defaults: the node reads it as ROS parameters, the CLI
# as option defaults. Descriptions and ranges live in affordance_ros/config.py.
/affordance:
  ros__parameters:
    autostart: true           # configure + activate at start; false = wait for ~/change_state
    backbone: embedded        # embedded | facebook/dinov2-{small,base,large,giant}[-with-registers] | HF dir
    head: ""                  # safetensors head; empty = the shipped head; baseline = DINO feature norm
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
    gripper_finger_width: 0.022      # finger across the closing direction (m); the bench's MuJoCo gripper
    gripper_finger_thickness: 0.008  # finger along the closing direction (m)
    gripper_finger_length: 0.045     # finger along the approach (m)
    gripper_palm_width: 0.096        # palm along the closing direction (m)
    gripper_palm_thickness: 0.022    # palm across the closing direction (m)
    gripper_palm_depth: 0.012        # palm along the approach, behind the fingers (m)
    grasp_depth: 0.024        # fingertips this far beyond the grasp origin (m), less near the table
    grasp_standoff: 0.10      # the approach checked from this far back (m)
    depth_min: 0.1            # nearer depths (m) count as no depth
    depth_max: 10.0           # farther depths (m) count as no depth (16UC1 65535 = 65.5 m)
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
