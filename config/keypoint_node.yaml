# Example parameters: ros2 run sc3k_ros keypoint_node --ros-args --params-file keypoint_node.yaml
keypoint_node:
  ros__parameters:
    model_path: ""            # empty: the bundled bathtub model
    num_points: 0             # 0: the model's own (2048)
    decimation: random_fps    # random_fps | fps | voxel_fps | random
    min_points: 32
    max_points: 2000000
    device: auto              # auto | cpu | cuda
    threads: 1                # 0: torch default (one per core)
    input_reliability: best_effort   # sensor-data QoS; 'reliable' for reliable publishers
    input_depth: 1
    publish_markers: true
    marker_diameter: 0.02
    max_pose_residual: 0.0    # 0: publish every pose
    warn_throttle_sec: 5.0
    diagnostics_period: 1.0
