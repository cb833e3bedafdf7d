"""The node's message pipeline without ROS (sc3k_core.tracking.pipeline.FramePipeline) on the
bundled
model and real clouds: the order estimate -> trust gate -> track -> teach, and what each step
leaves in the FrameResult."""
import numpy as np
import pytest

from sc3k_core.geometry import random_rotations, rotation_angle_deg
from sc3k_core.inference.estimator import KeypointEstimator
from sc3k_core.tracking.filter import PoseTracker, TrackerSettings, TURNS
from sc3k_core.tracking.pipeline import FramePipeline, Job, PipelineConfig


@pytest.fixture(scope="module")
def est():
    return KeypointEstimator.from_checkpoint(device="cpu")


def _job(est, clouds, stamp, instances=None, stream="cam"):
    return Job(None, stream, [est.prepare(c) for c in clouds], instances, 0.0, stamp)


def test_teaching_after_tracking_teaches_the_published_turned_pose(est, bathtub_records):
    """The tracker turns the raw estimate (a track whose last pose is the raw pose turned
    about y, and settings that leave every turn open), and ~/set_reference on that message
    teaches the published, turned keypoints: that message's pose is the identity, and the next
    message's raw estimate of the same cloud is turned the same way, so its pose is the
    identity too."""
    est.poses.reset()
    cloud = bathtub_records[0].points
    tracker = PoseTracker(TrackerSettings(rule_out=0.0))
    pipe = FramePipeline(est, tracker)
    raw = pipe.process(_job(est, [cloud], 0.0), PipelineConfig()).objects[0]
    assert raw.turn == 0  # a new track: the raw estimate
    track = tracker.tracks["cam"][0]
    track.R = track.R @ TURNS[2]  # the track's last pose: the raw one turned about y
    try:
        taught = pipe.process(_job(est, [cloud], 0.05), PipelineConfig(), teach=True)
        obj = taught.objects[0]
        assert taught.taught and obj.turn == 2
        raw_kp = raw.estimate.keypoints
        assert np.abs(obj.estimate.keypoints - raw_kp).max() > 0.1 * np.ptp(cloud, 0).max()
        np.testing.assert_allclose(est.poses.reference.keypoints, obj.estimate.keypoints)
        assert rotation_angle_deg(obj.estimate.pose.R, np.eye(3)) < 1e-6
        again = pipe.process(_job(est, [cloud], 0.1), PipelineConfig()).objects[0]
        assert again.turn == 2 and rotation_angle_deg(again.estimate.pose.R, np.eye(3)) < 1e-6
    finally:
        est.poses.reset()


def test_the_trust_gate_withholds_by_residual_before_tracking_and_by_confidence_after(
        est, bathtub_records):
    """max_pose_residual withholds on the raw estimate (and keeps it out of tracking);
    min_pose_confidence withholds on the published pose's calibrated confidence."""
    clouds = [r.points for r in bathtub_records[:2]]
    pipe = FramePipeline(est, PoseTracker())
    strict = pipe.process(_job(est, clouds, 0.0, [1, 2]), PipelineConfig(max_pose_residual=1e-9))
    assert [o.withheld for o in strict.objects] == ["residual", "residual"]
    assert all(o.decision is None for o in strict.objects)  # no evidence for a track
    confs = [o.estimate.pose_confidence for o in
             pipe.process(_job(est, clouds, 1.0, [1, 2], "b"), PipelineConfig()).objects]
    cut = float(np.mean(confs))
    gated = pipe.process(_job(est, clouds, 2.0, [1, 2], "c"),
                         PipelineConfig(min_pose_confidence=cut))
    expected = ["confidence" if c < cut else "" for c in confs]
    assert [o.withheld for o in gated.objects] == expected
    everything = pipe.process(_job(est, clouds, 3.0, [1, 2], "d"), PipelineConfig())
    assert [o.withheld for o in everything.objects] == ["", ""]


def test_objects_keep_their_tracks_when_instance_ids_swap(est, bathtub_records):
    """Two objects of one camera, their instance ids swapped between messages: each object's
    pose follows its own track (matched by position and size), so nothing is turned towards
    the other object's pose."""
    base = [bathtub_records[k].points.astype(np.float64) for k in (0, 1)]
    offsets = [np.array([0.0, 0.0, 2.0]), np.array([1.5, 0.0, 2.0])]
    pipe = FramePipeline(est, PoseTracker())
    plain = FramePipeline(est, None)
    rng = np.random.default_rng(4)
    for m, ids in enumerate(([1, 2], [2, 1], [1, 2])):
        Rs = random_rotations(2, "so3", rng)
        clouds = [(b @ R.T + o).astype(np.float32) for b, R, o in zip(base, Rs, offsets)]
        tracked = pipe.process(_job(est, clouds, float(m), ids), PipelineConfig())
        untracked = plain.process(_job(est, clouds, float(m), ids), PipelineConfig())
        for t, u in zip(tracked.objects, untracked.objects):
            assert t.instance == u.instance
            np.testing.assert_allclose(t.estimate.pose.R, u.estimate.pose.R, atol=1e-9)
