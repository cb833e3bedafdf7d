# keypoint_node parameters. Keyed '/**' so every instance picks them up whatever its name or
# namespace (e.g. `-r __node:=kp2 -r __ns:=/left`):
#   ros2 run sc3k_ros keypoint_node --ros-args --params-file keypoint_node.yaml
/**:
  ros__parameters:
    model_path: ""            # empty: the bundled bathtub model
    num_points: 0             # 0: the model's own (2048)
    decimation: random_fps    # random_fps | fps | voxel_fps | random
    precision: float32        # float32 | bfloat16 (faster on CPUs with AMX / AVX-512 BF16:
                              # many objects per message; not exactly rotation-equivariant)
    frame_rescore: 0          # candidate frames re-rated over every point; 0: off
    pose_rotation: frame      # frame (the model's canonical frame) | keypoints (SC3K Procrustes)
    min_points: 32            # fewer finite points: cloud rejected / instance skipped
    max_points: 2000000
    instance_field: ""        # e.g. label: many objects per message; "": one object
    max_instances: 32         # per message; the largest instances are kept
    device: auto              # auto | cpu | cuda
    threads: 1                # 0: torch default (one per core)
    batch_threads: 0          # torch threads for several objects per message; 0: torch default
    input_reliability: best_effort   # sensor-data QoS; 'reliable' for reliable publishers
    input_depth: 1
    publish_markers: true
    marker_diameter: 0.02
    up_axis: []               # gravity UP in the cloud's frame, e.g. [0.0, -1.0, 0.0] for a
                              # horizontal camera's optical frame; []: unknown (full 3D search)
    symmetric_turns: [model]  # the turns the published pose's promise is modulo (announced on
                              # pose_hypotheses): [model] the model's declaration, e.g. [y];
                              # []: none (the strict promise: front and back must be right)
    tracking: true            # keep each object's front/back consistent where the cloud leaves
                              # it open or its change says the part barely moved (objects
                              # matched per frame_id by position and size)
    tracking_max_gap_sec: 1.0       # a longer gap between two clouds starts a new track
    tracking_rate_deg_s: 180.0      # how fast an object may turn: at most rate x dt between
    tracking_noise_deg: 6.0         # two clouds, give or take this jitter
    tracking_motion_check: 2.0      # re-placed, not turned, when the raw estimate's move
                                    # explains the cloud's change this much better; the
                                    # track held against a jump beyond reach when its
                                    # continuation's does (by more after re-placements);
                                    # 0: off (both)
    tracking_smoothing: 0.5         # weight of the previous keypoints (damps jitter, lags a
                                    # moving object by w / (1 - w) frames); 0: off
    report_symmetries: true   # near-symmetry axes: pose_with_covariance + /diagnostics
    min_pose_confidence: -1.0  # trust gate on the calibrated pose confidence; -1: the checkpoint's; 0: every pose
    max_pose_residual: 0.0    # trust gate on the keypoint alignment residual; 0: off
    warn_throttle_sec: 5.0
    diagnostics_period: 1.0
    diag_stale_input_sec: 5.0       # WARN: no input for this long (0: off)
    diag_window_sec: 10.0           # history the ratios and latency below cover
    diag_reject_warn_ratio: 0.5     # WARN: rejected share of the window's clouds (1: off)
    diag_drop_warn_ratio: 0.5       # WARN: dropped share (inference slower than input; 1: off)
    diag_latency_budget_ms: 250.0   # WARN: p95 arrival-to-publish latency (0: off)
    diag_confidence_warn: 0.5       # WARN: median frame confidence below this (0: off)
