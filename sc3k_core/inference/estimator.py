"""KeypointEstimator: the one inference pipeline (node, evaluation, benchmark and demo use it).

PreparedCloud (preprocess.prepare_cloud: finite filter, size check, normalisation) ->
decimation (preprocess.model_input) -> model (canonicaliser, network, weighted means) ->
keypoints in the input frame -> pose (pose.fit_poses against the reference). Many clouds
(several objects of one camera frame) go through one batched forward.

The estimator is inference only: it is built from a loaded model (`from_checkpoint` reads
one), its settings arrive with every forward as arguments (model.InferenceOptions), never as
model attributes, and poses, references and the hypotheses tracking weighs are pose.py's.
"""
from __future__ import annotations

from pathlib import Path
import time
from typing import NamedTuple

import numpy as np
import torch

from msg_tools.rotation import nearest_rotations
from sc3k_core.device import resolve_device
from sc3k_core.inference.model import InferenceOptions, KeypointModel
from sc3k_core.inference.model_io import load_model
from sc3k_core.inference.pose import (fit_poses, frame_confidence, frame_confidences, Pose,
                                      PoseFitter)
from sc3k_core.inference.precision import PrecisionChoice, resolve_precision
from sc3k_core.inference.settings import EstimatorSettings
from sc3k_core.inference.trust import Calibration, Signals, TrustGate
from sc3k_core.preprocess import (InputError, model_input, ModelInput, Normalization,
                                  prepare_cloud, PreparedCloud, strided_indices)
from sc3k_core.symmetry import AXIS_TURNS, DEFAULT_RATIO, turn_ratios
from sc3k_core.turns import (DeclaredSymmetry, group_indices, group_key, TURNS,
                             upright_turns)


DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "sc3k_bathtub.safetensors"
# Why a gravity prior is not used with some models (their config's model.up_sign 0)
UP_UNKNOWN = ("the model's frame has no known up (trained on unaligned clouds whose up could "
              "not be read; its checkpoint's canonical_up says why)")


class Estimate(NamedTuple):
    keypoints: np.ndarray  # (K, 3) float64, input frame, keypoint order fixed by the model
    pose: Pose
    num_input_points: int  # finite points before decimation
    timings_ms: dict  # stage -> milliseconds (per batch for estimate_many)
    normalization: Normalization  # the cloud's centre and radius (the residual's unit)
    # Share of the frame scorer's probability on candidate frames within 90 degrees of the
    # published frame (1 = no discrete alternative is plausible); 1.0 without a scorer.
    confidence: float = 1.0
    frame: np.ndarray | None = None  # (3, 3) the canonical frame the pose stands on
    frame_probs: np.ndarray | None = None  # (C,) the scorer's probabilities of its candidates
    frame_candidates: np.ndarray | None = None  # (C, 3, 3) those candidate frames
    # grid_learned: the proposal's probability near the chosen frame (1.0 for the others)
    proposal_mass: float = 1.0
    # The canonical frame Q the pose's rotation stands on (pose.py, "frame" poses); None for
    # keypoint-based poses
    rotation: np.ndarray | None = None
    # Calibrated probability that the pose is within 10 degrees of the truth, modulo the
    # object's symmetry and the promise's turns (trust.TrustGate, from the checkpoint);
    # without a calibration, the frame scorer's probability of the pose's class under those
    # turns. The node's min_pose_confidence gate reads it.
    pose_confidence: float = 1.0
    # (4,) the probability of the pose turned by turns.TURNS[m] (m = 0: the pose itself): the
    # frame scorer's, or along a stream the tracker's (tracking.TrackDecision.turn_probs);
    # [1, 0, 0, 0] without a scorer. A declared turn's entry is its alternative's probability.
    turn_probs: np.ndarray | None = None
    # (4,) grid_learned: the proposal's mass within 45 degrees of the pose turned by TURNS[m]
    # (frame_grid.CLASS_MASS_DEG); None for the other frame families
    proposal_turn_mass: np.ndarray | None = None
    # Whether a gravity prior stood the frame upright (only the yaw searched): its promise
    # then keeps only the declared turn about up (KeypointEstimator.turns_for)
    upright: bool = False


class _Forward(NamedTuple):
    """The model's answer for B inputs: keypoints in their normalised frames and, for a model
    with a frame scorer, its candidate frames and their probabilities."""

    keypoints: np.ndarray  # (B, K, 3) float64
    probs: np.ndarray | None  # (B, C)
    candidates: np.ndarray | None  # (B, C, 3, 3)
    mass: np.ndarray | None = None  # (B,) grid_learned proposal mass
    rotations: np.ndarray | None = None  # (B, 3, 3) the canonical frames Q
    turn_mass: np.ndarray | None = None  # (B, 4) grid_learned proposal mass per turn


class KeypointEstimator:
    # On a CPU a many-object batch runs in chunks of at most this many points. In float32
    # the per-point layers already work in blocks that stay in the caches
    # (network.mlp_max_blocked), so a larger batch only saves per-call work; bfloat16 has no
    # blocked path, and there smaller chunks measured best (docs/PERFORMANCE.md, "What was
    # tried, kept or dropped": chunked batches).
    CHUNK_POINTS = 32768
    CHUNK_POINTS_BFLOAT16 = 4096

    def __init__(self, model: KeypointModel, reference: np.ndarray,
                 settings: EstimatorSettings | None = None, meta: dict | None = None,
                 model_path: Path | None = None):
        """model: in eval mode, on its device; reference: (K, 3) the checkpoint's pose
        reference keypoints (normalised object frame)."""
        self.model, self.meta, self.model_path = model, dict(meta or {}), model_path
        self.device = next(model.parameters()).device
        self.gate = TrustGate.from_meta(self.meta.get("trust"))
        self.symmetry = DeclaredSymmetry.from_meta(self.meta.get("symmetry"))
        self.poses = PoseFitter(reference, self.pose_confidences)
        self.settings = settings or EstimatorSettings()

    # --- the promise ----------------------------------------------------------------------
    # Every method that reads settings takes a snapshot (EstimatorSettings) and falls back
    # to self.settings: a caller such as the node passes the one snapshot a message runs on.
    def turns_for(self, settings: EstimatorSettings | None = None,
                  up_prior: bool | None = None) -> tuple:
        """The turns the published pose's promise is modulo: the settings' override (kept as
        given), else the checkpoint's declaration (declared_turns) for frames that a gravity
        prior stands upright or not (up_prior: whether the clouds have one; None: the
        settings' `up` says)."""
        s = settings or self.settings
        if s.symmetric_turns is not None:
            return s.symmetric_turns
        return self.declared_turns(self._up_prior_used(s, up_prior) and self.prior_stands_upright)

    def declared_turns(self, upright: bool = False) -> tuple:
        """The checkpoint's declaration (none for a checkpoint without one); for upright
        frames only the turns about the frame's up it implies (turns.upright_turns): the
        prior's frames all stand the canonical up along gravity (only the yaw is searched),
        so a turn about a horizontal axis, which would stand the object on its head, is no
        alternative."""
        declared = self.symmetry.turns if self.symmetry is not None else ()
        return upright_turns(declared, self.model.cfg.up_axis) if upright else declared

    @property
    def prior_stands_upright(self) -> bool:
        """Whether a gravity prior stands this model's frames upright: its frame has a known
        up and comes from a frame search (a model without a canonicaliser ignores it)."""
        return self.model.knows_up and self.model.canonicalizes

    def _up_prior_used(self, settings: EstimatorSettings, up_prior: bool | None) -> bool:
        """Whether the clouds have a gravity prior (up_prior; None: the settings' `up` says)
        that this model uses (its frame has a known up)."""
        with_up = settings.up is not None if up_prior is None else bool(up_prior)
        return with_up and self.model.knows_up

    def calibration_for(self, settings: EstimatorSettings | None = None,
                        up_prior: bool | None = None) -> Calibration | None:
        """The trust calibration of the promise in effect (None: the checkpoint has none for
        these turns); up_prior as in turns_for."""
        key = group_key(self.turns_for(settings, up_prior))
        return None if self.gate is None else self.gate.for_group(key)

    def threshold_for(self, settings: EstimatorSettings | None = None,
                      up_prior: bool | None = None) -> float:
        """The min_pose_confidence fitted with the calibration in effect (the lowest meeting
        the checkpoint's risk on every deployment condition of its val split, those with a
        gravity prior apart: trust.Calibration); 0.0 (publish every pose) without a
        calibration. up_prior: whether the clouds have the gravity prior (None: the
        settings' `up` says); a model whose frame has no known up never uses one."""
        s = settings or self.settings
        calibration = self.calibration_for(s, up_prior)
        if calibration is None:
            return 0.0
        return calibration.threshold_given(self._up_prior_used(s, up_prior))

    @property
    def symmetric_turns(self) -> tuple:
        return self.turns_for()

    @property
    def calibration(self) -> Calibration | None:
        return self.calibration_for()

    @property
    def calibrated_threshold(self) -> float:
        return self.threshold_for()

    def pose_confidences(self, estimates: list, settings: EstimatorSettings | None = None,
                         up_prior: bool | None = None) -> np.ndarray:
        """The estimates' calibrated pose confidences (Estimate.pose_confidence) -> (B,), in
        one evaluation of the trust model (a call's numpy overhead on three scalars is most of
        its cost); without a calibration, the frame scorer's probability of each estimate's
        class under the promise's turns (the pose and its declared alternatives). up_prior
        as in turns_for; None: whether the estimates' frames were stood upright by one
        (Estimate.upright), so a turned copy of an estimate reads the promise it was made
        under whatever the settings say."""
        if up_prior is None and estimates:
            up_prior = any(e.upright for e in estimates)
        signals, turns = Signals.of(estimates), self.turns_for(settings, up_prior)
        calibration = self.calibration_for(settings, up_prior)
        if calibration is None:
            return signals.turn_probs[:, list(group_indices(turns))].sum(1)
        return calibration.model.of(signals, turns)

    @classmethod
    def from_checkpoint(cls, path: str | Path | None = None, device: str = "auto",
                        settings: EstimatorSettings | None = None) -> "KeypointEstimator":
        """The estimator of a checkpoint (default: the bundled model) on device (auto, cpu,
        cuda, cuda:N). CheckpointError / DeviceError with one clear line."""
        path = Path(path) if path else DEFAULT_MODEL
        loaded = load_model(path, resolve_device(device))
        return cls(loaded.model, loaded.reference, settings, loaded.meta, path)

    # --- settings -----------------------------------------------------------------------------
    def set_settings(self, settings: EstimatorSettings) -> EstimatorSettings:
        """Swap in a whole (already checked) settings object: one assignment, so a call that
        started with the old settings finishes with them."""
        self.settings = settings
        return settings

    def configure(self, **changes) -> EstimatorSettings:
        """Apply setting changes (EstimatorSettings field names) at once; SettingsError."""
        return self.set_settings(self.settings.replace(**changes))

    def precision_for(self, settings: EstimatorSettings | None = None) -> PrecisionChoice:
        """The precision the settings ask for and the one that runs on this device (bfloat16
        only where it is native: precision.resolve_precision)."""
        return resolve_precision((settings or self.settings).precision, self.device)

    def points_for(self, settings: EstimatorSettings | None = None) -> int:
        """Points fed to the network per cloud under these settings."""
        return int((settings or self.settings).num_points or self.model.cfg.num_points)

    @property
    def precision(self) -> PrecisionChoice:
        return self.precision_for()

    @property
    def num_points(self) -> int:
        return self.points_for()

    @property
    def num_keypoints(self) -> int:
        return self.model.cfg.num_keypoints

    # --- inference ----------------------------------------------------------------------------
    def prepare(self, points: np.ndarray) -> PreparedCloud:
        """Finite filter, size check and normalisation of an (N, 3) cloud (any frame, any
        units). Raises InputError for a cloud that cannot be used."""
        return prepare_cloud(points, self.settings.min_points)

    def model_input(self, cloud: PreparedCloud, settings: EstimatorSettings | None = None
                    ) -> ModelInput:
        """The network's input for one prepared cloud, exactly as this estimator builds it."""
        s = settings or self.settings
        n = int(s.num_points or self.model.cfg.num_points)
        return model_input(cloud, n, s.decimation, np.random.default_rng(s.seed))

    def __call__(self, points: np.ndarray) -> Estimate:
        """Keypoints and pose of one raw (N, 3) cloud."""
        return self.estimate_many([self.prepare(points)])[0]

    def estimate_many(self, clouds: list[PreparedCloud], up: np.ndarray | None = None,
                      skip_nonfinite: bool = False, settings: EstimatorSettings | None = None
                      ) -> list[Estimate | None]:
        """Keypoints and poses of several prepared clouds (e.g. the objects of one camera
        frame) through one batched forward. A cloud whose result is not finite raises
        InputError, or with skip_nonfinite is None in the list. up: gravity direction, (3,)
        for all clouds or (B, 3) per cloud, in the clouds' frames; default: settings.up
        (None = unknown; not used by a model whose frame has no known up). settings: the
        snapshot to run on (default: self.settings)."""
        s, reference = settings or self.settings, self.poses.reference
        if up is None and s.up is not None:
            up = np.asarray(s.up, np.float64)
        t1 = time.perf_counter()
        inputs = [self.model_input(c, s) for c in clouds]
        t2 = time.perf_counter()
        out = self._forward(np.stack([m.points for m in inputs]), up, s)
        t3 = time.perf_counter()
        keypoints = np.stack([c.normalization.invert(kp) for c, kp in zip(clouds, out.keypoints)])
        frames = out.rotations if s.pose_rotation == "frame" and self.model.canonicalizes \
            else None
        # One batched pose fit, none on non-finite keypoints (the SVD raises instead).
        finite = [i for i, kp in enumerate(keypoints) if np.isfinite(kp).all()
                  and (frames is None or np.isfinite(frames[i]).all())]
        poses = dict(zip(finite, fit_poses(keypoints[finite], [
            clouds[i].normalization.scale for i in finite], reference,
            None if frames is None else frames[finite]))) if finite else {}
        estimates = [self._estimate(i, c, keypoints[i], poses.get(i), out, skip_nonfinite)
                     for i, c in enumerate(clouds)]
        if frames is not None:
            estimates = [None if e is None else e._replace(rotation=frames[i].copy())
                         for i, e in enumerate(estimates)]
        upright = up is not None and self.prior_stands_upright
        scored = [i for i, e in enumerate(estimates) if e is not None]
        estimates = [e if e is None else e._replace(upright=upright) for e in estimates]
        confidences = self.pose_confidences([estimates[i] for i in scored], s, up is not None)
        for i, c in zip(scored, confidences):
            estimates[i] = estimates[i]._replace(pose_confidence=float(c))
        t4 = time.perf_counter()
        timings = {"decimate": 1e3 * (t2 - t1), "network": 1e3 * (t3 - t2),
                   "pose": 1e3 * (t4 - t3)}
        return [None if e is None else e._replace(timings_ms=dict(
            timings, preprocess=c.prepare_ms, total=c.prepare_ms + 1e3 * (t4 - t1)))
            for e, c in zip(estimates, clouds)]

    @staticmethod
    def _estimate(i: int, cloud: PreparedCloud, keypoints: np.ndarray, pose: Pose | None,
                  out: _Forward, skip_nonfinite: bool) -> Estimate | None:
        """Cloud i's Estimate from the batch's answers; None / InputError when not finite."""
        if pose is None or not (np.isfinite(pose.R).all() and np.isfinite(pose.t).all()
                                and np.isfinite(pose.scale)):
            if skip_nonfinite:
                return None
            raise InputError("non-finite result (degenerate cloud)")
        est = Estimate(keypoints, pose, len(cloud.points), {}, cloud.normalization,
                       turn_probs=np.eye(4)[0])
        if out.probs is None:
            return est
        frame = out.candidates[i, int(out.probs[i].argmax())]
        return est._replace(confidence=frame_confidence(out.probs[i], out.candidates[i], frame),
                            frame=frame, frame_probs=out.probs[i],
                            frame_candidates=out.candidates[i],
                            proposal_mass=1.0 if out.mass is None else float(out.mass[i]),
                            turn_probs=frame_confidences(out.probs[i], out.candidates[i],
                                                         frame @ TURNS),
                            proposal_turn_mass=None if out.turn_mass is None
                            else out.turn_mass[i].copy())

    def _forward(self, clouds: np.ndarray, up: np.ndarray | None,
                 settings: EstimatorSettings) -> _Forward:
        """Model inputs (B, n, 3) [+ up (B, 3) or (3,)] -> _Forward. One call; on a CPU the
        batch runs in chunks of CHUNK_POINTS points. settings: the caller's snapshot."""
        options = InferenceOptions(resolve_precision(settings.precision, self.device).dtype,
                                   settings.frame_rescore)
        clouds = np.asarray(clouds, np.float32)
        ups = None if up is None else \
            np.broadcast_to(np.asarray(up, np.float32), (len(clouds), 3))
        chunk = self.CHUNK_POINTS_BFLOAT16 if options.compute_dtype == torch.bfloat16 \
            else self.CHUNK_POINTS
        step = len(clouds) if self.device.type != "cpu" else \
            max(1, chunk // max(1, clouds.shape[1]))
        parts = [self._forward_chunk(clouds[i:i + step],
                                     None if ups is None else ups[i:i + step], options)
                 for i in range(0, len(clouds), step)]
        kp = np.concatenate([p.keypoints for p in parts])
        rotations = np.concatenate([p.rotations for p in parts])
        if parts[0].probs is None:
            return _Forward(kp, None, None, None, rotations)
        mass = None if parts[0].mass is None else np.concatenate([p.mass for p in parts])
        turn_mass = None if parts[0].turn_mass is None else \
            np.concatenate([p.turn_mass for p in parts])
        return _Forward(kp, np.concatenate([p.probs for p in parts]),
                        np.concatenate([p.candidates for p in parts]), mass, rotations,
                        turn_mass)

    def _forward_chunk(self, clouds: np.ndarray, up: np.ndarray | None,
                       options: InferenceOptions) -> _Forward:
        """One batched forward of model inputs (b, n, 3) [+ up (b, 3)]."""
        with torch.inference_mode():
            x = torch.as_tensor(clouds, device=self.device)
            up_t = None if up is None else torch.as_tensor(np.array(up, np.float32),
                                                           device=self.device)
            out = self.model(x, up=up_t, options=options)
            kp = out.keypoints.double().cpu().numpy()
            # float32 frames are orthonormal only to ~1e-7, which a pose composed of two of
            # them would carry
            Q = nearest_rotations(out.rotation.double().cpu().numpy())
            if out.frame_logits is None:
                return _Forward(kp, None, None, None, Q)
            prob = torch.softmax(out.frame_logits.double(), 1).cpu().numpy()  # (b, C)
            mass = None if out.proposal_mass is None else \
                out.proposal_mass.double().cpu().numpy()
            turn_mass = None if out.proposal_turn_mass is None else \
                out.proposal_turn_mass.double().cpu().numpy()
            return _Forward(kp, prob, out.frame_candidates.double().cpu().numpy(), mass, Q,
                            turn_mass)

    # --- what the observed cloud says about the pose -----------------------------------------
    def symmetry_axes(self, estimate: Estimate, cloud: PreparedCloud,
                      ratio: float = DEFAULT_RATIO, max_points: int = 512,
                      settings: EstimatorSettings | None = None) -> np.ndarray:
        """The observed cloud's near-symmetries: unit axes (M, 3), 0 <= M <= 3, in the input
        frame, of the 180-degree turns about the object's own axes (through the cloud's
        centroid) under which the cloud looks the same at its own sampling resolution
        (symmetry.py's half-vs-half Chamfer test). About such an axis the frame, and so the
        pose, is ambiguous: a pick task may treat the two poses as one.
        cloud: the PreparedCloud the estimate was made from."""
        pts = cloud.points[strided_indices(len(cloud.points), max_points)]  # fixed, cheap
        if len(pts) < 8:
            return np.zeros((0, 3))
        R = self.poses.object_pose(estimate).R
        try:
            ratios = turn_ratios(pts.astype(np.float64) @ R, AXIS_TURNS,
                                 np.random.default_rng((settings or self.settings).seed))
        except ValueError:  # every point duplicated: no evidence either way
            return np.zeros((0, 3))
        return R[:, ratios <= ratio].T.copy()
