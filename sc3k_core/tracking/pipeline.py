"""What keypoint_node does with one message's objects, without ROS: one batched estimate, the
pose gate, tracking along each object's stream, teaching the pose reference, and the
observed cloud's symmetry axes. The node decodes messages into Jobs, runs them through a
FramePipeline on its worker thread and publishes the FrameResult; tests and tools can run
the same steps in-process.

Order (docs/ARCHITECTURE.md, The node's threads): estimate -> gate (decided once, on the raw
estimates) -> track -> teach -> [the node publishes] -> symmetry axes -> [covariance,
diagnostics]. The symmetry test (~1-3 ms per object) runs after the poses are out, so it is
never on the pose latency, and it stops when a newer message waits.
"""
from __future__ import annotations

from dataclasses import dataclass
import time
from typing import Callable, NamedTuple

import numpy as np

from sc3k_core.inference.settings import EstimatorSettings
from sc3k_core.preprocess import PreparedCloud
from sc3k_core.tracking.filter import PoseTracker, track_estimates, TrackDecision
from sc3k_core.turns import group_indices, TURNS


class Job(NamedTuple):
    """One usable message: its objects, prepared on arrival."""

    header: object  # opaque here: the message header, handed to the outputs
    stream: str  # the camera stream's name (frame_id): with the instance id, a track's key
    clouds: list  # PreparedCloud per object
    instances: list | None  # instance id per cloud; None = single-object mode
    arrival: float  # perf_counter at arrival (latency)
    stamp_s: float  # stream time in seconds (header stamp; arrival clock when zero)


@dataclass(frozen=True)
class PipelineConfig:
    """What one message runs on, one immutable snapshot: the estimator's settings and the
    message steps' own (a change swaps the whole object, so a message that started with one
    finishes with it)."""

    # the estimator settings of every step (None: the estimator's own, for callers that
    # configure the estimator instead)
    estimator: EstimatorSettings | None = None
    max_pose_residual: float = 0.0  # trust gate on the raw alignment residual; 0 = off
    # trust gate on the published pose's calibrated confidence; 0 = off; negative = the
    # checkpoint's own threshold (KeypointEstimator.calibrated_threshold)
    min_pose_confidence: float = 0.0
    report_symmetries: bool = True  # find the observed clouds' near-symmetry axes


class Hypothesis(NamedTuple):
    """The published pose or one of its declared alternatives (the pose turned 180 degrees
    about one of the object's own axes), with the probability the node gives it: the frame
    scorer's, or along a stream the tracker's, normalised over the pose and its alternatives
    (given that the promise holds, the truth is this hypothesis with this probability)."""

    turn: int  # index into turns.TURNS: 0 the pose itself, 1-3 turned about x, y, z
    R: np.ndarray  # (3, 3) rotation in the input frame (against the current reference)
    t: np.ndarray  # (3,)
    probability: float
    axis: np.ndarray | None  # (3,) the object axis turned about, in the input frame (None: 0)


class ObjectResult(NamedTuple):
    """One object of a processed message."""

    instance: int | None
    cloud: PreparedCloud
    estimate: object  # estimator.Estimate, after tracking and teaching
    # why the trust gate withholds this pose ("" = published): "residual" (the raw estimate's
    # alignment) or "confidence" (the published pose's calibrated confidence); a withheld
    # pose's keypoints are still published
    withheld: str
    decision: TrackDecision | None  # None: not tracked (tracking off, or withheld by residual)
    axes: np.ndarray | None = None  # symmetry axes (M, 3); None: not computed
    hypotheses: tuple = ()  # Hypothesis: the pose first, then its declared alternatives

    @property
    def gated(self) -> bool:
        return bool(self.withheld)

    @property
    def turn(self) -> int:
        """The tracker's turn applied (0 = the raw estimate; -1 = not tracked)."""
        return -1 if self.decision is None else self.decision.turn


class FrameResult(NamedTuple):
    job: Job
    objects: list  # ObjectResult per usable object, in the job's order
    nonfinite: int  # objects skipped (instances) or rejected (single object): non-finite
    taught: bool  # this message's first object became the pose reference
    track_ms: float | None  # tracking time (None: tracking off)
    turns: tuple = ()  # the turns the published poses' promise was modulo (the settings')

    @property
    def single(self) -> bool:
        return self.job.instances is None


class FramePipeline:
    """The estimator (with its pose interface) and the tracker (None: tracking off); the node
    swaps `tracker` whole on a reset, so a message in flight finishes on the old one."""

    def __init__(self, estimator, tracker: PoseTracker | None = None):
        self.estimator = estimator
        self.tracker = tracker

    def process(self, job: Job, config: PipelineConfig, teach: bool = False) -> FrameResult:
        """Estimate, gate, track and (teach) every object of the job in one batched forward.
        A non-finite result rejects a single-object message (no objects) and skips that
        object of a multi-object one."""
        s = config.estimator
        raw = self.estimator.estimate_many(job.clouds, skip_nonfinite=True, settings=s) \
            if job.clouds else []
        keep = [k for k, r in enumerate(raw) if r is not None]
        nonfinite = len(raw) - len(keep)
        if job.instances is None and nonfinite:
            keep = []
        instances = job.instances or [None] * len(job.clouds)
        objects = [ObjectResult(instances[k], job.clouds[k], raw[k],
                                "residual" if self._misaligned(raw[k], config) else "", None)
                   for k in keep]
        tracker = self.tracker
        t0 = time.perf_counter()
        if tracker is not None:
            objects = self._track(tracker, job, objects, s)
        track_ms = 1e3 * (time.perf_counter() - t0) if tracker is not None else None
        cut = self.confidence_threshold(config)
        objects = [o._replace(withheld="confidence") if not o.withheld and
                   o.estimate.pose_confidence < cut else o for o in objects]
        taught = teach and bool(objects)
        if taught:
            objects = self._teach(objects)
        turns = self.estimator.turns_for(s)
        objects = [o._replace(hypotheses=self.hypotheses(o.estimate, turns, s))
                   for o in objects]
        return FrameResult(job, objects, nonfinite, taught, track_ms, turns)

    def hypotheses(self, estimate, turns: tuple, settings=None) -> tuple:
        """The estimate's pose and its declared alternatives (Hypothesis), in group order
        (settings: the message's estimator settings)."""
        group = group_indices(turns)
        probs = np.asarray(estimate.turn_probs if estimate.turn_probs is not None
                           else np.eye(4)[0], np.float64)[list(group)]
        probs = probs / probs.sum() if probs.sum() > 0 else np.eye(len(group))[0]
        turned = self.estimator.poses.turned_many([estimate] * (len(group) - 1),
                                                  [TURNS[k] for k in group[1:]], settings)
        poses = [estimate.pose] + [e.pose for e in turned]
        axes = self.estimator.poses.object_pose(estimate).R.T  # rows: the object's axes
        return tuple(Hypothesis(k, p.R, p.t, float(q), None if k == 0 else axes[k - 1].copy())
                     for k, p, q in zip(group, poses, probs))

    def confidence_threshold(self, config: PipelineConfig) -> float:
        """The min_pose_confidence in effect: the config's, or for a negative one the
        checkpoint's calibrated threshold (0 when the checkpoint has no calibration)."""
        if config.min_pose_confidence >= 0:
            return config.min_pose_confidence
        return self.estimator.threshold_for(config.estimator)

    @staticmethod
    def _misaligned(estimate, config: PipelineConfig) -> bool:
        """The residual half of the trust gate, decided once on the raw estimate: tracking's
        smoothing and a taught reference refit the pose (another residual) and must not flip
        it. (The confidence half reads the published hypothesis, after tracking.)"""
        gate = config.max_pose_residual
        return gate > 0 and estimate.pose.residual > gate

    def _track(self, tracker: PoseTracker, job: Job, objects: list, settings) -> list:
        """The ungated objects through their stream's tracks (matched by position and size,
        not instance id). Gated estimates stay out: a poor alignment is no evidence about the
        frame, and they publish no pose anyway."""
        tracked = [k for k, o in enumerate(objects) if not o.withheld]
        outs, decisions = track_estimates(tracker, self.estimator.poses, job.stream, job.stamp_s,
                                          [objects[k].estimate for k in tracked],
                                          [objects[k].cloud for k in tracked], settings)
        objects = list(objects)
        for k, out, d in zip(tracked, outs, decisions):
            objects[k] = objects[k]._replace(estimate=out, decision=d)
        return objects

    def _teach(self, objects: list) -> list:
        """The first object's published (possibly turned) keypoints become the pose reference
        (multi-object: the lowest instance id teaches the reference shared by all), so the
        taught cloud's pose is the identity; every object's pose is refitted against it."""
        poses = self.estimator.poses
        poses.teach(objects[0].estimate.keypoints, objects[0].estimate.rotation)
        refit = poses.refit([o.estimate for o in objects])
        return [o._replace(estimate=e) for o, e in zip(objects, refit)]

    def symmetry_axes(self, result: FrameResult, config: PipelineConfig,
                      stop: Callable[[], bool] = lambda: False) -> tuple[FrameResult, int]:
        """The result with each object's symmetry axes (withheld poses too: their covariance
        carries them). stop(), asked before each object, ends the test early (a newer message
        waits): the objects left are counted as preempted. -> (result, preempted)."""
        if not config.report_symmetries:
            return result, 0
        objects = list(result.objects)
        for k, o in enumerate(objects):
            if stop():
                return result._replace(objects=objects), len(objects) - k
            objects[k] = o._replace(axes=self.estimator.symmetry_axes(
                o.estimate, o.cloud, settings=config.estimator))
        return result._replace(objects=objects), 0
