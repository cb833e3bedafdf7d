"""SC3K's losses (paper eq. 1-8), as written in the paper rather than its reference code.

All functions are batched: keypoints kp (B, K, 3), clouds pc (B, N, 3), rotations (B, 3, 3),
and return a scalar (mean over the batch) unless stated.
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from sc3k_core.config import LossConfig
from sc3k_core.geometry import chordal_pose_angle, procrustes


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


def _any_of(log_probs: torch.Tensor, positive: torch.Tensor) -> torch.Tensor:
    """Cross-entropy that counts any positive as right: -log sum_{positive} p, (B, C) log
    probabilities and a (B, C) bool mask with at least one positive per row -> (B,)."""
    return -torch.logsumexp(log_probs.masked_fill(~positive, -torch.inf), 1)


def grid_frame_terms(out, R: torch.Tensor, sym: torch.Tensor, grid: torch.Tensor) -> dict:
    """grid_learned's frame terms for one view (frame_grid.py): "frame", the proposal's
    cross-entropy over the grid cells; "frame_res", the L1 of the positive cells' residual
    rotations (radians); "turn", the verifier's cross-entropy over the 4 turns.

    out: ModelOutput with frame_proposal (log_probs (B, G), residuals (B, G, 3), principal
    (B, 3, 3)) and frame_logits (B, 4) over the turns of a near-true frame; R: (B, 3, 3) the
    true rotations; sym: (B, 3) bool, the 180-degree turns about the canonical x, y, z that
    are self-symmetries of the object (symmetry.self_symmetries): a frame they make
    equivalent is never punished as wrong; grid: (G, 3, 3) the cells."""
    from sc3k_core.geometry import rotation_log
    from sc3k_core.inference.frame_grid import turned_frames
    prop = out.frame_proposal
    targets = turned_frames(R)  # (B, 4, 3, 3): the truth and its turned equivalents
    valid = torch.cat([torch.ones_like(sym[:, :1]), sym], 1)  # (B, 4)
    cells = prop.principal[:, None] @ grid[None]  # (B, G, 3, 3)
    nearest = torch.einsum("bgij,beij->beg", cells, targets).argmax(2)  # (B, 4)
    positive = torch.zeros_like(prop.log_probs, dtype=torch.bool)
    rows = torch.arange(len(R), device=R.device)
    for e in range(valid.shape[1]):
        positive[rows, nearest[:, e]] |= valid[:, e]
    ar = rows[:, None]
    delta = rotation_log(cells[ar, nearest].transpose(-1, -2) @ targets)  # (B, 4, 3)
    res = (prop.residuals[ar, nearest] - delta).abs().sum(-1)  # (B, 4)
    # The verifier's candidates are the 4 turns of a near-true frame: the first, and every
    # turn that is a self-symmetry, are right.
    return {"frame": _any_of(prop.log_probs, positive).mean(),
            "frame_res": (res * valid).sum() / valid.sum(),
            "turn": _any_of(out.frame_logits.log_softmax(1), valid).mean()}


def pair_loss(out_a, out_b, R_a: torch.Tensor, R_b: torch.Tensor, cfg,
              sym: torch.Tensor | None = None, grid: torch.Tensor | None = None) -> LossTerms:
    """The training loss of a rotation pair: SC3K's (sc3k_loss) plus the frame terms: for
    pca_learned the frame head's cross-entropy weighted by cfg.loss.w_frame (term "frame"); for
    grid_learned grid_frame_terms, weighted by w_frame, w_frame_residual and w_turn.

    out_a, out_b: the model's ModelOutputs for the two views (keypoints (B, K, 3), net_points
    (B, N, 3), net_keypoints (B, K, 3), frame_logits (B, C) and frame_target (B,) or None).
    R_a, R_b: (B, 3, 3) the views' true rotations. cfg: the whole Config (loss section used).
    sym: (B, 3) bool self-symmetry turns of each object (grid_learned; None: none);
    grid: (G, 3, 3) the grid_learned cells.
    """
    loss = sc3k_loss(out_a.net_keypoints, out_a.net_points, out_b.net_keypoints,
                     out_b.net_points, out_a.keypoints, out_b.keypoints, R_a, R_b, cfg.loss)
    if out_a.frame_proposal is not None:
        sym = torch.zeros(len(R_a), 3, dtype=torch.bool, device=R_a.device) if sym is None \
            else sym.bool()
        ta, tb = (grid_frame_terms(o, R, sym, grid) for o, R in ((out_a, R_a), (out_b, R_b)))
        terms = {k: ta[k] + tb[k] for k in ta}
        w = cfg.loss
        extra = w.w_frame * terms["frame"] + w.w_frame_residual * terms["frame_res"] + \
            w.w_turn * terms["turn"]
        return LossTerms(loss.total + extra, dict(loss.terms, **terms))
    if out_a.frame_logits is None or out_a.frame_target is None:
        return loss
    ce = F.cross_entropy(out_a.frame_logits, out_a.frame_target) + \
        F.cross_entropy(out_b.frame_logits, out_b.frame_target)
    return LossTerms(loss.total + cfg.loss.w_frame * ce, dict(loss.terms, frame=ce))
