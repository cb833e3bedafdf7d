"""keypoint_node's parameters: names, defaults, descriptors and the checks descriptors cannot
express. No node machinery, so the table is importable (and testable) on its own."""
from __future__ import annotations

from rcl_interfaces.msg import FloatingPointRange, IntegerRange

from sc3k_core.device import DeviceError, check_device_name
from sc3k_core.preprocess import DECIMATION_METHODS

RELIABILITY = ("best_effort", "reliable")


class ParameterValueError(ValueError):
    """A parameter value the node refuses; the text says why."""


def _int_range(lo: int, hi: int) -> list:
    return [IntegerRange(from_value=lo, to_value=hi, step=1)]


def _float_range(lo: float, hi: float) -> list:
    return [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]


# name -> (default, description, extra descriptor fields, read_only)
PARAMETERS = {
    "model_path": ("", "sc3k checkpoint (.safetensors); empty = the bundled bathtub model", {},
                   True),
    "num_points": (0, "points fed to the network after decimation; 0 = the model's own",
                   {"integer_range": _int_range(0, 65536)}, False),
    # random_fps: exact FPS up to 4 x num_points input points, FPS on a uniform 4n subset
    # above; same quality as exact FPS on dense clouds (sc3k-eval --sweeps dense), 3-10x
    # faster at 50k-200k points (sc3k-bench).
    "decimation": ("random_fps", f"decimation method: {', '.join(DECIMATION_METHODS)}", {},
                   False),
    "min_points": (32, "clouds (instances) with fewer finite points are rejected (skipped)",
                   {"integer_range": _int_range(3, 1_000_000)}, False),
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
    "input_reliability": ("best_effort", "cloud_in QoS reliability: best_effort (sensor data) "
                          "or reliable", {}, True),
    "input_depth": (1, "cloud_in queue depth (keep last)", {"integer_range": _int_range(1, 100)},
                    True),
    "publish_markers": (True, "publish a MarkerArray on 'markers' for RViz", {}, False),
    "marker_diameter": (0.02, "marker sphere diameter in the input frame's units (m)",
                        {"floating_point_range": _float_range(1e-6, 100.0)}, False),
    "max_pose_residual": (0.0, "pose gate: the pose is not published when the keypoint "
                          "alignment residual (unit-sphere units) exceeds it; 0 = off",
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
    "diag_latency_budget_ms": (250.0, "diagnostics WARN when the p95 arrival-to-publish latency "
                               "in the window exceeds it; 0 = off",
                               {"floating_point_range": _float_range(0.0, 600000.0)}, False),
}


def validate_parameter(name: str, value) -> None:
    """Raise ParameterValueError with a reason for values the descriptors cannot express."""
    if name == "decimation" and value not in DECIMATION_METHODS:
        raise ParameterValueError(f"decimation must be one of {', '.join(DECIMATION_METHODS)}")
    if name == "device":
        try:
            check_device_name(value)
        except DeviceError as exc:
            raise ParameterValueError(str(exc)) from None
    if name == "input_reliability" and value not in RELIABILITY:
        raise ParameterValueError("input_reliability must be best_effort or reliable")
    if name == "num_points" and value != 0 and value < 16:
        raise ParameterValueError("num_points must be 0 (model default) or >= 16")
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
    return [f"parameter {name}: {old.get(name)!r} -> {value!r}" if isinstance(value, str)
            else f"parameter {name}: {old.get(name)} -> {value}"
            for name, value in new.items() if old.get(name) != value]
