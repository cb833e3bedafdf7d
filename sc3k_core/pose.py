"""The pose of an object from its ordered keypoints, and the hypotheses tracking weighs.

An estimate's keypoints stay in the input frame from the moment the estimator makes them
until they are published; every pose here is fitted there, in float64 (a similarity
Procrustes of the reference keypoints onto them), so nothing shuttles between the cloud's
normalised frame and the input frame on a refit.

`PoseFitter` holds the references: the checkpoint's (in the normalised object frame) and,
after teaching, keypoints taught from a cloud (in the input frame). It is the small interface
tracking uses: `object_pose` (the pose against the object's own frame, whatever was taught),
`turned` (the other hypothesis of a discrete frame error) and `refit`.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from .geometry import procrustes
from .preprocess import InputError


class Pose(NamedTuple):
    """observed keypoints ~= scale * reference @ R.T + t (input frame)."""
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    scale: float
    residual: float  # RMS alignment error, in units of the normalised object (unit sphere)


class PoseReference(NamedTuple):
    """The keypoints whose pose is the identity.

    frame "object": the checkpoint's reference, in the normalised object frame (unit sphere);
    frame "input": keypoints taught from a cloud (PoseFitter.teach), in the sensor frame."""
    keypoints: np.ndarray  # (K, 3) float64
    frame: str


def fit_poses(keypoints: np.ndarray, radii, reference: PoseReference) -> list[Pose]:
    """Similarity Procrustes of the reference onto each set of keypoints, in one batched fit.

    keypoints: (B, K, 3) in the input frame; radii: (B,) each cloud's radius (its
    Normalization.scale), which turns the residual into unit-sphere units."""
    kp = np.ascontiguousarray(keypoints, np.float64)
    ref = np.repeat(np.asarray(reference.keypoints, np.float64)[None], len(kp), 0)
    fit = procrustes(torch.from_numpy(ref), torch.from_numpy(kp), with_scale=True)
    R, t, s, residual = (v.numpy() for v in fit)
    radii = np.asarray(radii, np.float64)
    return [Pose(R[i].copy(), t[i].copy(), float(s[i]), float(residual[i] / radii[i]))
            for i in range(len(kp))]


def frame_confidence(probs: np.ndarray, candidates: np.ndarray, frame: np.ndarray) -> float:
    """The scorer's probability mass (probs (C,)) on candidates (C, 3, 3) within 90 degrees
    of frame (3, 3): angle <= 90 deg  <=>  trace(frame^T C_j) >= 1."""
    near = np.einsum("ij,cij->c", frame, candidates) >= 1.0 - 1e-6
    return float((probs * near).sum())


class PoseFitter:
    """Poses of estimates (sc3k_core.estimator.Estimate) against the current reference."""

    def __init__(self, checkpoint_keypoints: np.ndarray):
        self.checkpoint = PoseReference(np.asarray(checkpoint_keypoints, np.float64), "object")
        self.reference = self.checkpoint  # one assignment swaps it (read by one worker)

    @property
    def num_keypoints(self) -> int:
        return len(self.checkpoint.keypoints)

    def teach(self, keypoints: np.ndarray) -> None:
        """Make these keypoints (K, 3), in the input frame, the reference (their pose = I).
        InputError unless they are (K, 3) and finite."""
        kp = np.asarray(keypoints, np.float64)
        if kp.shape != (self.num_keypoints, 3) or not np.isfinite(kp).all():
            raise InputError(f"reference must be ({self.num_keypoints}, 3) finite")
        self.reference = PoseReference(kp.copy(), "input")

    def reset(self) -> None:
        """Back to the checkpoint's reference (undoes teach)."""
        self.reference = self.checkpoint

    def poses(self, estimates: list, reference: PoseReference | None = None) -> list[Pose]:
        """The poses of estimates (their keypoints) against `reference` (default: the current
        one), one batched fit."""
        if not estimates:
            return []
        return fit_poses(np.stack([e.keypoints for e in estimates]),
                         [e.normalization.scale for e in estimates], reference or self.reference)

    def refit(self, estimates: list) -> list:
        """The estimates with their poses fitted again to their (changed) keypoints."""
        return [e._replace(pose=p) for e, p in zip(estimates, self.poses(estimates))]

    def object_pose(self, estimate) -> Pose:
        """The pose against the checkpoint's reference (the object's own frame, whatever was
        taught): what tracking and the symmetry axes work in."""
        if self.reference.frame == "object":
            return estimate.pose
        return self.poses([estimate], self.checkpoint)[0]

    def turned(self, estimate, turn: np.ndarray):
        """The estimate turned by `turn` (3, 3), a rotation in the object's frame, about the
        object's origin: the keypoints move on the object and the pose becomes R @ turn
        (against the checkpoint's reference). The other hypothesis of a discrete frame error
        (tracking.py); its frame confidence is the scorer's belief in the turned frame."""
        obj = self.object_pose(estimate)
        M = obj.R @ turn @ obj.R.T
        moved = estimate._replace(keypoints=(estimate.keypoints - obj.t) @ M.T + obj.t)
        moved = self.refit([moved])[0]
        if estimate.frame is None:
            return moved
        frame = estimate.frame @ turn
        return moved._replace(frame=frame, confidence=frame_confidence(
            estimate.frame_probs, estimate.frame_candidates, frame))
