"""Self-symmetries of an object from its cloud alone (docs/ARCHITECTURE.md, Evaluation:
"modulo self-symmetry").

A cloud is a sample of a surface, so even a perfectly symmetric object never maps point for
point onto itself. The test therefore compares against the sampling floor: split the points
at random into halves a and b (two independent samples of the same surface); floor = the
symmetric mean nearest-neighbour distance between a and b. A turn S is a self-symmetry when
turning b by S leaves it as close to a as b itself was: d(a, S b) <= ratio x floor.

Conventions: points are rows, a turn acts as ``points @ S.T`` about an axis through the
cloud's centroid (the origin of the normalised frame the evaluation works in). The candidate
turns are the 180-degree turns about the canonical x, y and z axes; each is its own inverse,
so S and S^-1 name the same turn. Nothing here looks at a model: it is geometry only, and the
estimator can run the same test on an observed cloud in its estimated canonical frame.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


# 180-degree turns about x, y, z: (3, 3, 3), AXIS_TURNS[k] turns about axis k.
AXIS_TURNS = np.stack([np.diag(s).astype(np.float64) for s in
                       ((1, -1, -1), (-1, 1, -1), (-1, -1, 1))])
DEFAULT_RATIO = 1.5  # docs/ARCHITECTURE.md, Evaluation


def symmetric_nn_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean nearest-neighbour distance of a (A, 3) to b (B, 3) and of b to a, averaged.

    Both sides count: a one-sided distance would call a turn symmetric when the turned half
    covers a but also puts points where the object has none."""
    d_ab, _ = cKDTree(b).query(a)
    d_ba, _ = cKDTree(a).query(b)
    return 0.5 * (float(d_ab.mean()) + float(d_ba.mean()))


def _halves(points: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Centroid-centred float64 points (N, 3) split at random into two halves (N//2, 3) and
    (N - N//2, 3)."""
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 4:
        raise ValueError(f"need an (N >= 4, 3) cloud, got shape {pts.shape}")
    pts = pts - pts.mean(0)
    perm = rng.permutation(len(pts))
    half = len(pts) // 2
    return pts[perm[:half]], pts[perm[half:]]


def turn_ratios(points: np.ndarray, turns: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """d(a, S b) / d(a, b) for each turn S (T, 3, 3) over one random split of points (N, 3),
    (T,). 1 = as close as two samples of the same surface; the floor is shared by all turns.

    Two trees serve every turn: a rotation keeps distances, so b's turned points' nearest
    neighbours in a are found as before and a's nearest neighbours in S b are those of
    a @ S (= S^-1 a, rows) in b: one query per half for all turns (the same numbers as a
    symmetric_nn_distance per turn, about 4x faster for the three axis turns)."""
    a, b = _halves(points, rng)
    turns = np.concatenate([np.eye(3)[None], np.asarray(turns, np.float64)])  # floor first
    # (T+1, |b|): distance of each turned b point to a; (T+1, |a|): of each a point to S b.
    d_ba = cKDTree(a).query(np.concatenate([b @ S.T for S in turns]))[0].reshape(len(turns), -1)
    d_ab = cKDTree(b).query(np.concatenate([a @ S for S in turns]))[0].reshape(len(turns), -1)
    d = 0.5 * (d_ab.mean(1) + d_ba.mean(1))
    if d[0] <= 0:  # every point duplicated: halves coincide, any ratio would be 0 / 0
        raise ValueError("degenerate cloud: the two halves coincide (floor 0)")
    return d[1:] / d[0]


def self_symmetry_mask(points: np.ndarray, rng: np.random.Generator,
                       ratio: float = DEFAULT_RATIO) -> np.ndarray:
    """(3,) bool: which of AXIS_TURNS (180 degrees about x, y, z) are self-symmetries of the
    clean canonical cloud points (N, 3); all False for a degenerate cloud."""
    try:
        return turn_ratios(points, AXIS_TURNS, rng) <= ratio
    except ValueError:
        return np.zeros(len(AXIS_TURNS), bool)


def self_symmetries(points: np.ndarray, ratio: float = DEFAULT_RATIO,
                    rng: np.random.Generator | None = None,
                    turns: np.ndarray = AXIS_TURNS) -> np.ndarray:
    """The turns among `turns` (T, 3, 3; default the 180-degree turns about x, y, z) that map
    the clean canonical cloud points (N, 3) onto itself, (S, 3, 3) with 0 <= S <= T; identity
    not included."""
    rng = rng if rng is not None else np.random.default_rng(0)
    keep = turn_ratios(points, turns, rng) <= ratio
    return np.asarray(turns, np.float64)[keep]


def symmetry_masks(clouds, seed: int) -> np.ndarray:
    """(R, 3) bool: each clean canonical cloud's (R clouds (N, 3)) 180-degree
    self-symmetries about x, y, z (self_symmetry_mask; cloud i draws from its own random
    stream (seed, i)). The training losses' symmetry rule and the declared turns
    (turns.declare) read them."""
    return np.stack([self_symmetry_mask(c, np.random.default_rng([seed, i]))
                     for i, c in enumerate(clouds)]) if len(clouds) else np.zeros((0, 3), bool)
