"""keypoint_node's parameters: names, defaults, descriptors and the checks descriptors cannot
express. No node machinery, so the table is importable (and testable) on its own."""
from __future__ import annotations

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterType

from sc3k_core.device import check_device_name, DeviceError
from sc3k_core.inference.settings import LIMITS
from sc3k_core.preprocess import DECIMATION_METHODS
from sc3k_core.tracking.filter import TrackerSettings
from sc3k_core.turns import parse_turns


RELIABILITY = ("best_effort", "reliable")


class ParameterValueError(ValueError):
    """A parameter value the node refuses; the text says why."""


def _int_range(lo: int, hi: int) -> list:
    return [IntegerRange(from_value=lo, to_value=hi, step=1)]


def _limit(name: str) -> dict:
    """The descriptor range of an estimator setting: the estimator's own limit
    (sc3k_core.inference.settings.LIMITS), so both accept the same values."""
    return {"integer_range": _int_range(*LIMITS[name].descriptor_range)}


def _float_range(lo: float, hi: float) -> list:
    return [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]


# up_axis is declared with dynamic typing: an empty default would make rclpy infer a byte
# array and then refuse `-p up_axis:=[0.0,-1.0,0.0]` as the wrong type; `[]` in a params file
# or on the command line arrives as NOT_SET (None), and `[0,-1,0]` as an integer array. All of
# them are accepted here and checked by up_from_parameter, with a reason when refused.
_UP_DESCRIPTOR = {"type": ParameterType.PARAMETER_DOUBLE_ARRAY, "dynamic_typing": True}


# symmetric_turns: the same dynamic typing, for the same reason (`[]` arrives as NOT_SET);
# the default names the model's own declaration
_TURNS_DESCRIPTOR = {"type": ParameterType.PARAMETER_STRING_ARRAY, "dynamic_typing": True}
MODEL_TURNS = "model"


SMOOTHING_DEFAULT = 0.5  # tracking_smoothing: a lag of one frame (docs/RESULTS.md, Streams)
RATE_DEFAULT = TrackerSettings.rate_deg_s  # tracking_rate_deg_s (sc3k_core.tracking.filter)
# min_pose_confidence: -1 = the checkpoint's threshold, chosen with its calibration (the
# bundled model's on the val split, so that at most 1 % of the published poses are more than
# 10 degrees off on every deployment condition: docs/RESULTS.md, The trust gate)
MIN_POSE_CONFIDENCE_DEFAULT = -1.0
NOISE_DEFAULT = TrackerSettings.noise_deg
MOTION_CHECK_DEFAULT = TrackerSettings.motion_check

# name -> (default, description, extra descriptor fields, read_only)
PARAMETERS = {
    "model_path": ("", "sc3k checkpoint (.safetensors); empty = the bundled bathtub model", {},
                   True),
    "num_points": (0, "points fed to the network after decimation; 0 = the model's own",
                   _limit("num_points"), False),
    # random_fps: exact FPS up to 4 x num_points input points, FPS on a uniform 4n subset
    # above; same quality as exact FPS on dense clouds (sc3k-eval --sweeps dense), 3-10x
    # faster at 50k-200k points (sc3k-bench).
    "decimation": ("random_fps", f"decimation method: {', '.join(DECIMATION_METHODS)}", {},
                   False),
    # bfloat16: several times faster on CPUs with AMX / AVX-512 BF16 (many objects per
    # message); same accuracy on noisy and partial clouds, but exact rotation equivariance on
    # clean whole clouds is lost.
    "precision": ("float32", "network matmul precision: float32 or bfloat16 (faster on CPUs "
                  "with AMX / AVX-512 BF16; not exactly rotation-equivariant)", {}, False),
    # The candidate frames re-rated by their mean score over interleaved 256-point subsets of
    # all the points (at least 512 needed). Off by default: with the bundled grid_learned model
    # it changed no per-view share beyond one view in 196 on the val split, for 5.1 ms per
    # object on an AVX2-only CPU (docs/RESULTS.md, Choices made on the val split).
    "frame_rescore": (0, "candidate frames re-rated by the frame verifier's mean score over "
                      "interleaved subsets of all the network's input points (grid_learned: "
                      "its 4 turns; pca_learned: the best this many of 24; ~5 ms per object "
                      "on an AVX2-only CPU); 0 = off",
                      _limit("frame_rescore"), False),
    "pose_rotation": ("frame", "where the pose's rotation comes from: 'frame', the model's "
                      "canonical frame (scale and translation from the keypoints), or "
                      "'keypoints', SC3K's Procrustes of the reference keypoints", {}, False),
    "min_points": (32, "clouds (instances) with fewer finite points are rejected (skipped)",
                   _limit("min_points"), False),
    "max_points": (2_000_000, "clouds with more points (width*height) are rejected before "
                   "conversion", {"integer_range": _int_range(1, 100_000_000)}, False),
    "instance_field": ("", "PointField holding each point's object id (e.g. 'label'); empty = "
                       "one object per message", {}, False),
    "max_instances": (32, "most instances estimated per message; the largest are kept",
                      {"integer_range": _int_range(1, 1024)}, False),
    "device": ("auto", "torch device: auto, cpu or cuda", {}, True),
    # 1 by default: the DDS, executor and inference threads share the cores; on 2 cores torch's
    # default (one thread per core) doubled the 2048-point round trip (measured 53 -> 27 ms).
    "threads": (1, "torch intra-op threads; 0 = torch default (one per core)",
                {"integer_range": _int_range(0, 256)}, True),
    # A message of several objects is one batched forward, large enough that a second core
    # pays (10 objects of 3,000 points through DDS on a 2-core AMD EPYC: 113.9 -> 91.5 ms in
    # one benchmark run; docs/PERFORMANCE.md).
    "batch_threads": (0, "torch intra-op threads for a message of several objects "
                      "(instance_field); 0 = torch default (one per core)",
                      {"integer_range": _int_range(0, 256)}, True),
    "input_reliability": ("best_effort", "cloud_in QoS reliability: best_effort (sensor data) "
                          "or reliable", {}, True),
    "input_depth": (1, "cloud_in queue depth (keep last)", {"integer_range": _int_range(1, 100)},
                    True),
    "publish_markers": (True, "publish a MarkerArray on 'markers' for RViz", {}, False),
    "marker_diameter": (0.02, "marker sphere diameter in the input frame's units (m)",
                        {"floating_point_range": _float_range(1e-6, 100.0)}, False),
    "up_axis": ([], "gravity UP direction in the cloud's frame, 3 numbers (any length), e.g. "
                "[0.0, -1.0, 0.0] for a horizontal camera's optical frame; empty = unknown "
                "(full 3D rotation search). Changing it restarts every track",
                _UP_DESCRIPTOR, False),
    "symmetric_turns": ([MODEL_TURNS], "the 180-degree turns about the object's own axes the "
                        "published pose's promise is modulo (each announced as an alternative "
                        "with its probability on pose_hypotheses): ['model'] = the model's "
                        "declaration (from its training clouds), e.g. ['y'] for the turn "
                        "about up, [] = none (the strict promise: front and back must be "
                        "right)", _TURNS_DESCRIPTOR, False),
    "tracking": (True, "keep each object's frame choice (front/back) consistent from cloud to "
                 "cloud where the cloud leaves it open: a filter over the 180-degree turns "
                 "weighing the frame scorer's evidence and a motion prior (a smooth turn or "
                 "a re-placement, weighed by what each track has seen); objects are matched "
                 "per frame_id by position and size", {}, False),
    "tracking_max_gap_sec": (1.0, "a longer gap between two clouds of one stream (header "
                             "stamps; arrival time when the stamp is zero) starts a new track",
                             {"floating_point_range": _float_range(0.0, 3600.0)}, False),
    "tracking_rate_deg_s": (RATE_DEFAULT, "how fast an object may turn (deg/s): between two "
                            "clouds dt apart it turns at most rate x dt, give or take "
                            "tracking_noise_deg, unless it was re-placed (on a part seen "
                            "turning smoothly a 180-degree turn at camera rate is all but "
                            "impossible; where the stream re-places the part, or once rate x dt "
                            "covers a half turn, the cloud decides); an estimate beyond that "
                            "reach + 3 x noise starts a new track",
                            {"floating_point_range": _float_range(0.0, 36000.0)}, False),
    "tracking_noise_deg": (NOISE_DEFAULT, "estimate-to-estimate jitter the motion bound allows "
                           "on top of the rate (deg)",
                           {"floating_point_range": _float_range(0.0, 90.0)}, False),
    "tracking_motion_check": (MOTION_CHECK_DEFAULT, "when the hypothesis the tracker would "
                              "publish is a turn of the raw estimate and the raw estimate's "
                              "own move explains the object's change since its last cloud this "
                              "many times better than the turn's, the object counts as "
                              "re-placed and the cloud decides alone; when the choice lies beyond "
                              "the motion bound's reach and the track's continuation's move "
                              "explains the change this many times better (divided by 1 - the "
                              "track's re-placement share), the track holds; "
                              "0 = off "
                              "(the scores and the motion bound alone); values under 1 act as 1",
                              {"floating_point_range": _float_range(0.0, 100.0)}, False),
    "tracking_smoothing": (SMOOTHING_DEFAULT, "weight of the previous keypoints in each "
                           "stream's exponential average (damps frame-to-frame jitter; lags a "
                           "moving object by w / (1 - w) frames); 0 = off",
                           {"floating_point_range": _float_range(0.0, 0.95)}, False),
    "report_symmetries": (True, "find the observed cloud's 180-degree near-symmetries of each "
                          "published pose (~2 ms per object, on the inference worker): in the "
                          "covariance and /diagnostics", {}, False),
    "min_pose_confidence": (MIN_POSE_CONFIDENCE_DEFAULT, "trust gate: a pose whose calibrated "
                            "confidence (the estimated probability that it is within 10 degrees "
                            "of the truth, modulo the object's symmetry) is below it is "
                            "withheld from pose / poses (its keypoints and an inflated "
                            "pose_with_covariance are still published); 0 = publish every "
                            "pose; -1 = the checkpoint's threshold (fitted with its "
                            "calibration; 0 for a checkpoint without one)",
                            {"floating_point_range": _float_range(-1.0, 1.0)}, False),
    "max_pose_residual": (0.0, "trust gate: a pose whose keypoint alignment residual "
                          "(unit-sphere units) exceeds it is withheld like one below "
                          "min_pose_confidence; 0 = off",
                          {"floating_point_range": _float_range(0.0, 10.0)}, False),
    "warn_throttle_sec": (5.0, "minimum seconds between repeated rejection warnings",
                          {"floating_point_range": _float_range(0.0, 3600.0)}, False),
    "diagnostics_period": (1.0, "seconds between /diagnostics messages",
                           {"floating_point_range": _float_range(0.05, 3600.0)}, True),
    "diag_stale_input_sec": (5.0, "diagnostics WARN when no cloud arrived for this long; 0 = off",
                             {"floating_point_range": _float_range(0.0, 86400.0)}, False),
    "diag_window_sec": (10.0, "seconds of history the diagnostics ratios and latency cover",
                        {"floating_point_range": _float_range(0.1, 3600.0)}, False),
    "diag_reject_warn_ratio": (0.5, "diagnostics WARN when more than this share of the clouds "
                               "received in the window was rejected; 1 = off",
                               {"floating_point_range": _float_range(0.0, 1.0)}, False),
    "diag_drop_warn_ratio": (0.5, "diagnostics WARN when more than this share of the clouds "
                             "received in the window was dropped (inference slower than the "
                             "input); 1 = off", {"floating_point_range": _float_range(0.0, 1.0)},
                             False),
    "diag_confidence_warn": (0.5, "diagnostics WARN when the median frame confidence of the "
                             "window's estimates is below it; 0 = off",
                             {"floating_point_range": _float_range(0.0, 1.0)}, False),
    "diag_latency_budget_ms": (250.0, "diagnostics WARN when the p95 arrival-to-publish latency "
                               "in the window exceeds it; 0 = off",
                               {"floating_point_range": _float_range(0.0, 600000.0)}, False),
}


# Parameters whose change alters the frame decision itself: the tracks made under the old
# value describe another decision and are dropped (model_path is read-only; set_reference does
# not count: tracking works against the checkpoint's own reference).
TRACK_RESET_PARAMETERS = ("up_axis", "tracking", "tracking_max_gap_sec",
                          "tracking_rate_deg_s", "tracking_noise_deg", "tracking_motion_check",
                          "tracking_smoothing")


def up_from_parameter(value) -> tuple | None:
    """up_axis parameter value -> None (unknown) or a 3-tuple of floats; ParameterValueError
    (with the reason) for what is not 3 numbers. None / [] mean unknown: rclpy delivers `[]`
    from a params file or the command line as NOT_SET, and the empty default as a byte array.
    Whether the 3 numbers are a usable direction (finite, not all zero) is
    EstimatorSettings' to say (sc3k_core.inference.settings)."""
    if value is None:
        return None
    if isinstance(value, (str, bytes, bool, int, float)) or not hasattr(value, "__len__"):
        raise ParameterValueError("up_axis must be an array of 3 numbers (e.g. [0.0, -1.0, 0.0])"
                                  " or empty (unknown)")
    items = list(value)
    if not items:
        return None
    if len(items) != 3:
        raise ParameterValueError(f"up_axis must be 3 numbers or empty, got {len(items)}")
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in items):
        raise ParameterValueError("up_axis must be 3 numbers (integer or double array)")
    return tuple(float(v) for v in items)


def turns_from_parameter(value) -> tuple | None:
    """symmetric_turns parameter value -> None (the model's declaration) or a tuple of turn
    names (empty: none); ParameterValueError with the reason. [] arrives as NOT_SET (None)
    or an empty array: no turns."""
    if value is None:
        return ()
    if isinstance(value, (str, bytes, bool, int, float)) or not hasattr(value, "__len__"):
        raise ParameterValueError("symmetric_turns must be an array of turn names, e.g. ['y'], "
                                  "['model'] or []")
    items = [str(v) for v in value]
    if items == [MODEL_TURNS]:
        return None
    try:
        return parse_turns(items)
    except ValueError as exc:
        raise ParameterValueError(f"symmetric_turns: {exc}; or ['model'] for the model's "
                                  "declaration") from None


def validate_parameter(name: str, value) -> None:
    """Raise ParameterValueError with a reason for values the descriptors cannot express and
    the node's own parameters. The estimator's settings (num_points, decimation, precision,
    min_points, frame_rescore, the values of up) are checked by EstimatorSettings
    (sc3k_core.inference.settings) when the node's config is made; its SettingsError message is the
    reason the node gives."""
    if name == "up_axis":
        up_from_parameter(value)
        return
    if name == "symmetric_turns":
        turns_from_parameter(value)
        return
    if name == "device":
        try:
            check_device_name(value)
        except DeviceError as exc:
            raise ParameterValueError(str(exc)) from None
    if name == "input_reliability" and value not in RELIABILITY:
        raise ParameterValueError("input_reliability must be best_effort or reliable")
    if name == "instance_field" and value in ("x", "y", "z"):
        raise ParameterValueError("instance_field cannot be a coordinate (x, y or z)")
    spec = PARAMETERS.get(name)
    if spec:
        extra = spec[2]
        for rng in extra.get("integer_range", []) + extra.get("floating_point_range", []):
            if not rng.from_value <= value <= rng.to_value:
                raise ParameterValueError(f"{name} must be in [{rng.from_value}, {rng.to_value}]")


def describe_changes(old: dict, new: dict) -> list[str]:
    """One log line per accepted change, e.g. 'parameter num_points: 0 -> 1024'."""
    return [f"parameter {name}: {_shown(old.get(name))} -> {_shown(value)}"
            for name, value in new.items() if old.get(name) != value]


def _shown(value) -> str:
    """A parameter value as a log line shows it: strings quoted, arrays as lists (rclpy hands
    integer and double arrays over as array.array)."""
    if isinstance(value, str):
        return repr(value)
    if hasattr(value, "tolist"):
        return str(value.tolist())
    return str(value)
