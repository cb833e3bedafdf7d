"""keypoint_node: PointCloud2 in -> ordered 3D keypoints + object pose(s) out.

Wiring only: parameters (node_params), QoS, callbacks, publishing, diagnostics
(node_diagnostics decides the level). The pipeline is sc3k_core's KeypointEstimator; instance
splitting is msg_tools.instances. Inference runs in a worker thread that always takes the
newest cloud, so when inference is slower than the input, stale clouds are dropped (and
counted), never queued.
"""
from __future__ import annotations

import sys
import threading
import time
from collections import deque
from typing import NamedTuple

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseArray, PoseStamped
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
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

from msg_tools.builders import (instance_keypoints_to_cloud, instance_markers,
                                keypoints_to_cloud, keypoints_to_markers, pose_to_msg,
                                poses_to_array)
from msg_tools.cloud_decode import CloudFormatError, cloud_to_xyz
from msg_tools.instances import check_labels, split_instances
from sc3k_core.checkpoint import CheckpointError
from sc3k_core.device import DeviceError, set_torch_threads
from sc3k_core.estimator import EstimatorSettings, KeypointEstimator, SettingsError
from sc3k_core.preprocess import InputError
from sc3k_ros.node_diagnostics import HealthWindow, Thresholds, assess
from sc3k_ros.node_params import (PARAMETERS, ParameterValueError, describe_changes,
                                  validate_parameter)

# Re-exported: callers and tests import them from here.
__all__ = ["KeypointNode", "PARAMETERS", "ParameterValueError", "validate_parameter", "main"]

STARTUP_ERRORS = (CheckpointError, DeviceError, ParameterValueError, SettingsError, ValueError,
                  InvalidParameterTypeException, InvalidParameterValueException,
                  ParameterException)
COUNTERS = ("received", "processed", "dropped", "rejected", "pose_gated", "errors",
            "instances_processed", "instances_skipped_small", "instances_skipped_cap",
            "instances_degenerate", "label_dropped_nonfinite", "label_dropped_fractional",
            "label_dropped_out_of_range")


class LabelError(ValueError):
    """No point of a message carries a usable instance label."""


class Job(NamedTuple):
    """One usable message for the worker: its objects, prepared on arrival."""
    header: object
    clouds: list  # PreparedCloud per object
    instances: list | None  # instance id per cloud; None = single-object mode
    stamp: float  # perf_counter at arrival (latency)


class KeypointNode(Node):
    def __init__(self, **kwargs):
        super().__init__("keypoint_node", **kwargs)
        try:
            self._start()
        except STARTUP_ERRORS as exc:
            # The node's own logger (rosout, log files) as well as main's stderr line.
            self.get_logger().fatal(f"start-up failed: {exc}")
            raise

    def _start(self) -> None:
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
        self._init_state()
        self._init_ros_interfaces()
        self._worker = threading.Thread(target=self._work, name="sc3k_inference", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"keypoint_node ready: model {self.estimator.model_path} "
            f"({self.estimator.model.cfg.arch}, K={self.estimator.num_keypoints}, "
            f"{self.estimator.num_points} points, device {self.estimator.device})")

    def _init_state(self) -> None:
        self.stats = dict.fromkeys(COUNTERS, 0)
        self.reject_reasons: dict[str, int] = {}
        self.latencies_ms: deque = deque(maxlen=300)
        self.health = HealthWindow()
        self._last_objects: list = []  # (instance or None, points, residual, confidence)
        self._last_warn = 0.0
        self._pending: Job | None = None
        self._take_reference = False
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._running = True

    def _init_ros_interfaces(self) -> None:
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
        self.pub_poses = self.create_publisher(PoseArray, "poses", qos_out)
        self.pub_markers = self.create_publisher(MarkerArray, "markers", qos_out)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(PointCloud2, "cloud_in", self._on_cloud, qos_in)
        self.create_service(Trigger, "~/set_reference", self._on_set_reference)
        self.create_timer(self.p["diagnostics_period"], self._publish_diagnostics)

    # --- parameters -----------------------------------------------------------------------
    def _on_set_parameters(self, params) -> SetParametersResult:
        for param in params:
            if param.name not in PARAMETERS:
                continue
            try:
                validate_parameter(param.name, param.value)
            except ParameterValueError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        changes = {q.name: q.value for q in params if q.name in PARAMETERS}
        new = dict(self.p, **changes)
        try:
            settings = self._estimator_settings(new).validate()
        except SettingsError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        for line in describe_changes(self.p, changes):
            self.get_logger().info(line)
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
        self._count(received=1)
        self.health.received()
        try:
            job = self._job(msg, stamp)
        except CloudFormatError as exc:
            return self._reject("format", str(exc))
        except InputError as exc:
            return self._reject("input", str(exc))
        except LabelError as exc:
            return self._reject("label", str(exc))
        except Exception as exc:  # a bug or resource exhaustion: reported, never fatal
            self._count(errors=1)
            return self._reject("internal_error", f"{type(exc).__name__}: {exc}")
        with self._lock:
            if self._pending is not None:
                self.stats["dropped"] += 1
                self.health.dropped()
            self._pending = job
            self._wake.notify()

    def _job(self, msg: PointCloud2, stamp: float) -> Job:
        """Decode a message and prepare its object(s): the estimator's own checks (finite,
        min_points, degenerate) and normalisation, done once, on arrival."""
        field = self.p["instance_field"]
        decoded = cloud_to_xyz(msg, max_points=self.p["max_points"], field=field or None)
        if not field:
            return Job(msg.header, [self.estimator.prepare(decoded.xyz)], None, stamp)
        labels = check_labels(decoded.values)
        self._count(**{f"label_dropped_{k}": v for k, v in labels.dropped.items()})
        if len(labels.ids) == 0:
            counts = ", ".join(f"{k} {v}" for k, v in labels.dropped.items())
            raise LabelError(f"no point has a usable '{field}' label (integers 0..2^32-1; "
                             f"dropped: {counts})")
        xyz = decoded.xyz[labels.keep]
        split = split_instances(labels.ids, self.estimator.settings.min_points,
                                self.p["max_instances"])
        clouds, instances, degenerate = [], [], 0
        for instance, index in split.groups:
            try:
                clouds.append(self.estimator.prepare(xyz[index]))
                instances.append(instance)
            except InputError:  # e.g. all points of one object coincide: skip that object
                degenerate += 1
        self._count(instances_skipped_small=split.skipped_small,
                    instances_skipped_cap=split.skipped_cap, instances_degenerate=degenerate)
        return Job(msg.header, clouds, instances, stamp)

    def _on_set_reference(self, request, response):
        with self._lock:
            self._take_reference = True
        response.success = True
        response.message = "the next valid cloud's keypoints become the pose reference"
        return response

    def _count(self, **deltas) -> None:
        with self._lock:
            for key, delta in deltas.items():
                self.stats[key] += delta

    def _reject(self, reason: str, detail: str) -> None:
        with self._lock:
            self.stats["rejected"] += 1
            self.reject_reasons[reason] = self.reject_reasons.get(reason, 0) + 1
        self.health.rejected(reason, detail)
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
                job, self._pending = self._pending, None
            try:
                self._process(job)
            except Exception as exc:  # never let one message kill the node
                if not self.context.ok() or not self._running:
                    return  # shutting down: the publishers are gone, nothing to report
                self._count(errors=1)
                self._reject("internal_error", f"{type(exc).__name__}: {exc}")

    def _process(self, job: Job) -> None:
        with self._lock:
            take_reference = self._take_reference
        try:
            # One batched forward pass for every object of the message.
            results = self.estimator.estimate_many(job.clouds) if job.clouds else []
        except InputError as exc:  # prepared clouds only fail here on a non-finite result
            self._reject("nonfinite", str(exc))
            return
        if take_reference and results:
            # Multi-object: the lowest instance id teaches the reference shared by all.
            self.estimator.set_reference(results[0].keypoints)
            results = [r._replace(pose=self.estimator.pose_for(r)) for r in results]
            with self._lock:
                self._take_reference = False
            self.get_logger().info("pose reference set from the current cloud")
        if job.instances is None:
            self._publish_single(job.header, results[0])
        else:
            self._publish_instances(job.header, job.instances, results)
        latency = 1e3 * (time.perf_counter() - job.stamp)
        self.health.processed(latency)
        objects = [(i, r.num_input_points, r.pose.residual, getattr(r, "confidence", None))
                   for i, r in zip(job.instances or [None], results)]
        with self._lock:
            self.stats["processed"] += 1
            self.stats["instances_processed"] += len(results) if job.instances is not None else 0
            self.latencies_ms.append(latency)
            self._last_objects = objects

    def _gated(self, result) -> bool:
        gate = self.p["max_pose_residual"]
        return gate > 0 and result.pose.residual > gate

    def _publish_single(self, header, result) -> None:
        """The single-object contract: keypoints (x, y, z, id), pose unless gated, markers."""
        self.pub_keypoints.publish(keypoints_to_cloud(result.keypoints, header))
        if self._gated(result):
            self._count(pose_gated=1)
        else:
            self.pub_pose.publish(pose_to_msg(result.pose.R, result.pose.t, header))
        if self.p["publish_markers"]:
            self.pub_markers.publish(keypoints_to_markers(result.keypoints, header,
                                                          self.p["marker_diameter"]))

    def _publish_instances(self, header, instances: list, results: list) -> None:
        """Multi-object: keypoints with an instance field and a PoseArray, both in ascending
        instance id, so poses[i] belongs to the i-th instance of the keypoint cloud. A gated
        instance is left out of every output (so that pairing holds); an empty message (all
        instances skipped) still publishes empty outputs: downstream sees the frame."""
        kept = [(i, r) for i, r in zip(instances, results) if not self._gated(r)]
        self._count(pose_gated=len(results) - len(kept))
        ids = [i for i, _ in kept]
        kp = np.array([r.keypoints for _, r in kept]) if kept else np.zeros((0, 0, 3))
        self.pub_keypoints.publish(instance_keypoints_to_cloud(kp, ids, header))
        self.pub_poses.publish(poses_to_array([(r.pose.R, r.pose.t) for _, r in kept], header))
        if self.p["publish_markers"]:
            self.pub_markers.publish(instance_markers(kp, ids, header,
                                                      self.p["marker_diameter"]))

    # --- diagnostics ----------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        with self._lock:
            stats = dict(self.stats)
            reasons = dict(self.reject_reasons)
            lat = np.array(self.latencies_ms) if self.latencies_ms else np.zeros(1)
            objects = list(self._last_objects)
            p = dict(self.p)
        thresholds = Thresholds.from_parameters(p)
        window = self.health.summary(thresholds.window_sec)
        level, message = assess(window, thresholds)
        status = DiagnosticStatus(name=f"{self.get_name()}: keypoints", hardware_id="sc3k_ros",
                                  level=bytes([level]), message=message)
        values = {**stats, **{f"rejected_{k}": v for k, v in reasons.items()},
                  "latency_ms_p50": f"{np.percentile(lat, 50):.2f}",
                  "latency_ms_p95": f"{np.percentile(lat, 95):.2f}",
                  "num_points": self.estimator.num_points,
                  "seconds_since_input": f"{window.since_input_sec:.1f}",
                  "window_received": window.received,
                  "window_rejected": sum(window.rejected.values()),
                  "window_dropped": window.dropped}
        values.update(self._object_values(objects))
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    @staticmethod
    def _object_values(objects: list) -> dict:
        """Per-object quality of the last processed message: instance_<id>_residual (pose
        alignment RMS, unit-sphere units), _confidence (frame choice), _points; 'last_' keys
        in single-object mode."""
        out = {}
        if objects and objects[0][0] is not None:
            out["last_instances"] = ",".join(str(o[0]) for o in objects)
        for instance, points, residual, confidence in objects:
            prefix = "last" if instance is None else f"instance_{instance}"
            out[f"{prefix}_points"] = points
            out[f"{prefix}_residual"] = f"{residual:.4f}"
            if confidence is not None:
                out[f"{prefix}_confidence"] = f"{confidence:.3f}"
        return out

    def destroy_node(self):
        if hasattr(self, "_worker"):  # start-up may have failed before the worker existed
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
    except STARTUP_ERRORS as exc:  # already logged FATAL through the node's logger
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
