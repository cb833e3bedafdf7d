"""A shared frame for clouds that have none: the pseudo-alignment of an unaligned recording.

A robot's recording holds each part in whatever pose it lay, so the grid_learned recipe,
which learns the canonical frame from the training clouds' shared pose, has nothing to learn
from. This module gives the clouds a shared frame by a consensus over instances (groupwise
registration): a category template is re-estimated from the clouds aligned to it, round
after round, and each cloud is aligned to the current template over the same hypotheses the
grid proposal uses (the cloud's principal frame times the 24 signed axis permutations times
a local grid of each one's cell: 1,200 rotations, geometry.octahedral_grid), scored by a
trimmed two-way Chamfer, the best few refined by rigid ICP. The template's own principal
axes (sorted by extent, signs by the third moment) then name the frame's x, y, z, so the
frame does not depend on which cloud started it. The aligned route is the special case
where every rotation is the identity.

Frames the clouds' shapes make equivalent (a near-symmetric part's front and back) are
pooled by the training losses, which count a self-symmetric turn as right.

What it measures on a generated recording is in docs/RESULTS.md ("Your own objects").
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from sc3k_core.geometry import octahedral_grid, procrustes
from sc3k_core.inference.canonical import principal_frames
from sc3k_core.preprocess import decimate

ROUNDS = 4
POINTS = 128  # points of each cloud the scores and ICP use
TEMPLATE_POINTS = 1024
TOP_K = 4  # hypotheses refined by ICP
COARSE_POINTS, COARSE_TEMPLATE = 32, 256  # the first pass over all 1,200 hypotheses
COARSE_KEEP = 16  # hypotheses the two-way score rates after it
KEEP = 0.8  # the template is rebuilt from the clouds that fit it best
ROUND_CLOUDS = 256  # clouds (spread over the set) the template's rounds use; all are aligned last


class Consensus(NamedTuple):
    """The shared frame found for a set of clouds."""

    rotations: np.ndarray  # (V, 3, 3): cloud @ R is the cloud in the shared frame
    template: np.ndarray  # (M, 3) the category template in that frame
    fit: np.ndarray  # (V,) each cloud's trimmed distance to the template (radii)
    rounds: int


def _decimated(clouds: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
    """(V, POINTS, 3) float64: each cloud (V, N, 3) farthest-point sampled to POINTS."""
    return torch.from_numpy(np.stack([decimate(c, POINTS, "fps", rng) for c in clouds])).double()


def _grid() -> torch.Tensor:
    octa, local = octahedral_grid(1152)
    return torch.from_numpy((octa[:, None] @ local[None]).reshape(-1, 3, 3))


def _score(q: torch.Tensor, template: torch.Tensor, keep: float = 0.8,
           back: float = 0.5) -> torch.Tensor:
    """(B,) trimmed two-way Chamfer of placements q (B, n, 3) against the template (m, 3):
    the nearest `keep` of the cloud's points to the template (a partial view lies on it), and
    half the weight on the nearest `back` of the template's points to the cloud (it must not
    squeeze into one corner of it)."""
    d = torch.cdist(q, template[None].expand(len(q), -1, -1))
    there = d.min(2).values.sort(1).values[:, : max(1, int(keep * q.shape[1]))].mean(1)
    near = d.min(1).values.sort(1).values[:, : max(1, int(back * template.shape[0]))].mean(1)
    return there + 0.5 * near


def _icp(q: torch.Tensor, template: torch.Tensor, iters: int = 5, keep: float = 0.8):
    """Rigid trimmed ICP of placements q (k, n, 3) onto the template, all k at once ->
    (R (k, 3, 3), t (k, 3)): q @ R^T + t lies on the template."""
    k, n, _ = q.shape
    R = torch.eye(3, dtype=q.dtype).expand(k, 3, 3).clone()
    t = torch.zeros(k, 3, dtype=q.dtype)
    m = max(1, int(keep * n))
    for _ in range(iters):
        moved = q @ R.transpose(1, 2) + t[:, None]
        dist, idx = torch.cdist(moved, template[None].expand(k, -1, -1)).min(2)  # (k, n)
        near = dist.topk(m, dim=1, largest=False).indices  # (k, m) the nearest share counts
        fit = procrustes(torch.gather(q, 1, near[..., None].expand(-1, -1, 3)),
                         template[torch.gather(idx, 1, near)])
        R, t = fit.R, fit.T
    return R, t


def _coarse(q: torch.Tensor, template: torch.Tensor) -> torch.Tensor:
    """(G,) a cheaper first score of placements q (G, n, 3): the two-way score on half the
    cloud's points, in float32."""
    return _score(q[:, ::2].float(), template.float()).double()


def align(clouds: torch.Tensor, template: torch.Tensor, grid: torch.Tensor
          ) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """Each cloud (V, n, 3) aligned to the template -> (R (V, 3, 3): cloud @ R in the
    template's frame, t (V, 3), fit (V,)). Every hypothesis is rated cheaply (_coarse), the
    best COARSE_KEEP by the two-way score, the best TOP_K of those refined by ICP."""
    frames = principal_frames(clouds.float()).double()
    out_R, out_t, out_fit = [], [], []
    for x, P in zip(clouds, frames):
        hyps = P[None] @ grid  # (G, 3, 3): x @ H is x in that hypothesis' frame
        q = torch.einsum("nj,gjk->gnk", x, hyps)
        keep = _coarse(q, template).topk(COARSE_KEEP, largest=False).indices
        rated = _score(q[keep], template)
        top = keep[rated.topk(TOP_K, largest=False).indices]
        R, t = _icp(q[top], template)
        fits = _score(q[top] @ R.transpose(1, 2) + t[:, None], template)
        j = int(fits.argmin())
        out_R.append(hyps[top[j]] @ R[j].T)
        out_t.append(t[j])
        out_fit.append(float(fits[j]))
    return torch.stack(out_R), torch.stack(out_t), np.array(out_fit)


def _named_axes(template: torch.Tensor) -> torch.Tensor:
    """(3, 3) F: template @ F has its principal axes, by decreasing extent, on x, y, z, each
    axis' sign set by its third moment (a proper rotation)."""
    c = template - template.mean(0)
    F = principal_frames(c[None])[0]
    skew = ((c @ F) ** 3).mean(0)
    F = F * torch.where(skew < 0, -1.0, 1.0).to(F)
    if torch.det(F) < 0:
        F[:, 2] = -F[:, 2]
    return F


def consensus_frames(clouds: np.ndarray, seed: int = 0, rounds: int = ROUNDS,
                     progress=lambda text: None) -> Consensus:
    """The shared frame of clouds (V, N, 3), each centred in its unit sphere (the model's
    input path) -> Consensus. Deterministic for a seed."""
    rng = np.random.default_rng(seed)
    x = _decimated(clouds, rng)
    grid = _grid().double()
    # the first template: a spread of clouds, each in its principal frame, signs by moments
    start = torch.cat([c @ _named_axes(c) for c in x[:: max(1, len(x) // 40)]])
    template = torch.from_numpy(decimate(start.float().numpy(), TEMPLATE_POINTS, "fps", rng))
    template = template.double()
    sample = x[:: max(1, -(-len(x) // ROUND_CLOUDS))]
    for r in range(rounds):
        R, t, fit = align(sample, template, grid)
        placed = torch.einsum("vnj,vjk->vnk", sample, R) + t[:, None]
        good = torch.from_numpy(fit <= np.quantile(fit, KEEP))
        union = placed[good].reshape(-1, 3).float().numpy()
        template = torch.from_numpy(decimate(union, TEMPLATE_POINTS, "fps", rng)).double()
        template = template - template.mean(0)
        progress(f"consensus round {r + 1}/{rounds}: median fit {np.median(fit):.4f}")
    F = _named_axes(template)
    template = template @ F
    R, _, fit = align(x, template, grid)
    return Consensus(R.numpy(), template.float().numpy(), fit, rounds)


def aligned_to(clouds: np.ndarray, consensus: Consensus, seed: int = 0
               ) -> tuple[np.ndarray, np.ndarray]:
    """Other clouds (V, N, 3) aligned to a consensus' template (the val split's) ->
    (rotations (V, 3, 3), fit (V,))."""
    x = _decimated(clouds, np.random.default_rng(seed))
    R, _, fit = align(x, torch.from_numpy(consensus.template).double(), _grid().double())
    return R.numpy(), fit
