"""keypoint_node: PointCloud2 in -> ordered 3D keypoints + object pose(s) out.

Wiring only: parameters (node_params, node_config), QoS, callbacks, publishing
(node_outputs), diagnostics (node_stats, node_diagnostics). A message becomes a Job on arrival
(message_jobs); a worker thread that always takes the newest job (latest_worker) runs it
through sc3k_core's FramePipeline, so when inference is slower than the input, stale clouds
are dropped (and counted), never queued.
"""
from __future__ import annotations

import sys
import threading
import time

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
import rclpy
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterException)
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from msg_tools.cloud_decode import CloudFormatError
from sc3k_core.checkpoint import CheckpointError
from sc3k_core.device import DeviceError, use_torch_threads
from sc3k_core.inference.estimator import KeypointEstimator, UP_UNKNOWN
from sc3k_core.inference.settings import SettingsError
from sc3k_core.preprocess import InputError
from sc3k_core.tracking.pipeline import FramePipeline
from sc3k_ros.node.config import NodeConfig
from sc3k_ros.node.diagnostics import HealthWindow
from sc3k_ros.node.jobs import decode_job, LabelError, stream_time
from sc3k_ros.node.latest_worker import LatestWorker
from sc3k_ros.node.outputs import input_qos, OutputPublishers
from sc3k_ros.node.params import (describe_changes, PARAMETERS, ParameterValueError,
                                  TRACK_RESET_PARAMETERS)
from sc3k_ros.node.stats import diagnostics_message, NodeStats, Throttle, vector_text
from sc3k_ros.node.work import process_job


STARTUP_ERRORS = (CheckpointError, DeviceError, ParameterValueError, SettingsError, ValueError,
                  InvalidParameterTypeException, InvalidParameterValueException,
                  ParameterException)
REJECTIONS = ((CloudFormatError, "format"), (InputError, "input"), (LabelError, "label"))


class KeypointNode(Node):
    """PointCloud2 in, keypoints and poses out (the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__("keypoint_node", **kwargs)
        try:
            self._start()
        except STARTUP_ERRORS as exc:
            # The node's own logger (rosout, log files) as well as main's stderr line.
            self.get_logger().fatal(f"start-up failed: {exc}")
            raise

    def _start(self) -> None:
        for name, p in PARAMETERS.items():
            self.declare_parameter(name, p.default, ParameterDescriptor(
                description=p.description, read_only=p.read_only,
                additional_constraints=p.values, **p.extra))
        # Every check, the estimator's included, before the model is loaded: a bad value is
        # the one error line, whatever the model file.
        self.config = NodeConfig.from_parameters(
            {name: self.get_parameter(name).value for name in PARAMETERS})
        v = self.config.values
        # The node is the process: it owns torch's threads. The inference thread sets its own
        # count per message (threads, or batch_threads for several objects: node_work).
        self.torch_threads = use_torch_threads(v["threads"])
        # The estimator's settings are never read on the node's path: every message runs on
        # the one snapshot of its config (config.pipeline.estimator), swapped whole.
        self.estimator = KeypointEstimator.from_checkpoint(v["model_path"] or None, v["device"])
        self.pipeline = FramePipeline(self.estimator, self.config.new_tracker())
        self.stats, self.health, self.warn_throttle = NodeStats(), HealthWindow(), Throttle()
        self._lock = threading.Lock()  # guards the config swap and the teach request only
        self._teach = False
        self.outputs = OutputPublishers(self)
        self.create_subscription(PointCloud2, "cloud_in", self._on_cloud,
                                 input_qos(v["input_reliability"], v["input_depth"]))
        self.create_service(Trigger, "~/set_reference", self._on_set_reference)
        self.create_service(Trigger, "~/reset_reference", self._on_reset_reference)
        self.create_service(Trigger, "~/reset_tracking", self._on_reset_tracking)
        self.create_timer(v["diagnostics_period"], self._publish_diagnostics)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.worker = LatestWorker(lambda job: process_job(self, job), self._on_worker_error,
                                   "sc3k_inference")
        self._warn_precision()
        self._warn_up()
        self._warn_label_free_gate()
        est, s = self.estimator, self.config.estimator
        self.get_logger().info(
            f"keypoint_node ready: model {est.model_path} ({est.model.cfg.arch}, "
            f"K={est.num_keypoints}, {est.points_for(s)} points, device {est.device}, "
            f"precision {est.precision_for(s).effective}); a published pose is within 10 degrees "
            f"of the truth modulo {self._promise_text()}, min_pose_confidence "
            f"{self.pipeline.confidence_threshold(self.config.pipeline):g}")

    def _promise_text(self) -> str:
        """The turns the promise forgives, in words (start-up line)."""
        est, s = self.estimator, self.config.estimator
        turns = est.turns_for(s)
        named = ", ".join(f"the turn about {a}" for a in turns)
        text = f"the object's own symmetry and {named}" if turns else "the object's own symmetry"
        declared = est.turns_for(s, up_prior=False)
        if declared != turns:
            text += (f" (declared: {', '.join(declared)}; with up_axis set, a turn about a "
                     "horizontal axis is no alternative)")
        return text

    def _warn_precision(self) -> None:
        """One WARN line when the precision asked for does not run natively here (bfloat16 on
        a CPU without AMX / AVX-512 BF16): float32 runs instead, and /diagnostics says so."""
        note = self.estimator.precision_for(self.config.estimator).message()
        if note:
            self.get_logger().warning(note)

    def _warn_up(self) -> None:
        """One WARN line when up_axis is set for a model whose frame has no known up (trained
        on a recording whose up could not be read): the prior is not used, and /diagnostics
        says so."""
        if self.config.estimator.up is not None and not self.estimator.model.knows_up:
            self.get_logger().warning(f"up_axis {vector_text(self.config.estimator.up)} is not "
                                      f"used: {UP_UNKNOWN}")

    def _warn_label_free_gate(self) -> None:
        """One WARN line when the model's gate was fitted without labels (a model of a
        recording) and up_axis is not set: without gravity its views from any direction
        cannot be told from table views, so its threshold withholds most poses."""
        est, s = self.estimator, self.config.estimator
        if est.gate is None or not est.gate.label_free or s.up is not None \
                or not est.model.knows_up:
            return
        self.get_logger().warning(
            "the model's trust gate was fitted without labels; without up_axis, "
            f"min_pose_confidence {self.pipeline.confidence_threshold(self.config.pipeline):g} "
            "withholds most poses (a view from any direction cannot be told from a table "
            "view): give up_axis for a camera over a table")

    # --- parameters and services ----------------------------------------------------------
    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {q.name: q.value for q in params if q.name in PARAMETERS}
        try:
            new = self.config.changed(changes)
        except (ParameterValueError, SettingsError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        old = self.config
        for line in describe_changes(dict(old.values), changes):
            self.get_logger().info(line)
        # One object swapped at once (the estimator's settings are the config's): a message
        # runs on the config it started with; the tracks are reset after the swap, so a
        # message that starts after it is estimated with the new settings, one that started
        # before it feeds the dropped tracker.
        with self._lock:
            self.config = new
        if new.estimator.precision != old.estimator.precision:
            self._warn_precision()
        if new.estimator.up != old.estimator.up:
            self._warn_up()
        if new.frame_decision() != old.frame_decision():
            dropped = self._reset_tracking(new)
            names = ", ".join(n for n in TRACK_RESET_PARAMETERS
                              if old.values[n] != new.values[n])
            self.get_logger().info(f"tracking reset ({names} changed): {dropped} track(s) "
                                   "dropped")
        return SetParametersResult(successful=True)

    def _reset_tracking(self, config: NodeConfig) -> int:
        """A new, empty tracker (or none when tracking is off), swapped whole: a message in
        flight finishes on the old one. -> the number of tracks dropped."""
        old = self.pipeline.tracker
        self.pipeline.tracker = config.new_tracker()
        self.stats.tracking_reset()
        return sum(map(len, old.tracks.values())) if old is not None else 0

    def request_teach(self) -> None:
        """The next valid cloud's keypoints become the pose reference."""
        with self._lock:
            self._teach = True

    def take_teach_request(self) -> bool:
        """Test-and-clear in one step (the worker, per message): a request arriving while a
        message is processed stays set for the next one."""
        with self._lock:
            teach, self._teach = self._teach, False
            return teach

    def _answer(self, service: str, response, text: str):
        response.success, response.message = True, text
        self.get_logger().info(f"{service}: {text}")
        return response

    def _on_set_reference(self, request, response):
        self.request_teach()
        return self._answer("set_reference", response, "the next valid cloud's keypoints "
                            "become the pose reference")

    def _on_reset_reference(self, request, response):
        self.estimator.poses.reset()
        return self._answer("reset_reference", response,
                            "pose reference reset to the checkpoint's")

    def _on_reset_tracking(self, request, response):
        """Forget every track: the next cloud of each stream starts a new one."""
        dropped = self._reset_tracking(self.config)
        return self._answer("reset_tracking", response, f"{dropped} track(s) dropped; the next "
                            "cloud of each stream starts a new track" if self.config.tracking
                            else "tracking is off: nothing to reset")

    # --- input ----------------------------------------------------------------------------
    def _on_cloud(self, msg: PointCloud2) -> None:
        """Validate and convert at once (cheap, exact reject counts); queue only usable clouds.
        A newer usable cloud replaces one the worker has not started."""
        arrival = time.perf_counter()
        self.stats.count(received=1)
        self.health.received()
        config = self.config
        try:
            decoded = decode_job(msg, config.instance_field, config.max_points,
                                 config.estimator.min_points, config.max_instances, arrival,
                                 stream_time(msg.header,
                                             1e-9 * self.get_clock().now().nanoseconds))
        except Exception as exc:  # a user's message, a bug or resource exhaustion: never fatal
            reason = next((r for t, r in REJECTIONS if isinstance(exc, t)), None)
            if reason is None:
                self.stats.count(errors=1)
                return self.reject("internal_error", f"{type(exc).__name__}: {exc}")
            return self.reject(reason, str(exc))
        self.stats.count(**decoded.counts)
        if self.worker.submit(decoded.job):
            self.stats.count(dropped=1)
            self.health.dropped()

    def reject(self, reason: str, detail: str) -> None:
        self.stats.reject(reason)
        self.health.rejected(reason, detail)
        self.warn(f"rejected cloud ({reason}): {detail}")

    def warn(self, text: str) -> None:
        """A warning at most every warn_throttle_sec."""
        if self.warn_throttle.ready(self.config.warn_throttle_sec):
            self.get_logger().warning(text)

    def _on_worker_error(self, exc: Exception) -> None:
        if not self.context.ok():
            return  # shutting down: the publishers are gone, nothing to report
        self.stats.count(errors=1)
        self.reject("internal_error", f"{type(exc).__name__}: {exc}")

    # --- diagnostics ----------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        config, tracker, est = self.config, self.pipeline.tracker, self.estimator
        precision = est.precision_for(config.estimator)
        up = config.estimator.up
        msg = diagnostics_message(
            f"{self.get_name()}: keypoints", self.stats.snapshot(),
            self.health.summary(config.health.window_sec), config.health, {
                "num_points": est.points_for(config.estimator),
                "precision_requested": precision.requested,
                "precision_effective": precision.effective,
                "torch_threads": str(self.torch_threads),
                "min_pose_confidence_effective":
                    f"{self.pipeline.confidence_threshold(config.pipeline):g}",
                "symmetric_turns": ",".join(est.turns_for(config.estimator)) or "none",
                "symmetric_turns_declared": "none (the model declares nothing)"
                    if est.symmetry is None else est.symmetry.summary(),
                "trust_calibrated": str(est.calibration_for(config.estimator) is not None).lower(),
                "trust_fitted": "none" if est.gate is None else
                    "without labels" if est.gate.label_free else "with labels",
                "up_axis": "none" if up is None else vector_text(up) + (
                    "" if est.model.knows_up else f" (not used: {UP_UNKNOWN})")},
            {"tracking": "off"} if tracker is None else
            {"tracking": "on", "tracks_active": sum(map(len, tracker.tracks.values()))})
        msg.header.stamp = self.get_clock().now().to_msg()
        self.outputs.diagnostics.publish(msg)

    def destroy_node(self):
        if hasattr(self, "worker"):  # start-up may have failed before the worker existed
            self.worker.stop()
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
    except RuntimeError:
        # A signal that shuts the context down while the executor builds its wait set makes
        # rclpy raise RCLError ("the given context is not valid"), not
        # ExternalShutdownException: after a shutdown that is a clean stop too.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
