"""keypoint_node's parameters: names, defaults, descriptors and the checks descriptors cannot
express. No node machinery, so the table is importable (and testable) on its own."""
from __future__ import annotations

from typing import NamedTuple

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterType

from sc3k_core.device import check_device_name, DeviceError
from sc3k_core.inference.settings import EstimatorSettings, LIMITS, POSE_ROTATIONS
from sc3k_core.preprocess import DECIMATION_METHODS
from sc3k_core.tracking.filter import NODE_TRACKING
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


# The node's defaults come from where they are decided, never written here again: the
# estimator's settings (EstimatorSettings), the node's tracker (filter.NODE_TRACKING).
ESTIMATOR = EstimatorSettings()
SMOOTHING_DEFAULT = NODE_TRACKING.smoothing
RATE_DEFAULT = NODE_TRACKING.rate_deg_s  # tracking_rate_deg_s (sc3k_core.tracking.filter)
# min_pose_confidence: -1 = the checkpoint's threshold, chosen with its calibration (the
# bundled model's on the val split, so that at most 1 % of the published poses are more than
# 10 degrees off on every deployment condition: docs/RESULTS.md, The trust gate)
MIN_POSE_CONFIDENCE_DEFAULT = -1.0
NOISE_DEFAULT = NODE_TRACKING.noise_deg
MOTION_CHECK_DEFAULT = NODE_TRACKING.motion_check


class Param(NamedTuple):
    """One parameter: the one place its default and its reference text are written
    (docs/PARAMETERS.md and config/keypoint_node.yaml are generated from this table:
    sc3k_ros.tools.param_docs)."""

    default: object
    description: str  # the reference text (the descriptor's description)
    extra: dict  # descriptor fields: ranges, dynamic typing
    read_only: bool
    values: str = ""  # the accepted values in words, where no range says them


def _p(default, description: str, read_only: bool = False, values: str = "", **extra) -> Param:
    return Param(default, description, extra, read_only, values)


PARAMETERS = {
    "model_path": _p("", "sc3k checkpoint (.safetensors); empty = the bundled bathtub model",
                     True, "a path"),
    "num_points": _p(ESTIMATOR.num_points, "points fed to the network after decimation; 0 = "
                     "the model's own (2,048 for the bundled one)", **_limit("num_points")),
    "decimation": _p(ESTIMATOR.decimation, "decimation method. random_fps: exact farthest "
                     "point sampling up to 4 x num_points input points, FPS on a uniform 4n "
                     "subset above (the same quality as exact FPS on dense clouds, several "
                     "times faster: docs/PERFORMANCE.md); fps: exact FPS on everything",
                     values=", ".join(DECIMATION_METHODS)),
    "precision": _p(ESTIMATOR.precision, "matmul precision of the keypoint network and the "
                    "frame scorer. bfloat16 is faster on CPUs with AMX / AVX-512 BF16 and on "
                    "GPUs, as accurate on noisy, partial and resampled clouds, but not exactly "
                    "rotation-equivariant on clean ones; where it is not native, float32 runs "
                    "with one WARN line (docs/NODE.md, Precision)",
                    values="float32, bfloat16"),
    "frame_rescore": _p(ESTIMATOR.frame_rescore, "the frame verifier's candidates re-rated by "
                        "their mean score over interleaved 256-point subsets of all the "
                        "network's input points instead of one strided subset (grid_learned: "
                        "its 4 turns for any value from 4; pca_learned: its best this many of "
                        "24; needs num_points >= 512); 0 = off. Its cost: docs/PERFORMANCE.md",
                        **_limit("frame_rescore")),
    "pose_rotation": _p(ESTIMATOR.pose_rotation, "where the pose's rotation comes from: "
                        "'frame', the model's canonical frame (scale and translation from the "
                        "keypoints), or 'keypoints', SC3K's Procrustes of the reference "
                        "keypoints", values=", ".join(POSE_ROTATIONS)),
    "min_points": _p(ESTIMATOR.min_points, "clouds (instances) with fewer finite points are "
                     "rejected (skipped)", **_limit("min_points")),
    "max_points": _p(2_000_000, "clouds with more points (width * height) are rejected before "
                     "conversion", integer_range=_int_range(1, 100_000_000)),
    "instance_field": _p("", "point field holding each point's object id (e.g. 'label', any "
                         "datatype): several objects per message, all in one batched forward; "
                         "empty = one object per message", values="a field name, not x, y, z"),
    "max_instances": _p(32, "most instances estimated per message; the largest are kept",
                        integer_range=_int_range(1, 1024)),
    "device": _p("auto", "torch device", True, "auto, cpu, cuda, cuda:N"),
    "threads": _p(1, "torch intra-op threads for a message of one object; 0 = torch's default "
                  "(one per physical core, or OMP_NUM_THREADS). 1 keeps the tail latency "
                  "lowest where the DDS, executor and inference threads share few cores "
                  "(docs/PERFORMANCE.md)", True, integer_range=_int_range(0, 256)),
    "batch_threads": _p(0, "torch intra-op threads for a message of several objects "
                        "(instance_field); 0 = torch's default: the batched forward is large "
                        "enough for a second core to pay (docs/PERFORMANCE.md); /diagnostics "
                        "torch_threads is the count the last message ran on", True,
                        integer_range=_int_range(0, 256)),
    "input_reliability": _p("best_effort", "cloud_in QoS reliability. Use reliable for clouds "
                            "over ~40k xyz points: with Fast DDS's default shared-memory "
                            "segment larger messages travel as UDP fragments, and a best-effort "
                            "sample with a lost fragment is lost (docs/PERFORMANCE.md)", True,
                            ", ".join(RELIABILITY)),
    "input_depth": _p(1, "cloud_in queue depth (keep last)", True,
                      integer_range=_int_range(1, 100)),
    "publish_markers": _p(True, "publish a MarkerArray on 'markers' for RViz (one colour per "
                          "keypoint id)"),
    "marker_diameter": _p(0.02, "marker sphere diameter, in the input frame's units",
                          floating_point_range=_float_range(1e-6, 100.0)),
    "up_axis": _p([], "gravity UP in the cloud's frame, 3 numbers (any length; integers "
                  "allowed), e.g. [0.0, -1.0, 0.0] for a horizontal camera's optical frame, "
                  "[0.0, 0.0, 1.0] for a z-up base frame: the frame search then looks for the "
                  "yaw about up only; empty = unknown (the full 3D search). Not used (a "
                  "WARN line, /diagnostics says so) with a model whose frame has no known up. "
                  "Changing it restarts every track", values="3 numbers, not all zero; or []",
                  **_UP_DESCRIPTOR),
    "symmetric_turns": _p([MODEL_TURNS], "the 180-degree turns about the object's own axes the "
                          "published pose's promise is modulo, each announced as an "
                          "alternative with its probability on pose_hypotheses: ['model'] = "
                          "the model's declaration (from its training clouds), e.g. ['y'] for "
                          "the turn about up, and with up_axis set only its turn about the "
                          "model's up (the prior rules out the others); [] = none (the strict "
                          "promise: front and back must be right)",
                          values="['model'], [], or names among x, y, z",
                          **_TURNS_DESCRIPTOR),
    "tracking": _p(True, "keep each object's frame choice (front / back) consistent from cloud "
                   "to cloud where the cloud leaves it open: a filter over the 180-degree "
                   "turns weighing the frame scorer's evidence and a motion prior (a smooth "
                   "turn or a re-placement, weighed by what each track has seen); objects are "
                   "matched per frame_id by position and size (docs/NODE.md, Tracking)"),
    "tracking_max_gap_sec": _p(1.0, "a longer gap between two clouds of one stream (header "
                               "stamps; arrival time when the stamp is zero) starts a new "
                               "track", floating_point_range=_float_range(0.0, 3600.0)),
    "tracking_rate_deg_s": _p(RATE_DEFAULT, "how fast an object may turn (deg/s): between two "
                              "clouds dt apart it turns at most rate x dt, give or take "
                              "tracking_noise_deg, unless it was re-placed (on a part seen "
                              "turning smoothly a 180-degree turn at camera rate is all but "
                              "impossible; where the stream re-places the part, or once "
                              "rate x dt covers a half turn, the cloud decides); an estimate "
                              "beyond that reach + 3 x noise starts a new track",
                              floating_point_range=_float_range(0.0, 36000.0)),
    "tracking_noise_deg": _p(NOISE_DEFAULT, "estimate-to-estimate jitter the motion bound "
                             "allows on top of the rate (deg)",
                             floating_point_range=_float_range(0.0, 90.0)),
    "tracking_motion_check": _p(MOTION_CHECK_DEFAULT, "when the hypothesis the tracker would "
                                "publish is a turn of the raw estimate and the raw estimate's "
                                "own move explains the object's change since its last cloud "
                                "this many times better than the turn's, the object counts as "
                                "re-placed and the cloud decides alone; when the choice lies "
                                "beyond the motion bound's reach and the track's "
                                "continuation's move explains the change this many times "
                                "better (divided by 1 - the track's re-placement share), the "
                                "track holds; 0 = off (the scores and the motion bound alone); "
                                "values under 1 act as 1",
                                floating_point_range=_float_range(0.0, 100.0)),
    "tracking_smoothing": _p(SMOOTHING_DEFAULT, "weight w of a track's previous keypoints and "
                             "frame in an exponential average with the new ones (the pose is "
                             "fitted to the average): damps the jitter of fresh noisy views, "
                             "lags a moving object by w / (1 - w) frames; a change over 0.2 "
                             "object radii (RMS) is taken as it comes; 0 = off (objects that "
                             "move fast relative to the frame rate)",
                             floating_point_range=_float_range(0.0, 0.95)),
    "report_symmetries": _p(True, "find the observed cloud's 180-degree near-symmetry axes of "
                            "each pose (on the inference worker, after the poses are out): in "
                            "pose_with_covariance and /diagnostics"),
    "min_pose_confidence": _p(MIN_POSE_CONFIDENCE_DEFAULT, "trust gate: a pose whose "
                              "calibrated confidence (the probability that it keeps its "
                              "promise: within 10 degrees of the truth modulo the object's "
                              "symmetry and symmetric_turns) is below it is withheld from "
                              "pose / poses (counted; its keypoints, hypotheses and an "
                              "inflated pose_with_covariance still published); -1 = the "
                              "checkpoint's threshold for the promise in effect (fitted with "
                              "its calibration, on views with a gravity prior when up_axis "
                              "is set; 0 for a checkpoint without one); 0 = publish "
                              "every pose; /diagnostics min_pose_confidence_effective",
                              floating_point_range=_float_range(-1.0, 1.0)),
    "max_pose_residual": _p(0.0, "trust gate: a pose whose raw estimate's keypoint alignment "
                            "residual (unit-sphere units, before tracking and smoothing) is "
                            "larger is withheld the same way (and feeds no track); 0 = off",
                            floating_point_range=_float_range(0.0, 10.0)),
    "warn_throttle_sec": _p(5.0, "minimum seconds between repeated rejection warnings",
                            floating_point_range=_float_range(0.0, 3600.0)),
    "diagnostics_period": _p(1.0, "seconds between /diagnostics messages", True,
                             floating_point_range=_float_range(0.05, 3600.0)),
    "diag_stale_input_sec": _p(5.0, "diagnostics WARN when no cloud arrived for this long; 0 = "
                               "off", floating_point_range=_float_range(0.0, 86400.0)),
    "diag_window_sec": _p(10.0, "seconds of history the diagnostics ratios and latency cover",
                          floating_point_range=_float_range(0.1, 3600.0)),
    "diag_reject_warn_ratio": _p(0.5, "diagnostics WARN when more than this share of the "
                                 "clouds received in the window was rejected; 1 = off",
                                 floating_point_range=_float_range(0.0, 1.0)),
    "diag_drop_warn_ratio": _p(0.5, "diagnostics WARN when more than this share of the clouds "
                               "received in the window was dropped (inference slower than "
                               "the input); 1 = off",
                               floating_point_range=_float_range(0.0, 1.0)),
    "diag_confidence_warn": _p(0.5, "diagnostics WARN when the median frame confidence of the "
                               "window's estimates is below it; 0 = off",
                               floating_point_range=_float_range(0.0, 1.0)),
    "diag_latency_budget_ms": _p(250.0, "diagnostics WARN when the p95 arrival-to-publish "
                                 "latency in the window exceeds it; 0 = off",
                                 floating_point_range=_float_range(0.0, 600000.0)),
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
        extra = spec.extra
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
