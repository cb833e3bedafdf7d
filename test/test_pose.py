"""Pose fits (sc3k_core.inference.pose.fit_poses) on real KeypointNet keypoint layouts: a known
similarity of the reference is recovered exactly by both rotation sources, the residual is
the RMS misfit in unit-sphere units, and a layout opposite to the reference gets no negative
scale."""
import numpy as np
import pytest

from sc3k_core.geometry import random_rotations
from sc3k_core.inference.pose import fit_poses, PoseReference


@pytest.fixture(scope="module")
def layouts(bathtub_records):
    """(B, K, 3) real annotated keypoint layouts of one K, from the test split's bathtubs."""
    ks = [np.asarray(r.keypoints, np.float64) for r in bathtub_records]
    k = max({len(x) for x in ks}, key=[len(x) for x in ks].count)  # the commonest count
    return np.stack([x for x in ks if len(x) == k][:6])


@pytest.mark.parametrize("frame_based", [True, False])
def test_a_known_similarity_of_the_reference_is_recovered(layouts, frame_based):
    rng = np.random.default_rng(0)
    ref = PoseReference(layouts[0], "object")
    R = random_rotations(4, "so3", rng)
    scale = np.array([0.2, 0.5, 1.0, 3.0])
    t = rng.normal(size=(4, 3))
    kp = scale[:, None, None] * layouts[0][None] @ R.transpose(0, 2, 1) + t[:, None]
    poses = fit_poses(kp, scale, ref, R if frame_based else None)
    for i, p in enumerate(poses):
        np.testing.assert_allclose(p.R, R[i], atol=1e-6)
        np.testing.assert_allclose(p.t, t[i], atol=1e-6 * scale[i])
        assert p.scale == pytest.approx(scale[i], rel=1e-6)
        assert p.residual < 1e-6


def test_the_residual_is_the_rms_misfit_in_unit_sphere_units(layouts):
    """Another object's layout posed with the true rotation: the fitted scale and translation
    are the least-squares ones (no small change lowers the misfit), and the residual is that
    misfit's RMS divided by the cloud's radius."""
    rng = np.random.default_rng(1)
    R = random_rotations(1, "so3", rng)
    radius = 2.5
    kp = radius * layouts[1][None] @ R.transpose(0, 2, 1) + np.array([1.0, -2.0, 0.5])
    p = fit_poses(kp, [radius], PoseReference(layouts[0], "object"), R)[0]

    def rms(s, t):
        return np.sqrt(((s * layouts[0] @ p.R.T + t - kp[0]) ** 2).sum(-1).mean())
    best = rms(p.scale, p.t)
    assert p.residual == pytest.approx(best / radius, rel=1e-9) and p.residual > 1e-3
    for ds, dt in ((1e-3, 0.0), (-1e-3, 0.0), (0.0, 1e-3), (0.0, -1e-3)):
        assert rms(p.scale * (1 + ds), p.t + dt) > best


def test_a_layout_opposite_to_the_reference_gets_scale_one(layouts):
    R = np.eye(3)[None]
    kp = -layouts[0][None]  # every keypoint through the centre: negative least-squares scale
    p = fit_poses(kp, [1.0], PoseReference(layouts[0], "object"), R)[0]
    assert p.scale == 1.0
