"""The one path from a raw cloud to the model's input, shared by training, inference,
evaluation, the CLI and the demo: finite filter -> size check -> normalisation -> decimation.

``prepare_cloud`` does the part that depends on the cloud only (the node runs it on arrival so
rejections are counted exactly); ``model_input`` adds the decimation to the model's size. The
normalisation is kept with the result so keypoints can be mapped back to the input frame
(docs/ARCHITECTURE.md, "The data path").
"""
from __future__ import annotations

import time
from typing import NamedTuple

import fpsample
import numpy as np


DECIMATION_METHODS = ("fps", "random_fps", "voxel_fps", "random")


class InputError(ValueError):
    """A cloud that cannot be used (too few points, degenerate, ...); the message says why."""


class Normalization(NamedTuple):
    """points_normalised = (points - centre) / scale; keeps the inverse."""

    centre: np.ndarray  # (3,) float64
    scale: float

    def apply(self, points: np.ndarray) -> np.ndarray:
        return ((np.asarray(points, np.float64) - self.centre) / self.scale).astype(np.float32)

    def invert(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, np.float64) * self.scale + self.centre


def finite_points(points: np.ndarray) -> np.ndarray:
    """(N, >=3) array -> (M, 3) float32 rows whose x, y, z are all finite.

    No copy when the input is already a C-contiguous float32 (N, 3) array without NaN/inf
    (the common sensor case)."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InputError(f"expected an (N, 3) array, got shape {pts.shape}")
    pts = np.ascontiguousarray(pts[:, :3], dtype=np.float32)
    finite = np.isfinite(pts)
    if finite.all():  # flat test first: 50x cheaper than the per-row reduction
        return pts
    return pts[finite.all(1)]


def strided_indices(total: int, n: int) -> np.ndarray:
    """Indices (min(n, total),) of an evenly strided subset of `total` points, first and last
    included: a fixed, deterministic subset (the frame scorer's, ICP's, the symmetry
    test's)."""
    if total <= n:
        return np.arange(total)
    return np.linspace(0, total - 1, n).astype(np.int64)


def farthest_point_sample(points: np.ndarray, n: int, rng: np.random.Generator | None = None
                          ) -> np.ndarray:
    """Indices (n,) of a farthest point sample of points (N, 3); N >= n.

    Uses fpsample's bucket (QuickFPS) sampler, exact FPS in ~O(N log N).
    """
    start = 0 if rng is None else int(rng.integers(len(points)))
    if n >= len(points):
        return np.arange(len(points))
    # The bucket tree's height only changes the speed (the sample is exact FPS either way):
    # 4 below 4,096 points, 5 above, 7 for very large clouds (docs/PERFORMANCE.md, "What was
    # tried, kept or dropped": FPS tree height).
    height = 4 if len(points) < 4096 else (5 if len(points) < 65536 else 7)
    # fpsample works in float32/float64 and cannot handle huge magnitudes well; points here
    # are already finite.
    idx = fpsample.bucket_fps_kdline_sampling(points, n, h=height, start_idx=start)
    return np.asarray(idx, dtype=np.int64)


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the first seen), (M,)."""
    cells = np.floor((points - points.min(0)) / voxel).astype(np.int64)
    dims = cells.max(0) + 1
    # One integer key per cell: 1-D unique is ~10x faster than unique over rows.
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    _, idx = np.unique(keys, return_index=True)
    return np.sort(idx)


def decimate(points: np.ndarray, n: int, method: str = "fps",
             rng: np.random.Generator | None = None) -> np.ndarray:
    """(N, 3) -> (n, 3) float32.

    Fewer than n points are padded by resampling existing points (the network needs exactly
    n). fps: exact farthest point sampling; random_fps: FPS on a uniform subset of 4n points;
    voxel_fps: a voxel grid first brings large clouds to about 4n points (evens out the
    density of near and far surfaces), then FPS; random: uniform subset.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    pts = np.asarray(points, dtype=np.float32)
    N = len(pts)
    if N == 0:
        raise InputError("cannot decimate an empty cloud")
    if N < n:
        extra = rng.integers(0, N, n - N)
        return np.concatenate([pts, pts[extra]], 0)
    if method == "random":
        return pts[rng.choice(N, n, replace=False)]
    if method == "random_fps" and N > 4 * n:
        # Exact FPS on a uniform 4n subset: on dense sensor clouds nearly the same spread as
        # FPS on everything, at a fraction of the cost (the benchmark measures both).
        pts = pts[rng.choice(N, 4 * n, replace=False)]
    if method == "voxel_fps" and N > 4 * n:
        extent = float(np.max(pts.max(0) - pts.min(0)))
        # Voxel size chosen so a surface of this extent leaves about 4n occupied cells.
        voxel = extent / np.sqrt(4.0 * n) if extent > 0 else 1.0
        keep = voxel_downsample(pts, voxel)
        if len(keep) >= n:
            pts = pts[keep]
    elif method not in DECIMATION_METHODS:
        raise InputError(f"unknown decimation method '{method}' (use one of {DECIMATION_METHODS})")
    return pts[farthest_point_sample(pts, n, rng)]


def normalize(points: np.ndarray, min_extent: float = 1e-9) -> tuple[np.ndarray, Normalization]:
    """Finite float32 points (N, 3) -> (points in the unit sphere (N, 3) float32, Normalization).

    Centre = mean, scale = largest distance from it. The centre is rounded to float32 before
    subtracting, so ``points - centre`` is exact to float32 rounding of the *result*: huge
    coordinates (1e6) keep the precision the float32 input had. Rejects degenerate clouds.
    """
    pts = np.asarray(points, dtype=np.float32)
    if len(pts) == 0:
        raise InputError("empty cloud")
    # Column by column: a float64 sum over a strided column is ~7x faster than mean(axis=0).
    centre = np.array([pts[:, k].sum(dtype=np.float64) for k in range(3)]) / len(pts)
    centre = centre.astype(np.float32)
    local = pts - centre
    radius = float(np.sqrt(np.einsum("ij,ij->i", local, local).max()))
    if not np.isfinite(radius) or radius <= min_extent * max(1.0, float(np.abs(centre).max())):
        raise InputError("degenerate cloud: all points coincide")
    local *= np.float32(1.0 / radius)
    return local, Normalization(centre.astype(np.float64), radius)


class PreparedCloud(NamedTuple):
    """A usable cloud: finite, enough points, not degenerate, in its unit sphere."""

    points: np.ndarray  # (M, 3) float32, (input - centre) / scale
    normalization: Normalization
    prepare_ms: float  # time spent in prepare_cloud


class ModelInput(NamedTuple):
    """What the network is fed for one cloud."""

    points: np.ndarray  # (n, 3) float32, decimated, in the cloud's unit sphere
    normalization: Normalization  # of the whole (finite) cloud, before decimation
    num_finite: int  # finite points before decimation


def prepare_cloud(points: np.ndarray, min_points: int = 3) -> PreparedCloud:
    """(N, >=3) raw points, any frame and units -> PreparedCloud. Raises InputError for a cloud
    that cannot be used (too few finite points, degenerate)."""
    t0 = time.perf_counter()
    return prepare_finite(finite_points(points), min_points, t0)


def prepare_finite(points: np.ndarray, min_points: int = 3, started: float | None = None
                   ) -> PreparedCloud:
    """prepare_cloud for points already known finite, (N, 3) float32 (a decoded PointCloud2:
    msg_tools.cloud_decode drops the non-finite rows), without a second finite filter.
    started: perf_counter when preparing began (for prepare_ms)."""
    t0 = time.perf_counter() if started is None else started
    if len(points) < min_points:
        raise InputError(f"cloud has {len(points)} finite points, fewer than min_points="
                         f"{min_points}")
    # Normalise before sampling so huge coordinates (1e6) keep float32 precision.
    local, norm = normalize(points)
    return PreparedCloud(local, norm, 1e3 * (time.perf_counter() - t0))


def model_input(prepared: PreparedCloud, num_points: int, method: str = "random_fps",
                rng: np.random.Generator | None = None) -> ModelInput:
    """A PreparedCloud -> the model's (num_points, 3) input: its normalised points decimated
    with `method` (training data uses "fps", the node "random_fps")."""
    sample = decimate(prepared.points, num_points, method, rng)
    return ModelInput(sample, prepared.normalization, len(prepared.points))


def normalization_of(points: np.ndarray, min_extent: float = 1e-9) -> Normalization:
    """Centre (mean) and unit-sphere scale of a cloud (N, 3); rejects degenerate clouds."""
    return normalize(points, min_extent)[1]
