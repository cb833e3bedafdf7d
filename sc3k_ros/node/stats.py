"""keypoint_node's statistics for /diagnostics, behind their own lock: counters, reject
reasons, latencies and stage times, the last message's per-object report, and per-stream
tracking counts; and the pure formatting of all of it as diagnostic key/values. No node
machinery: the executor thread, the worker and the diagnostics timer all call in here."""
from __future__ import annotations

from collections import deque, OrderedDict
import threading
import time
from typing import NamedTuple

import numpy as np

from sc3k_core.tracking.filter import TrackerSettings


COUNTERS = ("received", "processed", "dropped", "rejected", "errors", "poses_published",
            "poses_withheld", "poses_withheld_residual", "poses_withheld_confidence",
            "instances_processed", "instances_skipped_small", "instances_skipped_cap",
            "instances_degenerate", "instances_nonfinite", "label_dropped_nonfinite",
            "label_dropped_fractional", "label_dropped_out_of_range", "tracks_started",
            "tracking_turned", "tracking_replaced", "tracking_resets",
            "symmetry_tests_preempted")
# Streams whose counters are kept: the least recently seen beyond this are dropped, so a
# publisher that gives every cloud its own frame_id cannot grow the node without bound.
MAX_STREAMS = TrackerSettings.max_tracks  # as many streams as the tracker keeps tracks of
DIAG_STREAMS = 8  # streams listed one by one in /diagnostics (the most recently seen)
TURN_NAMES = {0: "none", 1: "x", 2: "y", 3: "z"}  # tracking.TURNS: 180 degrees about that axis
_KEPT = 300  # latencies and stage times kept for the percentiles


class ObjectReport(NamedTuple):
    """The quality of one object of the last processed message."""

    instance: int | None
    points: int
    residual: float
    confidence: float  # the frame confidence
    pose_confidence: float  # calibrated: what the trust gate reads
    withheld: str  # "" = published; else why the trust gate withheld the pose
    turn: int  # the tracker's turn applied (0 = raw; -1 = not tracked)
    axes: np.ndarray | None  # symmetry axes (M, 3); None = not computed (off, or gated)
    alternatives: tuple = ()  # (turn name, probability) of each declared alternative


class StreamCounts:
    """Per stream (frame_id, instance): tracks started, frames of the current track, frames
    published turned away from the raw estimate, tracks restarted because the object moved
    beyond reach of its track (re-placed, or turned faster than the rate bound), and the
    current track's re-placement share (tracking.TrackDecision.replace_share)."""

    __slots__ = ("tracks", "frames", "turned", "replaced", "replace_share")

    def __init__(self):
        self.tracks = self.frames = self.turned = self.replaced = 0
        self.replace_share = float("nan")


class Snapshot(NamedTuple):
    counters: dict
    reasons: dict
    latencies_ms: list
    stage_ms: dict  # tracking_ms / symmetry_ms -> recent values
    objects: list  # ObjectReport of the last processed message
    header: object  # its header (None before the first)
    streams: list  # [(key, StreamCounts copy)], the DIAG_STREAMS most recently seen, newest first


class NodeStats:
    """Counters, reasons, latencies and the last message's report, behind one lock."""

    def __init__(self):
        self._lock = threading.Lock()
        self._counters = dict.fromkeys(COUNTERS, 0)
        self._reasons: dict[str, int] = {}
        self._latencies: deque = deque(maxlen=_KEPT)
        self._stages = {"tracking_ms": deque(maxlen=_KEPT), "symmetry_ms": deque(maxlen=_KEPT)}
        self._objects: list = []
        self._header = None
        self._streams: OrderedDict = OrderedDict()  # key -> StreamCounts, newest last

    def count(self, **deltas) -> None:
        with self._lock:
            for key, delta in deltas.items():
                self._counters[key] += delta

    def reject(self, reason: str) -> None:
        with self._lock:
            self._counters["rejected"] += 1
            self._reasons[reason] = self._reasons.get(reason, 0) + 1

    def tracked(self, key, decision) -> None:
        """One tracked object's decision (tracking.TrackDecision) on stream `key`."""
        with self._lock:
            counts = self._streams.pop(key, None) or StreamCounts()
            self._streams[key] = counts
            if decision.new_track:
                counts.tracks += 1
                counts.frames = 0
            counts.frames += 1
            counts.turned += decision.turn != 0
            counts.replaced += decision.replaced
            counts.replace_share = float(decision.replace_share)
            while len(self._streams) > MAX_STREAMS:
                self._streams.popitem(last=False)
            self._counters["tracks_started"] += decision.new_track
            self._counters["tracking_turned"] += decision.turn != 0
            self._counters["tracking_replaced"] += decision.replaced

    def tracking_reset(self) -> None:
        with self._lock:
            self._streams.clear()
            self._counters["tracking_resets"] += 1

    def processed(self, objects: list, header, latency_ms: float, single: bool,
                  stage_ms: dict) -> None:
        """A published message: its ObjectReports, latency and stage times (None: not run)."""
        with self._lock:
            self._counters["processed"] += 1
            self._counters["instances_processed"] += 0 if single else len(objects)
            self._latencies.append(latency_ms)
            for name, ms in stage_ms.items():
                if ms is not None:
                    self._stages[name].append(ms)
            self._objects, self._header = list(objects), header

    def snapshot(self) -> Snapshot:
        with self._lock:
            streams = [(k, _copy(c)) for k, c in list(self._streams.items())[-DIAG_STREAMS:]]
            return Snapshot(dict(self._counters), dict(self._reasons), list(self._latencies),
                            {k: list(v) for k, v in self._stages.items()},
                            list(self._objects), self._header, streams[::-1])


def _copy(c: StreamCounts) -> StreamCounts:
    out = StreamCounts()
    for name in StreamCounts.__slots__:  # every field, so a new one cannot be left out
        setattr(out, name, getattr(c, name))
    return out


class Throttle:
    """At most one call per `period` seconds passes (rclpy's own throttle cannot follow a
    parameter: its settings must not change between calls); thread-safe."""

    def __init__(self):
        self._lock = threading.Lock()
        self._last = -float("inf")

    def ready(self, period: float) -> bool:
        now = time.monotonic()
        with self._lock:
            if now - self._last < period:
                return False
            self._last = now
            return True


def vector_text(v) -> str:
    return " ".join(f"{float(x):.3f}" for x in v)


def _percentiles(name: str, values: list) -> dict:
    if not values:
        return {}
    return {f"{name}_p50": f"{np.percentile(values, 50):.3f}",
            f"{name}_p95": f"{np.percentile(values, 95):.3f}"}


def diagnostic_values(snap: Snapshot, window, node_values: dict, tracking: dict) -> dict:
    """/diagnostics key -> value of a Snapshot, the health window's Summary, the node's own
    values (num_points, precision, up_axis) and tracking on/off + active tracks."""
    lat = snap.latencies_ms or [0.0]
    values = {**snap.counters, **{f"rejected_{k}": v for k, v in snap.reasons.items()},
              "latency_ms_p50": f"{np.percentile(lat, 50):.2f}",
              "latency_ms_p95": f"{np.percentile(lat, 95):.2f}", **node_values,
              "seconds_since_input": f"{window.since_input_sec:.1f}",
              "window_received": window.received,
              "window_rejected": sum(window.rejected.values()),
              "window_dropped": window.dropped,
              "window_confidence_median": "none" if window.confidence_median is None
              else f"{window.confidence_median:.3f}"}
    for name, ms in snap.stage_ms.items():
        values.update(_percentiles(name, ms))
    values.update(tracking)
    if tracking.get("tracking") == "on":
        for (frame, instance), c in snap.streams:
            label = frame if instance is None else f"{frame}#{instance}"
            values.update({f"track_{label}_tracks": c.tracks, f"track_{label}_frames": c.frames,
                           f"track_{label}_turned": c.turned,
                           f"track_{label}_replaced": c.replaced,
                           f"track_{label}_replace_share": f"{c.replace_share:.3f}"})
    if snap.header is not None:  # lets a client match the per-object values to its message
        values["last_frame_id"] = snap.header.frame_id
        values["last_stamp"] = f"{snap.header.stamp.sec}.{snap.header.stamp.nanosec:09d}"
    values.update(object_values(snap.objects))
    return values


def object_values(objects: list) -> dict:
    """Per-object quality of the last processed message: instance_<id>_residual (pose
    alignment RMS, unit-sphere units), _confidence (frame choice), _pose_confidence
    (calibrated: the trust gate's), _withheld (none, residual or confidence), _points, _turn
    (the tracker's 180-degree turn: none, x, y or z about the object's own axes; untracked),
    _symmetry_axes (unit axes in the input frame, ';'-separated; none), _alternatives (each
    declared alternative's turn axis and probability, e.g. 'y 0.310'; none); 'last_' keys in
    single-object mode."""
    out = {}
    if objects and objects[0].instance is not None:
        out["last_instances"] = ",".join(str(o.instance) for o in objects)
    for o in objects:
        prefix = "last" if o.instance is None else f"instance_{o.instance}"
        out[f"{prefix}_points"] = o.points
        out[f"{prefix}_residual"] = f"{o.residual:.4f}"
        out[f"{prefix}_confidence"] = f"{o.confidence:.3f}"
        out[f"{prefix}_pose_confidence"] = f"{o.pose_confidence:.3f}"
        out[f"{prefix}_withheld"] = o.withheld or "none"
        out[f"{prefix}_turn"] = TURN_NAMES.get(o.turn, "untracked")
        if o.axes is not None:
            out[f"{prefix}_symmetry_axes"] = "; ".join(vector_text(a) for a in o.axes) \
                or "none"
        out[f"{prefix}_alternatives"] = "; ".join(f"{n} {p:.3f}" for n, p in o.alternatives) \
            or "none"
    return out


def diagnostics_message(name: str, snap: Snapshot, window, thresholds, node_values: dict,
                        tracking: dict):
    """The /diagnostics DiagnosticArray (stamp left to the caller): the level and message of
    node_diagnostics.assess and diagnostic_values' key/values."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    from sc3k_ros.node.diagnostics import assess
    level, message = assess(window, thresholds)
    values = diagnostic_values(snap, window, node_values, tracking)
    status = DiagnosticStatus(name=name, hardware_id="sc3k_ros", level=bytes([level]),
                              message=message,
                              values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
    return DiagnosticArray(status=[status])
