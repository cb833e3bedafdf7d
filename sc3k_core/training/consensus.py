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

A single-view cloud is a surface seen from one side: where the camera is known (the clouds in
the sensor's frame, as a segmentation pipeline publishes them: the camera at the origin), each
point's surface normal is turned toward it, and the Chamfer runs on positions and normals
(NORMAL_WEIGHT). A view of a tub's inside and the same points turned over onto its outside
then differ, which positions alone cannot tell apart (docs/RESULTS.md: the frame against the
generator's truth). The camera also says which side of the template a view can cover: the
template's side of the score can ask for the template points whose normals face the camera
as each hypothesis places it (seen_side, VISIBLE_BACK; off by default).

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
from sc3k_core.preprocess import decimate, farthest_point_sample

ROUNDS = 4
POINTS = 128  # points of each cloud the scores and ICP use
TEMPLATE_POINTS = 1024
TOP_K = 4  # hypotheses refined by ICP
# The first pass over all 1,200 hypotheses: with normals 32 cloud points against 256 template
# points rank as well as 64 against all 1,024 and 5x faster (786 bathtub views: 73.7 against
# 73.8 % within 10 degrees modulo the turns); positions alone need the finer pass (23.4 % at
# 32 / 256 against 34.0 % at 64 / 1,024), which they get
COARSE_POINTS, COARSE_TEMPLATE = 32, 256
NORMAL_WEIGHT = 0.3  # radii per unit of normal difference (0.3 against 1.0 on bathtub views)
NORMAL_NEIGHBOURS = 16
COARSE_KEEP = 16  # hypotheses the two-way score rates after it
KEEP = 0.8  # the template is rebuilt from the clouds that fit it best
ROUND_CLOUDS = 256  # clouds (spread over the set) the template's rounds use; all are aligned last
# A view fits its template as well turned by 180 degrees about an axis (its ICP fit there at
# most this times its fit where it is) when the category looks the same under that turn; the
# turn is declared when half the views do (turns.DECLARE_LEVEL). In the true frames of the
# generated recordings: bathtubs' turn about up 1.01 at the median (97.6 % of the views
# within 1.1), about the other axes 1.5 (16 %); airplanes 1.45 and more (13 % at most)
TURN_FIT_RATIO = 1.1


class Consensus(NamedTuple):
    """The shared frame found for a set of clouds."""

    rotations: np.ndarray  # (V, 3, 3): cloud @ R is the cloud in the shared frame
    template: np.ndarray  # (M, 3) the category template in that frame
    fit: np.ndarray  # (V,) each cloud's trimmed distance to the template (radii)
    rounds: int
    normals: np.ndarray  # (M, 3) the template's unit normals (toward the cameras; 0: none)
    # (V, n, 6) float64: each cloud's decimated rows (positions, normals) placed in the
    # shared frame, as the template was fitted to them (view_turn_masks reads them)
    placed: torch.Tensor | None = None


def rotated(clouds: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """(V, N, 3) float32: each cloud (V, N, 3) @ its rotation (V, 3, 3)."""
    return np.einsum("vnj,vjk->vnk", clouds, rotations).astype(np.float32)


def _template_rows(consensus: Consensus) -> torch.Tensor:
    """(M, 6) float64: the consensus template's positions and normals."""
    return torch.from_numpy(np.concatenate([consensus.template, consensus.normals], 1)).double()


def viewpoints(normalizations) -> np.ndarray:
    """(V, 3): where the camera of each cloud is in its unit sphere, for clouds in the
    sensor's frame (the camera at the origin), from their Normalization (centre, scale)."""
    return np.stack([-np.asarray(n.centre, np.float64) / n.scale for n in normalizations])


def oriented_normals(points: torch.Tensor, cloud: torch.Tensor, camera: torch.Tensor
                     ) -> torch.Tensor:
    """(n, 3) unit normals at points (n, 3) of a cloud (N, 3), each the least-variance axis of
    its NORMAL_NEIGHBOURS nearest cloud points, turned toward the camera (3,)."""
    k = min(NORMAL_NEIGHBOURS, len(cloud))
    near = cloud[torch.cdist(points, cloud).topk(k, largest=False).indices]  # (n, k, 3)
    near = near - near.mean(1, keepdim=True)
    normal = torch.linalg.eigh(near.transpose(1, 2) @ near)[1][:, :, 0]
    facing = ((camera[None] - points) * normal).sum(1)
    return normal * torch.where(facing < 0, -1.0, 1.0).to(normal)[:, None]


def _decimated(clouds: np.ndarray, rng: np.random.Generator,
               cameras: np.ndarray | None = None) -> torch.Tensor:
    """(V, POINTS, 6) float64: each cloud (V, N, 3) farthest-point sampled to POINTS, each
    point with its normal toward the cloud's camera (cameras (V, 3); None: zero normals)."""
    rows = []
    for i, c in enumerate(clouds):
        pts = torch.from_numpy(decimate(c, POINTS, "fps", rng)).double()
        normal = torch.zeros_like(pts) if cameras is None else oriented_normals(
            pts, torch.from_numpy(np.asarray(c, np.float64)),
            torch.from_numpy(cameras[i]).double())
        rows.append(torch.cat([pts, normal], 1))
    return torch.stack(rows)


def _features(q: torch.Tensor) -> torch.Tensor:
    """Rows (..., 6) of positions and normals -> what the Chamfer compares: the positions and
    NORMAL_WEIGHT times the normals."""
    return torch.cat([q[..., :3], NORMAL_WEIGHT * q[..., 3:]], -1)


def _turned(q: torch.Tensor, R: torch.Tensor, t: torch.Tensor | None = None) -> torch.Tensor:
    """Rows q (B, n, 6) turned by R (B, 3, 3) as q @ R (normals too), positions moved by t."""
    pts, normal = q[..., :3] @ R, q[..., 3:] @ R
    return torch.cat([pts if t is None else pts + t[:, None], normal], -1)


def _template_of(rows: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """(TEMPLATE_POINTS, 6): a farthest point sample of placed rows (K, 6), centred."""
    pick = rows[torch.from_numpy(np.asarray(farthest_point_sample(
        rows[:, :3].float().numpy(), TEMPLATE_POINTS, rng)))]
    return torch.cat([pick[:, :3] - pick[:, :3].mean(0), pick[:, 3:]], 1)


def _grid() -> torch.Tensor:
    octa, local = octahedral_grid(1152)
    return torch.from_numpy((octa[:, None] @ local[None]).reshape(-1, 3, 3))


# With seen_side (train.consensus_seen_side) and a known camera, the template's side of the
# two-way score counts only the template points a camera placed as the view's was would see
# (their normal facing it), the nearest VISIBLE_BACK of them: a view from any direction covers
# its own side of the part, not any half of it. Views within 10 degrees of the truth modulo
# the turn about up, against the nearest half of all template points (docs/RESULTS.md, "The
# seen side"): the generated bathtub recordings' views from any direction 40.9-44.0 %
# against 27.2-34.5 (two recordings, two seeds), table views 78.6-89.6 against 83.6-88.0;
# airplanes strictly 80.8 against 43.3 %. Modulo every turn from any direction, 0.6 of the
# seen points gave 46.6 % on the 2-view bathtubs (0.8: 49.6; twice the weight: 45.0), all of
# them 38.2 % on the 4-view ones (0.8: 47.3)
VISIBLE_BACK = 0.8


def _seen_side_cameras(cameras: np.ndarray | None, seen_side: bool) -> torch.Tensor | None:
    """(V, 3) float64: the cameras (V, 3) for align's seen-side score, or None when it is off
    or there is no camera."""
    if cameras is None or not seen_side:
        return None
    return torch.from_numpy(np.asarray(cameras, np.float64))


def _visible(template: torch.Tensor, cameras: torch.Tensor) -> torch.Tensor:
    """(B, m) bool: the template's points (m, 6) whose normal faces each camera (B, 3)."""
    return ((cameras[:, None] - template[None, :, :3]) * template[None, :, 3:]).sum(-1) > 0


def _score(q: torch.Tensor, template: torch.Tensor, keep: float = 0.8,
           back: float = 0.5, cameras: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) trimmed two-way Chamfer of placements q (B, n, 6) against the template (m, 6), on
    positions and weighted normals: the nearest `keep` of the cloud's points to the template
    (a partial view lies on it), and half the weight on the nearest `back` of the template's
    points to the cloud (it must not squeeze into one corner of it). cameras (B, 3): each
    placement's camera in the template's frame; with them (and template normals) the
    template's side counts the nearest VISIBLE_BACK of the points that camera would see."""
    d = torch.cdist(_features(q), _features(template)[None].expand(len(q), -1, -1))
    there = d.min(2).values.sort(1).values[:, : max(1, int(keep * q.shape[1]))].mean(1)
    if cameras is not None and bool(template[:, 3:].any()):
        seen = _visible(template, cameras)  # (B, m)
        back_d = torch.where(seen, d.min(1).values, torch.full_like(d[:, 0], float("inf")))
        order = back_d.sort(1).values
        count = (VISIBLE_BACK * seen.sum(1)).clamp(min=1).floor()  # (B,)
        rank = torch.arange(order.shape[1], device=order.device)[None]
        use = rank < count[:, None]
        near = torch.where(use, order, torch.zeros_like(order)).sum(1) / count
        return there + 0.5 * near
    near = d.min(1).values.sort(1).values[:, : max(1, int(back * template.shape[0]))].mean(1)
    return there + 0.5 * near


def _icp(q: torch.Tensor, template: torch.Tensor, iters: int = 5, keep: float = 0.8):
    """Rigid trimmed ICP of placements q (k, n, 6) onto the template (m, 6), all k at once,
    matched on positions and normals, solved on positions -> (R (k, 3, 3), t (k, 3)):
    q's points @ R^T + t lie on the template."""
    k, n, _ = q.shape
    R = torch.eye(3, dtype=q.dtype).expand(k, 3, 3).clone()
    t = torch.zeros(k, 3, dtype=q.dtype)
    m = max(1, int(keep * n))
    target = _features(template)[None].expand(k, -1, -1)
    for _ in range(iters):
        moved = _turned(q, R.transpose(1, 2), t)
        dist, idx = torch.cdist(_features(moved), target).min(2)  # (k, n)
        near = dist.topk(m, dim=1, largest=False).indices  # (k, m) the nearest share counts
        fit = procrustes(torch.gather(q[..., :3], 1, near[..., None].expand(-1, -1, 3)),
                         template[:, :3][torch.gather(idx, 1, near)])
        R, t = fit.R, fit.T
    return R, t


def _coarse(q: torch.Tensor, template: torch.Tensor, cameras: torch.Tensor | None = None
            ) -> torch.Tensor:
    """(G,) a cheaper first score of placements q (G, n, 6), cameras (G, 3) as for _score:
    the two-way score of COARSE_POINTS of the cloud's points against COARSE_TEMPLATE of the
    template's (with normals; twice the cloud's points against the whole template without),
    in float32."""
    normals = bool(template[:, 3:].any())
    few = q[:, :: max(1, q.shape[1] // (COARSE_POINTS if normals else 2 * COARSE_POINTS))]
    if normals:
        template = template[torch.from_numpy(np.linspace(0, len(template) - 1, COARSE_TEMPLATE)
                                             .round().astype(np.int64))]
    return _score(few.float(), template.float(),
                  cameras=None if cameras is None else cameras.float()).double()


def align(clouds: torch.Tensor, template: torch.Tensor, grid: torch.Tensor,
          cameras: torch.Tensor | None = None
          ) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """Each cloud's rows (V, n, 6) aligned to the template (m, 6) -> (R (V, 3, 3): cloud @ R
    in the template's frame, t (V, 3), fit (V,)); cameras (V, 3): each cloud's camera in its
    own frame (viewpoints), for the score's seen side. Every hypothesis is rated cheaply
    (_coarse), the best COARSE_KEEP by the two-way score, the best TOP_K of those refined by
    ICP."""
    frames = principal_frames(clouds[..., :3].float()).double()
    out_R, out_t, out_fit = [], [], []
    for i, (x, P) in enumerate(zip(clouds, frames)):
        hyps = P[None] @ grid  # (G, 3, 3): x @ H is x in that hypothesis' frame
        q = _turned(x[None].expand(len(hyps), -1, -1), hyps)
        # (G, 3): the cloud's camera in each hypothesis' frame, as its points
        cam = None if cameras is None else (cameras[i][None, None] @ hyps)[:, 0]
        keep = _coarse(q, template, cam).topk(COARSE_KEEP, largest=False).indices
        rated = _score(q[keep], template, cameras=None if cam is None else cam[keep])
        top = keep[rated.topk(TOP_K, largest=False).indices]
        R, t = _icp(q[top], template)
        camt = None if cam is None else (cam[top][:, None] @ R.transpose(1, 2))[:, 0] + t
        fits = _score(_turned(q[top], R.transpose(1, 2), t), template, cameras=camt)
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
                     progress=lambda text: None, cameras: np.ndarray | None = None,
                     seen_side: bool = False) -> Consensus:
    """The shared frame of clouds (V, N, 3), each centred in its unit sphere (the model's
    input path) -> Consensus. cameras (V, 3): each cloud's camera in its unit sphere
    (viewpoints), for normals toward it; None: positions only. seen_side: the score's
    template side asks for what each placement's camera would see (train.consensus_seen_side).
    Deterministic for a seed."""
    rng = np.random.default_rng(seed)
    x = _decimated(clouds, rng, cameras)
    grid = _grid().double()
    # the first template: a spread of clouds, each in its principal frame, signs by moments
    start = torch.cat([_turned(c[None], _named_axes(c[:, :3])[None])[0]
                       for c in x[:: max(1, len(x) // 40)]])
    template = _template_of(start, rng)
    step = max(1, -(-len(x) // ROUND_CLOUDS))
    sample = x[::step]
    cams = _seen_side_cameras(cameras, seen_side)
    for r in range(rounds):
        R, t, fit = align(sample, template, grid, None if cams is None else cams[::step])
        placed = _turned(sample, R, t)
        good = torch.from_numpy(fit <= np.quantile(fit, KEEP))
        template = _template_of(placed[good].reshape(-1, 6), rng)
        progress(f"consensus round {r + 1}/{rounds}: median fit {np.median(fit):.4f}")
    template = _turned(template[None], _named_axes(template[:, :3])[None])[0]
    R, t, fit = align(x, template, grid, cams)
    return Consensus(R.numpy(), template[:, :3].float().numpy(), fit, rounds,
                     template[:, 3:].float().numpy(), _turned(x, R, t))


def turn_masks(placed: torch.Tensor, template: torch.Tensor, chunk: int = 64) -> np.ndarray:
    """(V, 3) bool: whether each placed cloud's rows (V, n, 6) fit the template (m, 6) as well
    turned by 180 degrees about x, y, z (turns.TURNS[1:], about the template's centre) as
    where they are: the score after ICP from the turned placement at most TURN_FIT_RATIO
    times the score after ICP from the placement itself."""
    from sc3k_core.turns import TURNS
    turns = torch.from_numpy(TURNS).to(placed)
    fits = np.zeros((len(placed), len(turns)))
    for i in range(0, len(placed), chunk):  # ICP's distances are (chunk, n, m)
        q = placed[i:i + chunk]
        for k, T in enumerate(turns):
            start = _turned(q, T.expand(len(q), 3, 3))
            R, t = _icp(start, template)
            fits[i:i + chunk, k] = _score(_turned(start, R.transpose(1, 2), t), template).numpy()
    return fits[:, 1:] <= TURN_FIT_RATIO * np.maximum(fits[:, :1], 1e-12)


def view_turn_masks(consensus: Consensus) -> np.ndarray:
    """(V, 3) bool: turn_masks of the consensus' placed clouds against its template (the
    declaration reads them once, at the end of a run)."""
    return turn_masks(consensus.placed, _template_rows(consensus))


def aligned_to(clouds: np.ndarray, consensus: Consensus, seed: int = 0,
               cameras: np.ndarray | None = None, seen_side: bool = False
               ) -> tuple[np.ndarray, np.ndarray]:
    """Other clouds (V, N, 3) aligned to a consensus' template (the val split's), cameras and
    seen_side as for consensus_frames -> (rotations (V, 3, 3), fit (V,))."""
    x = _decimated(clouds, np.random.default_rng(seed), cameras)
    R, _, fit = align(x, _template_rows(consensus), _grid().double(),
                      _seen_side_cameras(cameras, seen_side))
    return R.numpy(), fit


def rebuilt(clouds: np.ndarray, consensus: Consensus, turns: np.ndarray, seed: int = 0,
            cameras: np.ndarray | None = None, chunk: int = 64) -> Consensus:
    """The consensus with each cloud (V, N, 3, in its own frame as given to consensus_frames)
    turned further by turns (V, 3, 3) in the shared frame, and the template rebuilt from the
    turned clouds: each placed by ICP onto the old template from its turned pose (the old
    template holds both sides of every turn it declares, so a turned cloud fits it where it
    is), the best KEEP of them sampled (placed: those placements). The frame is kept, not
    named again. The rotations are the consensus' times the turns (ICP's small
    correction only places the clouds for the template), and fit is each cloud's score
    against the old template, which chose the best KEEP."""
    rng = np.random.default_rng(seed)
    x = _decimated(clouds, rng, cameras)
    old = _template_rows(consensus)
    R = torch.from_numpy(np.asarray(consensus.rotations, np.float64)
                         @ np.asarray(turns, np.float64))
    placed, fit = [], []
    for i in range(0, len(x), chunk):  # ICP's distances are (chunk, n, M): bounded memory
        q = _turned(x[i:i + chunk], R[i:i + chunk])
        dR, t = _icp(q, old)
        moved = _turned(q, dR.transpose(1, 2), t)
        placed.append(moved)
        fit.append(_score(moved, old).numpy())
    placed, fit = torch.cat(placed), np.concatenate(fit)
    good = torch.from_numpy(fit <= np.quantile(fit, KEEP))
    template = _template_of(placed[good].reshape(-1, 6), rng)
    return Consensus(R.numpy(), template[:, :3].float().numpy(), fit, consensus.rounds,
                     template[:, 3:].float().numpy(), placed)
