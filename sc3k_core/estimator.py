"""KeypointEstimator: the one inference pipeline (node, evaluation, benchmark and demo use it).

(N, 3) points in any frame -> preprocess.model_input (finite filter, normalisation,
decimation) -> model -> keypoints in the input frame -> similarity Procrustes against the pose
reference. Many clouds (several objects of one camera frame) go through one batched forward.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from .device import resolve_device
from .geometry import procrustes
from .model_io import load_model
from .symmetry import AXIS_TURNS, DEFAULT_RATIO, turn_ratios
from .precision import PRECISIONS, PrecisionChoice, resolve_precision
from .preprocess import (DECIMATION_METHODS, InputError, ModelInput, Normalization,
                         PreparedCloud, model_input, prepare_cloud)

DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "sc3k_bathtub.safetensors"


class SettingsError(ValueError):
    """An estimator setting out of range; the message names it."""


@dataclass(frozen=True)
class EstimatorSettings:
    """What a caller may change at run time. Immutable: a change swaps the whole object, so a
    call that started with one settings object finishes with it (no lock needed)."""
    num_points: int = 0  # points fed to the network; 0 = the model's own
    decimation: str = "random_fps"  # one of preprocess.DECIMATION_METHODS
    min_points: int = 32  # fewer finite points: InputError
    seed: int = 0  # decimation rng seed: the same cloud always gives the same answer
    # Gravity prior: the up direction (3 numbers, any length) in the clouds' frame, or None
    # (unknown: the full SO(3) frame search). With it only the yaw is searched.
    up: tuple | None = None
    # "float32", or "bfloat16": the MLPs' matmuls in bfloat16 (float32 accumulation), several
    # times faster on CPUs with AMX / AVX-512 BF16; geometry stays float32 / float64. Where
    # bfloat16 is not native (AVX2-only CPUs) float32 runs instead (KeypointEstimator.precision
    # says so). docs/PERFORMANCE.md and RESULTS.md give its speed and its quality cost.
    precision: str = "float32"
    # pca_learned: the best this many of the 24 candidate frames are re-rated by their mean
    # score over interleaved 256-point subsets of all the points the network gets, not one
    # strided subset (canonical.rescored_logits; needs >= 512 points): fewer flips
    # on noisy, partial and resampled clouds for a few ms per object (docs/RESULTS.md,
    # Re-rating the best candidates). 0 = off (the pipeline of sessions 1-5).
    frame_rescore: int = 4

    def validate(self) -> "EstimatorSettings":
        if self.up is not None:
            up = np.asarray(self.up, np.float64)
            if up.shape != (3,) or not np.isfinite(up).all() or np.linalg.norm(up) < 1e-9:
                raise SettingsError("up must be 3 finite numbers, not all zero (or unset)")
        if self.precision not in PRECISIONS:
            raise SettingsError(f"precision must be one of {', '.join(PRECISIONS)}")
        if self.decimation not in DECIMATION_METHODS:
            raise SettingsError(f"decimation must be one of {', '.join(DECIMATION_METHODS)}")
        if self.num_points != 0 and not 16 <= self.num_points <= 65536:
            raise SettingsError("num_points must be 0 (model default) or in [16, 65536]")
        if not 0 <= self.frame_rescore <= 24:
            raise SettingsError("frame_rescore must be in [0, 24] (0 = off)")
        if self.min_points < 3:
            raise SettingsError("min_points must be >= 3")
        return self


class PoseReference(NamedTuple):
    """The keypoints whose pose is the identity.

    frame "object": the checkpoint's reference, in the normalised object frame (unit sphere);
    frame "input": keypoints taught from a cloud (set_reference), in the sensor frame."""
    keypoints: np.ndarray  # (K, 3) float64
    frame: str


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
    timings_ms: dict  # stage -> milliseconds (per batch for estimate_many)
    normalization: Normalization  # the cloud's centre and scale (pose_for reuses it)
    # Share of the frame scorer's probability on candidate frames within 90 degrees of the
    # published frame (1 = no discrete alternative is plausible); 1.0 without a scorer.
    confidence: float = 1.0
    frame: np.ndarray | None = None  # (3, 3) the canonical frame the pose stands on
    frame_probs: np.ndarray | None = None  # (C,) the scorer's probabilities of its candidates
    frame_candidates: np.ndarray | None = None  # (C, 3, 3) those candidate frames


def frame_confidence(probs: np.ndarray, candidates: np.ndarray, frame: np.ndarray) -> float:
    """The scorer's probability mass (probs (C,)) on candidates (C, 3, 3) within 90 degrees
    of frame (3, 3): angle <= 90 deg  <=>  trace(frame^T C_j) >= 1."""
    near = np.einsum("ij,cij->c", frame, candidates) >= 1.0 - 1e-6
    return float((probs * near).sum())


class KeypointEstimator:
    def __init__(self, model_path: str | Path | None = None, device: str = "auto",
                 settings: EstimatorSettings | None = None):
        self.model_path = Path(model_path) if model_path else DEFAULT_MODEL
        self.device = resolve_device(device)
        loaded = load_model(self.model_path, self.device)
        self.model, self.meta = loaded.model, loaded.meta
        self.checkpoint_reference = PoseReference(loaded.reference.astype(np.float64), "object")
        self.reference = self.checkpoint_reference
        self.settings = (settings or EstimatorSettings()).validate()

    def set_settings(self, settings: EstimatorSettings) -> EstimatorSettings:
        """Validate and swap in a whole settings object (one atomic assignment: a call that
        started with the old settings finishes with them)."""
        self.settings = settings.validate()
        return self.settings

    # --- settings and reference -------------------------------------------------------------
    def configure(self, **changes) -> EstimatorSettings:
        """Validate and apply setting changes (EstimatorSettings field names) at once."""
        try:
            new = dataclasses.replace(self.settings, **changes)
        except TypeError as exc:
            raise SettingsError(str(exc)) from None
        return self.set_settings(new)

    @property
    def precision(self) -> PrecisionChoice:
        """The precision the current settings ask for and the one that runs on this device
        (bfloat16 only where it is native: precision.resolve_precision)."""
        return resolve_precision(self.settings.precision, self.device)

    @property
    def num_points(self) -> int:
        return int(self.settings.num_points or self.model.cfg.num_points)

    @property
    def num_keypoints(self) -> int:
        return self.model.cfg.num_keypoints

    def set_reference(self, keypoints: np.ndarray) -> None:
        """Make these keypoints (K, 3), in the input frame, the pose reference (pose = I)."""
        kp = np.asarray(keypoints, np.float64)
        if kp.shape != (self.num_keypoints, 3) or not np.isfinite(kp).all():
            raise InputError(f"reference must be ({self.num_keypoints}, 3) finite")
        self.reference = PoseReference(kp, "input")

    def reset_reference(self) -> None:
        self.reference = self.checkpoint_reference

    # --- inference --------------------------------------------------------------------------
    def prepare(self, points: np.ndarray) -> PreparedCloud:
        """Finite filter, size check and normalisation of an (N, 3) cloud (any frame, any
        units). Raises InputError for a cloud that cannot be used. The node calls this on
        arrival, so rejections are counted exactly and the worker does not repeat the work."""
        return prepare_cloud(points, self.settings.min_points)

    def model_input(self, cloud: np.ndarray | PreparedCloud,
                    settings: EstimatorSettings | None = None) -> ModelInput:
        """The network's input for one cloud, exactly as this estimator builds it."""
        s = settings or self.settings
        prepared = cloud if isinstance(cloud, PreparedCloud) else prepare_cloud(cloud,
                                                                                 s.min_points)
        n = int(s.num_points or self.model.cfg.num_points)
        return model_input(prepared, n, s.decimation, np.random.default_rng(s.seed))

    def keypoints_batch(self, clouds: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
        """Model inputs (B, n, 3), each in its unit sphere -> keypoints (B, K, 3), same frames.
        up: optional (B, 3) or (3,) gravity direction in those frames."""
        return self._forward(clouds, up, self.settings)[0]

    # On a CPU a larger batch leaves the caches (the frame scorer's activations are 24
    # candidate clouds per object) and costs more per cloud than a loop over chunks of this
    # many points (measured: scorer 5 -> 15 ms per object at 10 objects in one batch).
    CHUNK_POINTS = 4096

    def _forward(self, clouds: np.ndarray, up: np.ndarray | None,
                 settings: EstimatorSettings):
        """Model inputs (B, n, 3) [+ up (B, 3) or (3,)] -> keypoints (B, K, 3) float64, the
        frame scorer's probabilities (B, C) and candidate frames (B, C, 3, 3) (both None for
        models without a scorer). One call; on a CPU the batch runs in chunks of CHUNK_POINTS
        points. settings: the caller's snapshot (precision, frame_rescore)."""
        # Set here, by the one thread that runs forwards, from the caller's settings snapshot
        # (a settings swap never changes them in the middle of a forward).
        self.model.set_compute_dtype(resolve_precision(settings.precision, self.device).dtype)
        self.model.set_frame_rescore(settings.frame_rescore)
        clouds = np.asarray(clouds, np.float32)
        ups = None if up is None else \
            np.broadcast_to(np.asarray(up, np.float32), (len(clouds), 3))
        step = len(clouds) if self.device.type != "cpu" else \
            max(1, self.CHUNK_POINTS // max(1, clouds.shape[1]))
        parts = [self._forward_chunk(clouds[i:i + step], None if ups is None else ups[i:i + step])
                 for i in range(0, len(clouds), step)]
        kp = np.concatenate([p[0] for p in parts])
        if parts[0][1] is None:
            return kp, None, None
        return kp, np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts])

    def _forward_chunk(self, clouds: np.ndarray, up: np.ndarray | None):
        """One batched forward of model inputs (b, n, 3) [+ up (b, 3)]: see _forward."""
        with torch.inference_mode():
            x = torch.as_tensor(clouds, device=self.device)
            up_t = None if up is None else torch.as_tensor(np.array(up, np.float32),
                                                           device=self.device)
            out = self.model(x, up=up_t)
            kp = out.keypoints.double().cpu().numpy()
            if out.frame_logits is None:
                return kp, None, None
            prob = torch.softmax(out.frame_logits.double(), 1).cpu().numpy()  # (b, C)
            return kp, prob, out.frame_candidates.double().cpu().numpy()  # (b, C, 3, 3)

    def __call__(self, points: np.ndarray | PreparedCloud) -> Estimate:
        """Keypoints and pose of one cloud: (N, 3) points or an already prepared cloud."""
        return self.estimate_many([points])[0]

    def estimate_many(self, clouds: list, up: np.ndarray | None = None,
                      skip_nonfinite: bool = False) -> list[Estimate | None]:
        """Keypoints and poses of several clouds ((N_i, 3) arrays or PreparedClouds, e.g. the
        objects of one camera frame) through one batched forward. Raises InputError if any
        cloud is unusable; callers that must skip bad clouds prepare them first. A cloud whose
        result is not finite raises InputError too, or with skip_nonfinite is None in the list.
        up: gravity direction, (3,) for all clouds or (B, 3) per cloud, in the clouds'
        frames; default: settings.up (None = unknown)."""
        s, reference = self.settings, self.reference
        if up is None and s.up is not None:
            up = np.asarray(s.up, np.float64)
        prepared = [c if isinstance(c, PreparedCloud) else prepare_cloud(c, s.min_points)
                    for c in clouds]
        t1 = time.perf_counter()
        inputs = [self.model_input(p, s) for p in prepared]
        t2 = time.perf_counter()
        kp_local, probs, cands = self._forward(np.stack([m.points for m in inputs]), up, s)
        t3 = time.perf_counter()
        # One batched Procrustes for every cloud, none on non-finite keypoints (the SVD raises
        # instead of answering).
        finite = [i for i, kp in enumerate(kp_local) if np.isfinite(kp).all()]
        poses = dict(zip(finite, self._poses(kp_local[finite], [
            prepared[i].normalization for i in finite], reference))) if finite else {}
        out = []
        for i, (p, kp) in enumerate(zip(prepared, kp_local)):
            keypoints = p.normalization.invert(kp)
            pose = poses.get(i)
            if pose is None or not (np.isfinite(keypoints).all() and np.isfinite(pose.R).all()
                                    and np.isfinite(pose.t).all() and np.isfinite(pose.scale)):
                if skip_nonfinite:
                    out.append(None)
                    continue
                raise InputError("non-finite result (degenerate cloud)")
            est = Estimate(keypoints, pose, len(p.points), {}, p.normalization)
            if probs is not None:
                frame = cands[i, int(probs[i].argmax())]
                est = est._replace(confidence=frame_confidence(probs[i], cands[i], frame),
                                   frame=frame, frame_probs=probs[i], frame_candidates=cands[i])
            out.append(est)
        t4 = time.perf_counter()
        timings = {"decimate": 1e3 * (t2 - t1), "network": 1e3 * (t3 - t2),
                   "pose": 1e3 * (t4 - t3)}
        return [None if e is None else e._replace(timings_ms=dict(
            timings, preprocess=p.prepare_ms, total=p.prepare_ms + 1e3 * (t4 - t1)))
            for e, p in zip(out, prepared)]

    def object_pose(self, estimate: Estimate) -> Pose:
        """The pose of an estimate against the checkpoint's reference (the object's own frame,
        whatever reference the caller taught): what tracking and symmetry axes work in."""
        if self.reference.frame == "object":
            return estimate.pose
        return self.poses_for([estimate], self.checkpoint_reference)[0]

    def turned(self, estimate: Estimate, turn: np.ndarray) -> Estimate:
        """The estimate turned by `turn` (3, 3), a rotation in the object's frame, about the
        object's origin: the keypoints move on the object and the pose becomes R @ turn. This
        is the other hypothesis of a discrete frame error (tracking.py)."""
        obj = self.object_pose(estimate)
        M = obj.R @ turn @ obj.R.T
        keypoints = (estimate.keypoints - obj.t) @ M.T + obj.t
        moved = estimate._replace(keypoints=keypoints)
        moved = moved._replace(pose=self.pose_for(moved))
        if estimate.frame is None:
            return moved
        # The scorer's belief in the turned frame, not in the one it chose.
        frame = estimate.frame @ turn
        return moved._replace(frame=frame, confidence=frame_confidence(
            estimate.frame_probs, estimate.frame_candidates, frame))

    def symmetry_axes(self, estimate: Estimate, cloud: PreparedCloud,
                      ratio: float = DEFAULT_RATIO, max_points: int = 512) -> np.ndarray:
        """The observed cloud's near-symmetries: unit axes (M, 3), 0 <= M <= 3, in the input
        frame, of the 180-degree turns about the object's own axes (through the cloud's
        centroid) under which the cloud looks the same at its own sampling resolution
        (symmetry.py's half-vs-half Chamfer test). About such an axis the frame, and so the
        pose, is ambiguous: a pick task may treat the two poses as one.
        cloud: the PreparedCloud the estimate was made from."""
        pts = cloud.points
        if len(pts) > max_points:  # a fixed, evenly strided subset: deterministic and cheap
            pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(np.int64)]
        if len(pts) < 8:
            return np.zeros((0, 3))
        R = self.object_pose(estimate).R
        try:
            ratios = turn_ratios(pts.astype(np.float64) @ R, AXIS_TURNS,
                                 np.random.default_rng(self.settings.seed))
        except ValueError:  # every point duplicated: no evidence either way
            return np.zeros((0, 3))
        return R[:, ratios <= ratio].T.copy()

    def pose_for(self, estimate: Estimate) -> Pose:
        """The pose of an earlier estimate against the current reference (no new inference)."""
        return self.poses_for([estimate])[0]

    def poses_for(self, estimates: list, reference: PoseReference | None = None
                  ) -> list[Pose]:
        """pose_for of several estimates, in one batched fit, against `reference` (default:
        the current one)."""
        norms = [e.normalization for e in estimates]
        local = np.stack([n.apply(e.keypoints).astype(np.float64)
                          for n, e in zip(norms, estimates)])
        return self._poses(local, norms, reference or self.reference)

    @staticmethod
    def _poses(kp_local: np.ndarray, norms: list, reference: PoseReference) -> list[Pose]:
        """Similarity Procrustes of the reference onto each cloud's keypoints, kp_local
        (B, K, 3) given in the clouds' normalised frames (well-conditioned whatever the input
        units; norms: their B Normalizations), mapped to the input frames: keypoints =
        scale * kp_local + centre. One batched fit (the same numbers as B single fits)."""
        in_object_frame = reference.frame == "object"
        if in_object_frame:
            ref_local = np.repeat(reference.keypoints[None], len(kp_local), 0)
        else:
            ref_local = np.stack([(reference.keypoints - n.centre) / n.scale for n in norms])
        fit = procrustes(torch.from_numpy(np.ascontiguousarray(ref_local, np.float64)),
                         torch.from_numpy(np.ascontiguousarray(kp_local, np.float64)),
                         with_scale=True)
        R, T, s, residual = (v.numpy() for v in fit)
        poses = []
        for i, norm in enumerate(norms):
            if in_object_frame:
                scale = float(s[i]) * norm.scale
                t = norm.scale * T[i] + norm.centre
            else:  # reference in the input frame: undo its normalisation too
                scale = float(s[i])
                t = norm.scale * T[i] + norm.centre - scale * (R[i] @ norm.centre)
            poses.append(Pose(R[i].copy(), t, scale, float(residual[i])))
        return poses
