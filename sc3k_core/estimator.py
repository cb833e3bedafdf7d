"""KeypointEstimator: the one inference pipeline (node, evaluation, benchmark and demo use it).

(N, 3) points in any frame -> finite filter -> decimation -> normalisation -> model ->
keypoints in the input frame -> similarity Procrustes against the reference keypoints.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from .geometry import procrustes
from .model_io import load_model
from .preprocess import (DECIMATION_METHODS, InputError, Normalization, decimate,
                         finite_points, normalize)
from .device import resolve_device

DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "sc3k_bathtub.safetensors"


class Pose(NamedTuple):
    """observed keypoints ~= scale * reference @ R.T + t."""
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)
    scale: float
    residual: float  # RMS alignment error, in units of the normalised object (unit sphere)


class Estimate(NamedTuple):
    keypoints: np.ndarray  # (K, 3) float64, input frame, keypoint order fixed by the model
    pose: Pose
    num_input_points: int  # finite points before decimation
    timings_ms: dict  # stage -> milliseconds
    normalization: Normalization  # the cloud's centre and scale (pose_for reuses it)


class PreparedCloud(NamedTuple):
    """A usable cloud: finite, enough points, not degenerate, in its unit sphere."""
    points: np.ndarray  # (M, 3) float32, (input - centre) / scale
    normalization: Normalization
    prepare_ms: float


class KeypointEstimator:
    def __init__(self, model_path: str | Path | None = None, device: str = "auto",
                 num_points: int | None = None, decimation: str = "random_fps",
                 min_points: int = 32, threads: int = 0, seed: int = 0):
        self.model_path = Path(model_path) if model_path else DEFAULT_MODEL
        self.device = resolve_device(device)
        if threads > 0:
            torch.set_num_threads(threads)
        self.model, self.reference, self.meta, _ = load_model(self.model_path, self.device)
        self.num_points = int(num_points or self.model.cfg.num_points)
        if decimation not in DECIMATION_METHODS:
            raise ValueError(f"decimation must be one of {DECIMATION_METHODS}")
        self.decimation = decimation
        self.min_points = max(3, int(min_points))
        # The checkpoint's reference lives in the normalised object frame; set_reference()
        # replaces it with keypoints in the input frame.
        self._reference_is_object_frame = True
        self._seed = seed

    @property
    def num_keypoints(self) -> int:
        return self.model.cfg.num_keypoints

    def set_reference(self, keypoints: np.ndarray) -> None:
        """Make these keypoints (K, 3), in any frame, the pose reference (pose = identity)."""
        kp = np.asarray(keypoints, np.float64)
        if kp.shape != (self.num_keypoints, 3) or not np.isfinite(kp).all():
            raise InputError(f"reference must be ({self.num_keypoints}, 3) finite")
        self.reference = kp
        self._reference_is_object_frame = False

    def keypoints_batch(self, clouds: np.ndarray) -> np.ndarray:
        """Already decimated clouds (B, n, 3) -> keypoints (B, K, 3), same frames (no pose)."""
        with torch.inference_mode():
            x = torch.as_tensor(np.asarray(clouds, np.float32), device=self.device)
            return self.model(x).keypoints.double().cpu().numpy()

    def prepare(self, points: np.ndarray) -> PreparedCloud:
        """Finite filter, size check and normalisation of an (N, 3) cloud (any frame, any
        units). Raises InputError for a cloud that cannot be used. The node calls this on
        arrival, so rejections are counted exactly and the worker does not repeat the work."""
        t0 = time.perf_counter()
        pts = finite_points(points)
        if len(pts) < self.min_points:
            raise InputError(f"cloud has {len(pts)} finite points, fewer than min_points="
                             f"{self.min_points}")
        # Normalise before sampling so huge coordinates (1e6) keep float32 precision.
        local, norm = normalize(pts)
        return PreparedCloud(local, norm, 1e3 * (time.perf_counter() - t0))

    def __call__(self, points: np.ndarray | PreparedCloud) -> Estimate:
        """Keypoints and pose of one cloud: (N, 3) points or an already prepared cloud."""
        prepared = points if isinstance(points, PreparedCloud) else self.prepare(points)
        local, norm = prepared.points, prepared.normalization
        t1 = time.perf_counter()
        sample = decimate(local, self.num_points, self.decimation,
                          np.random.default_rng(self._seed))
        t2 = time.perf_counter()
        with torch.inference_mode():
            x = torch.as_tensor(sample[None], device=self.device)
            kp_local = self.model(x).keypoints[0].double().cpu().numpy()
        t3 = time.perf_counter()
        keypoints = norm.invert(kp_local)
        pose = self._pose(kp_local, norm)
        t4 = time.perf_counter()
        if not (np.isfinite(keypoints).all() and np.isfinite(pose.R).all()
                and np.isfinite(pose.t).all() and np.isfinite(pose.scale)):
            raise InputError("non-finite result (degenerate cloud)")
        timings = {"preprocess": prepared.prepare_ms, "decimate": 1e3 * (t2 - t1),
                   "network": 1e3 * (t3 - t2), "pose": 1e3 * (t4 - t3),
                   "total": prepared.prepare_ms + 1e3 * (t4 - t1)}
        return Estimate(keypoints, pose, len(local), timings, norm)

    def pose_for(self, estimate: Estimate) -> Pose:
        """The pose of an earlier estimate against the current reference (no new inference)."""
        return self._pose(estimate.normalization.apply(estimate.keypoints).astype(np.float64),
                          estimate.normalization)

    def _pose(self, kp_local: np.ndarray, norm) -> Pose:
        """Similarity Procrustes of the reference onto keypoints kp_local (K, 3), given in the
        cloud's normalised frame (well-conditioned whatever the input units), mapped to the
        input frame: keypoints = scale * kp_local + centre."""
        ref_local = (self.reference.astype(np.float64) if self._reference_is_object_frame
                     else (self.reference.astype(np.float64) - norm.centre) / norm.scale)
        fit = procrustes(torch.from_numpy(ref_local), torch.from_numpy(kp_local), with_scale=True)
        if self._reference_is_object_frame:
            scale = float(fit.s) * norm.scale
            t = norm.scale * fit.T.numpy() + norm.centre
        else:  # reference in the input frame (set_reference): undo its normalisation too
            scale = float(fit.s)
            t = norm.scale * fit.T.numpy() + norm.centre - scale * (fit.R.numpy() @ norm.centre)
        return Pose(fit.R.numpy(), t, scale, float(fit.residual))
