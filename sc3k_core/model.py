"""The keypoint model: per-cloud normalisation, optional canonicaliser, network, weighted means.

Everything the checkpoint was trained with lives here, so callers (trainer, estimator,
evaluation) hand in points in any frame and get keypoints back in that same frame.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from .canonical import (candidate_clouds, candidate_frames, icp_refine, nearest_candidate,
                        template_choice)
from .config import ModelConfig
from .network import FrameScorer, build_network


class ModelOutput(NamedTuple):
    keypoints: torch.Tensor  # (B, K, 3) in the input frame
    weights: torch.Tensor  # (B, K, N) softmax over the points
    net_points: torch.Tensor  # (B, N, 3) the cloud as the network saw it (normalised frame)
    net_keypoints: torch.Tensor  # (B, K, 3) keypoints in that frame
    frame_logits: torch.Tensor | None  # (B, 24) pca_learned: scores of the candidate frames
    frame_target: torch.Tensor | None  # (B,) index of the true canonical candidate (training)


class KeypointModel(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.network = build_network(cfg.arch, cfg.num_keypoints)
        # The canonicaliser's template is a buffer so it is saved with the weights.
        self.register_buffer("template", torch.zeros(cfg.template_points, 3))
        self.frame_head = FrameScorer() if cfg.canonicalizer == "pca_learned" else None

    @property
    def canonicalizes(self) -> bool:
        return self.cfg.canonicalizer != "none"

    def forward(self, points: torch.Tensor, jitter: torch.Tensor | None = None,
                true_rotation: torch.Tensor | None = None, teacher_forcing: bool = False
                ) -> ModelOutput:
        """points: (B, N, 3) any frame.
        jitter: optional (B, 3, 3) rotations applied in the canonical frame (training
        augmentation against small frame errors).
        true_rotation: (B, 3, 3) R with points = canonical @ R.T, when known (training on
        aligned data); gives the frame head its target, and with teacher_forcing the network
        is fed the true candidate frame instead of the predicted one."""
        centre = points.mean(1, keepdim=True)
        x = points - centre
        scale = x.norm(dim=2).amax(1).clamp_min(1e-9)[:, None, None]
        x = x / scale
        logits = target = None
        B = x.shape[0]
        if self.cfg.canonicalizer == "none":
            Q = torch.eye(3, device=x.device, dtype=x.dtype).expand(B, 3, 3)
        else:
            cands = candidate_frames(x)  # (B,24,3,3)
            if self.frame_head is not None:
                logits = self.frame_head(candidate_clouds(x, cands, 2 * self.cfg.score_points))
                choice = logits.argmax(1)
                if true_rotation is not None:
                    target = nearest_candidate(cands, true_rotation)
                    if teacher_forcing:
                        choice = target
            else:
                choice = template_choice(x, cands, self.template, self.cfg.score_points)
            Q = icp_refine(x, cands[torch.arange(B), choice], self.template,
                           2 * self.cfg.score_points, self.cfg.icp_iters)
        if jitter is not None:
            Q = Q @ jitter
        Q = Q.detach()
        xc = x @ Q
        weights = torch.softmax(self.network(xc), dim=2)  # (B,K,N)
        kc = weights @ xc
        keypoints = (kc @ Q.transpose(1, 2)) * scale + centre
        return ModelOutput(keypoints, weights, xc, kc, logits, target)
