"""keypoint_node: PointCloud2 in -> ordered 3D keypoints + object pose out.

Wiring only: parameters, QoS, callbacks, publishing. The pipeline is sc3k_core's
KeypointEstimator. Inference runs in a worker thread that always takes the newest cloud, so
when inference is slower than the input, stale clouds are dropped (and counted), never queued.
"""
from __future__ import annotations

import sys
import threading
import time
from collections import deque

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterException)
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.qos import (QoSDurabilityPolicy, QoSHistoryPolicy, QoSProfile,
                       QoSReliabilityPolicy, qos_profile_sensor_data)
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from msg_tools.builders import keypoints_to_cloud, keypoints_to_markers, pose_to_msg
from msg_tools.cloud_decode import CloudFormatError, cloud_to_xyz
from sc3k_core.checkpoint import CheckpointError
from sc3k_core.device import DeviceError, check_device_name, set_torch_threads
from sc3k_core.estimator import (EstimatorSettings, KeypointEstimator, PreparedCloud,
                                 SettingsError)
from sc3k_core.preprocess import DECIMATION_METHODS, InputError

RELIABILITY = ("best_effort", "reliable")


class ParameterValueError(ValueError):
    pass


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
    "min_points": (32, "clouds with fewer finite points are rejected",
                   {"integer_range": _int_range(3, 1_000_000)}, False),
    "max_points": (2_000_000, "clouds with more points (width*height) are rejected before "
                   "conversion", {"integer_range": _int_range(1, 100_000_000)}, False),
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
    spec = PARAMETERS.get(name)
    if spec:
        extra = spec[2]
        for rng in extra.get("integer_range", []) + extra.get("floating_point_range", []):
            if not rng.from_value <= value <= rng.to_value:
                raise ParameterValueError(f"{name} must be in [{rng.from_value}, {rng.to_value}]")


class KeypointNode(Node):
    def __init__(self, **kwargs):
        super().__init__("keypoint_node", **kwargs)
        for name, (default, description, extra, read_only) in PARAMETERS.items():
            self.declare_parameter(name, default, ParameterDescriptor(
                description=description, read_only=read_only, **extra))
        self.p = {name: self.get_parameter(name).value for name in PARAMETERS}
        for name, value in self.p.items():
            validate_parameter(name, value)
        # The node is the process: it owns torch's process-wide thread count.
        set_torch_threads(self.p["threads"])
        self.estimator = KeypointEstimator(self.p["model_path"] or None, self.p["device"],
                                           self._estimator_settings(self.p))
        self.add_on_set_parameters_callback(self._on_set_parameters)

        qos_in = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=self.p["input_depth"],
                            reliability=QoSReliabilityPolicy.BEST_EFFORT
                            if self.p["input_reliability"] == "best_effort"
                            else QoSReliabilityPolicy.RELIABLE,
                            durability=qos_profile_sensor_data.durability)
        qos_out = QoSProfile(history=QoSHistoryPolicy.KEEP_LAST, depth=10,
                             reliability=QoSReliabilityPolicy.RELIABLE,
                             durability=QoSDurabilityPolicy.VOLATILE)
        self.pub_keypoints = self.create_publisher(PointCloud2, "keypoints", qos_out)
        self.pub_pose = self.create_publisher(PoseStamped, "pose", qos_out)
        self.pub_markers = self.create_publisher(MarkerArray, "markers", qos_out)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(PointCloud2, "cloud_in", self._on_cloud, qos_in)
        self.create_service(Trigger, "~/set_reference", self._on_set_reference)
        self.create_timer(self.p["diagnostics_period"], self._publish_diagnostics)

        self.stats = {"received": 0, "processed": 0, "dropped": 0, "rejected": 0,
                      "pose_gated": 0, "errors": 0}
        self.reject_reasons: dict[str, int] = {}
        self.latencies_ms: deque = deque(maxlen=300)
        self._last_warn = 0.0
        self._pending = None
        self._take_reference = False
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._running = True
        self._worker = threading.Thread(target=self._work, name="sc3k_inference", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"keypoint_node ready: model {self.estimator.model_path} "
            f"({self.estimator.model.cfg.arch}, K={self.estimator.num_keypoints}, "
            f"{self.estimator.num_points} points, device {self.estimator.device})")

    # --- parameters -----------------------------------------------------------------------
    def _on_set_parameters(self, params) -> SetParametersResult:
        for param in params:
            if param.name not in PARAMETERS:
                continue
            try:
                validate_parameter(param.name, param.value)
            except ParameterValueError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        new = dict(self.p, **{q.name: q.value for q in params if q.name in PARAMETERS})
        try:
            settings = self._estimator_settings(new).validate()
        except SettingsError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        with self._lock:
            self.p = new
        self.estimator.settings = settings  # one atomic swap; a running call keeps its own
        return SetParametersResult(successful=True)

    @staticmethod
    def _estimator_settings(p: dict) -> EstimatorSettings:
        return EstimatorSettings(num_points=int(p["num_points"]), decimation=p["decimation"],
                                 min_points=int(p["min_points"]))

    # --- input ----------------------------------------------------------------------------
    def _on_cloud(self, msg: PointCloud2) -> None:
        """Validate and convert at once (cheap, exact reject counts); queue only usable clouds.
        A newer usable cloud replaces one the worker has not started: stale clouds are dropped
        and counted, never queued."""
        stamp = time.perf_counter()
        with self._lock:
            self.stats["received"] += 1
        try:
            decoded = cloud_to_xyz(msg, max_points=self.p["max_points"])
        except CloudFormatError as exc:
            self._reject("format", str(exc))
            return
        try:
            # The estimator's own checks (finite, min_points, degenerate) and normalisation,
            # done once, on arrival.
            prepared = self.estimator.prepare(decoded.xyz)
        except InputError as exc:
            self._reject("input", str(exc))
            return
        with self._lock:
            if self._pending is not None:
                self.stats["dropped"] += 1
            self._pending = (msg.header, prepared, stamp)
            self._wake.notify()

    def _on_set_reference(self, request, response):
        with self._lock:
            self._take_reference = True
        response.success = True
        response.message = "the next valid cloud's keypoints become the pose reference"
        return response

    def _reject(self, reason: str, detail: str) -> None:
        with self._lock:
            self.stats["rejected"] += 1
            self.reject_reasons[reason] = self.reject_reasons.get(reason, 0) + 1
        now = time.monotonic()
        if now - self._last_warn >= self.p["warn_throttle_sec"]:
            self._last_warn = now
            self.get_logger().warning(f"rejected cloud ({reason}): {detail}")

    # --- inference worker -----------------------------------------------------------------
    def _work(self) -> None:
        while True:
            with self._lock:
                while self._pending is None and self._running:
                    self._wake.wait(0.5)
                if not self._running:
                    return
                (header, prepared, stamp), self._pending = self._pending, None
            try:
                self._process(header, prepared, stamp)
            except Exception as exc:  # never let one message kill the node
                if not self.context.ok() or not self._running:
                    return  # shutting down: the publishers are gone, nothing to report
                with self._lock:
                    self.stats["errors"] += 1
                self._reject("internal_error", f"{type(exc).__name__}: {exc}")

    def _process(self, header, prepared: PreparedCloud, stamp: float) -> None:
        try:
            with self._lock:
                take_reference = self._take_reference
            result = self.estimator(prepared)
        except InputError as exc:
            self._reject("input", str(exc))
            return
        if take_reference:
            self.estimator.set_reference(result.keypoints)
            result = result._replace(pose=self.estimator.pose_for(result))
            with self._lock:
                self._take_reference = False
            self.get_logger().info("pose reference set from the current cloud")
        self.pub_keypoints.publish(keypoints_to_cloud(result.keypoints, header))
        gate = self.p["max_pose_residual"]
        if gate > 0 and result.pose.residual > gate:
            with self._lock:
                self.stats["pose_gated"] += 1
        else:
            self.pub_pose.publish(pose_to_msg(result.pose.R, result.pose.t, header))
        if self.p["publish_markers"]:
            self.pub_markers.publish(keypoints_to_markers(result.keypoints, header,
                                                          self.p["marker_diameter"]))
        with self._lock:
            self.stats["processed"] += 1
            self.latencies_ms.append(1e3 * (time.perf_counter() - stamp))

    # --- diagnostics ----------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        with self._lock:
            stats = dict(self.stats)
            reasons = dict(self.reject_reasons)
            lat = np.array(self.latencies_ms) if self.latencies_ms else np.zeros(1)
        status = DiagnosticStatus(name=f"{self.get_name()}: keypoints", hardware_id="sc3k_ros")
        status.level = DiagnosticStatus.OK if stats["errors"] == 0 else DiagnosticStatus.WARN
        status.message = "ok" if stats["errors"] == 0 else "internal errors occurred"
        values = {**stats, **{f"rejected_{k}": v for k, v in reasons.items()},
                  "latency_ms_p50": f"{np.percentile(lat, 50):.2f}",
                  "latency_ms_p95": f"{np.percentile(lat, 95):.2f}"}
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    def destroy_node(self):
        with self._lock:
            self._running = False
            self._wake.notify_all()
        self._worker.join(timeout=5.0)
        super().destroy_node()


def main(args=None) -> int:
    # SIGTERM too (rclpy's default handles SIGINT only): both end spin and shut down cleanly.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.ALL)
    node = None
    code = 0
    try:
        node = KeypointNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (CheckpointError, DeviceError, ParameterValueError, SettingsError, ValueError,
            InvalidParameterTypeException, InvalidParameterValueException,
            ParameterException) as exc:
        print(f"keypoint_node: error: {exc}", file=sys.stderr)
        code = 1
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
