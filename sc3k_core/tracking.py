"""Keeping a frame choice along a stream of clouds of one object.

Why: a near-symmetric object (85 % of the KeypointNet bathtubs look the same after a 180-degree
turn about their up axis) has no single-frame function that picks front or back consistently
under resampling and noise (a discrete frame choice is necessarily discontinuous, Dym et al.,
ICML 2024). A robot gets a stream, though, and an object does not turn 180 degrees between two
frames at 10-30 Hz. So for each new estimate we consider the estimate itself and the estimate
turned by 180 degrees about each axis of the object's frame (the discrete errors a frame choice
makes), and keep the hypothesis nearest the previous pose. The raw estimate wins back when it
has disagreed with the track for long enough (the track was locked on a wrong choice, or the
object was put down differently between two frames).

A turn S about object axis a, through the object's origin, maps a pose (R, t, s) of the
checkpoint's reference to (R S, t, s) and every keypoint p to t + R S R^T (p - t): the keypoint
layout turned on the object, which is what the network produces when it mistakes the frame.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .geometry import rotation_angle_deg
from .symmetry import AXIS_TURNS

# The identity, then the 180-degree turns about the object frame's axes x, y, z.
TURNS = np.concatenate([np.eye(3)[None], AXIS_TURNS])


class TrackDecision(NamedTuple):
    turn: int  # index into TURNS applied to the raw estimate (0 = the raw estimate)
    R: np.ndarray  # (3, 3) object rotation after the turn
    raw_disagrees: bool  # the raw estimate was not the hypothesis nearest the track
    relocked: bool  # the track was given up for the raw estimate on this frame
    jump_deg: float  # angle between the kept pose and the previous one
    new_track: bool = False  # this frame started a track (first frame of a key, or after a gap)


@dataclass
class _Track:
    R: np.ndarray
    stamp: float
    position: np.ndarray | None = None  # the object's origin in the input frame
    frames: int = 1
    keypoints: np.ndarray | None = None  # (K, 3) the last published (smoothed) keypoints
    # Net count of frames where the raw estimate disagreed with the track (+1) or agreed
    # (-1), floored at -evidence_floor so a long good run does not make the track deaf.
    evidence: float = 0.0


@dataclass
class PoseTracker:
    """One track per stream key (e.g. the cloud's frame_id and instance id).

    Lock-in: during a track's first `lock_in_frames` the track follows the majority of the
    raw estimates (relock at `lock_in_evidence` net disagreements). After it, relocking takes
    `relock_evidence` net disagreements: a near-symmetric object seen from some directions
    gets a flipped raw estimate for many frames in a row, and a gripper must not follow that.
    max_gap_s: a longer gap between two clouds of one key starts a new track.
    max_jump: so does an object origin that moved more than max_jump object radii since the
    key's previous cloud: with one message per object, several objects of one camera share a
    frame_id (and segmentation instance ids are not always stable), and one object's track
    must not turn another object's pose.
    smoothing: 0 = off; else the weight of the previous published keypoints in an exponential
    average with the new ones (smooth), which damps the frame-to-frame jitter of fresh noisy
    views at the price of a lag of smoothing / (1 - smoothing) frames behind a moving object.
    smoothing_gate: a change of the keypoints beyond this RMS (object radii) is taken as it
    comes (a real move, a relock): the average restarts there.
    max_tracks: tracks kept; the least recently updated beyond it are forgotten, so a
    publisher that gives every cloud its own frame_id cannot grow the tracker without bound.
    """
    max_gap_s: float = 1.0
    lock_in_frames: int = 15
    lock_in_evidence: float = 2.0
    relock_evidence: float = 240.0
    evidence_floor: float = 10.0
    max_jump: float = 0.5
    smoothing: float = 0.0
    smoothing_gate: float = 0.1
    max_tracks: int = 256
    tracks: OrderedDict = field(default_factory=OrderedDict)

    def update(self, key, stamp: float, R_raw: np.ndarray, position: np.ndarray | None = None,
               size: float = 1.0) -> TrackDecision:
        """Decide which hypothesis of the raw object rotation R_raw (3, 3) to keep. position
        (3,): the object's origin in the input frame, size: its radius (same units)."""
        track = self.tracks.get(key)
        pos = None if position is None else np.asarray(position, np.float64)
        jumped = (track is not None and pos is not None and track.position is not None
                  and np.linalg.norm(pos - track.position) > self.max_jump * size)
        if track is None or jumped or not 0.0 <= stamp - track.stamp <= self.max_gap_s:
            self.tracks.pop(key, None)
            self.tracks[key] = _Track(R_raw.copy(), stamp, pos)
            while len(self.tracks) > self.max_tracks:
                self.tracks.popitem(last=False)
            return TrackDecision(0, R_raw, False, False, 0.0, True)
        self.tracks.move_to_end(key)
        hyps = R_raw[None] @ TURNS  # (4, 3, 3)
        angles = rotation_angle_deg(hyps, track.R[None])
        best = int(np.argmin(angles))
        disagrees = best != 0
        track.evidence = max(-self.evidence_floor, track.evidence + (1.0 if disagrees else -1.0))
        limit = self.lock_in_evidence if track.frames < self.lock_in_frames \
            else self.relock_evidence
        relocked = disagrees and track.evidence >= limit
        if relocked:  # the raw estimate's frame from here: the smoothing restarts too
            best, track.evidence, track.keypoints = 0, 0.0, None
        jump = float(angles[best])
        track.R, track.stamp, track.frames = hyps[best].copy(), stamp, track.frames + 1
        track.position = pos
        return TrackDecision(best, hyps[best], disagrees, relocked, jump)

    def smooth(self, key, keypoints: np.ndarray, size: float = 1.0) -> np.ndarray:
        """The keypoints (K, 3) to publish for stream `key` after update(): the exponential
        average with the track's previous ones (see the class docstring), or keypoints itself
        when smoothing is off, on a track's first frame, or beyond the gate."""
        track = self.tracks[key]
        prev, out = track.keypoints, keypoints
        if self.smoothing > 0 and prev is not None and prev.shape == keypoints.shape:
            rms = float(np.sqrt(((keypoints - prev) ** 2).sum(1).mean()))
            if rms <= self.smoothing_gate * size:
                out = self.smoothing * prev + (1.0 - self.smoothing) * keypoints
        track.keypoints = np.array(out, np.float64)
        return out


def track_estimates(tracker: PoseTracker, poses, keys: list, stamp: float,
                    estimates: list) -> tuple[list, list]:
    """The estimates (sc3k_core.estimator.Estimate) of several streams (the objects of one
    message, stream `keys`, at time `stamp` in seconds) through the tracker -> (the estimates
    to publish, TrackDecisions). poses: the pose interface (pose.PoseFitter: object_pose,
    turned, refit). With smoothing the published keypoints are the track's average and the
    poses are refitted to them in one batched call."""
    outs, decisions, refit = [], [], []
    for key, estimate in zip(keys, estimates):
        obj = poses.object_pose(estimate)
        size = estimate.normalization.scale
        decision = tracker.update(key, stamp, obj.R, obj.t, size)
        out = estimate if decision.turn == 0 else poses.turned(estimate, TURNS[decision.turn])
        if tracker.smoothing > 0:
            keypoints = tracker.smooth(key, out.keypoints, size)
            if keypoints is not out.keypoints:
                out = out._replace(keypoints=keypoints)
                refit.append(len(outs))
        outs.append(out)
        decisions.append(decision)
    for i, moved in zip(refit, poses.refit([outs[i] for i in refit])):
        outs[i] = moved
    return outs, decisions
