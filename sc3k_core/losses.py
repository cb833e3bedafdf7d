"""SC3K's losses (paper eq. 1-8), as written in the paper rather than its reference code.

All functions are batched: keypoints kp (B, K, 3), clouds pc (B, N, 3), rotations (B, 3, 3),
and return a scalar (mean over the batch) unless stated.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from .config import LossConfig
from .geometry import chordal_pose_angle, procrustes


def _pairwise(kp: torch.Tensor) -> torch.Tensor:
    """(B, K, 3) -> (B, K, K) distances with +inf on the diagonal."""
    diff = kp[:, :, None] - kp[:, None]
    d = ((diff ** 2).sum(-1) + 1e-12).sqrt()
    eye = torch.eye(kp.shape[1], dtype=torch.bool, device=kp.device)
    return d.masked_fill(eye, float("inf"))


def separation_loss(kp: torch.Tensor, min_distance: float = 0.01) -> torch.Tensor:
    """Eq. 1: 1 / max(mean nearest-neighbour distance between keypoints, min_distance)."""
    mean_nn = _pairwise(kp).min(2).values.mean(1)
    return (1.0 / mean_nn.clamp_min(min_distance)).mean()


def shape_loss(kp: torch.Tensor, pc: torch.Tensor) -> torch.Tensor:
    """Eq. 2: mean distance from each keypoint to its nearest cloud point (keypoint -> cloud,
    the paper's direction; the reference code swaps the arguments)."""
    d2 = ((kp[:, :, None] - pc[:, None]) ** 2).sum(-1)  # (B,K,N)
    return (d2.min(2).values + 1e-12).sqrt().mean()


def volume_loss(kp: torch.Tensor, pc: torch.Tensor) -> torch.Tensor:
    """Eq. 3: smooth-L1 between the bounding-box extents of keypoints and cloud."""
    ext_kp = kp.amax(1) - kp.amin(1)
    ext_pc = pc.amax(1) - pc.amin(1)
    return F.smooth_l1_loss(ext_kp, ext_pc)


def overlap_loss(kp: torch.Tensor, tau: float = 0.05) -> torch.Tensor:
    """Eq. 4-5, differentiable: the hinge relu(tau - d_ij) / tau summed over all ordered pairs
    of distinct keypoints closer than tau, divided by K^2 as in the paper, averaged over the
    batch. (The reference code counts a boolean, which has no gradient; an earlier version of
    ours divided by K, weighing the term K times more than the paper: docs/RESULTS.md.)"""
    d = _pairwise(kp)
    K = kp.shape[1]
    return (torch.relu(tau - d) / tau).sum((1, 2)).mean() / (K * K)


def consistency_loss(kp_a: torch.Tensor, kp_b: torch.Tensor, R_a: torch.Tensor,
                     R_b: torch.Tensor) -> torch.Tensor:
    """Eq. 6: mean squared distance between R_a^-1 k^a_i and R_b^-1 k^b_i (row vectors:
    x @ R undoes x @ R.T)."""
    return ((kp_a @ R_a - kp_b @ R_b) ** 2).sum(-1).mean()


def pose_loss(kp_a: torch.Tensor, kp_b: torch.Tensor, R_a: torch.Tensor,
              R_b: torch.Tensor) -> torch.Tensor:
    """Eq. 7-8: chordal-geodesic angle between the Procrustes estimate of R_ab (k^a -> k^b) and
    the true R_ab = R_b R_a^T, averaged per sample (the reference code sums over the batch)."""
    R_est = procrustes(kp_a, kp_b).R
    return chordal_pose_angle(R_est, R_b @ R_a.transpose(1, 2)).mean()


class LossTerms(NamedTuple):
    total: torch.Tensor
    terms: dict  # name -> scalar tensor (unweighted)


def individual_terms(kp: torch.Tensor, pc: torch.Tensor, cfg: LossConfig) -> dict:
    return {"sep": separation_loss(kp, cfg.min_separation), "shape": shape_loss(kp, pc),
            "vol": volume_loss(kp, pc), "ovr": overlap_loss(kp, cfg.tau_overlap)}


def sc3k_loss(net_kp_a, net_pc_a, net_kp_b, net_pc_b, kp_a, kp_b, R_a, R_b,
              cfg: LossConfig) -> LossTerms:
    """Total SC3K loss for a batch of rotation pairs.

    Individual terms are computed for each keypoint set in the frame the network saw
    (net_kp_*, net_pc_*: (B, K, 3), (B, N, 3)) and summed over the two sets; mutual terms use
    the keypoints in the input frames (kp_*: (B, K, 3)) and the true rotations R_*: (B, 3, 3).
    """
    ia = individual_terms(net_kp_a, net_pc_a, cfg)
    ib = individual_terms(net_kp_b, net_pc_b, cfg)
    terms = {k: ia[k] + ib[k] for k in ia}
    terms["con"] = consistency_loss(kp_a, kp_b, R_a, R_b)
    terms["pose"] = pose_loss(kp_a, kp_b, R_a, R_b)
    weights = {"sep": cfg.w_sep, "shape": cfg.w_shape, "vol": cfg.w_vol, "ovr": cfg.w_ovr,
               "con": cfg.w_con, "pose": cfg.w_pose}
    total = sum(weights[k] * v for k, v in terms.items())
    return LossTerms(total, terms)


def pair_loss(out_a, out_b, R_a: torch.Tensor, R_b: torch.Tensor, cfg) -> LossTerms:
    """The training loss of a rotation pair: SC3K's (sc3k_loss) plus, for pca_learned, the frame
    head's cross-entropy weighted by cfg.loss.w_frame (term "frame").

    out_a, out_b: the model's ModelOutputs for the two views (keypoints (B, K, 3), net_points
    (B, N, 3), net_keypoints (B, K, 3), frame_logits (B, 24) and frame_target (B,) or None).
    R_a, R_b: (B, 3, 3) the views' true rotations. cfg: the whole Config (loss section used).
    """
    loss = sc3k_loss(out_a.net_keypoints, out_a.net_points, out_b.net_keypoints,
                     out_b.net_points, out_a.keypoints, out_b.keypoints, R_a, R_b, cfg.loss)
    if out_a.frame_logits is None or out_a.frame_target is None:
        return loss
    ce = F.cross_entropy(out_a.frame_logits, out_a.frame_target) + \
        F.cross_entropy(out_b.frame_logits, out_b.frame_target)
    return LossTerms(loss.total + cfg.loss.w_frame * ce, dict(loss.terms, frame=ce))
