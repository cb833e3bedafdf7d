"""Training / evaluation augmentations on (N, 3) float32 clouds (numpy, seedable)."""
from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .preprocess import decimate


def add_noise(points: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Isotropic Gaussian noise of standard deviation sigma (normalised units)."""
    if sigma <= 0:
        return points
    return (points + rng.normal(0.0, sigma, points.shape)).astype(np.float32)


def dense_resample(points: np.ndarray, n: int, sigma: float, rng: np.random.Generator
                   ) -> np.ndarray:
    """A denser cloud (n, 3) of the same surface: points drawn with replacement, each moved by
    Gaussian noise sigma (so no two coincide), like a depth sensor's dense, noisy sampling."""
    return (points[rng.integers(0, len(points), n)] + rng.normal(0.0, sigma, (n, 3))
            ).astype(np.float32)


def hidden_point_removal(points: np.ndarray, viewpoint: np.ndarray,
                         radius_factor: float = 100.0) -> np.ndarray:
    """Indices of the points visible from viewpoint (Katz et al. 2007, spherical flipping).

    points: (N, 3); viewpoint: (3,). Returns sorted indices (M,).
    """
    p = points.astype(np.float64) - viewpoint
    norms = np.linalg.norm(p, axis=1, keepdims=True).clip(1e-12)
    radius = norms.max() * radius_factor
    flipped = p + 2.0 * (radius - norms) * p / norms
    try:
        hull = ConvexHull(np.vstack([flipped, np.zeros((1, 3))]))
    except QhullError:
        return np.arange(len(points))
    visible = hull.vertices[hull.vertices < len(points)]
    return np.sort(visible)


def single_view_partial(points: np.ndarray, rng: np.random.Generator,
                        distance: float = 3.0) -> np.ndarray:
    """The part of a (unit-scale) cloud seen from a random viewpoint at `distance` from its
    centre, (M, 3) with M < N."""
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    centre = points.mean(0)
    idx = hidden_point_removal(points, centre + distance * direction)
    return points[idx] if len(idx) >= 16 else points


def augment_view(points: np.ndarray, rotation: np.ndarray, rng: np.random.Generator,
                 num_points: int, noise_sigma: float = 0.0, partial: bool = False,
                 decimate_to: int = 0) -> np.ndarray:
    """One training / evaluation view: (partial) -> (decimate) -> rotate -> noise, resampled
    to exactly num_points. points: (N, 3); rotation: (3, 3). Returns (num_points, 3)."""
    pts = points
    if partial:
        pts = single_view_partial(pts, rng)
    if decimate_to and decimate_to < len(pts):
        pts = decimate(pts, decimate_to, "fps", rng)
    pts = decimate(pts, num_points, "fps", rng) if len(pts) != num_points else pts
    pts = (pts.astype(np.float64) @ rotation.T).astype(np.float32)
    return add_noise(pts, noise_sigma, rng)
