"""The keypoint model: per-cloud normalisation, a canonicaliser, network, weighted means.

Everything the checkpoint was trained with lives here, so callers (trainer, estimator,
evaluation) hand in points in any frame and get keypoints back in that same frame.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from sc3k_core.config import ModelConfig
from sc3k_core.inference.canonical import (Canonicalizer, LearnedCanonicalizer, NoCanonicalizer,
                                           TemplateCanonicalizer)
from sc3k_core.inference.frame_grid import GridCanonicalizer
from sc3k_core.inference.network import build_network, reduced_precision


# The canonicaliser's state (its `template` buffer, pca_learned's `frame_head.*`) is saved
# under these top-level names, as it was before the canonicaliser became its own module: the
# bundled and all earlier checkpoints load unchanged.
_CANON = "canonicalizer."


CANONICALIZER_TYPES = {c.name: c for c in (NoCanonicalizer, TemplateCanonicalizer,
                                           LearnedCanonicalizer, GridCanonicalizer)}


def build_canonicalizer(cfg: ModelConfig) -> Canonicalizer:
    """The canonicaliser named by cfg.canonicalizer (config.CANONICALIZERS)."""
    if cfg.canonicalizer not in CANONICALIZER_TYPES:
        raise ValueError(f"unknown canonicalizer '{cfg.canonicalizer}' "
                         f"(use one of {sorted(CANONICALIZER_TYPES)})")
    return CANONICALIZER_TYPES[cfg.canonicalizer](cfg)


class InferenceOptions(NamedTuple):
    """How an inference forward runs; never saved, never a model attribute (the estimator
    passes its settings' snapshot with each call)."""

    compute_dtype: torch.dtype | None = None  # the MLPs' matmuls (network.reduced_precision)
    frame_rescore: int = 0  # candidate frames re-rated over every point (0 = off)


class ModelOutput(NamedTuple):
    keypoints: torch.Tensor  # (B, K, 3) in the input frame
    weights: torch.Tensor  # (B, K, N) softmax over the points
    net_points: torch.Tensor  # (B, N, 3) the cloud as the network saw it (normalised frame)
    net_keypoints: torch.Tensor  # (B, K, 3) keypoints in that frame
    frame_logits: torch.Tensor | None  # (B, 24) pca_learned: scores of the candidate frames
    frame_target: torch.Tensor | None  # (B,) index of the true canonical candidate (training)
    frame_candidates: torch.Tensor | None = None  # (B, C, 3, 3) the frames the logits score
    frame_proposal: object = None  # grid_learned: frame_grid.Proposal (the training losses')
    proposal_mass: torch.Tensor | None = None  # (B,) grid_learned: the proposal's sureness
    rotation: torch.Tensor | None = None  # (B, 3, 3) Q: net_points = normalised input @ Q
    # (B, 4) grid_learned: the proposal's mass near the chosen frame turned by TURNS[m]
    proposal_turn_mass: torch.Tensor | None = None


def _flatten_canonicalizer_keys(module, state_dict, prefix, local_metadata) -> None:
    """state_dict post-hook: 'canonicalizer.template' -> 'template' (checkpoint layout)."""
    for key in [k for k in state_dict if k.startswith(prefix + _CANON)]:
        state_dict[prefix + key[len(prefix + _CANON):]] = state_dict.pop(key)


def _nest_canonicalizer_keys(module, state_dict, prefix, *_) -> None:
    """load_state_dict pre-hook: the inverse of _flatten_canonicalizer_keys."""
    own = {prefix + name for name in module.canonicalizer.state_dict()}
    for key in [k for k in state_dict if k in own]:
        state_dict[prefix + _CANON + key[len(prefix):]] = state_dict.pop(key)


class KeypointModel(nn.Module):
    """The keypoint network behind a canonicaliser (see the module docstring)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        # Built in this order (network, then canonicaliser) so a seed gives the same weights.
        self.network = build_network(cfg.arch, cfg.num_keypoints)
        self.canonicalizer = build_canonicalizer(cfg)
        self.register_state_dict_post_hook(_flatten_canonicalizer_keys)
        self.register_load_state_dict_pre_hook(_nest_canonicalizer_keys)

    @property
    def canonicalizes(self) -> bool:
        return self.cfg.canonicalizer != "none"

    @property
    def knows_up(self) -> bool:
        """Whether the canonical frame has a known up (a gravity prior can be used)."""
        return self.cfg.up_sign != 0

    def forward(self, points: torch.Tensor, jitter: torch.Tensor | None = None,
                true_rotation: torch.Tensor | None = None, teacher_forcing: bool = False,
                up: torch.Tensor | None = None, options: InferenceOptions = InferenceOptions()
                ) -> ModelOutput:
        """points: (B, N, 3) any frame.
        jitter: optional (B, 3, 3) rotations applied in the canonical frame (training
        augmentation against small frame errors).
        true_rotation: (B, 3, 3) R with points = canonical @ R.T, when known (training on
        aligned data); gives the frame head its target, and with teacher_forcing the network
        is fed the true candidate frame instead of the predicted one.
        up: optional (B, 3) gravity direction ("up") in the input frame: the canonicaliser then
        searches the yaw only (canonical.upright_frames), with the canonical up (cfg.up_axis,
        signed by cfg.up_sign) along it; ignored when the frame has no known up (up_sign 0).
        options: inference precision and frame re-rating (the estimator's settings).

        The model centres and scales each cloud itself (even when the caller already did) and
        maps the keypoints back: that keeps ``keypoints`` in the input frame, where the
        training views' mutual losses compare them."""
        if up is not None:
            # the canonicalisers put column up_axis along the up they are given: for a frame
            # whose up is -axis that is gravity reversed
            up = None if self.cfg.up_sign == 0 else up * float(self.cfg.up_sign)
        centre = points.mean(1, keepdim=True)
        x = points - centre
        scale = x.norm(dim=2).amax(1).clamp_min(1e-9)[:, None, None]
        x = x / scale
        frame = self.canonicalizer(x, true_rotation, teacher_forcing, up,
                                   options.compute_dtype, options.frame_rescore)
        Q = frame.rotation
        if jitter is not None:
            Q = Q @ jitter
        Q = Q.detach()
        xc = x @ Q
        with reduced_precision(xc, options.compute_dtype):
            logits = self.network(xc)
        weights = torch.softmax(logits.float(), dim=2)  # (B,K,N)
        kc = weights @ xc
        keypoints = (kc @ Q.transpose(1, 2)) * scale + centre
        return ModelOutput(keypoints, weights, xc, kc, frame.logits, frame.target,
                           frame.candidates, getattr(frame, "proposal", None),
                           getattr(frame, "proposal_mass", None), Q,
                           getattr(frame, "proposal_turn_mass", None))
