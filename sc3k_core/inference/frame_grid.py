"""grid_learned: a canonical frame from any viewpoint, as a distribution over a grid of frames.

Why (docs/RESULTS.md, "The frame hypothesis families"): the 24 signed principal frames of a
partial view seen from below or from the side are far from the object's frame, so even the
best of them after ICP puts under half of such views within 10 degrees. This family keeps the
principal frame P as an exactly rotation-equivariant reference and learns the rest:

1. Proposal. One PointNet pass over the cloud in its principal frame, y = x @ P, rates every
   cell of a 1,200-cell grid on SO(3) (network.FrameProposal: features computed once, a light
   head per cell) and regresses each cell's residual rotation. The grid is the 24 signed axis
   permutations O times a local grid of O's cell around the identity (geometry.octahedral_grid),
   so O's 24 frames (all a whole cloud's principal axes can give) are cells exactly, and the
   4 sign choices of P's eigenvectors only permute the cells' O index: at inference the
   proposal runs on all 4 and their log-probabilities are averaged cell by cell, so the answer
   does not depend on which signs the eigensolver returned (exact equivariance on a given
   point set) and the 4 looks vote. With model.proposal_variants 24 the looks are all of O
   (the axes' order as well as their signs), so neither does it depend on the order of
   near-equal extents, which can swap between instances of a category.
2. Verification. The best cell's frame F and its three 180-degree turns about F's own axes
   (the discrete errors a near-symmetric object invites, and the hypotheses tracking weighs)
   are rated by a shared PointNet on the cloud seen in each (network.FrameScorer); the best
   is the frame, and its probability is the frame confidence. With a gravity prior only the
   cells whose up axis lies within 60 degrees of it and the turn about up are allowed, and
   the frame is brought back upright.

Trained on aligned data (cross-entropy over the cells with every frame the object's own
self-symmetries make equivalent counted as right, L1 on the residuals, cross-entropy over
the turns, with the same symmetry rule); the keypoint network is fed the true frame (teacher
forcing), so it never learns on a wrong frame.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from sc3k_core.config import Config, ModelConfig
from sc3k_core.geometry import octahedral_grid, rotation_exp, signed_permutations
from sc3k_core.inference.canonical import (_subsample, candidate_clouds,
                                           Canonicalizer, icp_refine, keep_upright,
                                           nearest_candidate, principal_frames, rescored_logits)
from sc3k_core.inference.network import FrameProposal, FrameScorer
from sc3k_core.symmetry import AXIS_TURNS


# The identity, then the 180-degree turns about x, y, z (as tracking.TURNS).
_TURNS = torch.from_numpy(np.concatenate([np.eye(3)[None], AXIS_TURNS])).float()


def turned_frames(F: torch.Tensor) -> torch.Tensor:
    """(B, 4, 3, 3) the frames F (B, 3, 3) and their 180-degree turns about their own axes
    x, y, z: the verifier's candidates."""
    return F[:, None] @ _TURNS.to(F)[None]


# The 4 det +1 sign flips of a frame's columns: the sign choices of P's eigenvectors.
_SIGNS = torch.from_numpy(np.stack([np.diag(s) for s in
                                    ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))])).float()


def _matrix_key(M: np.ndarray) -> tuple:
    """A signed permutation matrix (3, 3) as a hashable key (its rounded entries)."""
    return tuple(np.round(M).astype(int).ravel())


def proposal_looks(n: int) -> np.ndarray:
    """(n, 3, 3) the looks D of a principal frame P the proposal rates (the input x @ P @ D):
    n = 4, the sign flips of its axes; n = 24, every signed permutation of them (the sign
    flips first)."""
    signs = _SIGNS.numpy().astype(np.float64)
    if n == len(signs):
        return signs
    taken = {_matrix_key(S) for S in signs}
    rest = [D for D in signed_permutations() if _matrix_key(D) not in taken]
    looks = np.concatenate([signs, np.stack(rest)])
    if n != len(looks):
        raise ValueError(f"a principal frame has 4 or 24 looks, not {n}")
    return looks


UP_CONE_COS = 0.5  # gravity prior: cells whose up axis is within 60 degrees of the given up


class Proposal(NamedTuple):
    """The proposal's answer, in the base cell order (principal frame with eigh's signs)."""

    log_probs: torch.Tensor  # (B, G) log-softmax over the cells (mean over sign variants)
    residuals: torch.Tensor  # (B, G, 3) rotation vectors, in each cell's frame
    principal: torch.Tensor  # (B, 3, 3) P: cell g stands for the frame P @ grid[g]


class GridFrame(NamedTuple):
    """CanonicalFrame plus the proposal (what the training losses read) and its mass near the
    chosen frame (how sure the proposal was: a trust feature)."""

    rotation: torch.Tensor
    logits: torch.Tensor | None
    target: torch.Tensor | None
    candidates: torch.Tensor | None
    proposal: Proposal | None = None
    proposal_mass: torch.Tensor | None = None  # (B,) probability within MASS_DEG of F
    # (B, 4) probability within CLASS_MASS_DEG of the chosen frame turned by TURNS[m]: a
    # pose's class under a group of declared turns holds the sum over the group (trust.Signals)
    proposal_turn_mass: torch.Tensor | None = None


MASS_DEG = 15.0  # the proposal's probability within this angle of its best frame
# ... and within this angle of each turn of that frame: the regions stay disjoint (the turns
# are 180 degrees apart), and 45 rated the views best among 15-60 on the val split
# (docs/RESULTS.md, "The trust gate")
CLASS_MASS_DEG = 45.0


def _variant_cells(octa: np.ndarray, n_local: int, looks: np.ndarray) -> np.ndarray:
    """(K, G) long: for look k (looks (K, 3, 3) in O, proposal_looks), the base cell
    of each of the look's cells. Input y D (D = looks[k]) with residual o' l means the frame
    P D o' l of the base cell (D o') l."""
    index = {_matrix_key(o): i for i, o in enumerate(octa)}
    out = []
    for D in looks:
        o_base = [index[_matrix_key(D @ o)] for o in octa]
        out.append([o_base[c // n_local] * n_local + c % n_local
                    for c in range(len(octa) * n_local)])
    return np.asarray(out, np.int64)


class GridCanonicalizer(Canonicalizer):
    name = "grid_learned"

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        O, L = octahedral_grid(cfg.grid_points)
        grid = (O[:, None] @ L[None]).reshape(-1, 3, 3)
        self.register_buffer("grid", torch.from_numpy(grid).float())  # (G, 3, 3)
        looks = proposal_looks(cfg.proposal_variants)
        self.register_buffer("looks", torch.from_numpy(looks).float(), persistent=False)
        # For look k: the look's cell that stands for each base cell (inverse map).
        cells = _variant_cells(O, len(L), looks)
        self.register_buffer("variant_of_base", torch.from_numpy(np.argsort(cells, 1)))
        self.proposal = FrameProposal(len(grid))
        self.frame_head = FrameScorer(cfg.verifier_dropout)

    def propose(self, x: torch.Tensor, compute_dtype=None,
                principal: torch.Tensor | None = None) -> Proposal:
        """The proposal of centred unit clouds x (B, N, 3): in training one random look of the
        principal frame per cloud (augmentation), in eval all of them (proposal_looks),
        averaged cell by cell. principal: (B, 3, 3) the principal frames to look from
        (default principal_frames(x))."""
        B, K = len(x), len(self.looks)
        P = principal_frames(x) if principal is None else principal
        sub = _subsample(x, self.cfg.proposal_points)
        if self.training:
            k = torch.randint(0, K, (B,), device=x.device)[:, None]
        else:
            k = torch.arange(K, device=x.device).expand(B, K)
        frames = P[:, None] @ self.looks.to(x)[k]  # (B, V, 3, 3)
        y = torch.einsum("bnj,bvjk->bvnk", sub, frames)
        V = k.shape[1]
        logits, residuals = self.proposal(y.reshape(B * V, *y.shape[2:]), compute_dtype)
        idx = self.variant_of_base[k]  # (B, V, G): the variant's cell for each base cell
        logp = torch.gather(logits.view(B, V, -1).log_softmax(-1), 2, idx)
        res = torch.gather(residuals.view(B, V, -1, 3), 2, idx[..., None].expand(-1, -1, -1, 3))
        return Proposal(logp.mean(1), res.mean(1), P)

    def cell_frames(self, prop: Proposal, cells: torch.Tensor) -> torch.Tensor:
        """The refined frames (B, 3, 3) of one cell index (B,) per cloud."""
        ar = torch.arange(len(cells), device=cells.device)
        return prop.principal @ self.grid[cells] @ rotation_exp(prop.residuals[ar, cells])

    def _best_cells(self, prop: Proposal, up: torch.Tensor | None) -> torch.Tensor:
        """The most probable cell (B,); with up (B, 3) only cells whose up axis lies within
        60 degrees of it."""
        scores = prop.log_probs
        if up is not None:
            u = up / up.norm(dim=1, keepdim=True).clamp_min(1e-12)
            axis = prop.principal[:, None] @ self.grid[None, :, :, self.cfg.up_axis, None]
            near = (axis[..., 0] * u[:, None]).sum(-1) >= UP_CONE_COS  # (B, G)
            near = near | ~near.any(1, keepdim=True)  # never an empty choice
            scores = scores.masked_fill(~near, -torch.inf)
        return scores.argmax(1)

    def proposed_frame(self, prop: Proposal, up: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 3, 3) the frame of the proposal's most probable cell (within the up cone when
        up is given), residual rotation applied: what the verifier's turns start from."""
        return self.cell_frames(prop, self._best_cells(prop, up))

    def forward(self, x, true_rotation=None, teacher_forcing=False, up=None, compute_dtype=None,
                rescore=0) -> GridFrame:
        if self.training:
            up = None  # the gravity prior only restricts the choice: nothing to train
        prop = self.propose(x, compute_dtype)
        F = self.proposed_frame(prop, up)
        if self.training and true_rotation is not None:  # verify turns of a near-true frame
            F = true_rotation @ self._jitter(len(x), x)
        cands = turned_frames(F)
        n = 2 * self.cfg.score_points
        logits = self.frame_head(candidate_clouds(x, cands, n), compute_dtype)
        if rescore and not self.training:
            logits = rescored_logits(lambda c: self.frame_head(c, compute_dtype), x, cands,
                                     logits, min(rescore, 4), n)
        if up is not None:  # only the turn about up keeps gravity where it is
            keeps = torch.zeros(4, dtype=torch.bool, device=x.device)
            keeps[0], keeps[1 + self.cfg.up_axis] = True, True
            logits = logits.masked_fill(~keeps, -torch.inf)
        target = None if true_rotation is None else nearest_candidate(cands, true_rotation)
        Q = cands[torch.arange(len(x)), logits.argmax(1)]
        if teacher_forcing and true_rotation is not None:
            Q = true_rotation
        elif self.cfg.icp_iters:
            Q = icp_refine(x, Q, self.template, 2 * self.cfg.score_points, self.cfg.icp_iters)
        if up is not None:
            Q = keep_upright(Q, up, self.cfg.up_axis)
        chosen = cands[torch.arange(len(x)), logits.argmax(1)]
        return GridFrame(Q, logits, target, cands, prop, self._mass(prop, F[:, None])[:, 0],
                         self._mass(prop, turned_frames(chosen), CLASS_MASS_DEG))

    def _mass(self, prop: Proposal, frames: torch.Tensor, within_deg: float = MASS_DEG
              ) -> torch.Tensor:
        """(B, M) the proposal's probability on cells within within_deg of each of frames
        (B, M, 3, 3): near 1 when the proposal is sure of a frame, low when it spread over
        far frames."""
        cells = prop.principal[:, None] @ self.grid[None]  # (B, G, 3, 3)
        cos = (torch.einsum("bgij,bmij->bmg", cells, frames) - 1.0) / 2.0  # (B, M, G)
        near = cos >= float(np.cos(np.radians(within_deg)))
        return (prop.log_probs.exp()[:, None] * near).sum(2)

    def _jitter(self, B: int, like: torch.Tensor) -> torch.Tensor:
        """(B, 3, 3) random rotations about uniform axes by angles up to verify_jitter_deg."""
        axis = torch.randn(B, 3, device=like.device, dtype=like.dtype)
        axis = axis / axis.norm(dim=1, keepdim=True).clamp_min(1e-12)
        angle = torch.rand(B, 1, device=like.device, dtype=like.dtype) * np.radians(
            self.cfg.verify_jitter_deg)
        return rotation_exp(axis * angle)

    def fit(self, clouds: np.ndarray, cfg: Config, shared_pose: bool | None = None) -> None:
        self.fit_aligned_template(clouds, cfg, shared_pose)
