"""Training / evaluation augmentations on (N, 3) float32 clouds (numpy, seedable), and the
camera geometry of the evaluation's deployment protocols (docs/ARCHITECTURE.md, Evaluation).

Convention: points are rows, a rotation R acts as ``points @ R.T``.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from sc3k_core.geometry import axis_rotation
from sc3k_core.preprocess import decimate, normalize


# Katz, Tal & Basri 2007 spherical-flip radius, in units of the largest point distance from the
# viewpoint (docs/ARCHITECTURE.md, Evaluation). Larger radii call more points visible; at 100
# a bathtub seen from 3 radii keeps ~36 % of its points, at 10^2.5 ~48 % (about the near half,
# as a camera sees).
HPR_RADIUS_FACTOR = 10 ** 2.5
CAMERA_DISTANCE = 3.0  # object radii from the object's centre
TABLE_ELEVATION_DEG = (15.0, 75.0)  # camera height above the horizon, table protocol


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
                         radius_factor: float = HPR_RADIUS_FACTOR) -> np.ndarray:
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
                        distance: float = CAMERA_DISTANCE) -> np.ndarray:
    """The part of a (unit-scale) cloud seen from a random viewpoint at `distance` from its
    centre, (M, 3) with M < N."""
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    centre = points.mean(0)
    idx = hidden_point_removal(points, centre + distance * direction)
    return points[idx] if len(idx) >= 16 else points


def random_subset(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points (n, 3) drawn without replacement from points (N, 3); all of them if N <= n."""
    if n <= 0 or len(points) <= n:
        return points
    return points[np.sort(rng.choice(len(points), n, replace=False))]


def look_at(camera: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) from the world into the optical frame of a camera at `camera` (3,)
    looking at the origin (x right, y down, z forward, as ROS optical frames); `up` (3,) is the
    world's up, not parallel to the line of sight. Rows: right, down, forward."""
    forward = -np.asarray(camera, np.float64) / np.linalg.norm(camera)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(forward, right), forward])


def table_camera(rng: np.random.Generator, up_axis: int = 1,
                 elevation_deg: tuple = TABLE_ELEVATION_DEG,
                 distance: float = CAMERA_DISTANCE) -> tuple[np.ndarray, np.ndarray]:
    """A camera at a uniform azimuth, elevation uniform in elevation_deg above the horizon,
    `distance` from the origin. Returns (position (3,), world -> optical frame rotation (3, 3))."""
    az = rng.uniform(0.0, 2.0 * np.pi)
    el = np.deg2rad(rng.uniform(*elevation_deg))
    h1, h2 = (up_axis + 1) % 3, (up_axis + 2) % 3
    direction = np.zeros(3)
    direction[h1], direction[h2] = np.cos(el) * np.cos(az), np.cos(el) * np.sin(az)
    direction[up_axis] = np.sin(el)
    up = np.eye(3)[up_axis]
    return distance * direction, look_at(distance * direction, up)


def table_view(points: np.ndarray, rng: np.random.Generator, up_axis: int = 1,
               partial: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The `table` protocol: the object (canonical, centred, unit radius, (N, 3)) stands upright
    on a table, turned by a uniform yaw about up_axis, seen by table_camera(); with partial only
    the points visible from the camera (hidden point removal).

    Returns (view (M, 3) float32 in the camera's optical frame, centred on the object's centre
    rather than the camera, R (3, 3)) with view = points[visible] @ R.T. The gravity direction
    in the view frame is R[:, up_axis] (what an up prior would be given)."""
    yaw = axis_rotation(rng.uniform(0.0, 2.0 * np.pi), up_axis)[0]
    camera, R_cam = table_camera(rng, up_axis)
    world = points.astype(np.float64) @ yaw.T
    if partial:
        world = world[hidden_point_removal(world, camera)]
    R = R_cam @ yaw
    return (world @ R_cam.T).astype(np.float32), R


def any_view(points: np.ndarray, rotation: np.ndarray, rng: np.random.Generator,
             partial: bool = True) -> np.ndarray:
    """Partial `so3`: the object (N, 3) turned by rotation (3, 3), seen by a camera in a uniform
    direction CAMERA_DISTANCE away (all points when not partial). Returns (M, 3) float32,
    points[visible] @ rotation.T."""
    view = points.astype(np.float64) @ np.asarray(rotation).T
    if partial:
        direction = rng.normal(size=3)
        view = view[hidden_point_removal(view, CAMERA_DISTANCE * direction
                                         / np.linalg.norm(direction))]
    return view.astype(np.float32)


def axis_scaled(points: np.ndarray, axis_scale: float, rng: np.random.Generator) -> np.ndarray:
    """A unit-sphere cloud (N, 3) stretched along x, y and z by factors log-uniform in
    [1 / (1 + axis_scale), 1 + axis_scale], re-centred on its mean and scaled back into the
    unit sphere (preprocess.normalize, as every cloud). Returns (N, 3) float32. Axis-aligned,
    so the canonical frame and any 180-degree self-symmetry about the axes are kept."""
    bound = np.log1p(axis_scale)
    factors = np.exp(rng.uniform(-bound, bound, 3))
    return normalize(points.astype(np.float64) * factors)[0]


def augment_view(points: np.ndarray, rotation: np.ndarray, rng: np.random.Generator,
                 num_points: int, noise_sigma: float = 0.0, partial: bool = False,
                 decimate_to: int = 0) -> np.ndarray:
    """One training / evaluation view: (partial) -> (decimate) -> rotate -> noise, resampled
    to exactly num_points. points: (N, 3); rotation: (3, 3). Returns (num_points, 3)."""
    pts = single_view_partial(points, rng) if partial else points
    pts = _resampled(pts, num_points, decimate_to, rng)
    pts = (pts.astype(np.float64) @ rotation.T).astype(np.float32)
    return add_noise(pts, noise_sigma, rng)


def table_training_view(points: np.ndarray, rng: np.random.Generator, num_points: int,
                        noise_sigma: float = 0.0, decimate_to: int = 0, up_axis: int = 1
                        ) -> tuple[np.ndarray, np.ndarray]:
    """A training view as the deployment's camera sees it: table_view's partial view of the
    upright object (N, 3) -> (decimate) -> noise, resampled to num_points. Returns (view
    (num_points, 3), R (3, 3)) with view ~ points @ R.T (R: the yaw and the camera, drawn
    here)."""
    view, R = table_view(points, rng, up_axis, partial=True)
    return add_noise(_resampled(view, num_points, decimate_to, rng), noise_sigma, rng), R


def _resampled(pts: np.ndarray, num_points: int, decimate_to: int, rng: np.random.Generator
               ) -> np.ndarray:
    """Optionally decimated to decimate_to points, then to exactly num_points (FPS, or padded
    by repeats when fewer)."""
    if decimate_to and decimate_to < len(pts):
        pts = decimate(pts, decimate_to, "fps", rng)
    return decimate(pts, num_points, "fps", rng) if len(pts) != num_points else pts
