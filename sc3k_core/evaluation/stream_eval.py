"""Stream conditions of the evaluation (sc3k-eval --streams): what tracking does to poses a
robot acts on, through the node's own message pipeline (pipeline.FramePipeline, the tracker
with the node's defaults), tracked and untracked side by side on the same clouds.

- reorient_<whole|partial>_<rate>hz: one object re-placed on the same spot in a random
  orientation before every cloud (a pick cell where the next part lands where the last one
  was, or a robot turning the part in its hand), at 1, 2, 5 and 15 clouds per second;
- multi<n>_reorient: n objects of one camera in one message, each re-oriented between
  messages, instance ids shuffled every message (segmentation ids are not stable);
- turntable_<whole|partial>: each object turning 1 degree per frame in front of a fixed camera
  (streams.turntable_views), errors relative to the first frame after lock-in.

Errors: each pose against the truth modulo the object's self-symmetry (degrees), as in
evaluate.view_errors_sym; flips are errors over 90 degrees. The turntable rows also give
the strict relative errors, flips and frame-to-frame jumps (streams.stream_pose_errors).
Every row also says what the node's default trust gate (the checkpoint's threshold) does on
the stream: the share of the poses it publishes and how many of those break the promise
(modulo the declared turns too).
"""
from __future__ import annotations

import numpy as np

from sc3k_core.data.views import add_noise, any_view
from sc3k_core.evaluation.evaluate import condition_seed, EvalObject
from sc3k_core.evaluation.metrics import with_identity
from sc3k_core.evaluation.streams import pool_streams, stream_pose_errors, turntable_views
from sc3k_core.geometry import random_rotations, rotation_angle_deg
from sc3k_core.tracking import filter as filter_defaults
from sc3k_core.tracking.filter import PoseTracker, TrackerSettings
from sc3k_core.tracking.pipeline import FramePipeline, Job, PipelineConfig
from sc3k_core.turns import group_indices, TURNS


RATES_HZ = (1.0, 2.0, 5.0, 15.0)
NODE_TRACKING = filter_defaults.NODE_TRACKING  # the tracker as the node runs it by default
FRAMES = 12  # clouds per reoriented stream
NOISE = 0.005  # object radii, the deployment rows' partial-view noise


def _errors_sym(R_est: np.ndarray, R_true: np.ndarray, turns: np.ndarray) -> float:
    return min(float(rotation_angle_deg(R_est, R_true @ S)) for S in turns)


def _summary(errors: list, promise: list, published: list) -> dict:
    e, p = np.asarray(errors, np.float64), np.asarray(promise, np.float64)
    shown = np.asarray(published, bool)
    return {"frames": int(len(e)), "median_deg_sym": float(np.median(e)),
            "within_10_sym": 100.0 * float(np.mean(e <= 10.0)),
            "flips_sym": 100.0 * float(np.mean(e > 90.0)),
            "within_10_promise": 100.0 * float(np.mean(p <= 10.0)),
            "published_pct": 100.0 * float(shown.mean()),
            "published_off_promise": int((p[shown] > 10.0).sum())}


def _promise_error(R_est: np.ndarray, R_true: np.ndarray, turns: np.ndarray,
                   group: np.ndarray) -> float:
    """The error modulo the object's self-symmetry and the promise's group of turns."""
    return min(_errors_sym(R_est, R_true @ S, group) for S in turns)


def _pipeline(est, tracked: bool, tracking: TrackerSettings) -> FramePipeline:
    tracker = PoseTracker(tracking) if tracked else None
    return FramePipeline(est, tracker)


# the node's default gate (the checkpoint's threshold); it withholds poses, never changes one
NODE_GATE = PipelineConfig(min_pose_confidence=-1.0, report_symmetries=False)


def _published(pipe: FramePipeline, clouds: list, stamp: float, instances=None) -> dict:
    """One message through the pipeline -> {instance: (the object-frame rotation, whether the
    default gate published it)}."""
    job = Job(None, "cam", [pipe.estimator.prepare(c) for c in clouds], instances, 0.0, stamp)
    result = pipe.process(job, NODE_GATE)
    return {o.instance: (pipe.estimator.poses.object_pose(o.estimate).R, not o.gated)
            for o in result.objects}


def _group(est) -> np.ndarray:
    """(G, 3, 3) the promise's group of turns (the estimator's symmetric_turns)."""
    return TURNS[list(group_indices(est.symmetric_turns))]


def reorient(est, objects: list[EvalObject], partial: bool, rate_hz: float, seed: int,
             tracking: TrackerSettings = NODE_TRACKING) -> dict:
    """reorient_<whole|partial>_<rate>hz, tracked and untracked."""
    out, group = {}, _group(est)
    for tracked in (True, False):
        errors, promise, shown = [], [], []
        rng = condition_seed(seed, f"reorient_{partial}_{rate_hz:g}")
        for obj in objects:
            pipe = _pipeline(est, tracked, tracking)
            turns = with_identity([obj.turns])[0]
            for k, R in enumerate(random_rotations(FRAMES, "so3", rng)):
                view = add_noise(any_view(obj.cloud, R, rng, partial), NOISE if partial else 0.0,
                                 rng) + np.float32(2.0)
                R_est, published = _published(pipe, [view], k / rate_hz)[None]
                errors.append(_errors_sym(R_est, R, turns))
                promise.append(_promise_error(R_est, R, turns, group))
                shown.append(published)
        out["tracked" if tracked else "untracked"] = _summary(errors, promise, shown)
    return out


def multi_reorient(est, objects: list[EvalObject], n: int, seed: int, messages: int = 6,
                   tracking: TrackerSettings = NODE_TRACKING) -> dict:
    """multi<n>_reorient: n objects (taken in turn) 1.5 radii apart in one message at 1 Hz,
    each re-oriented before every message, instance ids shuffled every message."""
    out, group = {}, _group(est)
    for tracked in (True, False):
        rng = condition_seed(seed, f"multi{n}")
        pipe = _pipeline(est, tracked, tracking)
        errors, promise, shown = [], [], []
        for m in range(messages):
            picked = [objects[i % len(objects)] for i in range(n)]
            Rs = random_rotations(n, "so3", rng)
            ids = rng.permutation(np.arange(100, 100 + n))
            clouds = [any_view(o.cloud, R, rng, False) + np.array([1.5 * i, 0.0, 3.0],
                                                                  np.float32)
                      for i, (o, R) in enumerate(zip(picked, Rs))]
            poses = _published(pipe, clouds, float(m), [int(i) for i in ids])
            for i, (o, R) in enumerate(zip(picked, Rs)):
                R_est, published = poses[int(ids[i])]
                turns = with_identity([o.turns])[0]
                errors.append(_errors_sym(R_est, R, turns))
                promise.append(_promise_error(R_est, R, turns, group))
                shown.append(published)
        out["tracked" if tracked else "untracked"] = _summary(errors, promise, shown)
    return out


def turntable(est, objects: list[EvalObject], partial: bool, seed: int, frames: int = 120,
              lock_in: int = 16, tracking: TrackerSettings = NODE_TRACKING) -> dict:
    """turntable_<whole|partial>: each object its own stream at 15 Hz (strict relative errors
    after lock-in, pooled over the objects), tracked and untracked."""
    out, group = {}, _group(est)
    for tracked in (True, False):
        runs = []
        for i, obj in enumerate(objects):
            pipe = _pipeline(est, tracked, tracking)
            views = turntable_views(obj.cloud, frames, partial,
                                    condition_seed(seed, f"turntable_{partial}_{i}"))
            answers = [_published(pipe, [v], k / 15.0)[None] for k, (v, _) in enumerate(views)]
            runs.append(stream_pose_errors([r for r, _ in answers], [t for _, t in views],
                                           list(range(frames)), lock_in, group,
                                           [p for _, p in answers]))
        out["tracked" if tracked else "untracked"] = pool_streams(runs)
    return out


def stream_conditions(est, objects: list[EvalObject], seed: int = 0, turntable_objects: int = 12,
                      progress=lambda name: None,
                      tracking: TrackerSettings = NODE_TRACKING) -> dict:
    """Every stream condition -> {"tracked": ..., "untracked": ...}; tracking: the tracked
    side's settings (default: the node's)."""
    results = {}
    for partial in (False, True):
        for rate in RATES_HZ:
            name = f"reorient_{'partial' if partial else 'whole'}_{rate:g}hz"
            progress(name)
            results[name] = reorient(est, objects, partial, rate, seed, tracking)
    for n in (4, 10):
        progress(f"multi{n}_reorient")
        results[f"multi{n}_reorient"] = multi_reorient(est, objects, n, seed,
                                                       tracking=tracking)
    for partial in (False, True):
        name = f"turntable_{'partial' if partial else 'whole'}"
        progress(name)
        results[name] = turntable(est, objects[:turntable_objects], partial, seed,
                                  tracking=tracking)
    return results
