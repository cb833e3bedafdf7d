"""SO(3) canonicalisation front-end: principal axes + template disambiguation + ICP.

Why: the plain network does not learn rotation consistency in a CPU budget (docs/RESULTS.md;
docs/ARCHITECTURE.md, The model).
Principal axes make the frame rotation-equivariant, but their signs and order are ambiguous
and flip between instances of near-symmetric shapes. We resolve them without labels: among the
24 signed axis permutations of the principal frame, pick the one whose cloud is closest
(Chamfer) to a template fitted on the training clouds, then refine with a few ICP steps
against the template. Every step is a function of the cloud's own geometry, so rotating the
input rotates the frame with it, and all instances land in one consistent frame.

The model talks to this through one interface: ``model.build_canonicalizer(cfg)`` gives a
``Canonicalizer`` (none, pca_template, pca_learned, or frame_grid's grid_learned) whose
forward returns a CanonicalFrame and whose ``fit`` prepares it from the training clouds.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np
import torch
from torch import nn

from sc3k_core.config import Config, ModelConfig
from sc3k_core.geometry import procrustes, signed_permutations
from sc3k_core.inference.network import FrameScorer
from sc3k_core.preprocess import strided_indices


_CANDIDATES = torch.from_numpy(signed_permutations()).float()  # (24, 3, 3)


def principal_frames(x: torch.Tensor) -> torch.Tensor:
    """Principal axes of centred clouds, x: (B, N, 3) -> (B, 3, 3), columns by decreasing
    variance, det +1."""
    cov = x.double().transpose(1, 2) @ x.double() / x.shape[1]
    cov = cov + torch.diag_embed(torch.tensor([3e-9, 2e-9, 1e-9], dtype=cov.dtype,
                                              device=cov.device).expand(x.shape[0], 3))
    _, vecs = torch.linalg.eigh(cov)  # ascending
    frame = vecs.flip(-1)
    det = torch.linalg.det(frame)
    frame[:, :, 2] = frame[:, :, 2] * torch.where(det < 0, -1.0, 1.0).to(frame.dtype)[:, None]
    return frame.to(x.dtype)


def _chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric mean squared Chamfer distance, a: (B, n, 3), b: (B or 1, m, 3) -> (B,)."""
    d = torch.cdist(a, b.expand(a.shape[0], -1, -1)) ** 2
    return d.min(2).values.mean(1) + d.min(1).values.mean(1)


def _subsample(x: torch.Tensor, n: int) -> torch.Tensor:
    """Evenly strided subset of the points, (B, N, 3) -> (B, min(n, N), 3)."""
    if x.shape[1] <= n:
        return x
    return x[:, torch.from_numpy(strided_indices(x.shape[1], n)).to(x.device)]


def candidate_frames(x: torch.Tensor) -> torch.Tensor:
    """The 24 signed axis permutations of the principal frame, (B, N, 3) -> (B, 24, 3, 3)."""
    return principal_frames(x)[:, None] @ _CANDIDATES.to(x)[None]


def candidate_clouds(x: torch.Tensor, cands: torch.Tensor, n: int) -> torch.Tensor:
    """An evenly strided n-point subset of x (B, N, 3) seen in each candidate frame
    (B, 24, 3, 3) -> (B, 24, min(n, N), 3): what the template score and the frame scorer rate."""
    return torch.einsum("bnj,bcjk->bcnk", _subsample(x, n), cands)


def upright_frames(x: torch.Tensor, up: torch.Tensor, up_axis: int = 1, n_yaw: int = 24
                   ) -> torch.Tensor:
    """Candidate frames that respect a known up direction: (B, N, 3) centred clouds and up
    (B, 3) unit vectors in their frame -> (B, n_yaw, 3, 3) frames Q whose column up_axis is
    `up` (so in ``x @ Q`` the canonical up axis points along gravity), at n_yaw yaws evenly
    spaced from the cloud's horizontal principal direction.

    Why not the 24 principal frames: the principal axes of a partial view are not the whole
    object's, and with gravity known only the yaw is unknown (the paper's upright protocol).
    Rotating x and up together rotates the frames with them; the sign of the horizontal
    principal direction is arbitrary, which only shifts the (even) set of yaws by half a turn.
    """
    u = up / up.norm(dim=1, keepdim=True).clamp_min(1e-12)
    flat = x.double() - (x.double() @ u.double()[:, :, None]) * u.double()[:, None, :]
    cov = flat.transpose(1, 2) @ flat / x.shape[1]
    a = torch.linalg.eigh(cov)[1][:, :, 2].to(x.dtype)  # largest horizontal variance
    a = a - (a * u).sum(1, keepdim=True) * u
    a = a / a.norm(dim=1, keepdim=True).clamp_min(1e-12)
    b = torch.cross(u, a, dim=1)
    yaw = torch.arange(n_yaw, device=x.device, dtype=x.dtype) * (2 * torch.pi / n_yaw)
    h1 = torch.cos(yaw)[None, :, None] * a[:, None] + torch.sin(yaw)[None, :, None] * b[:, None]
    return _upright_frame(u[:, None].expand_as(h1), h1, up_axis)


def keep_upright(Q: torch.Tensor, up: torch.Tensor, up_axis: int = 1) -> torch.Tensor:
    """The frame nearest Q (B, 3, 3) whose column up_axis is up (B, 3): its yaw kept, its tilt
    removed (ICP against the template may tilt a partial view)."""
    u = up / up.norm(dim=1, keepdim=True).clamp_min(1e-12)
    h1 = Q[:, :, (up_axis + 1) % 3]
    h1 = h1 - (h1 * u).sum(1, keepdim=True) * u
    h1 = h1 / h1.norm(dim=1, keepdim=True).clamp_min(1e-12)
    return _upright_frame(u, h1, up_axis)


def _upright_frame(up: torch.Tensor, h1: torch.Tensor, up_axis: int) -> torch.Tensor:
    """Right-handed frames (..., 3, 3) from unit up (..., 3) and a unit horizontal h1 (..., 3)
    orthogonal to it: column up_axis = up, the next column (cyclically) h1, the last up x h1."""
    cols = {up_axis: up, (up_axis + 1) % 3: h1, (up_axis + 2) % 3: torch.cross(up, h1, dim=-1)}
    return torch.stack([cols[0], cols[1], cols[2]], dim=-1)


def nearest_candidate(cands: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Index (B,) of the candidate frame (B, 24, 3, 3) closest to rotation R (B, 3, 3)."""
    rel = cands.transpose(-1, -2) @ R[:, None]
    return torch.diagonal(rel, dim1=-2, dim2=-1).sum(-1).argmax(1)  # max trace = min angle


def rescored_logits(scorer: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor,
                    cands: torch.Tensor,
                    logits: torch.Tensor, top: int, n: int) -> torch.Tensor:
    """The scores (B, C) of the `top` best candidate frames (B, C, 3, 3) re-rated as the mean
    of the scorer's scores over S = N // n interleaved subsets of x (B, N, 3) (points s, s + S,
    s + 2S, ...: together every point once when S divides N; otherwise the last N mod S points
    are left out); the other candidates keep their first scores, `logits` (B, C), which rated
    one strided n-point subset. With N < 2n there is one subset and nothing is re-rated.
    A candidate outside the best `top` keeps its first score and could in principle still win
    (not seen on the 24 noisy fixture views checked; the measured figures include it).

    Why: the first score depends on which n points the one subset holds, so under noise and
    resampling the choice between close candidates (a front/back turn) varies; the mean over
    subsets of every point is a steadier function of the whole cloud. Each subset keeps about
    n points, the size the scorer was trained on: one max-pool over all N points instead was
    as good on mild noise but broke down on strong noise (max-pooling picks the outliers), and
    re-rating only the best few keeps the cost at top x N points (docs/RESULTS.md,
    Re-rating the best candidates)."""
    B, N, _ = x.shape
    S = N // n
    if S <= 1 or top <= 0:
        return logits
    top = min(top, cands.shape[1])
    best = logits.topk(top, 1).indices  # (B, top)
    chosen = cands[torch.arange(B, device=x.device)[:, None], best]  # (B, top, 3, 3)
    m = N // S  # points per subset; the last N - S * m (< S) points are left out
    subsets = x[:, :S * m].reshape(B, m, S, 3).transpose(1, 2)  # (B, S, m, 3): x[:, s::S]
    moved = torch.einsum("bsnj,bcjk->bscnk", subsets, chosen)  # (B, S, top, m, 3)
    # One scorer call for all S x top clouds.
    rerated = scorer(moved.reshape(B, S * top, m, 3)).view(B, S, top).mean(1)  # (B, top)
    return logits.scatter(1, best, rerated)


@torch.no_grad()
def template_choice(x: torch.Tensor, cands: torch.Tensor, template: torch.Tensor,
                    score_points: int = 128) -> torch.Tensor:
    """Index (B,) of the candidate frame whose cloud is closest (Chamfer) to the template."""
    B = x.shape[0]
    C = cands.shape[1]
    moved = candidate_clouds(x, cands, score_points)  # (B,C,n,3)
    scores = _chamfer(moved.reshape(B * C, -1, 3), template[None]).reshape(B, C)
    return scores.argmin(1)


@torch.no_grad()
def icp_refine(x: torch.Tensor, Q: torch.Tensor, template: torch.Tensor, points: int = 256,
               iters: int = 3) -> torch.Tensor:
    """A few rotation-only ICP steps of ``x @ Q`` (B, N, 3) towards the template -> Q'."""
    B = x.shape[0]
    tmpl = template[None].expand(B, -1, -1)
    sub = _subsample(x, points)
    for _ in range(iters):
        y = sub @ Q
        # min(...).indices: the same index as argmin, ~2x faster on CPU (measured).
        nearest = torch.cdist(y, tmpl).min(2).indices  # (B,n)
        target = torch.gather(tmpl, 1, nearest[..., None].expand(-1, -1, 3))
        # Rotation-only update about the origin: the clouds are already centred.
        step = procrustes(y, target, centered=False).R  # target ~= y @ step.T
        Q = Q @ step.transpose(1, 2)
    return Q


@torch.no_grad()
def canonical_rotation(x: torch.Tensor, template: torch.Tensor, score_points: int = 128,
                       icp_iters: int = 3) -> torch.Tensor:
    """Rotation Q (B, 3, 3) such that ``x @ Q`` is x in the template's frame (unsupervised).

    x: (B, N, 3) centred, unit-scale clouds.  template: (M, 3) in the canonical frame.
    """
    B = x.shape[0]
    cands = candidate_frames(x)
    Q = cands[torch.arange(B), template_choice(x, cands, template, score_points)]
    return icp_refine(x, Q, template, 2 * score_points, icp_iters)


def fit_template(clouds: list[np.ndarray], n_points: int = 512, rounds: int = 3,
                 score_points: int = 256, icp_iters: int = 3, seed: int = 0) -> np.ndarray:
    """Unsupervised consensus frame for a set of clouds (each (N, 3), centred, unit scale).

    Starts from one cloud in its principal frame, aligns every cloud to the current template
    and rebuilds the template as a farthest-point sample of the union of the aligned clouds;
    a few rounds converge to a mean shape in a frame shared by the instances. Returns (M, 3).
    """
    from sc3k_core.preprocess import decimate
    rng = np.random.default_rng(seed)
    subs = torch.from_numpy(np.stack([decimate(c, score_points, "fps", rng) for c in clouds]))
    frame0 = principal_frames(subs[:1])[0]
    template = subs[0] @ frame0
    for _ in range(rounds):
        Q = canonical_rotation(subs, template, score_points, icp_iters)
        aligned = (subs @ Q).reshape(-1, 3).numpy()
        template = torch.from_numpy(decimate(aligned, n_points, "fps", rng))
    return template.numpy().astype(np.float32)


def aligned_template(clouds: np.ndarray, n_points: int = 256, seed: int = 0) -> np.ndarray:
    """Template for clouds that already share a canonical frame (e.g. ShapeNet's alignment):
    a uniform random sample of their union, so dense common parts dominate. (R, N, 3) ->
    (n_points, 3)."""
    rng = np.random.default_rng(seed)
    union = clouds.reshape(-1, 3)
    return union[rng.choice(len(union), n_points, replace=False)].astype(np.float32)


# --- the canonicaliser interface ----------------------------------------------------------------


class CanonicalizerError(ValueError):
    """A canonicaliser that cannot be fitted to this data; the message says why."""


class CanonicalFrame(NamedTuple):
    """Where a canonicaliser puts a batch of clouds: ``x @ rotation`` is x in its frame."""

    rotation: torch.Tensor  # (B, 3, 3) Q
    logits: torch.Tensor | None  # (B, C) pca_learned: scores of the candidate frames
    target: torch.Tensor | None  # (B,) pca_learned, true rotation given: nearest candidate
    # (B, C, 3, 3): the 24 signed principal frames, or the upright yaw frames given gravity
    candidates: torch.Tensor | None


class Canonicalizer(nn.Module):
    """A rotation front-end: centred, unit-scale clouds (B, N, 3) -> CanonicalFrame.

    Every implementation keeps a ``template`` buffer (template_points, 3), used or not, so the
    checkpoints of all canonicalisers share one layout. ``fit`` sets the fitted state up from
    the training clouds before training (the template); it is never called on resume.
    """

    name = ""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        # A buffer so it is saved with the weights and moves with the model.
        self.register_buffer("template", torch.zeros(cfg.template_points, 3))

    def forward(self, x: torch.Tensor, true_rotation: torch.Tensor | None = None,
                teacher_forcing: bool = False, up: torch.Tensor | None = None,
                compute_dtype: torch.dtype | None = None, rescore: int = 0) -> CanonicalFrame:
        """x: (B, N, 3) centred, unit scale. true_rotation: (B, 3, 3) R with x = canonical @
        R.T when known (training on aligned data). teacher_forcing: use it to choose.
        up: (B, 3) the gravity direction in x's frame when known (only the yaw is searched).
        compute_dtype, rescore: inference options of a learned choice (model.InferenceOptions);
        the others ignore them."""
        raise NotImplementedError

    def fit(self, clouds: np.ndarray, cfg: Config, shared_pose: bool | None = None) -> None:
        """Fit to the training clouds (R, N, 3) (centred, unit scale); default: nothing.
        shared_pose: whether they share a canonical pose (None: cfg.data.is_aligned(); the
        trainer says True for clouds it pseudo-aligned)."""

    def fit_aligned_template(self, clouds: np.ndarray, cfg: Config,
                             shared_pose: bool | None = None) -> None:
        """fit() of a canonicaliser that learns the training set's canonical pose: refuses
        clouds without one, and takes the ICP target, the training set's mean shape already
        in the canonical frame, as its template."""
        if not (cfg.data.is_aligned() if shared_pose is None else shared_pose):
            raise CanonicalizerError(f"model.canonicalizer={self.name} learns the training "
                                     "set's canonical pose; unaligned clouds need the "
                                     "trainer's consensus frame first (or use pca_template)")
        self.template.copy_(torch.from_numpy(
            aligned_template(clouds, cfg.model.template_points, cfg.train.seed)))


class NoCanonicalizer(Canonicalizer):
    """The paper's plain path: the network sees the cloud as it comes (Q = I)."""

    name = "none"

    def forward(self, x, true_rotation=None, teacher_forcing=False, up=None, compute_dtype=None,
                rescore=0) -> CanonicalFrame:
        eye = torch.eye(3, device=x.device, dtype=x.dtype).expand(x.shape[0], 3, 3)
        return CanonicalFrame(eye, None, None, None)


class _PrincipalCanonicalizer(Canonicalizer):
    """Principal frame, one of its 24 signed axis permutations, then ICP to the template.
    Subclasses say how the candidate is chosen."""

    def choose(self, x: torch.Tensor, cands: torch.Tensor, true_rotation, teacher_forcing,
               compute_dtype=None, rescore: int = 0):
        """-> (choice (B,), logits (B, 24) or None, target (B,) or None)."""
        raise NotImplementedError

    def forward(self, x, true_rotation=None, teacher_forcing=False, up=None, compute_dtype=None,
                rescore=0) -> CanonicalFrame:
        if up is None:
            cands = candidate_frames(x)  # (B, 24, 3, 3)
        else:
            cands = upright_frames(x, up, self.cfg.up_axis)  # (B, 24, 3, 3), yaws only
        choice, logits, target = self.choose(x, cands, true_rotation, teacher_forcing,
                                             compute_dtype, rescore)
        Q = icp_refine(x, cands[torch.arange(x.shape[0]), choice], self.template,
                       2 * self.cfg.score_points, self.cfg.icp_iters)
        if up is not None:
            Q = keep_upright(Q, up, self.cfg.up_axis)
        return CanonicalFrame(Q, logits, target, cands)


class TemplateCanonicalizer(_PrincipalCanonicalizer):
    """pca_template: the candidate closest (Chamfer) to a template fitted without labels."""

    name = "pca_template"

    def choose(self, x, cands, true_rotation, teacher_forcing, compute_dtype=None, rescore=0):
        return template_choice(x, cands, self.template, self.cfg.score_points), None, None

    def fit(self, clouds: np.ndarray, cfg: Config, shared_pose: bool | None = None) -> None:
        m = cfg.model
        template = fit_template(list(clouds), m.template_points, score_points=m.score_points,
                                icp_iters=m.icp_iters, seed=cfg.train.seed)
        self.template.copy_(torch.from_numpy(template))


class LearnedCanonicalizer(_PrincipalCanonicalizer):
    """pca_learned: a FrameScorer rates the 24 candidate clouds; trained (cross-entropy) on
    clouds that share a canonical pose, so it learns which candidate that pose is."""

    name = "pca_learned"

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg)
        self.frame_head = FrameScorer()

    def choose(self, x, cands, true_rotation, teacher_forcing, compute_dtype=None, rescore=0):
        """rescore: in eval mode the best `rescore` candidates are re-rated by their mean
        score over interleaved subsets of all the points (rescored_logits); 0 = off, as in
        training, so a training run's validation is what it always was."""
        n = 2 * self.cfg.score_points
        logits = self.frame_head(candidate_clouds(x, cands, n), compute_dtype)
        if rescore and not self.training:
            logits = rescored_logits(lambda c: self.frame_head(c, compute_dtype), x, cands,
                                     logits, rescore, n)
        choice, target = logits.argmax(1), None
        if true_rotation is not None:
            target = nearest_candidate(cands, true_rotation)
            if teacher_forcing:
                choice = target
        return choice, logits, target

    def fit(self, clouds: np.ndarray, cfg: Config, shared_pose: bool | None = None) -> None:
        self.fit_aligned_template(clouds, cfg, shared_pose)
