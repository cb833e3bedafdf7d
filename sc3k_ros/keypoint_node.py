"""keypoint_node: PointCloud2 in -> ordered 3D keypoints + object pose(s) out.

Wiring only: parameters (node_params), QoS, callbacks, publishing, diagnostics
(node_diagnostics decides the level). The pipeline is sc3k_core's KeypointEstimator, the frame
decision along a stream sc3k_core.tracking, instance splitting msg_tools.instances and the
pose covariance msg_tools.covariance. Inference runs in a worker thread that always takes the
newest cloud, so when inference is slower than the input, stale clouds are dropped (and
counted), never queued.
"""
from __future__ import annotations

import sys
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseArray, PoseStamped, PoseWithCovarianceStamped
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
                                pose_with_covariance_to_msg, poses_to_array)
from msg_tools.cloud_decode import CloudFormatError, cloud_to_xyz
from msg_tools.covariance import pose_covariance
from msg_tools.instances import check_labels, split_instances
from sc3k_core.checkpoint import CheckpointError
from sc3k_core.device import DeviceError, set_torch_threads
from sc3k_core.estimator import EstimatorSettings, KeypointEstimator, SettingsError
from sc3k_core.preprocess import InputError
from sc3k_core.tracking import PoseTracker, track_estimates
from sc3k_ros.node_diagnostics import HealthWindow, Thresholds, assess
from sc3k_ros.node_params import (PARAMETERS, TRACK_RESET_PARAMETERS, ParameterValueError,
                                  describe_changes, up_from_parameter, validate_parameter)

# Re-exported: callers and tests import them from here.
__all__ = ["KeypointNode", "PARAMETERS", "ParameterValueError", "validate_parameter", "main"]

STARTUP_ERRORS = (CheckpointError, DeviceError, ParameterValueError, SettingsError, ValueError,
                  InvalidParameterTypeException, InvalidParameterValueException,
                  ParameterException)
COUNTERS = ("received", "processed", "dropped", "rejected", "pose_gated", "errors",
            "instances_processed", "instances_skipped_small", "instances_skipped_cap",
            "instances_degenerate", "instances_nonfinite", "label_dropped_nonfinite", "label_dropped_fractional",
            "label_dropped_out_of_range", "tracks_started", "tracking_turned",
            "tracking_relocks", "tracking_resets", "symmetry_tests_preempted")
# Streams whose tracks and counters are kept: the least recently seen beyond this are dropped,
# so a publisher that gives every cloud its own frame_id cannot grow the node without bound.
MAX_STREAMS = 256
DIAG_STREAMS = 8  # streams listed one by one in /diagnostics (the most recently seen)
TURN_NAMES = {0: "none", 1: "x", 2: "y", 3: "z"}  # tracking.TURNS: 180 degrees about that axis


def _vector_text(v) -> str:
    return " ".join(f"{float(x):.3f}" for x in v)


class LabelError(ValueError):
    """No point of a message carries a usable instance label."""


class Job(NamedTuple):
    """One usable message for the worker: its objects, prepared on arrival."""
    header: object
    clouds: list  # PreparedCloud per object
    instances: list | None  # instance id per cloud; None = single-object mode
    stamp: float  # perf_counter at arrival (latency)
    stamp_s: float = 0.0  # tracking time: header stamp (s), arrival time when it is zero


@dataclass
class ObjectReport:
    """The quality of one object of the last processed message, for /diagnostics."""
    instance: int | None
    points: int
    residual: float
    confidence: float
    turn: int  # the tracker's turn applied (0 = raw; -1 = not tracked)
    axes: np.ndarray | None  # symmetry axes (M, 3); None = not computed (off, or gated)


class StreamCounts:
    """Per stream (frame_id, instance): tracks started, frames of the current track, frames
    published turned away from the raw estimate, relocks onto the raw estimate."""
    __slots__ = ("tracks", "frames", "turned", "relocks")

    def __init__(self):
        self.tracks = self.frames = self.turned = self.relocks = 0


class TrackingState:
    """One PoseTracker and its per-stream counters. A reset swaps the whole object, so a worker
    in the middle of a message finishes on the old one and nothing of it leaks into the new."""

    def __init__(self, p: dict):
        self.tracker = PoseTracker(max_gap_s=float(p["tracking_max_gap_sec"]),
                                   lock_in_frames=int(p["tracking_lock_in_frames"]),
                                   relock_evidence=float(p["tracking_relock_frames"]),
                                   smoothing=float(p["tracking_smoothing"]))
        self.streams: OrderedDict = OrderedDict()  # key -> StreamCounts, newest last

    def track(self, estimator, keys: list, stamp_s: float, estimates: list):
        """The objects of one message, each through its stream's track -> (estimates to
        publish, TrackDecisions)."""
        return track_estimates(self.tracker, estimator, keys, stamp_s, estimates)

    def count(self, key, turn: int, started: bool, relocked: bool) -> None:
        """Update the stream's counters (call under the node's lock: diagnostics read them);
        forget the least recently seen streams beyond MAX_STREAMS, tracks included."""
        counts = self.streams.pop(key, None) or StreamCounts()
        self.streams[key] = counts
        if started:
            counts.tracks += 1
            counts.frames = 0
        counts.frames += 1
        counts.turned += turn != 0
        counts.relocks += relocked
        while len(self.streams) > MAX_STREAMS:
            old, _ = self.streams.popitem(last=False)
            self.tracker.forget(old)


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
        # The estimator's own checks (num_points, decimation, up) before the model is loaded,
        # so a bad value is the one error line, whatever the model file.
        self._estimator_settings(self.p).validate()
        # The node is the process: it owns torch's process-wide thread count.
        set_torch_threads(self.p["threads"])
        self.estimator = KeypointEstimator(self.p["model_path"] or None, self.p["device"],
                                           self._estimator_settings(self.p))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._init_state()
        self._init_ros_interfaces()
        self._worker = threading.Thread(target=self._work, name="sc3k_inference", daemon=True)
        self._worker.start()
        self._warn_precision()
        self.get_logger().info(
            f"keypoint_node ready: model {self.estimator.model_path} "
            f"({self.estimator.model.cfg.arch}, K={self.estimator.num_keypoints}, "
            f"{self.estimator.num_points} points, device {self.estimator.device}, "
            f"precision {self.estimator.precision.effective})")

    def _warn_precision(self) -> None:
        """One WARN line when the precision asked for does not run natively here (bfloat16 on
        a CPU without AMX / AVX-512 BF16): float32 runs instead, and /diagnostics says so."""
        note = self.estimator.precision.message()
        if note:
            self.get_logger().warning(note)

    def _init_state(self) -> None:
        self.stats = dict.fromkeys(COUNTERS, 0)
        self.reject_reasons: dict[str, int] = {}
        self.latencies_ms: deque = deque(maxlen=300)
        self.health = HealthWindow()
        self._last_objects: list = []  # ObjectReport per object of the last message
        self._last_header = None  # that message's header (frame_id + stamp in /diagnostics)
        self.track_ms: deque = deque(maxlen=300)  # tracking time per message
        self.symmetry_ms: deque = deque(maxlen=300)  # symmetry test time per message
        self._tracking = TrackingState(self.p) if self.p["tracking"] else None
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
        self.pub_pose_cov = self.create_publisher(PoseWithCovarianceStamped,
                                                  "pose_with_covariance", qos_out)
        self.pub_markers = self.create_publisher(MarkerArray, "markers", qos_out)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(PointCloud2, "cloud_in", self._on_cloud, qos_in)
        self.create_service(Trigger, "~/set_reference", self._on_set_reference)
        self.create_service(Trigger, "~/reset_tracking", self._on_reset_tracking)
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
        reset = self._frame_decision(new) != self._frame_decision(self.p)
        # Settings first, tracks second: a message that starts after the reset is estimated
        # with the new settings, one that started before it feeds the dropped tracker.
        self.estimator.set_settings(settings)  # one atomic swap; a running call keeps its own
        if "precision" in changes and changes["precision"] != self.p["precision"]:
            self._warn_precision()
        with self._lock:
            old, self.p = self.p, new
            if reset:
                dropped = self._reset_tracking_locked()
        if reset:
            names = ", ".join(n for n in TRACK_RESET_PARAMETERS if old.get(n) != new.get(n))
            self.get_logger().info(f"tracking reset ({names} changed): {dropped} track(s) "
                                   "dropped")
        return SetParametersResult(successful=True)

    @staticmethod
    def _frame_decision(p: dict) -> tuple:
        """What the tracks depend on: a change of any of it makes them stale (node_params,
        TRACK_RESET_PARAMETERS). up_axis compared as the prior it means ([] = None)."""
        return tuple(up_from_parameter(p[n]) if n == "up_axis" else p[n]
                     for n in TRACK_RESET_PARAMETERS)

    @staticmethod
    def _estimator_settings(p: dict) -> EstimatorSettings:
        return EstimatorSettings(num_points=int(p["num_points"]), decimation=p["decimation"],
                                 precision=p["precision"], min_points=int(p["min_points"]),
                                 frame_rescore=int(p["frame_rescore"]),
                                 up=up_from_parameter(p["up_axis"]))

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
        stamp_s = self._stream_time(msg.header)
        if not field:
            return Job(msg.header, [self.estimator.prepare(decoded.xyz)], None, stamp, stamp_s)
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
        return Job(msg.header, clouds, instances, stamp, stamp_s)

    def _stream_time(self, header) -> float:
        """Seconds on the stream's own clock (the header stamp), so the tracker's gap test sees
        the sensor's timing, not the transport's; arrival time (node clock) when the publisher
        leaves the stamp zero."""
        t = header.stamp.sec + 1e-9 * header.stamp.nanosec
        return t if t > 0 else 1e-9 * self.get_clock().now().nanoseconds

    def _on_set_reference(self, request, response):
        with self._lock:
            self._take_reference = True
        response.success = True
        response.message = "the next valid cloud's keypoints become the pose reference"
        return response

    def _on_reset_tracking(self, request, response):
        """Forget every track: the next cloud of each stream starts a new one (e.g. after the
        object was picked up and put down again)."""
        with self._lock:
            tracking = self._tracking is not None
            dropped = self._reset_tracking_locked()
        response.success = True
        response.message = (f"{dropped} track(s) dropped; the next cloud of each stream starts "
                            "a new track" if tracking else "tracking is off: nothing to reset")
        self.get_logger().info(f"reset_tracking: {response.message}")
        return response

    def _reset_tracking_locked(self) -> int:
        """New, empty tracking state (or none when tracking is off); caller holds the lock.
        -> the number of tracks dropped."""
        dropped = len(self._tracking.tracker.tracks) if self._tracking is not None else 0
        self._tracking = TrackingState(self.p) if self.p["tracking"] else None
        self.stats["tracking_resets"] += 1
        return dropped

    def _count(self, **deltas) -> None:
        with self._lock:
            for key, delta in deltas.items():
                self.stats[key] += delta

    def _reject(self, reason: str, detail: str) -> None:
        with self._lock:
            self.stats["rejected"] += 1
            self.reject_reasons[reason] = self.reject_reasons.get(reason, 0) + 1
        self.health.rejected(reason, detail)
        self._warn_throttled(f"rejected cloud ({reason}): {detail}")

    def _warn_throttled(self, text: str) -> None:
        """A warning at most every warn_throttle_sec (rclpy's own throttle cannot follow a
        parameter: its settings must not change between calls)."""
        now = time.monotonic()
        if now - self._last_warn >= self.p["warn_throttle_sec"]:
            self._last_warn = now
            self.get_logger().warning(text)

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
            # Test-and-clear in one step: a ~/set_reference arriving while this message is
            # processed stays set for the next message instead of being cleared with this one.
            take_reference, self._take_reference = self._take_reference, False
            tracking, p = self._tracking, self.p
        taught = False
        try:
            job, results = self._estimate(job, p)
            if results is None:
                return  # rejected: every result of a single-object message was non-finite
            # The gate decides once, on the raw estimates: tracking's smoothing and a taught
            # reference refit the pose (another residual), and must not flip the decision.
            gated = [self._gated(r, p) for r in results]
            t0 = time.perf_counter()
            turns = self._track(tracking, job, results, gated)
            track_ms = 1e3 * (time.perf_counter() - t0) if tracking is not None else None
            if take_reference and results:
                # After tracking: the published (possibly turned) keypoints are taught, so the
                # taught cloud's published pose is the identity and later ones agree with it.
                results = self._teach(results)
                taught = True
            single = job.instances is None
            # The single object's axes travel in its pose_with_covariance: found before it is
            # published. With instances they only reach /diagnostics, so the poses go out
            # first and the test (~1 ms per object) runs after them, off the pose latency.
            t1 = time.perf_counter()
            axes = self._symmetries(job, results, gated, p) if single else None
            symmetry_s = time.perf_counter() - t1
            if single:
                self._publish_single(job.header, results[0], gated[0], axes[0], p)
            else:
                self._publish_instances(job.header, job.instances, results, gated, p)
            published = time.perf_counter()
            if not single:
                axes = self._symmetries_after_publishing(job, results, gated, p)
                symmetry_s = time.perf_counter() - published
            self._record(job, results, turns, axes, published, track_ms,
                         1e3 * symmetry_s if any(a is not None for a in axes) else None)
        finally:
            if take_reference and not taught:
                with self._lock:  # nothing to teach from: the next valid cloud teaches
                    self._take_reference = True

    def _estimate(self, job: Job, p: dict) -> tuple[Job, list | None]:
        """One batched forward pass for every object of the message. A non-finite result
        rejects a single-object message (-> results None); with instances only that object is
        skipped and counted (instances_nonfinite), and the rest are published. Both feed the
        health window's repeated-non-finite ERROR rule. -> (job without skipped objects,
        results)."""
        results = self.estimator.estimate_many(job.clouds, skip_nonfinite=True) \
            if job.clouds else []
        bad = sum(r is None for r in results)
        if not bad:
            return job, results
        if job.instances is None:
            self._reject("nonfinite", "non-finite result (the model's output is not finite)")
            return job, None
        keep = [k for k, r in enumerate(results) if r is not None]
        self._count(instances_nonfinite=bad)
        self.health.nonfinite(bad)
        self._warn_throttled(f"{bad} instance(s) of a message skipped: non-finite result")
        job = job._replace(clouds=[job.clouds[k] for k in keep],
                           instances=[job.instances[k] for k in keep])
        return job, [results[k] for k in keep]

    def _teach(self, results: list) -> list:
        """Make the first object's keypoints the pose reference (multi-object: the lowest
        instance id teaches the reference shared by all) -> results posed against it."""
        self.estimator.set_reference(results[0].keypoints)
        self.get_logger().info("pose reference set from the current cloud")
        return [r._replace(pose=self.estimator.pose_for(r)) for r in results]

    def _symmetries_after_publishing(self, job: Job, results: list, gated: list,
                                     p: dict) -> list:
        """_symmetries for a multi-object message whose poses are out: a failure now costs
        only the axes (counted as an error and warned, the message stays processed)."""
        try:
            return self._symmetries(job, results, gated, p, yield_to_input=True)
        except Exception as exc:
            self._count(errors=1)
            self._warn_throttled(f"symmetry test failed after publishing: "
                                 f"{type(exc).__name__}: {exc}")
            return [None] * len(results)

    def _symmetries(self, job: Job, results: list, gated: list, p: dict,
                    yield_to_input: bool = False) -> list:
        """Symmetry axes per object (None: report_symmetries off, the pose is gated, or the
        test yielded), found here on the worker, ~1 ms each: the single object's go into the
        covariance, before it is published; with instances they go to /diagnostics only and
        the test runs after the poses are out, in the worker's idle time: with
        yield_to_input a newer cloud waiting stops it (the rest of this message's objects are
        counted as symmetry_tests_preempted), so a fresh frame's poses never wait for the
        previous frame's diagnostics. A failure is an internal error like any other of the
        message (reported, never fatal)."""
        if not p["report_symmetries"]:
            return [None] * len(results)
        axes = []
        for k, (r, c) in enumerate(zip(results, job.clouds)):
            if yield_to_input and self._pending is not None:  # one read, no lock: a hint
                self._count(symmetry_tests_preempted=gated[k:].count(False))
                return axes + [None] * (len(results) - k)
            axes.append(None if gated[k] else self.estimator.symmetry_axes(r, c))
        return axes

    def _record(self, job: Job, results: list, turns: list, axes: list, published: float,
                track_ms, symmetry_ms) -> None:
        """Counts, latency (arrival to publish, perf_counter `published`), timings and the
        per-object report of a published message."""
        latency = 1e3 * (published - job.stamp)
        self.health.processed(latency, [r.confidence for r in results])
        single = job.instances is None
        reports = [ObjectReport(i, r.num_input_points, r.pose.residual, r.confidence, turn, a)
                   for i, r, turn, a in zip(job.instances or [None], results, turns, axes)]
        with self._lock:
            self.stats["processed"] += 1
            self.stats["instances_processed"] += 0 if single else len(results)
            self.latencies_ms.append(latency)
            if track_ms is not None:
                self.track_ms.append(track_ms)
            if symmetry_ms is not None:
                self.symmetry_ms.append(symmetry_ms)
            self._last_objects, self._last_header = reports, job.header

    def _track(self, tracking: TrackingState | None, job: Job, results: list,
               gated: list) -> list[int]:
        """Run each object's estimate through its stream's track (key: frame_id + instance),
        replacing it in `results` by the hypothesis kept. -> the turn applied per object (-1:
        not tracked). Gated estimates stay out: a poor alignment is no evidence about the
        frame, and they publish no pose anyway."""
        if tracking is None:
            return [-1] * len(results)
        tracked = [k for k, g in enumerate(gated) if not g]
        keys = [(job.header.frame_id, (job.instances or [None])[k]) for k in tracked]
        outs, decisions = tracking.track(self.estimator, keys, job.stamp_s,
                                         [results[k] for k in tracked])
        turns = [-1] * len(results)
        with self._lock:
            for k, key, out, d in zip(tracked, keys, outs, decisions):
                results[k], turns[k] = out, d.turn
                tracking.count(key, d.turn, d.new_track, d.relocked)
                self.stats["tracks_started"] += d.new_track
                self.stats["tracking_turned"] += d.turn != 0
                self.stats["tracking_relocks"] += d.relocked
        return turns

    @staticmethod
    def _gated(result, p: dict) -> bool:
        """The pose gate, read from the message's parameter snapshot p (a change arriving
        mid-message applies to the next one, never to half of this one)."""
        gate = p["max_pose_residual"]
        return gate > 0 and result.pose.residual > gate

    def _publish_single(self, header, result, gated: bool, axes, p: dict) -> None:
        """The single-object contract: keypoints (x, y, z, id), pose and pose_with_covariance
        unless gated, markers."""
        self.pub_keypoints.publish(keypoints_to_cloud(result.keypoints, header))
        if gated:
            self._count(pose_gated=1)
        else:
            R, t = result.pose.R, result.pose.t
            self.pub_pose.publish(pose_to_msg(R, t, header))
            # The residual is measured in the cloud's unit sphere: its radius brings it back
            # to the input's units, whichever pose reference (checkpoint or taught) is used.
            cov = pose_covariance(result.pose.residual, result.normalization.scale,
                                  result.confidence, axes)
            self.pub_pose_cov.publish(pose_with_covariance_to_msg(R, t, cov, header))
        if p["publish_markers"]:
            self.pub_markers.publish(keypoints_to_markers(result.keypoints, header,
                                                          p["marker_diameter"]))

    def _publish_instances(self, header, instances: list, results: list, gated: list,
                           p: dict) -> None:
        """Multi-object: keypoints with an instance field and a PoseArray, both in ascending
        instance id, so poses[i] belongs to the i-th instance of the keypoint cloud. A gated
        instance is left out of every output (so that pairing holds); an empty message (all
        instances skipped) still publishes empty outputs: downstream sees the frame."""
        kept = [(i, r) for i, r, g in zip(instances, results, gated) if not g]
        self._count(pose_gated=len(results) - len(kept))
        ids = [i for i, _ in kept]
        kp = np.array([r.keypoints for _, r in kept]) if kept else np.zeros((0, 0, 3))
        self.pub_keypoints.publish(instance_keypoints_to_cloud(kp, ids, header))
        self.pub_poses.publish(poses_to_array([(r.pose.R, r.pose.t) for _, r in kept], header))
        if p["publish_markers"]:
            self.pub_markers.publish(instance_markers(kp, ids, header, p["marker_diameter"]))

    # --- diagnostics ----------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        with self._lock:
            stats = dict(self.stats)
            reasons = dict(self.reject_reasons)
            lat = np.array(self.latencies_ms) if self.latencies_ms else np.zeros(1)
            objects, header = list(self._last_objects), self._last_header
            p = dict(self.p)
            tracking = self._tracking_values()
            timings = {"tracking_ms": list(self.track_ms), "symmetry_ms": list(self.symmetry_ms)}
        thresholds = Thresholds.from_parameters(p)
        window = self.health.summary(thresholds.window_sec)
        level, message = assess(window, thresholds)
        status = DiagnosticStatus(name=f"{self.get_name()}: keypoints", hardware_id="sc3k_ros",
                                  level=bytes([level]), message=message)
        up = up_from_parameter(p["up_axis"])
        values = {**stats, **{f"rejected_{k}": v for k, v in reasons.items()},
                  "latency_ms_p50": f"{np.percentile(lat, 50):.2f}",
                  "latency_ms_p95": f"{np.percentile(lat, 95):.2f}",
                  "num_points": self.estimator.num_points,
                  "precision_requested": self.estimator.precision.requested,
                  "precision_effective": self.estimator.precision.effective,
                  "seconds_since_input": f"{window.since_input_sec:.1f}",
                  "window_received": window.received,
                  "window_rejected": sum(window.rejected.values()),
                  "window_dropped": window.dropped,
                  "window_confidence_median": "none" if window.confidence_median is None
                  else f"{window.confidence_median:.3f}",
                  "up_axis": "none" if up is None else _vector_text(up)}
        for name, ms in timings.items():
            if ms:
                values[f"{name}_p50"] = f"{np.percentile(ms, 50):.3f}"
                values[f"{name}_p95"] = f"{np.percentile(ms, 95):.3f}"
        values.update(tracking)
        if header is not None:  # lets a client match the per-object values to its message
            values["last_frame_id"] = header.frame_id
            values["last_stamp"] = f"{header.stamp.sec}.{header.stamp.nanosec:09d}"
        values.update(self._object_values(objects))
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    def _tracking_values(self) -> dict:
        """tracking on/off, active tracks and the most recently seen streams' counters:
        track_<frame_id>[#<instance>]_tracks / _frames / _turned / _relocks. Caller holds the
        lock (the worker updates the counters under it)."""
        if self._tracking is None:
            return {"tracking": "off"}
        out = {"tracking": "on", "tracks_active": len(self._tracking.tracker.tracks)}
        streams = list(self._tracking.streams.items())[-DIAG_STREAMS:]
        for (frame, instance), c in reversed(streams):
            label = frame if instance is None else f"{frame}#{instance}"
            out.update({f"track_{label}_tracks": c.tracks, f"track_{label}_frames": c.frames,
                        f"track_{label}_turned": c.turned, f"track_{label}_relocks": c.relocks})
        return out

    def _object_values(self, objects: list) -> dict:
        """Per-object quality of the last processed message: instance_<id>_residual (pose
        alignment RMS, unit-sphere units), _confidence (frame choice), _points, _turn (the
        tracker's 180-degree turn: none, x, y or z about the object's own axes; untracked),
        _symmetry_axes (unit axes in the input frame, ';'-separated; none); 'last_' keys in
        single-object mode."""
        out = {}
        if objects and objects[0].instance is not None:
            out["last_instances"] = ",".join(str(o.instance) for o in objects)
        for o in objects:
            prefix = "last" if o.instance is None else f"instance_{o.instance}"
            out[f"{prefix}_points"] = o.points
            out[f"{prefix}_residual"] = f"{o.residual:.4f}"
            out[f"{prefix}_confidence"] = f"{o.confidence:.3f}"
            out[f"{prefix}_turn"] = TURN_NAMES.get(o.turn, "untracked")
            if o.axes is not None:
                out[f"{prefix}_symmetry_axes"] = "; ".join(_vector_text(a) for a in o.axes) \
                    or "none"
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
