import numpy as np
import torch

from sc3k_core.geometry import (chordal_pose_angle, geodesic_angle, procrustes, random_rotations,
                                signed_permutations)


def test_procrustes_recovers_random_rotations():
    rng = np.random.default_rng(0)
    R = torch.from_numpy(random_rotations(64, "so3", rng))
    X = torch.from_numpy(rng.normal(size=(64, 10, 3)))
    fit = procrustes(X, X @ R.transpose(1, 2))
    assert torch.allclose(fit.R, R, atol=1e-5)
    assert torch.allclose(torch.linalg.det(fit.R), torch.ones(64, dtype=R.dtype), atol=1e-9)
    assert fit.residual.max() < 1e-5


def test_similarity_procrustes_recovers_scale_and_translation():
    rng = np.random.default_rng(1)
    R = torch.from_numpy(random_rotations(8, "so3", rng))
    X = torch.from_numpy(rng.normal(size=(8, 10, 3)))
    s = torch.from_numpy(rng.uniform(0.1, 5.0, 8))
    t = torch.from_numpy(rng.normal(size=(8, 3)))
    Y = s[:, None, None] * X @ R.transpose(1, 2) + t[:, None]
    fit = procrustes(X, Y, with_scale=True)
    assert torch.allclose(fit.R, R, atol=1e-6)
    assert torch.allclose(fit.s, s, atol=1e-6)
    assert torch.allclose(fit.T, t, atol=1e-6)


def test_procrustes_never_returns_a_reflection():
    rng = np.random.default_rng(2)
    X = torch.from_numpy(rng.normal(size=(16, 10, 3)))
    mirror = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    fit = procrustes(X, X @ mirror)
    assert torch.allclose(torch.linalg.det(fit.R), torch.ones(16, dtype=torch.float64))


def test_procrustes_gradients_finite_for_degenerate_sets():
    coincident = torch.zeros(1, 10, 3, requires_grad=True)
    line = (torch.linspace(0, 1, 10)[None, :, None] * torch.tensor([1.0, 2.0, 3.0])).clone()
    collinear = line.requires_grad_(True)
    for X in (coincident, collinear):
        Y = X.detach() @ torch.from_numpy(random_rotations(1, "so3")).float()[0].T
        fit = procrustes(X, Y + 0.0)
        loss = chordal_pose_angle(fit.R, torch.eye(3)[None]).sum() + fit.R.sum()
        loss.backward()
        assert torch.isfinite(fit.R).all()
        assert torch.isfinite(X.grad).all()


def test_random_rotations_protocols():
    rng = np.random.default_rng(3)
    for protocol in ("so3", "upright"):
        R = random_rotations(500, protocol, rng)
        assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-9)
        assert np.allclose(np.linalg.det(R), 1.0)
    # upright keeps the up axis (y) at the camera elevation 20-32 degrees from vertical
    R = random_rotations(500, "upright", rng, up_axis=1, elevation_deg=(20, 32))
    tilt = np.rad2deg(np.arccos(np.clip(R[:, 1, 1], -1, 1)))
    assert tilt.min() >= 20 - 1e-6 and tilt.max() <= 32 + 1e-6
    # so3 is uniform: the rotated up axis has mean ~0
    assert np.abs(random_rotations(4000, "so3", rng)[:, :, 1].mean(0)).max() < 0.05


def test_geodesic_angle_and_signed_permutations():
    S = signed_permutations()
    assert S.shape == (24, 3, 3) and np.allclose(np.linalg.det(S), 1.0)
    assert len({tuple(m.ravel()) for m in S}) == 24
    Rz = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert abs(float(geodesic_angle(Rz, torch.eye(3))) - np.pi / 2) < 1e-6
    assert abs(float(chordal_pose_angle(Rz[None], torch.eye(3)[None])) - np.pi / 2) < 1e-3
