"""The label-free check of a model on a user's own recording (sc3k-eval --source bag|folder).

A recording has no annotations and no true poses, yet SC3K's own metrics need neither: the
clouds are turned, decimated and made noisy by known amounts, and the keypoints must follow
(inclusivity, coverage, the matching error ME, the pose error and flips between two turned
copies of one cloud: Zohaib & Del Bue's measures). Along the recording played as a stream,
the published poses' frame-to-frame jumps say how stable the node's answer is. What needs
ground truth is said plainly and left out: DAS (annotated keypoints), each view's pose error
against the truth, the promise's share and the trust gate's risk (each cloud's true pose).

The held-out part is what training held out: the first data.val_fraction of the clouds (the
checkpoint's own setting; data/readers.held_out).
"""
from __future__ import annotations

import numpy as np

from sc3k_core.data.readers import CloudRecord, held_out
from sc3k_core.evaluation.evaluate import Condition, evaluate, parse_condition, prepare_objects
from sc3k_core.geometry import rotation_angle_deg
from sc3k_core.tracking.filter import NODE_TRACKING, PoseTracker, TrackerSettings
from sc3k_core.tracking.pipeline import FramePipeline, Job, PipelineConfig

# The recorded clouds as they are, turned at random (exact consistency expected of an
# equivariant front-end), then made noisy and cut to a random subset, then decimated hard
LABEL_FREE = ("so3_whole", "so3_whole_n0.01_p1024", "so3_whole_p256")
# Keys of a condition's results that compare against a truth a recording does not have
NEED_TRUTH = ("view_", "trust_", "promise_", "bop_", "nocs_", "adds_", "das_",
              "pose_confidence_median")
MISSING = {"das": "needs annotated keypoints (KeypointNet's, or your own)",
           "per-view pose error, within the promise, the trust gate's risk and coverage":
               "need each cloud's true pose (a labelled or generated recording)",
           "BOP MSSD, NOCS shares, ADD-S": "need each cloud's true pose"}


def part(records: list[CloudRecord], split: str, val_fraction: float
         ) -> tuple[list[CloudRecord], str]:
    """The records of a split of a recording: val / test = the held-out part, train = the
    rest, all = everything -> (records, how)."""
    train, val, how = held_out(records, val_fraction)
    if split in ("val", "test"):
        return val, f"held out: {how}"
    if split == "train":
        return train, f"the training part: {how}"
    return records, f"all {len(records)} clouds"


def label_free(results: dict) -> dict:
    """A condition's results without the figures that need a truth."""
    return {k: v for k, v in results.items() if not k.startswith(NEED_TRUTH)}


def check(est, records: list[CloudRecord], conditions: list[Condition] | None,
          rotations: int, seed: int, sweeps: tuple = (), progress: bool = False) -> dict:
    """The label-free metrics of each condition on these recorded clouds (each object of the
    evaluation is one recorded cloud, in its own frame)."""
    objects = prepare_objects(records, seed)
    conds = conditions or [parse_condition(n) for n in LABEL_FREE]
    results = evaluate(est, objects, rotations, sweeps, seed, progress=progress,
                       conditions=conds)
    return {name: label_free(r) for name, r in results.items()}


def stream_stability(est, records: list[CloudRecord], tracking: TrackerSettings = NODE_TRACKING,
                     max_gap_s: float = 1.0) -> dict:
    """The recording played in order through the node's pipeline, tracking on, default gate:
    the angle between consecutive published poses of one frame_id less than max_gap_s apart
    (a jump; over 90 degrees: a flip), and the share published. A recording of parts turning
    smoothly in front of the camera should jump a few degrees; a re-placed part jumps by its
    re-placement, which this cannot tell from a flip (what a generated recording's truth can)."""
    pipe = FramePipeline(est, PoseTracker(tracking))
    config = PipelineConfig(min_pose_confidence=-1.0, report_symmetries=False)
    last, jumps, published, answered = {}, [], 0, 0
    for k, rec in enumerate(records):
        stamp = float(rec.meta.get("stamp", k / 10.0))
        stream = str(rec.meta.get("frame_id", "recording"))
        try:
            job = Job(None, stream, [est.prepare(rec.points)], None, 0.0, stamp)
        except ValueError:  # a cloud the node would reject
            continue
        result = pipe.process(job, config)
        if not result.objects:
            continue
        answered += 1
        obj = result.objects[0]
        R = est.poses.object_pose(obj.estimate).R
        if not obj.gated:
            published += 1
        prev = last.get(stream)
        if prev is not None and 0.0 <= stamp - prev[0] <= max_gap_s:
            jumps.append(float(rotation_angle_deg(R @ prev[1].T)))
        last[stream] = (stamp, R)
    j = np.asarray(jumps, np.float64)
    return {"clouds": len(records), "answered": answered,
            "published_pct": 100.0 * published / max(answered, 1),
            "steps": int(len(j)),
            "jump_p50_deg": float(np.median(j)) if len(j) else None,
            "jump_p95_deg": float(np.percentile(j, 95)) if len(j) else None,
            "flips": int((j > 90.0).sum())}


def table(results: dict, stream: dict | None, up_line: str = "", promise: str = "") -> str:
    """Markdown of the label-free figures: one row per condition, the stream's line, what
    the model read of its frame's up (up_line, the checkpoint's canonical_up), what a
    published pose promises (report.promise_line) and what was not measured."""
    lines = ["| condition | Inc@0.1 | Cov | ME | pairs: flips % / within 10 deg % / median deg |",
             "|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r.get('inclusivity_0.1', float('nan')):.1f} | "
                     f"{r.get('coverage', float('nan')):.1f} | "
                     f"{r.get('me_mean', float('nan')):.3f} | "
                     f"{r.get('flip_rate_sym', float('nan')):.1f} / "
                     f"{r.get('within_10_sym', float('nan')):.1f} / "
                     f"{r.get('pose_err_median_deg_sym', float('nan')):.2f} |")
    if stream:
        jump = stream["jump_p95_deg"]
        lines += ["", f"Played as a stream (tracking on, default gate): {stream['answered']} of "
                  f"{stream['clouds']} answered, {stream['published_pct']:.1f} % published, "
                  f"frame-to-frame jump p95 {'-' if jump is None else f'{jump:.2f}'} deg over "
                  f"{stream['steps']} steps, {stream['flips']} over 90 degrees."]
    if up_line:
        lines += ["", f"The model's frame: {up_line}."]
    if promise:
        lines += ["", f"A published pose promises: {promise}."]
    lines += ["", "Not measured (they need what a recording does not have): "
              + "; ".join(f"{k}: {v}" for k, v in MISSING.items()) + "."]
    return "\n".join(lines)
