"""The model's own frames as the truth (sc3k_core/evaluation/self_truth.py): real KeypointNet
test clouds, each in a camera frame of its own, placed by the bundled model; a whole view of
a placed cloud, turned by a known rotation, keeps the placement's pose (the pipeline is
equivariant on a whole cloud), read through the offset that stands the model's up on +y."""
import numpy as np
import pytest

from sc3k_core.data.readers import CloudRecord
from sc3k_core.evaluation.evaluate import parse_condition, prepare_objects
from sc3k_core.evaluation.self_truth import placed_records, up_to_y
from sc3k_core.evaluation.trust_fit import collect
from sc3k_core.geometry import random_rotations
from sc3k_core.inference.estimator import KeypointEstimator


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1, -1])
def test_up_to_y_stands_each_signed_axis_on_plus_y(axis, sign):
    F = up_to_y(axis, sign)
    u = np.zeros(3)
    u[axis] = sign
    np.testing.assert_allclose(F @ u, [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(F @ F.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(F) == pytest.approx(1.0)


def test_views_of_a_placed_cloud_keep_the_models_pose_of_it(bundled_model_path,
                                                            bathtub_records):
    est = KeypointEstimator.from_checkpoint(bundled_model_path, device="cpu")
    # a frame whose up is -z (as a model of a recording may read it): the placement turns
    # the clouds so that up is +y, and the views' truth reads through that turn
    est.model.cfg.up_axis, est.model.cfg.up_sign = 2, -1
    rng = np.random.default_rng(4)
    cams = random_rotations(6, "so3", rng)
    recorded = [CloudRecord(r.name, (r.points @ R.T + rng.normal(size=3)).astype(np.float32))
                for r, R in zip(bathtub_records[:6], cams)]
    placed, F = placed_records(est, recorded)
    np.testing.assert_allclose(F @ [0.0, 0.0, -1.0], [0.0, 1.0, 0.0], atol=1e-12)
    objects = prepare_objects(placed, 0)
    whole = [parse_condition("so3_whole")]
    samples = collect(est, objects, whole, 3, 0, up_axis=1, offset=F)
    assert samples.turn_errors[:, 0].max() < 3.0, samples.turn_errors[:, 0]
    # read without the offset, the same poses are a quarter turn off: the check can fail
    unread = collect(est, objects, whole, 3, 0, up_axis=1)
    assert np.median(unread.turn_errors[:, 0]) > 45.0


def test_a_keypoint_fitted_pose_is_refused_for_the_placement(bundled_model_path,
                                                             bathtub_records):
    """A keypoint-fitted pose is against the reference keypoints' frame, where the model's up
    is not its canonical axis: the placement says so rather than reading the wrong up."""
    from sc3k_core.preprocess import InputError
    est = KeypointEstimator.from_checkpoint(bundled_model_path, device="cpu")
    est.configure(pose_rotation="keypoints")
    with pytest.raises(InputError, match="pose_rotation frame"):
        placed_records(est, bathtub_records[:2])
