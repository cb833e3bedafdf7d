"""The pose of an object from its ordered keypoints and canonical frame, and the hypotheses
tracking weighs.

An estimate's keypoints stay in the input frame from the moment the estimator makes them
until they are published; every pose here is fitted there, in float64, so nothing shuttles
between the cloud's normalised frame and the input frame on a refit. The rotation comes from
one of two sources (EstimatorSettings.pose_rotation):
- "frame": the canonical frame Q the model put the cloud in (Estimate.rotation: the reference
  keypoints are the model's keypoints in that frame, so R = Q, or Q Q_t^T against keypoints
  taught from a cloud whose frame was Q_t), scale and translation fitted to the keypoints with
  R fixed. A partial view's keypoints shift towards its visible side, its frame does not:
  measured, the frame's rotation is the better pose (docs/RESULTS.md, The pose's rotation);
- "keypoints": SC3K's similarity Procrustes of the reference keypoints onto the estimate's.

`PoseFitter` holds the references: the checkpoint's (in the normalised object frame) and,
after teaching, keypoints taught from a cloud (in the input frame). It is the small interface
tracking uses: `object_pose` (the pose against the object's own frame, whatever was taught),
`turned` / `turned_many` (the other hypothesis of a discrete frame error) and `refit`.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from sc3k_core.geometry import procrustes
from sc3k_core.preprocess import InputError
from sc3k_core.turns import reindexed, turn_index


class Pose(NamedTuple):
    """observed keypoints ~= scale * reference @ R.T + t (input frame)."""

    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    scale: float
    residual: float  # RMS alignment error, in units of the normalised object (unit sphere)


class PoseReference(NamedTuple):
    """The keypoints whose pose is the identity.

    frame "object": the checkpoint's reference, in the normalised object frame (unit sphere);
    frame "input": keypoints taught from a cloud (PoseFitter.teach), in the sensor frame.
    rotation: the canonical frame of the cloud they came from (the identity for the
    checkpoint's); a frame-based pose is R = Q @ rotation.T."""

    keypoints: np.ndarray  # (K, 3) float64
    frame: str
    rotation: np.ndarray = np.eye(3)


def fit_poses(keypoints: np.ndarray, radii, reference: PoseReference,
              frames: np.ndarray | None = None) -> list[Pose]:
    """The poses of the reference onto each set of keypoints, in one batched fit.

    keypoints: (B, K, 3) in the input frame; radii: (B,) each cloud's radius (its
    Normalization.scale), which turns the residual into unit-sphere units; frames: (B, 3, 3)
    the clouds' canonical frames for frame-based rotations (None: similarity Procrustes)."""
    kp = np.ascontiguousarray(keypoints, np.float64)
    ref = np.asarray(reference.keypoints, np.float64)
    radii = np.asarray(radii, np.float64)
    if frames is None:
        fit = procrustes(torch.from_numpy(np.repeat(ref[None], len(kp), 0)),
                         torch.from_numpy(kp), with_scale=True)
        R, t, s, residual = (v.numpy() for v in fit)
    else:
        R = np.asarray(frames, np.float64) @ np.asarray(reference.rotation).T
        t, s, residual = _fixed_rotation_fit(ref, kp, R)
    return [Pose(R[i].copy(), t[i].copy(), float(s[i]), float(residual[i] / radii[i]))
            for i in range(len(kp))]


def _fixed_rotation_fit(ref: np.ndarray, kp: np.ndarray, R: np.ndarray):
    """Least-squares scale and translation of s * ref @ R.T + t onto kp, R (B, 3, 3) given.
    ref (K, 3), kp (B, K, 3) -> (t (B, 3), s (B,), RMS residual (B,)).

    About the centroids: s = <kp_c, ref_c R^T> / |ref_c|^2, t = mean(kp) - s R mean(ref), and
    the residual is that of s ref_c R^T on kp_c (t cancels). Sums, not numpy means: at a few
    objects a message the calls' overhead is the cost."""
    K = len(ref)
    ref_mean, kp_mean = ref.sum(0) / K, kp.sum(1) / K  # (3,), (B, 3)
    rc = ref - ref_mean
    turned = rc @ R.transpose(0, 2, 1)  # (B, K, 3)
    kc = kp - kp_mean[:, None]
    s = (kc * turned).sum((1, 2)) / max(float((rc ** 2).sum()), 1e-18)
    s = np.where(s > 0, s, 1.0)  # a layout opposite to the reference: no negative scale
    t = kp_mean - s[:, None] * (R @ ref_mean)
    residual = np.sqrt(((s[:, None, None] * turned - kc) ** 2).sum((1, 2)) / K)
    return t, s, residual


def frame_confidence(probs: np.ndarray, candidates: np.ndarray, frame: np.ndarray) -> float:
    """The scorer's probability mass (probs (C,)) on candidates (C, 3, 3) within 90 degrees
    of frame (3, 3): angle <= 90 deg  <=>  trace(frame^T C_j) >= 1."""
    return float(frame_confidences(probs, candidates, np.asarray(frame)[None])[0])


def frame_confidences(probs: np.ndarray, candidates: np.ndarray,
                      frames: np.ndarray) -> np.ndarray:
    """frame_confidence of each of frames (H, 3, 3), in one product -> (H,)."""
    C = np.asarray(candidates).reshape(len(candidates), 9)
    near = np.asarray(frames).reshape(-1, 9) @ C.T >= 1.0 - 1e-6  # (H, C)
    return near @ np.asarray(probs, np.float64)


class PoseFitter:
    """Poses of estimates (sc3k_core.inference.estimator.Estimate) against the current
    reference."""

    def __init__(self, checkpoint_keypoints: np.ndarray, pose_confidences=None):
        """pose_confidences: (estimates (list), settings or None) -> their calibrated pose
        confidences (B,) (the estimator's), so a turned hypothesis carries its own; None: the
        frame confidence."""
        self.checkpoint = PoseReference(np.asarray(checkpoint_keypoints, np.float64), "object")
        self.reference = self.checkpoint  # one assignment swaps it (read by one worker)
        self._pose_confidences = pose_confidences or (
            lambda es, settings=None: np.array([e.confidence for e in es], np.float64))

    @property
    def num_keypoints(self) -> int:
        return len(self.checkpoint.keypoints)

    def teach(self, keypoints: np.ndarray, rotation: np.ndarray | None = None) -> None:
        """Make these keypoints (K, 3), in the input frame, the reference (their pose = I);
        rotation: the canonical frame (3, 3) of the cloud they came from (frame-based poses).
        InputError unless they are (K, 3) and finite."""
        kp = np.asarray(keypoints, np.float64)
        if kp.shape != (self.num_keypoints, 3) or not np.isfinite(kp).all():
            raise InputError(f"reference must be ({self.num_keypoints}, 3) finite")
        frame = np.eye(3) if rotation is None else np.asarray(rotation, np.float64).copy()
        self.reference = PoseReference(kp.copy(), "input", frame)

    def reset(self) -> None:
        """Back to the checkpoint's reference (undoes teach)."""
        self.reference = self.checkpoint

    def poses(self, estimates: list, reference: PoseReference | None = None) -> list[Pose]:
        """The poses of estimates (their keypoints) against `reference` (default: the current
        one), one batched fit."""
        if not estimates:
            return []
        frames = [e.rotation for e in estimates]
        return fit_poses(np.stack([e.keypoints for e in estimates]),
                         [e.normalization.scale for e in estimates], reference or self.reference,
                         None if any(f is None for f in frames) else np.stack(frames))

    def refit(self, estimates: list) -> list:
        """The estimates with their poses fitted again to their (changed) keypoints."""
        return [e._replace(pose=p) for e, p in zip(estimates, self.poses(estimates))]

    def object_pose(self, estimate) -> Pose:
        """The pose against the checkpoint's reference (the object's own frame, whatever was
        taught): what tracking and the symmetry axes work in."""
        if self.reference.frame == "object":
            return estimate.pose
        return self.poses([estimate], self.checkpoint)[0]

    def turned(self, estimate, turn: np.ndarray, settings=None):
        """The estimate turned by `turn` (3, 3), a rotation in the object's frame, about the
        object's origin: the keypoints move on the object and the pose becomes R @ turn
        (against the checkpoint's reference). The other hypothesis of a discrete frame error
        (tracking.py); its frame confidence is the scorer's belief in the turned frame, its
        pose confidence the calibration's under settings (the estimator's snapshot; None: its
        own)."""
        return self.turned_many([estimate], [turn], settings)[0]

    def turned_many(self, estimates: list, turns: list, settings=None) -> list:
        """turned() of each estimate by its turn (3, 3), without a refit.

        Why no refit is needed: the turn moves the keypoints rigidly, k -> o + M (k - o)
        (M = R_o turn R_o^T about the object pose (R_o, o)), and a frame-based pose's rotation
        by the same M (Q -> Q turn, so R -> M R). Both pose fits are equivariant under a rigid
        move of the data: the fixed-rotation fit of scale and translation exactly, the
        similarity Procrustes (M is a proper rotation) up to its SVD jitter (~1e-6,
        geometry._SVD_JITTER, fixed in the data's frame). So the refitted pose is the old one
        moved, (M R, o + M (t - o), s, residual), against the checkpoint's reference and a
        taught one alike (test_tracking checks it against a refit). It saves a batched fit per
        message, most of a turned frame's cost."""
        out = []
        for estimate, turn in zip(estimates, turns, strict=True):
            obj = self.object_pose(estimate)
            M = obj.R @ turn @ obj.R.T
            p = estimate.pose
            m = estimate._replace(
                keypoints=(estimate.keypoints - obj.t) @ M.T + obj.t,
                pose=Pose(M @ p.R, obj.t + M @ (p.t - obj.t), p.scale, p.residual))
            if estimate.rotation is not None:
                m = m._replace(rotation=estimate.rotation @ turn)
            if estimate.frame is not None:
                frame = estimate.frame @ turn
                m = m._replace(frame=frame, confidence=frame_confidence(
                    estimate.frame_probs, estimate.frame_candidates, frame))
            k = turn_index(turn)
            if estimate.turn_probs is not None:
                m = m._replace(turn_probs=reindexed(estimate.turn_probs, k))
            if estimate.proposal_turn_mass is not None:
                m = m._replace(proposal_turn_mass=reindexed(estimate.proposal_turn_mass, k))
            out.append(m)
        framed = [k for k, e in enumerate(estimates) if e.frame is not None]
        for k, c in zip(framed, self._pose_confidences([out[k] for k in framed], settings)):
            out[k] = out[k]._replace(pose_confidence=float(c))
        return out
