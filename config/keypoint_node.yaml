# keypoint_node's parameters, each at its default (generated from the parameter
# table by `python -m sc3k_ros.tools.param_docs`; the reference:
# docs/PARAMETERS.md).
# Keyed '/**' so every instance picks them up whatever its name or namespace:
#   ros2 run sc3k_ros keypoint_node --ros-args --params-file keypoint_node.yaml
/**:
  ros__parameters:
    # sc3k checkpoint (.safetensors); empty = the bundled bathtub model (a path)
    model_path: ''
    # points fed to the network after decimation; 0 = the model's own (2,048 for the bundled
    # one) (0, 16-65536)
    num_points: 0
    # decimation method. random_fps: exact farthest point sampling up to 4 x num_points input
    # points, FPS on a uniform 4n subset above (the same quality as exact FPS on dense clouds,
    # several times faster: docs/PERFORMANCE.md); fps: exact FPS on everything (fps,
    # random_fps, voxel_fps, random)
    decimation: random_fps
    # matmul precision of the keypoint network and the frame scorer. bfloat16 is faster on CPUs
    # with AMX / AVX-512 BF16 and on GPUs, as accurate on noisy, partial and resampled clouds,
    # but not exactly rotation-equivariant on clean ones; where it is not native, float32 runs
    # with one WARN line (docs/NODE.md, Precision) (float32, bfloat16)
    precision: float32
    # the frame verifier's candidates re-rated by their mean score over interleaved 256-point
    # subsets of all the network's input points instead of one strided subset (grid_learned:
    # its 4 turns for any value from 4; pca_learned: its best this many of 24; needs num_points
    # >= 512); 0 = off. Its cost: docs/PERFORMANCE.md (0-24)
    frame_rescore: 0
    # where the pose's rotation comes from: 'frame', the model's canonical frame (scale and
    # translation from the keypoints), or 'keypoints', SC3K's Procrustes of the reference
    # keypoints (frame, keypoints)
    pose_rotation: frame
    # clouds (instances) with fewer finite points are rejected (skipped) (3-1e+06)
    min_points: 32
    # clouds with more points (width * height) are rejected before conversion (1-1e+08)
    max_points: 2000000
    # point field holding each point's object id (e.g. 'label', any datatype): several objects
    # per message, all in one batched forward; empty = one object per message (a field name,
    # not x, y, z)
    instance_field: ''
    # most instances estimated per message; the largest are kept (1-1024)
    max_instances: 32
    # torch device (auto, cpu, cuda, cuda:N)
    device: auto
    # torch intra-op threads for a message of one object; 0 = torch's default (one per physical
    # core, or OMP_NUM_THREADS). 1 keeps the tail latency lowest where the DDS, executor and
    # inference threads share few cores (docs/PERFORMANCE.md) (0-256)
    threads: 1
    # torch intra-op threads for a message of several objects (instance_field); 0 = torch's
    # default: the batched forward is large enough for a second core to pay
    # (docs/PERFORMANCE.md); /diagnostics torch_threads is the count the last message ran on
    # (0-256)
    batch_threads: 0
    # cloud_in QoS reliability. Use reliable for clouds over ~40k xyz points: with Fast DDS's
    # default shared-memory segment larger messages travel as UDP fragments, and a best-effort
    # sample with a lost fragment is lost (docs/PERFORMANCE.md) (best_effort, reliable)
    input_reliability: best_effort
    # cloud_in queue depth (keep last) (1-100)
    input_depth: 1
    # publish a MarkerArray on 'markers' for RViz (one colour per keypoint id) (true, false)
    publish_markers: true
    # marker sphere diameter, in the input frame's units (1e-06-100)
    marker_diameter: 0.02
    # gravity UP in the cloud's frame, 3 numbers (any length; integers allowed), e.g. [0.0,
    # -1.0, 0.0] for a horizontal camera's optical frame, [0.0, 0.0, 1.0] for a z-up base
    # frame: the frame search then looks for the yaw about up only; empty = unknown (the full
    # 3D search). Not used (a WARN line, /diagnostics says so) with a model whose frame has no
    # known up. Changing it restarts every track (3 numbers, not all zero; or [])
    up_axis: []
    # the 180-degree turns about the object's own axes the published pose's promise is modulo,
    # each announced as an alternative with its probability on pose_hypotheses: ['model'] = the
    # model's declaration (from its training clouds), e.g. ['y'] for the turn about up, and
    # with up_axis set only its turn about the model's up (the prior rules out the others); []
    # = none (the strict promise: front and back must be right) (['model'], [], or names among
    # x, y, z)
    symmetric_turns: [model]
    # keep each object's frame choice (front / back) consistent from cloud to cloud where the
    # cloud leaves it open: a filter over the 180-degree turns weighing the frame scorer's
    # evidence and a motion prior (a smooth turn or a re-placement, weighed by what each track
    # has seen); objects are matched per frame_id by position and size (docs/NODE.md, Tracking)
    # (true, false)
    tracking: true
    # a longer gap between two clouds of one stream (header stamps; arrival time when the stamp
    # is zero) starts a new track (0-3600)
    tracking_max_gap_sec: 1.0
    # how fast an object may turn (deg/s): between two clouds dt apart it turns at most rate x
    # dt, give or take tracking_noise_deg, unless it was re-placed (on a part seen turning
    # smoothly a 180-degree turn at camera rate is all but impossible; where the stream re-
    # places the part, or once rate x dt covers a half turn, the cloud decides); an estimate
    # beyond that reach + 3 x noise starts a new track (0-36000)
    tracking_rate_deg_s: 180.0
    # estimate-to-estimate jitter the motion bound allows on top of the rate (deg) (0-90)
    tracking_noise_deg: 6.0
    # when the hypothesis the tracker would publish is a turn of the raw estimate and the raw
    # estimate's own move explains the object's change since its last cloud this many times
    # better than the turn's, the object counts as re-placed and the cloud decides alone; when
    # the choice lies beyond the motion bound's reach and the track's continuation's move
    # explains the change this many times better (divided by 1 - the track's re-placement
    # share), the track holds; 0 = off (the scores and the motion bound alone); values under 1
    # act as 1 (0-100)
    tracking_motion_check: 2.0
    # weight w of a track's previous keypoints and frame in an exponential average with the new
    # ones (the pose is fitted to the average): damps the jitter of fresh noisy views, lags a
    # moving object by w / (1 - w) frames; a change over 0.2 object radii (RMS) is taken as it
    # comes; 0 = off (objects that move fast relative to the frame rate) (0-0.95)
    tracking_smoothing: 0.5
    # find the observed cloud's 180-degree near-symmetry axes of each pose (on the inference
    # worker, after the poses are out): in pose_with_covariance and /diagnostics (true, false)
    report_symmetries: true
    # trust gate: a pose whose calibrated confidence (the probability that it keeps its
    # promise: within 10 degrees of the truth modulo the object's symmetry and symmetric_turns)
    # is below it is withheld from pose / poses (counted; its keypoints, hypotheses and an
    # inflated pose_with_covariance still published); -1 = the checkpoint's threshold for the
    # promise in effect (fitted with its calibration, on views with a gravity prior when
    # up_axis is set; 0 for a checkpoint without one); 0 = publish every pose; /diagnostics
    # min_pose_confidence_effective (-1-1)
    min_pose_confidence: -1.0
    # trust gate: a pose whose raw estimate's keypoint alignment residual (unit-sphere units,
    # before tracking and smoothing) is larger is withheld the same way (and feeds no track); 0
    # = off (0-10)
    max_pose_residual: 0.0
    # minimum seconds between repeated rejection warnings (0-3600)
    warn_throttle_sec: 5.0
    # seconds between /diagnostics messages (0.05-3600)
    diagnostics_period: 1.0
    # diagnostics WARN when no cloud arrived for this long; 0 = off (0-86400)
    diag_stale_input_sec: 5.0
    # seconds of history the diagnostics ratios and latency cover (0.1-3600)
    diag_window_sec: 10.0
    # diagnostics WARN when more than this share of the clouds received in the window was
    # rejected; 1 = off (0-1)
    diag_reject_warn_ratio: 0.5
    # diagnostics WARN when more than this share of the clouds received in the window was
    # dropped (inference slower than the input); 1 = off (0-1)
    diag_drop_warn_ratio: 0.5
    # diagnostics WARN when the median frame confidence of the window's estimates is below it;
    # 0 = off (0-1)
    diag_confidence_warn: 0.5
    # diagnostics WARN when the p95 arrival-to-publish latency in the window exceeds it; 0 =
    # off (0-600000)
    diag_latency_budget_ms: 250.0
