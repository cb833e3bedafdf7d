"""Rotations and batched, differentiable Procrustes alignment.

Convention: point sets are row vectors, a rotation R acts as ``points @ R.T``.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch


class SimilarityTransform(NamedTuple):
    """Result of Procrustes alignment: ``Y ~= s * X @ R.T + T``.

    R: (B, 3, 3) rotation, det +1.  T: (B, 3) translation.  s: (B,) scale (1 when not fitted).
    residual: (B,) RMS distance between the aligned X and Y.
    """

    R: torch.Tensor
    T: torch.Tensor
    s: torch.Tensor
    residual: torch.Tensor


# A distinct, tiny diagonal (relative to |H|) keeps the singular values of the 3x3 cross-covariance
# apart, so the SVD gradient (which divides by their differences) stays finite for coincident
# or collinear sets. Its effect on the rotation of a well-conditioned set is below 1e-6.
_SVD_JITTER = torch.tensor([3e-7, 2e-7, 1e-7], dtype=torch.float64)


def procrustes(X: torch.Tensor, Y: torch.Tensor, with_scale: bool = False,
               centered: bool = True) -> SimilarityTransform:
    """Best rotation (optionally + translation and scale) mapping X onto Y.

    X, Y: (B, K, 3) corresponding point sets (or (K, 3), treated as B = 1).
    centered: fit a translation (Kabsch); False fits a rotation about the origin only.
    Degenerate sets (all points coincident, collinear) give a finite, arbitrary rotation with
    finite gradients; never NaN.
    """
    squeeze = X.dim() == 2
    if squeeze:
        X, Y = X[None], Y[None]
    dtype = X.dtype
    Xd, Yd = X.double(), Y.double()
    if centered:
        mx, my = Xd.mean(1, keepdim=True), Yd.mean(1, keepdim=True)
    else:
        mx = torch.zeros_like(Xd[:, :1])
        my = torch.zeros_like(Yd[:, :1])
    Xc, Yc = Xd - mx, Yd - my
    H = Xc.transpose(1, 2) @ Yc  # (B,3,3)
    # Relative to H's own magnitude, so the result does not depend on the units of X and Y.
    size = H.detach().abs().amax((1, 2)).clamp_min(1e-30)[:, None]
    H = H + torch.diag_embed(_SVD_JITTER.to(H.device) * size)
    U, S, Vh = torch.linalg.svd(H)
    # Reflection fix: flip the last singular direction so det(R) = +1.
    d = torch.sign(torch.linalg.det(Vh.transpose(1, 2) @ U.transpose(1, 2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = Vh.transpose(1, 2) @ D @ U.transpose(1, 2)
    if with_scale:
        var_x = (Xc ** 2).sum((1, 2))
        s = (S * torch.diagonal(D, dim1=1, dim2=2)).sum(-1) / var_x.clamp_min(1e-12)
        s = torch.where(var_x > 1e-12, s, torch.ones_like(s))
    else:
        s = torch.ones(X.shape[0], dtype=torch.float64, device=X.device)
    T = my[:, 0] - s[:, None] * torch.einsum("bij,bj->bi", R, mx[:, 0])
    aligned = s[:, None, None] * Xd @ R.transpose(1, 2) + T[:, None]
    residual = ((aligned - Yd) ** 2).sum(-1).mean(-1).clamp_min(1e-18).sqrt()
    out = SimilarityTransform(R.to(dtype), T.to(dtype), s.to(dtype), residual.to(dtype))
    if squeeze:
        out = SimilarityTransform(*(v[0] for v in out))
    return out


def geodesic_angle(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Angle (radians) of R1 R2^T.  R1, R2: (..., 3, 3) -> (...)."""
    rel = R1 @ R2.transpose(-1, -2)
    cos = ((torch.diagonal(rel, dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.arccos(cos)


def rotation_angle_deg(R1: np.ndarray, R2: np.ndarray | None = None) -> np.ndarray:
    """Geodesic angle in degrees of rotations R1 (..., 3, 3), or between R1 and R2
    (broadcast); numpy, for evaluation, tracking and tests."""
    R1 = np.asarray(R1, np.float64)
    trace = np.trace(R1, axis1=-2, axis2=-1) if R2 is None else \
        np.einsum("...ij,...ij->...", R1, np.asarray(R2, np.float64))
    return np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))


def chordal_pose_angle(R_est: torch.Tensor, R_true: torch.Tensor) -> torch.Tensor:
    """The paper's pose distance 2 arcsin(||R_est - R_true||_F / (2 sqrt 2)), (B,3,3) -> (B,).

    The square root and arcsin are clamped away from their infinite-slope points so the
    gradient stays finite when the estimate is exact or opposite.
    """
    fro = (((R_est - R_true) ** 2).sum((-1, -2)) + 1e-12).sqrt()
    return 2.0 * torch.arcsin((fro / (2.0 * math.sqrt(2.0))).clamp(0.0, 1.0 - 1e-6))


def random_rotations(n: int, protocol: str = "so3", rng: np.random.Generator | None = None,
                     up_axis: int = 1, elevation_deg: tuple = (20.0, 32.0)) -> np.ndarray:
    """(n, 3, 3) float64 rotations.

    so3: uniform on SO(3) (normalised Gaussian quaternions).
    upright: the paper's camera viewpoints: a yaw uniform in [0, 2 pi) about the up axis,
    then a tilt by the camera elevation (uniform in elevation_deg) about a horizontal axis.
    none: identities.
    """
    rng = rng if rng is not None else np.random.default_rng()
    if protocol == "none":
        return np.repeat(np.eye(3)[None], n, 0)
    if protocol == "so3":
        q = rng.normal(size=(n, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        return quaternion_to_matrix(q)
    if protocol == "upright":
        yaw = rng.uniform(0.0, 2.0 * np.pi, n)
        elev = np.deg2rad(rng.uniform(elevation_deg[0], elevation_deg[1], n))
        horizontal = (up_axis + 1) % 3
        return axis_rotation(elev, horizontal) @ axis_rotation(yaw, up_axis)
    raise ValueError(f"unknown rotation protocol '{protocol}'")


def axis_rotation(angle: np.ndarray, axis: int) -> np.ndarray:
    """(n,) angles -> (n, 3, 3) rotations about coordinate axis 0, 1 or 2."""
    angle = np.atleast_1d(np.asarray(angle, dtype=np.float64))
    c, s = np.cos(angle), np.sin(angle)
    R = np.repeat(np.eye(3)[None], len(angle), 0)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[:, i, i], R[:, i, j], R[:, j, i], R[:, j, j] = c, -s, s, c
    return R


def small_rotations(n: int, max_deg: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, 3) rotations about uniform random axes by angles uniform in [0, max_deg]."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.deg2rad(rng.uniform(0.0, max_deg, n))
    return axis_angle_to_matrix(axis * angle[:, None])


def axis_angle_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """(n, 3) rotation vectors -> (n, 3, 3) (Rodrigues)."""
    theta = np.linalg.norm(rotvec, axis=1)
    k = rotvec / np.maximum(theta, 1e-12)[:, None]
    Kx = np.zeros((len(rotvec), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3)[None] + s * Kx + (1 - c) * (Kx @ Kx)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions (w, x, y, z) -> (n, 3, 3)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def signed_permutations() -> np.ndarray:
    """The 24 proper rotations that permute and flip coordinate axes, (24, 3, 3)."""
    import itertools
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            for row, (col, sgn) in enumerate(zip(perm, signs)):
                M[row, col] = sgn
            if np.linalg.det(M) > 0:
                mats.append(M)
    return np.stack(mats)


def super_fibonacci_rotations(n: int) -> np.ndarray:
    """n rotations (n, 3, 3) spread evenly over SO(3) (Alexa, CVPR 2022, "Super-Fibonacci
    spirals"): a deterministic grid whose points keep about equal distances at any n."""
    phi, psi = np.sqrt(2.0), 1.533751168755204288118041
    s = np.arange(n) + 0.5
    r, R = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    a, b = 2.0 * np.pi * s / phi, 2.0 * np.pi * s / psi
    return quaternion_to_matrix(np.stack([r * np.sin(a), r * np.cos(a), R * np.sin(b),
                                          R * np.cos(b)], 1))


def octahedral_grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A grid on SO(3) built on the 24 signed axis permutations O (the octahedral group):
    every cell is o @ l, o in O and l in L, the identity plus the rotations of an n-point
    super-Fibonacci grid whose nearest element of O is the identity (O's cell around I, max
    62.8 degrees). -> (O (24, 3, 3), L (|L|, 3, 3)); cell c = o * |L| + l.

    Why this structure: turning the input by an element of O only permutes the cells' O
    index (g = o l -> o' o l), so a distribution over the grid can be mapped exactly between
    the sign variants of a principal frame; and O itself is in the grid (l = I), so the 24
    frames a whole cloud's principal axes give are represented exactly."""
    octa = signed_permutations()
    F = super_fibonacci_rotations(n)
    nearest = np.einsum("cij,fij->fc", octa, F).argmax(1)  # max trace = min angle
    L = np.concatenate([np.eye(3)[None], F[nearest == 0]])
    return octa, L


def rotation_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) of rotations (..., 3, 3) (axis * angle, angle < pi)."""
    cos = ((torch.diagonal(R, dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1 + 1e-7, 1 - 1e-7)
    angle = torch.arccos(cos)
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                     R[..., 1, 0] - R[..., 0, 1]], -1)
    return w * (angle / (2.0 * torch.sin(angle))).unsqueeze(-1)


def rotation_exp(v: torch.Tensor) -> torch.Tensor:
    """Rotations (..., 3, 3) of rotation vectors (..., 3) (Rodrigues; finite at 0)."""
    angle = v.norm(dim=-1, keepdim=True)
    k = v / angle.clamp_min(1e-12)
    zero = torch.zeros_like(k[..., 0])
    K = torch.stack([zero, -k[..., 2], k[..., 1], k[..., 2], zero, -k[..., 0],
                     -k[..., 1], k[..., 0], zero], -1).reshape(v.shape[:-1] + (3, 3))
    a = angle.unsqueeze(-1)
    eye = torch.eye(3, dtype=v.dtype, device=v.device)
    return eye + torch.sin(a) * K + (1.0 - torch.cos(a)) * (K @ K)
