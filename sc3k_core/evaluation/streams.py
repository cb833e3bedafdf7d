"""A stream as a robot's camera delivers it: a real object turning on a turntable in front of a
fixed camera, each frame a fresh, noisy, (partial) view; and the stream's pose metrics.

Used by the turntable benchmark (sc3k-bench --stream, over DDS) and the tracking tests, so both
measure the same thing.
"""
from __future__ import annotations

import numpy as np

from sc3k_core.data.views import dense_resample, hidden_point_removal, look_at
from sc3k_core.geometry import axis_rotation, rotation_angle_deg


def turntable_views(cloud: np.ndarray, frames: int, partial: bool, rng: np.random.Generator,
                    points: int = 1500, noise: float = 0.005, elevation_deg: float = 40.0,
                    distance: float = 2.5, deg_per_frame: float = 1.0
                    ) -> list[tuple[np.ndarray, np.ndarray]]:
    """A real object (cloud (N, 3), canonical pose, up = y) on a turntable, deg_per_frame per
    frame, seen by a fixed camera at elevation_deg, `distance` object radii away: each frame a
    fresh view (hidden point removal when partial), a random `points` subset, Gaussian noise
    (object radii), in the camera's optical frame.

    -> [(view (points, 3) float32, the turntable's rotation C R C^T (3, 3) written in the
    camera frame)]: the rotation of frame k relative to frame j is truth_k truth_j^T, which is
    all the stream metrics use (the object's absolute rotation in the camera is C R)."""
    # A dense copy of the surface, so a partial view still has more than `points` points.
    base = cloud.astype(np.float64) - cloud.mean(0)
    base /= np.linalg.norm(base, axis=1).max()
    base = dense_resample(base, 20_000, 0.002, rng)
    e = np.radians(elevation_deg)
    camera = distance * np.array([0.0, np.sin(e), np.cos(e)])
    C = look_at(camera, np.array([0.0, 1.0, 0.0]))  # world -> optical frame
    views = []
    for k in range(frames):
        R = axis_rotation(np.radians(k * deg_per_frame), 1)[0]
        world = base @ R.T
        idx = hidden_point_removal(world, camera) if partial else np.arange(len(world))
        pick = rng.choice(idx, points, replace=len(idx) < points)
        seen = world[pick] + rng.normal(0.0, noise, (points, 3))
        views.append((((seen - camera) @ C.T).astype(np.float32), C @ R @ C.T))
    return views


def stream_pose_errors(rotations: list, truths: list, frames: list[int], lock_in: int,
                       turns: np.ndarray | None = None, published: list | None = None) -> dict:
    """Pose metrics of a stream. rotations: estimated (3, 3) object rotations of the answered
    frames, truths: their true rotations, frames: their frame numbers. Relative pose error of
    each answered frame after lock-in against the first answered frame at or after lock_in
    (deg; flips: > 90), and the frame-to-frame jump: the error of the estimated rotation
    between consecutive answered frames. turns (G, 3, 3): the promise's group of turns about
    the object's own axes: the relative errors modulo them too (a frame off by a declared turn
    against the reference frame is no flip of the promise; the turn's axes are read from the
    reference frame's estimate). published: per answered frame, whether the trust gate
    published it (the share after lock-in, and the promise's flips among those published)."""
    after = [i for i, k in enumerate(frames) if k >= lock_in]
    if len(after) < 2:
        return {"frames_evaluated": 0}
    r0 = after[0]

    def err(a, b, turn=np.eye(3)):  # estimated vs true rotation from answered frame a to b
        est = rotations[b] @ rotations[a].T
        move = rotations[a] @ turn @ rotations[a].T  # the turn, about frame a's object axes
        return float(rotation_angle_deg(est.T @ truths[b] @ truths[a].T @ move))
    rel = np.array([err(r0, i) for i in after[1:]])
    jumps = np.array([err(a, b) for a, b in zip(after[:-1], after[1:])])
    extra = {}
    if turns is not None:
        promise = np.array([min(err(r0, i, T) for T in turns) for i in after[1:]])
        extra["errors_promise_deg"] = promise.round(3).tolist()
    if published is not None:
        extra["published"] = [bool(published[i]) for i in after[1:]]
    return {**extra, "reference_frame": frames[r0], "frames_evaluated": len(rel),
            "median_error_deg": float(np.median(rel)),
            "p95_error_deg": float(np.percentile(rel, 95)), "flips": int((rel > 90).sum()),
            "within_10_pct": float(100.0 * np.mean(rel < 10.0)),
            "jump_p95_deg": float(np.percentile(jumps, 95)),
            "jump_max_deg": float(jumps.max()),
            "errors_deg": rel.round(3).tolist(), "jumps_deg": jumps.round(3).tolist()}


def pool_streams(runs: list[dict]) -> dict:
    """Several streams' stream_pose_errors (+ sent / answered counts) pooled into one row:
    counts summed, medians and percentiles over all evaluated frames."""
    rel = np.concatenate([r.get("errors_deg", []) for r in runs]).astype(np.float64)
    jumps = np.concatenate([r.get("jumps_deg", []) for r in runs]).astype(np.float64)
    out = {"streams": len(runs), "sent": sum(r.get("sent", 0) for r in runs),
           "answered": sum(r.get("answered", 0) for r in runs),
           "frames_evaluated": int(len(rel)), "flips": int((rel > 90).sum()),
           "streams_with_flips": sum(1 for r in runs if r.get("flips", 0) > 0)}
    if len(rel):
        out.update(median_error_deg=float(np.median(rel)),
                   within_10_pct=float(100.0 * np.mean(rel < 10.0)))
    if len(jumps):
        out.update(jump_p95_deg=float(np.percentile(jumps, 95)),
                   jumps_over_30_pct=float(100.0 * np.mean(jumps > 30.0)))
    if all("errors_promise_deg" in r and "published" in r for r in runs if r.get("errors_deg")):
        promise = np.concatenate([r.get("errors_promise_deg", []) for r in runs])
        shown = np.concatenate([r.get("published", []) for r in runs]).astype(bool)
        if len(promise):
            out.update(published_pct=float(100.0 * shown.mean()),
                       flips_promise=int((promise > 90).sum()),
                       published_flips_promise=int((promise[shown] > 90).sum()),
                       published_off_promise=int((promise[shown] > 10).sum()))
    return out
