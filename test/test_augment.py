"""Camera geometry of the evaluation protocols (sc3k_core.data.views) on real fixture clouds."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import KEYPOINTNET
from sc3k_core.data import views as augment
from sc3k_core.data.readers import read_keypointnet
from sc3k_core.geometry import random_rotations
from sc3k_core.preprocess import normalize


@pytest.fixture(scope="module")
def tub():
    rec = read_keypointnet(KEYPOINTNET, "bathtub", "test")[0]
    return normalize(rec.points)[0]  # (2048, 3), centred, radius 1


def _is_rotation(R):
    return np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)


def _rows_of(sub, points, tol=1e-5):
    """Every row of sub (M, 3) is a row of points (N, 3)."""
    return cKDTree(points).query(sub)[0].max() < tol


def test_hpr_uses_design_radius_and_sees_about_the_near_half(tub):
    assert augment.HPR_RADIUS_FACTOR == pytest.approx(10 ** 2.5)
    cam = np.array([3.0, 0.0, 0.0])
    seen = augment.hidden_point_removal(tub, cam)
    assert 0.1 * len(tub) < len(seen) < 0.7 * len(tub)  # side on: the outer wall only
    hidden = np.setdiff1d(np.arange(len(tub)), seen)
    assert tub[seen, 0].mean() > tub[hidden, 0].mean() + 0.2  # the +x side faces the camera
    # the radius matters: the protocol's 10^2.5 keeps more points than the former 100
    assert len(seen) > len(augment.hidden_point_removal(tub, cam, radius_factor=100.0))


def test_look_at_is_an_optical_frame():
    cam, up = np.array([2.0, 1.5, -1.0]), np.array([0.0, 1.0, 0.0])
    R = augment.look_at(cam, up)
    assert _is_rotation(R)
    np.testing.assert_allclose(R @ -cam, [0, 0, np.linalg.norm(cam)], atol=1e-9)  # z forward
    assert (R @ up)[1] < 0 and abs((R @ up)[0]) < 1e-9  # y down, no roll


def test_table_camera_height_and_distance():
    rng = np.random.default_rng(0)
    for up_axis in (1, 2):
        for _ in range(200):
            pos, R = augment.table_camera(rng, up_axis)
            assert np.linalg.norm(pos) == pytest.approx(augment.CAMERA_DISTANCE)
            elevation = np.degrees(np.arcsin(pos[up_axis] / np.linalg.norm(pos)))
            assert 15.0 <= elevation <= 75.0 and _is_rotation(R)


def test_table_view_is_an_upright_object_seen_from_above(tub):
    rng = np.random.default_rng(1)
    for _ in range(20):
        view, R = augment.table_view(tub, rng, up_axis=1, partial=True)
        assert _is_rotation(R) and view.dtype == np.float32
        assert 0.1 * len(tub) < len(view) < 0.8 * len(tub)
        assert _rows_of(view @ R, tub)  # view = points[visible] @ R.T
        # the object's up in the camera frame: points away from the line of sight by the
        # camera's elevation (15-75 deg above the horizon) and "up" in the image (y down)
        up_in_view = R[:, 1]
        assert np.sin(np.radians(15)) - 1e-9 <= -up_in_view[2] <= np.sin(np.radians(75)) + 1e-9
        assert up_in_view[1] < 0
        # the camera sits at -3 z in this object-centred frame: the seen side is the near one
        assert view[:, 2].mean() < (tub @ R.T)[:, 2].mean()
    whole, R = augment.table_view(tub, rng, partial=False)
    np.testing.assert_allclose(whole, tub @ R.T, atol=1e-6)


def test_any_view_and_random_subset(tub):
    rng = np.random.default_rng(2)
    R = random_rotations(1, "so3", rng)[0]
    part = augment.any_view(tub, R, rng, partial=True)
    assert 0.1 * len(tub) < len(part) < 0.8 * len(tub) and _rows_of(part @ R, tub)
    np.testing.assert_allclose(augment.any_view(tub, R, rng, partial=False), tub @ R.T,
                               atol=1e-6)
    sub = augment.random_subset(tub, 500, rng)
    assert sub.shape == (500, 3) and len(np.unique(sub, axis=0)) == 500 and _rows_of(sub, tub)
    assert augment.random_subset(tub, 0, rng) is tub
    assert augment.random_subset(tub[:100], 500, rng).shape == (100, 3)


def test_table_training_view_is_the_table_protocol_resampled(tub):
    rng = np.random.default_rng(3)
    for decimate_to in (0, 300):
        view, R = augment.table_training_view(tub, rng, 2048, noise_sigma=0.0,
                                              decimate_to=decimate_to)
        assert view.shape == (2048, 3) and _is_rotation(R)
        assert _rows_of(view @ R, tub)  # view ~ points @ R.T, as the losses assume
        unique = len(np.unique(view, axis=0))
        assert unique < 0.8 * len(tub)  # a partial view, padded back to 2048 points
        assert unique <= 300 if decimate_to else unique > 300
        # the object stands upright: its up seen from 15-75 degrees above the horizon
        assert np.sin(np.radians(15)) - 1e-9 <= -R[2, 1] <= np.sin(np.radians(75)) + 1e-9
    noisy, R = augment.table_training_view(tub, np.random.default_rng(4), 2048, noise_sigma=0.01)
    d = cKDTree(tub @ R.T).query(noisy)[0]
    assert 0.005 < np.median(d) < 0.03  # sigma 0.01 per coordinate: ~0.015 off the surface


def _axis_slopes(out, points):
    """Per axis: the slope of out[:, k] ~ a + b points[:, k]; the worst residual."""
    slopes, worst = [], 0.0
    for k in range(3):
        A = np.c_[np.ones(len(points)), points[:, k]]
        coef, *_ = np.linalg.lstsq(A, out[:, k], rcond=None)
        slopes.append(coef[1])
        worst = max(worst, np.abs(A @ coef - out[:, k]).max())
    return np.array(slopes), worst


def test_axis_scaled_stretches_along_the_axes_and_stays_in_the_unit_sphere(tub):
    for seed in range(5):
        out = augment.axis_scaled(tub, 0.25, np.random.default_rng(seed))
        assert out.shape == tub.shape and out.dtype == np.float32
        assert np.allclose(out.mean(axis=0), 0.0, atol=1e-5)
        assert np.linalg.norm(out, axis=1).max() == pytest.approx(1.0, abs=1e-5)
        slopes, worst = _axis_slopes(out, tub)
        assert worst < 1e-4  # each axis affine in its own coordinate: no turn, no mixing
        ratio = slopes.max() / slopes.min()
        assert 1.001 < ratio <= 1.25 ** 2 + 1e-4  # stretched, within the bounds
    same = augment.axis_scaled(tub, 0.0, np.random.default_rng(0))
    assert np.allclose(same, tub, atol=1e-5)  # already centred in the unit sphere


def test_training_pairs_share_one_stretched_cloud_and_val_is_not_stretched():
    """augment.axis_scale: both views of a training pair (the recipe's table, partial and
    decimated views) come from one stretched cloud, drawn from its own stream; the first
    rotation is the recipe's; val is never stretched."""
    import torch

    from sc3k_core.config import Config
    from sc3k_core.data.readers import prepare_clouds
    from sc3k_core.training.trainer import RotationPairs
    clouds = prepare_clouds(read_keypointnet(KEYPOINTNET, "bathtub", "test")[:4], 2048, 0)
    off, on = Config(), Config()
    off.augment.noise_prob = on.augment.noise_prob = 0.0  # views are rows of their cloud
    on.augment.axis_scale = 0.25
    plain_set, stretched_set = RotationPairs(clouds, off, 0), RotationPairs(clouds, on, 0)
    for epoch in (0, 1):
        plain_set.epoch = stretched_set.epoch = epoch
        for i in range(len(clouds)):
            plain, stretched = plain_set[i], stretched_set[i]
            expected = augment.axis_scaled(clouds[i], 0.25,
                                           np.random.default_rng([0, epoch, i, 1]))
            assert torch.equal(stretched[2], plain[2])  # drawn first, before the stretch
            for k in (0, 1):
                view = stretched[k].numpy() @ stretched[2 + k].double().numpy()
                assert _rows_of(view, expected, tol=1e-4)
                assert not _rows_of(view, clouds[i], tol=1e-3)
    val_off, val_on = RotationPairs(clouds, off, 7, jitter=False)[0], \
        RotationPairs(clouds, on, 7, jitter=False)[0]
    assert all(torch.equal(a, b) for a, b in zip(val_off, val_on))
