"""KeypointEstimator on the bundled checkpoint and real clouds: equivariance, pose, and
degenerate inputs (a sensible result or a clear rejection, never NaN)."""
import numpy as np
import pytest

from sc3k_core.geometry import random_rotations
from sc3k_core.inference.estimator import KeypointEstimator
from sc3k_core.preprocess import InputError


@pytest.fixture(scope="module")
def est(bundled_model_path):
    return KeypointEstimator.from_checkpoint(device="cpu")


def test_bundled_model_is_found_without_a_path(est, bundled_model_path):
    assert est.model_path == bundled_model_path
    assert est.num_keypoints == 10 and est.num_points == 2048
    assert "config" in est.meta and "reference" in est.meta


def test_rotating_the_input_rotates_the_keypoints(est, bathtub_records):
    rng = np.random.default_rng(0)
    for rec in bathtub_records[:3]:
        base = est(rec.points)
        for R in random_rotations(3, "so3", rng):
            t = rng.normal(size=3) * 5
            moved = est((rec.points.astype(np.float64) @ R.T + t).astype(np.float32))
            np.testing.assert_allclose(moved.keypoints, base.keypoints @ R.T + t, atol=2e-3)
            # pose changes by exactly the applied transform
            R_rel = moved.pose.R @ base.pose.R.T
            assert np.degrees(np.arccos(np.clip((np.trace(R_rel @ R.T) - 1) / 2, -1, 1))) < 0.5
            np.testing.assert_allclose(moved.pose.t, R @ base.pose.t + t, atol=2e-3)


def test_keypoints_follow_scale_and_pose_reports_it(est, bathtub_records):
    pts = bathtub_records[0].points
    base = est(pts)
    for s in (1e-6, 1e6):
        big = est(pts * s)
        np.testing.assert_allclose(big.keypoints, base.keypoints * s, rtol=1e-3,
                                   atol=2e-3 * s)
        assert abs(big.pose.scale / base.pose.scale - s) / s < 1e-3
        assert np.isfinite(big.pose.residual)


def test_timings_and_outputs(est, bathtub_records):
    r = est(bathtub_records[1].points)
    assert set(r.timings_ms) == {"preprocess", "decimate", "network", "pose", "total"}
    assert r.keypoints.shape == (10, 3) and r.num_input_points == 2048
    assert np.allclose(r.pose.R @ r.pose.R.T, np.eye(3), atol=1e-6)
    assert abs(np.linalg.det(r.pose.R) - 1) < 1e-6


def test_a_prepared_cloud_gives_the_same_estimate(est, bathtub_records):
    pts = bathtub_records[2].points
    prepared = est.prepare(pts)
    assert prepared.points.dtype == np.float32 and len(prepared.points) == len(pts)
    a, b = est(pts), est.estimate_many([prepared])[0]
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    np.testing.assert_array_equal(a.pose.R, b.pose.R)
    with pytest.raises(InputError, match="min_points"):
        est.prepare(pts[:5])


@pytest.mark.parametrize("cloud,outcome", [
    (np.zeros((0, 3)), "reject"),
    (np.ones((1, 3)), "reject"),
    (np.array([[0, 0, 0], [1, 1, 1]], float), "reject"),
    (np.ones((500, 3)), "reject"),
    (np.full((500, 3), np.nan), "reject"),
    (np.linspace(0, 1, 500)[:, None] * np.array([1.0, 2.0, 3.0]), "finite"),
    (np.c_[np.random.default_rng(0).uniform(size=(500, 2)), np.zeros(500)], "finite"),
    (np.random.default_rng(1).normal(size=(500, 3)) * 1e6 + 1e6, "finite"),
    (np.random.default_rng(2).normal(size=(500, 3)) * 1e-6, "finite"),
])
def test_degenerate_clouds_give_a_result_or_a_clear_rejection(est, cloud, outcome):
    if outcome == "reject":
        with pytest.raises(InputError):
            est(cloud)
        return
    r = est(cloud.astype(np.float32))
    assert np.isfinite(r.keypoints).all()
    assert np.isfinite(r.pose.R).all() and np.isfinite(r.pose.t).all()


def test_set_reference_makes_pose_identity(bathtub_records):
    e = KeypointEstimator.from_checkpoint(device="cpu")
    pts = bathtub_records[2].points
    first = e(pts)
    e.poses.teach(first.keypoints, first.rotation)
    for r in (e(pts), e.poses.refit([first])[0]):
        assert np.allclose(r.pose.R, np.eye(3), atol=1e-5)
        assert np.allclose(r.pose.t, 0, atol=1e-5) and abs(r.pose.scale - 1) < 1e-6
    with pytest.raises(InputError):
        e.poses.teach(np.zeros((3, 3)))


def test_symmetry_axes_are_the_object_axes_of_a_symmetric_cloud(bathtub_records):
    """A real bathtub made exactly symmetric about its up axis (one half plus that half
    turned): the up axis is reported, in the input frame; half a bathtub reports nothing."""
    from sc3k_core.symmetry import AXIS_TURNS
    e = KeypointEstimator.from_checkpoint(device="cpu")
    pts = bathtub_records[0].points.astype(np.float64)
    pts = pts - pts.mean(0)
    half = pts[pts[:, 0] > 0]
    sym = np.concatenate([half, half @ AXIS_TURNS[1].T]).astype(np.float32)
    R = random_rotations(1, "so3", np.random.default_rng(2))[0]
    moved = (sym @ R.T).astype(np.float32)
    prepared = e.prepare(moved)
    est = e.estimate_many([prepared])[0]
    axes = e.symmetry_axes(est, prepared)
    assert axes.shape[1] == 3 and np.allclose(np.linalg.norm(axes, axis=1), 1.0)
    # the true up axis of the object, in the input frame, is among them (sign free)
    assert np.abs(axes @ (R @ np.array([0.0, 1.0, 0.0]))).max() > 0.98
    part = (half[half[:, 2] > 0] @ R.T).astype(np.float32)  # a quarter: no symmetry
    p2 = e.prepare(part)
    assert len(e.symmetry_axes(e.estimate_many([p2])[0], p2)) == 0


def test_batched_poses_equal_one_cloud_at_a_time(bathtub_records):
    """estimate_many fits every pose in one batched Procrustes: the same poses as a fit of
    each cloud's keypoints on its own (PoseFitter.poses), against the checkpoint's reference and
    against a taught one (input frame)."""
    est = KeypointEstimator.from_checkpoint(device="cpu")
    clouds = [r.points for r in bathtub_records[:4]]
    for taught in (False, True):
        if taught:
            taught = est(clouds[1])
            est.poses.teach(taught.keypoints, taught.rotation)
        for many in est.estimate_many([est.prepare(c) for c in clouds]):
            one = est.poses.poses([many])[0]
            np.testing.assert_allclose(many.pose.R, one.R, atol=1e-9)
            np.testing.assert_allclose(many.pose.t, one.t, atol=1e-9)
            assert abs(many.pose.scale - one.scale) < 1e-9


def test_a_many_object_batch_answers_as_its_clouds_one_at_a_time(bathtub_records):
    """estimate_many runs a CPU batch in chunks of CHUNK_POINTS points: one chunk for six real
    clouds, or one cloud per chunk, gives the same keypoints, frames and confidences (to
    float32 precision: only the GEMMs' blocking differs)."""
    est = KeypointEstimator.from_checkpoint(device="cpu")
    prepared = [est.prepare(r.points) for r in bathtub_records[:6]]
    # the six are one chunk with the shipped chunk size (the model's 2,048 points each)
    assert len(prepared) * len(est.model_input(prepared[0]).points) <= est.CHUNK_POINTS
    whole = est.estimate_many(prepared)
    est.CHUNK_POINTS = 1  # one cloud per forward
    single = est.estimate_many(prepared)
    for a, b in zip(whole, single, strict=True):
        np.testing.assert_allclose(a.keypoints, b.keypoints, atol=1e-5)
        np.testing.assert_allclose(a.rotation, b.rotation, atol=1e-5)
        assert a.confidence == pytest.approx(b.confidence, abs=1e-5)


def test_a_precision_name_it_does_not_know_is_a_settings_error():
    from sc3k_core.inference.settings import EstimatorSettings, SettingsError
    est = KeypointEstimator.from_checkpoint(device="cpu")
    with pytest.raises(SettingsError, match="precision must be one of"):
        est.set_settings(EstimatorSettings(precision="float16"))


def test_frame_rescore_picks_the_candidate_rated_best_over_every_point(
        bathtub_records, pca_learned_model_path):
    """frame_rescore (the node's parameter) on a pca_learned checkpoint (24 candidate frames;
    the bundled grid_learned family re-rates its 4 turns: test_frame_grid): with all 24
    candidates re-rated, the published
    frame is the candidate with the best mean score over the interleaved subsets of the
    network input; with 0, the one rated best on the first strided subset. On noisy views the
    two choices differ often (11 of 24 fixture views measured), so the setting must reach the
    model for this to pass. Out of range is a SettingsError."""
    import torch

    from sc3k_core.inference.canonical import candidate_clouds, candidate_frames
    from sc3k_core.inference.settings import EstimatorSettings, SettingsError
    est = KeypointEstimator.from_checkpoint(pca_learned_model_path, device="cpu")
    assert est.settings.frame_rescore == 0  # the default
    head = est.model.canonicalizer.frame_head
    n = 2 * est.model.cfg.score_points
    rng = np.random.default_rng(4)
    differ = 0
    for rec in bathtub_records[:8]:
        R = random_rotations(1, "so3", rng)[0]
        sigma = 0.01 * np.abs(rec.points).max()  # noise of ~1 % of the object's size
        cloud = (rec.points @ R.T + rng.normal(0, sigma, rec.points.shape)).astype(np.float32)
        x = torch.from_numpy(est.model_input(est.prepare(cloud)).points)[None]
        x = x - x.mean(1, keepdim=True)  # as KeypointModel.forward normalises it
        x = x / x.norm(dim=2).amax()
        cands = candidate_frames(x)
        S = x.shape[1] // n
        with torch.no_grad():
            mean = torch.stack([head(candidate_clouds(x[:, s::S], cands, n))
                                for s in range(S)]).mean(0)[0]
            first = head(candidate_clouds(x, cands, n))[0]
        differ += int(mean.argmax() != first.argmax())
        for top, scores in ((24, mean), (0, first)):
            est.configure(frame_rescore=top)
            frame = est(cloud).frame
            np.testing.assert_allclose(frame, cands[0, int(scores.argmax())].numpy(), atol=1e-5)
    assert differ >= 1  # the two settings were told apart
    for bad in (-1, 25):
        with pytest.raises(SettingsError, match=r"frame_rescore must be in \[0, 24\]"):
            est.set_settings(EstimatorSettings(frame_rescore=bad))
