"""How sure an estimated object pose is, as a ROS pose covariance (numpy only).

6 x 6, row-major, order (x, y, z, rotation about X, Y, Z), both blocks in the parent (input)
frame, as geometry_msgs/PoseWithCovariance defines it:
- position: isotropic, sigma = max(residual, floor) * length_scale (the keypoint alignment RMS,
  measured in the cloud's unit sphere, brought back to the input's units);
- orientation: isotropic sigma^2 = max(residual, floor)^2 + ((1 - confidence) * pi / 2)^2 (the
  alignment error plus the frame scorer's doubt: confidence 0.5 reads as about 45 degrees),
  plus pi^2 * a a^T for each near-symmetry axis a: the object looks the same turned 180 degrees
  about a, so a grasp planner should read the rotation about a as free; plus p pi^2 * a a^T
  for each declared alternative (the pose turned 180 degrees about its axis a, with
  probability p): the expected squared rotation error about a when the truth is the
  alternative with that probability.
A pose the trust gate withheld (keypoint_node's min_pose_confidence / max_pose_residual) keeps
its estimate but reads as unusable: withheld_covariance adds pi^2 to every rotation variance
(no orientation information) and multiplies the position variances by WITHHELD_POSITION_GAIN.
"""
from __future__ import annotations

import numpy as np


RESIDUAL_FLOOR = 1e-3  # a perfect alignment still has sensor noise: never a zero variance
WITHHELD_POSITION_GAIN = 100.0  # a withheld pose's position sigma: 10 x the estimate's


def pose_covariance(residual: float, length_scale: float, confidence: float,
                    symmetry_axes=None, alternatives=()) -> np.ndarray:
    """(6, 6) symmetric positive semi-definite covariance (see the module docstring).

    residual: alignment RMS in unit-sphere units; length_scale: input units per unit-sphere
    unit (the cloud's radius); confidence in [0, 1] (clipped); symmetry_axes: (M, 3) directions
    in the parent frame (normalised here; zero or non-finite rows ignored); alternatives:
    (axis (3,), probability) of each declared alternative, the axis in the parent frame."""
    r = float(residual)
    r = max(r, RESIDUAL_FLOOR) if np.isfinite(r) else 1.0  # a NaN must not poison the matrix
    scale = abs(float(length_scale)) if np.isfinite(length_scale) else 1.0
    c = float(np.clip(confidence, 0.0, 1.0)) if np.isfinite(confidence) else 0.0
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.eye(3) * (r * scale) ** 2
    rot = np.eye(3) * (r ** 2 + ((1.0 - c) * np.pi / 2.0) ** 2)
    axes = np.zeros((0, 3)) if symmetry_axes is None else \
        np.asarray(symmetry_axes, np.float64).reshape(-1, 3)
    weighted = [(a, 1.0) for a in axes] + [
        (np.asarray(a, np.float64).reshape(3), float(np.clip(p, 0.0, 1.0)) if np.isfinite(p)
         else 1.0) for a, p in alternatives]
    for a, weight in weighted:
        n = np.linalg.norm(a)
        if np.isfinite(n) and n > 1e-9:
            a = a / n
            rot += weight * np.pi ** 2 * np.outer(a, a)
    cov[3:, 3:] = rot
    return cov


def withheld_covariance(covariance: np.ndarray) -> np.ndarray:
    """The covariance (6, 6) of a pose the trust gate withheld: no orientation information
    (pi^2 added to the rotation block's diagonal), position variances times
    WITHHELD_POSITION_GAIN."""
    cov = np.array(covariance, np.float64, copy=True)
    cov[:3, :3] *= WITHHELD_POSITION_GAIN
    cov[3:, 3:] += np.eye(3) * np.pi ** 2
    return cov
