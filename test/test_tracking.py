"""Tracking along a stream: the hypothesis rule on known rotations, and a real KeypointNet
bathtub on a turntable through the bundled model (the flips a near-symmetric object gets frame
by frame, and none once tracked)."""
import numpy as np
import pytest

from sc3k_core.estimator import KeypointEstimator
from sc3k_core.geometry import axis_rotation, random_rotations, rotation_angle_deg
from sc3k_core.streams import stream_pose_errors, turntable_views
from sc3k_core.tracking import TURNS, PoseTracker, track_estimates


def test_a_flipped_raw_estimate_is_turned_back_to_the_track():
    tracker = PoseTracker(lock_in_frames=0)  # locked from the first frame
    R0 = random_rotations(1, "so3", np.random.default_rng(3))[0]
    assert tracker.update("obj", 0.0, R0).turn == 0  # a new track takes the raw estimate
    for k, turn in enumerate((2, 1, 3), start=1):
        step = axis_rotation(np.radians(2.0 * k), 1)[0]
        flipped = step @ R0 @ TURNS[turn]  # the object moved 2 degrees, the raw frame flipped
        d = tracker.update("obj", 0.1 * k, flipped)
        assert d.turn == turn and d.raw_disagrees and not d.relocked
        assert rotation_angle_deg(d.R, step @ R0) < 1e-6
        assert d.jump_deg < 2.5


def test_lock_in_follows_the_majority_then_the_track_holds():
    tracker = PoseTracker(lock_in_frames=15, lock_in_evidence=2, relock_evidence=6)
    R = np.eye(3)
    wrong = TURNS[2]
    tracker.update("a", 0.0, wrong)  # first frame flipped
    decisions = [tracker.update("a", 0.05 * k, R) for k in range(1, 4)]
    assert decisions[1].relocked  # two disagreeing frames in lock-in: the majority wins
    assert rotation_angle_deg(tracker.tracks["a"].R, R) < 1e-9
    for k in range(4, 20):  # past lock-in, agreeing
        tracker.update("a", 0.05 * k, R)
    # five consecutive flipped frames after lock-in are held (relock takes net 6 + floor)
    held = [tracker.update("a", 1.0 + 0.05 * k, wrong) for k in range(5)]
    assert all(d.turn == 2 and not d.relocked for d in held)


def test_a_gap_or_another_key_starts_a_new_track():
    tracker = PoseTracker(max_gap_s=0.5)
    assert tracker.update("a", 0.0, np.eye(3)).new_track
    d = tracker.update("a", 0.1, TURNS[1])
    assert d.turn == 1 and not d.new_track
    d = tracker.update("a", 1.0, TURNS[1])  # gap 0.9 s > 0.5 s
    assert d.turn == 0 and d.new_track
    assert tracker.update("b", 1.0, TURNS[3]).turn == 0
    assert set(tracker.tracks) == {"a", "b"}


def test_the_tracker_keeps_at_most_max_tracks_the_least_recently_updated_go():
    tracker = PoseTracker(max_tracks=3)
    for k in range(5):
        tracker.update(f"s{k}", 0.01 * k, np.eye(3))
    tracker.update("s2", 0.1, np.eye(3))  # s2 updated last: the newest
    tracker.update("s5", 0.11, np.eye(3))
    assert list(tracker.tracks) == ["s4", "s2", "s5"]


def test_an_object_elsewhere_on_the_same_frame_id_starts_its_own_track():
    """One message per object from one camera: two objects share the frame_id."""
    tracker = PoseTracker(lock_in_frames=0)
    R_a, R_b = np.eye(3), TURNS[2]  # object b stands turned relative to a
    tracker.update("cam", 0.0, R_a, np.zeros(3), 0.3)
    d = tracker.update("cam", 0.03, R_b, np.array([1.0, 0.0, 0.0]), 0.3)  # 1 m away
    assert d.new_track and d.turn == 0  # b's pose is not turned towards a's
    d = tracker.update("cam", 0.06, R_b @ TURNS[2], np.array([1.02, 0.0, 0.0]), 0.3)
    assert not d.new_track and d.turn == 2  # b itself moved 2 cm: tracked


@pytest.fixture(scope="module")
def est():
    return KeypointEstimator.from_checkpoint(device="cpu")


def _stream(est, cloud, partial, frames, tracked, inject=(), smoothing=0.0):
    """A turntable stream through the estimator (and the tracker); frames in `inject` get
    their raw estimate flipped by a 180-degree turn about the object's up axis, the error a
    near-symmetric object gets under resampling."""
    tracker = PoseTracker(smoothing=smoothing)
    rotations, truths = [], []
    views = turntable_views(cloud, frames, partial, np.random.default_rng(1))
    for k, (view, truth) in enumerate(views):
        e = est(view)
        if k in inject:
            e = est.poses.turned(e, TURNS[2])
        if tracked:
            (e,), _ = track_estimates(tracker, est.poses, ["obj"], k / 15.0, [e])
        rotations.append(e.pose.R)
        truths.append(truth)
    return stream_pose_errors(rotations, truths, list(range(frames)), lock_in=16)


def test_turntable_whole_clouds_hold_their_frame_when_tracked(est, bathtub_records):
    """Real bathtubs, fresh noisy resampled views: the tracked stream, with the node's default
    smoothing (the issue's jump target is the node's), has no flip after lock-in and no jump
    a gripper could not follow, also when a block of raw frames flips. (Unsmoothed, the jitter
    of these fresh noisy views is 2.2-5.2 degrees p95.)"""
    from sc3k_ros.node_params import SMOOTHING_DEFAULT
    flipped = set(range(25, 40)) | {44, 47, 50}
    for rec in bathtub_records[:2]:
        raw = _stream(est, rec.points, False, 60, tracked=False, inject=flipped)
        tracked = _stream(est, rec.points, False, 60, tracked=True, inject=flipped,
                          smoothing=SMOOTHING_DEFAULT)
        assert raw["flips"] > 0  # untracked, the injected flips do show
        assert tracked["flips"] == 0
        assert tracked["jump_p95_deg"] <= 5.0 and tracked["median_error_deg"] < 5.0


def test_smoothing_averages_small_changes_and_restarts_beyond_the_gate():
    tracker = PoseTracker(smoothing=0.5, smoothing_gate=0.1)
    kp = np.zeros((4, 3))
    tracker.update("a", 0.0, np.eye(3))
    assert tracker.smooth("a", kp) is kp  # first frame: as it comes
    tracker.update("a", 0.1, np.eye(3))
    np.testing.assert_allclose(tracker.smooth("a", kp + 0.02), kp + 0.01)  # half way
    tracker.update("a", 0.2, np.eye(3))
    far = kp + 1.0  # a real move (or a relock): taken as it comes, the average restarts
    assert tracker.smooth("a", far) is far
    tracker.update("a", 0.3, np.eye(3))
    np.testing.assert_allclose(tracker.smooth("a", far + 0.04), far + 0.02)
    off = PoseTracker()  # smoothing 0: never averaged
    off.update("b", 0.0, np.eye(3))
    off.update("b", 0.1, np.eye(3))
    moved = kp + 0.02
    assert off.smooth("b", moved) is moved


def test_smoothing_restarts_when_the_track_relocks():
    """A relock adopts the raw estimate's frame: the keypoint average starts again from the
    raw keypoints instead of mixing the two layouts."""
    tracker = PoseTracker(lock_in_frames=0, relock_evidence=3, smoothing=0.5, smoothing_gate=10.0)
    kp = np.zeros((4, 3))
    tracker.update("a", 0.0, np.eye(3))
    tracker.smooth("a", kp)
    flipped, moved = TURNS[2], kp + 0.5  # within the (wide) gate: only the relock restarts
    decisions = [tracker.update("a", 0.1 * k, flipped) for k in range(1, 4)]
    assert [d.relocked for d in decisions] == [False, False, True]
    assert tracker.smooth("a", moved) is moved


def test_smoothing_damps_the_jitter_of_a_real_partial_stream(est, bathtub_records):
    """A real bathtub's fresh noisy partial views: with smoothing the frame-to-frame jumps
    shrink, the track still never flips and the error stays small (the lag of a 1 degree per
    frame turntable)."""
    cloud = bathtub_records[0].points
    plain = _stream(est, cloud, True, 60, tracked=True)
    smooth = _stream(est, cloud, True, 60, tracked=True, smoothing=0.5)
    assert smooth["jump_p95_deg"] < 0.8 * plain["jump_p95_deg"]
    assert smooth["flips"] == plain["flips"] == 0
    assert smooth["median_error_deg"] < plain["median_error_deg"] + 2.0


def test_turned_estimate_is_the_exact_turn_about_the_object_origin(est, bathtub_records):
    view, _ = turntable_views(bathtub_records[0].points, 1, False, np.random.default_rng(0))[0]
    e = est(view)
    R, t = e.pose.R, e.pose.t
    for turn in TURNS[1:]:
        tu = est.poses.turned(e, turn)
        M = R @ turn @ R.T
        np.testing.assert_allclose(tu.keypoints, (e.keypoints - t) @ M.T + t, atol=1e-9)
        assert rotation_angle_deg(tu.pose.R, R @ turn) < 1e-3
        assert abs(tu.pose.scale - e.pose.scale) < 1e-6 * e.pose.scale
        assert abs(tu.pose.residual - e.pose.residual) < 1e-6  # the same layout, turned
        # the confidence is the scorer's belief in the turned frame, not the chosen one
        near = np.einsum("ij,cij->c", e.frame @ turn, e.frame_candidates) >= 1 - 1e-6
        assert tu.confidence == pytest.approx(float(e.frame_probs[near].sum()))
