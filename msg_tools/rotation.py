"""Rotations in numpy alone: the nearest rotation to a matrix, and rotation <-> quaternion for
geometry_msgs. The one nearest-rotation projection of the project: sc3k_core's estimator and
tracking use it too (numpy only, so every layer may)."""
from __future__ import annotations

import numpy as np


def nearest_rotations(M: np.ndarray) -> np.ndarray:
    """The proper rotations (..., 3, 3) nearest (Frobenius) to the matrices M (..., 3, 3): U
    diag(1, 1, d) V^T of M's SVD, d the sign of det(U V^T). d is taken as +1 where the
    determinant is not negative (0 for a rank-deficient or NaN-free degenerate input), so
    the result is always a rotation, never a reflection or a zero column."""
    U, _, Vt = np.linalg.svd(np.asarray(M, np.float64))
    d = np.where(np.linalg.det(U @ Vt) < 0.0, -1.0, 1.0)
    return U @ (Vt * np.stack([np.ones_like(d), np.ones_like(d), d], -1)[..., :, None])


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> unit quaternion (w, x, y, z), w >= 0 (Shepperd's method).

    The input is re-orthonormalised first (nearest_rotations), so a slightly non-orthogonal
    matrix still gives a valid, normalised quaternion."""
    R = nearest_rotations(R)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-12))
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> (3, 3)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
