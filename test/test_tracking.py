"""Tracking along a stream (sc3k_core.tracking.filter): the filter's rules on known rotations and
evidence (a turn the scores rule out is not applied, a choice they leave open follows the
track, the motion bound grows with time, objects are matched by position and size, evidence
accumulates), the cloud's change on real KeypointNet bathtubs (a re-placement keeps the raw
pose, a part seen turning keeps its track against confidently flipped scores), and real
bathtubs through the bundled model: a turntable stream never flips once tracked, and a
re-oriented object's exact pose stays exact."""
import numpy as np
import pytest

from sc3k_core.data.views import look_at
from sc3k_core.evaluation.streams import stream_pose_errors, turntable_views
from sc3k_core.geometry import axis_rotation, random_rotations, rotation_angle_deg
from sc3k_core.inference.estimator import KeypointEstimator
from sc3k_core.symmetry import AXIS_TURNS, turn_ratios
from sc3k_core.tracking.filter import (ball_share, motion_fit, motion_log_prior, Observation,
                                       PoseTracker, REPLACE_MAX, REPLACE_MIN, replaced_share,
                                       track_estimates, TrackerSettings, TURNS)


OPEN = np.array([0.5, 0.0, 0.5, 0.0])  # the cloud cannot tell the y-turn from the raw
SURE = np.array([0.999, 1e-6, 1e-6, 1e-6])  # the cloud rules every turn out


def _obs(R, evidence, position=(0.0, 0.0, 1.0), size=0.3):
    return Observation(np.asarray(R, np.float64), np.asarray(position, np.float64), size,
                       np.asarray(evidence, np.float64))


def _decide(tracker, stream, stamp, *observations):
    return [d for d, _ in tracker.update(stream, stamp, list(observations))]


def test_a_choice_the_cloud_leaves_open_follows_the_track():
    tracker = PoseTracker()
    R0 = random_rotations(1, "so3", np.random.default_rng(3))[0]
    assert _decide(tracker, "cam", 0.0, _obs(R0, [0.9, 0.0, 0.1, 0.0]))[0].turn == 0
    for k in range(1, 4):  # the object turns 2 degrees a frame, the raw frame flips about y
        step = axis_rotation(np.radians(2.0 * k), 1)[0]
        d = _decide(tracker, "cam", k / 15, _obs(step @ R0 @ TURNS[2], OPEN))[0]
        assert d.turn == 2 and not d.new_track and d.jump_deg < 2.5
        assert rotation_angle_deg(d.R, step @ R0) < 1e-6


def test_a_turn_the_scores_rule_out_is_not_applied_without_the_clouds_change():
    """However near the track the turned frame is, a cloud whose scores rule the turn out (and
    no sample of the cloud to say otherwise) gets its raw estimate published: a pose the cloud
    determines stays exact."""
    tracker = PoseTracker()
    R0 = np.eye(3)
    for k in range(20):  # a long, confident track
        _decide(tracker, "cam", k / 15, _obs(R0, SURE))
    d = _decide(tracker, "cam", 20 / 15, _obs(R0 @ TURNS[2], SURE))[0]
    assert d.turn == 0 and rotation_angle_deg(d.R, TURNS[2]) < 1e-9


def test_the_motion_prior_holds_at_camera_rate_and_lets_the_cloud_decide_after_a_pause():
    """The prior's width is noise + rate x dt: 1/15 s after the last cloud a flipped raw
    estimate is turned back (a 180-degree turn is far less likely than a small one, even on a
    new track's second cloud, whose re-placement share is still at its start), 1 s later the
    cloud's evidence decides (a pick cell re-oriented the part), and a change beyond 3 widths
    in every hypothesis starts a new track (re-placed)."""
    settings = TrackerSettings(rate_deg_s=180.0, noise_deg=10.0)
    lean = np.array([0.7, 0.0, 0.3, 0.0])  # the cloud prefers its raw estimate, not sure
    for dt, turn in ((1 / 15, 2), (1.0, 0)):
        tracker = PoseTracker(settings)
        _decide(tracker, "cam", 0.0, _obs(np.eye(3), [0.9, 0.0, 0.1, 0.0]))
        d = _decide(tracker, "cam", dt, _obs(TURNS[2], lean))[0]
        assert d.turn == turn and not d.new_track, dt
    tracker = PoseTracker(settings)
    _decide(tracker, "cam", 0.0, _obs(np.eye(3), OPEN))
    far = axis_rotation(np.radians(90.0), 0)[0]  # every hypothesis > 3 x 19 degrees away
    d = _decide(tracker, "cam", 0.05, _obs(far, OPEN))[0]
    assert d.replaced and d.new_track and d.turn == 0


def test_a_stream_of_re_placements_lets_the_cloud_decide_what_its_change_cannot_tell():
    """The same last cloud at 5 clouds a second, after two histories: its raw estimate is
    preferred by the cloud, not sure (0.7 against 0.3), its y-turn lies 20 degrees from the
    track's last pose, and no sample of the cloud tells a move from a re-placement. After a
    part turning smoothly (the track's re-placement share at its floor) the turn is published:
    the raw estimate would be a half turn in a fifth of a second. After a stream whose
    clouds each re-placed the part beyond reach of its last pose (the share near 1) the motion
    prior is all but flat, and the cloud's own preference, the raw estimate, is published."""
    lean = np.array([0.7, 0.0, 0.3, 0.0])
    rng = np.random.default_rng(8)
    last = random_rotations(1, "so3", rng)[0]
    final = _obs(last @ axis_rotation(np.radians(20.0), 2)[0] @ TURNS[2], lean)
    smooth = PoseTracker()
    for k in range(16):  # 5 degrees a cloud about z, ending at `last`
        turn = axis_rotation(np.radians(5.0 * (k - 15)), 2)[0]
        _decide(smooth, "cam", k / 5, _obs(last @ turn, SURE))
    replaced = PoseTracker()
    for k in range(16):  # each cloud re-placed over 60 degrees from every turn of the last
        R = last if k == 15 else random_rotations(1, "so3", rng)[0]
        while 0 < k < 15 and rotation_angle_deg(
                R[None] @ TURNS, replaced.tracks["cam"][0].R[None]).min() <= 60.0:
            R = random_rotations(1, "so3", rng)[0]
        _decide(replaced, "cam", k / 5, _obs(R, SURE))
    assert smooth.tracks["cam"][0].replace_rate == REPLACE_MIN
    assert replaced.tracks["cam"][0].replace_rate > 0.99
    assert _decide(smooth, "cam", 16 / 5, final)[0].turn == 2
    d = _decide(replaced, "cam", 16 / 5, final)[0]
    assert d.turn == 0 and not d.new_track


def test_a_pick_cell_re_placing_the_part_at_2_hz_is_seen_as_one():
    """A part re-placed in a random orientation before every cloud, 2 clouds a second (the
    reach, 90 degrees, usually holds some turn of the new estimate), each cloud preferring its
    raw estimate, not sure (0.7 against 0.3 for the y-turn): the track's re-placement share
    rises to near 1 within a few clouds and the raw estimate is published every time after.
    With the share held at its floor (the smooth-turn story alone) the same stream gets the
    part turned towards the previous part's pose on many clouds."""
    lean = np.array([0.7, 0.0, 0.3, 0.0])
    Rs = random_rotations(40, "so3", np.random.default_rng(11))
    learning, fixed = PoseTracker(), PoseTracker(TrackerSettings(replace_rate=REPLACE_MIN,
                                                                 replace_memory=1e12))
    turned_learning = turned_fixed = 0
    for k, R in enumerate(Rs):
        d = _decide(learning, "cam", k / 2, _obs(R, lean))[0]
        turned_fixed += _decide(fixed, "cam", k / 2, _obs(R, lean))[0].turn != 0
        if k >= 10:
            turned_learning += d.turn != 0
            assert learning.tracks["cam"][0].replace_rate > 0.8, k
    assert turned_learning == 0
    assert turned_fixed >= 5, turned_fixed


def test_the_motion_mixture_is_a_density_on_so3():
    """ball_share is the rotation-angle CDF of a uniform rotation; the mixture's log-density
    is never under log(rate), flat once the reach covers a half turn (the posterior share of
    a re-placement is then the prior's), and a hypothesis within reach on a smooth track
    leaves almost no share to a re-placement."""
    assert ball_share(0.0) == 0.0 and ball_share(180.0) == pytest.approx(1.0)
    assert ball_share(90.0) == pytest.approx((np.pi / 2 - 1.0) / np.pi)
    angles = np.array([3.0, 60.0, 120.0, 178.0])
    for rate in (REPLACE_MIN, 0.5, REPLACE_MAX):
        prior = motion_log_prior(angles, 12.0, 6.0, rate)
        assert np.all(prior >= np.log(rate) - 1e-12) and prior[0] > prior[-1]
        flat = motion_log_prior(angles, 180.0, 6.0, rate)
        assert np.allclose(flat, flat[0])
        assert replaced_share(np.log([0.7, 0.1, 0.1, 0.1]), flat, rate) == pytest.approx(rate)
    smooth = motion_log_prior(angles, 12.0, 6.0, REPLACE_MIN)
    assert replaced_share(np.log([0.5, 1e-3, 1e-3, 0.5]), smooth, REPLACE_MIN) < 1e-3


def test_objects_are_matched_by_position_and_size_not_by_order():
    """Two objects of one camera sent in swapped order: each keeps its own track; an object
    of another size on the same spot is another object."""
    tracker = PoseTracker()
    Ra, Rb = np.eye(3), axis_rotation(np.radians(40.0), 2)[0]
    a = lambda R, e: _obs(R, e, (0.0, 0.0, 1.0), 0.3)  # noqa: E731
    b = lambda R, e: _obs(R, e, (0.8, 0.0, 1.0), 0.3)  # noqa: E731
    _decide(tracker, "cam", 0.0, a(Ra, [0.9, 0, 0.1, 0]), b(Rb, [0.9, 0, 0.1, 0]))
    db, da = _decide(tracker, "cam", 0.1, b(Rb @ TURNS[2], OPEN), a(Ra @ TURNS[2], OPEN))
    assert (db.turn, da.turn) == (2, 2) and not db.new_track and not da.new_track
    assert rotation_angle_deg(da.R, Ra) < 1e-5 and rotation_angle_deg(db.R, Rb) < 1e-5
    bigger = _decide(tracker, "cam", 0.2, _obs(Ra @ TURNS[2], OPEN, (0.0, 0.0, 1.0), 0.6))[0]
    assert bigger.new_track and bigger.turn == 0


def test_at_camera_rate_only_a_cloud_that_rules_the_track_out_overturns_it():
    """A stream of weak contrary evidence does not flip a track 1/15 s apart (the motion
    prior); the first cloud that rules the track's hypothesis out does."""
    tracker = PoseTracker()
    for k in range(10):
        _decide(tracker, "cam", k / 15, _obs(np.eye(3), [0.7, 0.0, 0.3, 0.0]))
    flipped = TURNS[2]
    weak = [_decide(tracker, "cam", (10 + k) / 15, _obs(flipped, [0.8, 0.0, 0.2, 0.0]))[0].turn
            for k in range(19)]
    assert weak == [2] * 19  # held: the raw flip is turned back every frame
    # a confident swap that leaves the track's frame 0.5 % (a near-symmetric partial view's
    # score, not a ruling out: TrackerSettings.rule_out) is held too
    d = _decide(tracker, "cam", 29 / 15, _obs(flipped, [0.995, 0.0, 0.005, 0.0]))[0]
    assert d.turn == 2
    d = _decide(tracker, "cam", 30 / 15, _obs(flipped, [0.99999, 0.0, 1e-5, 0.0]))[0]
    assert d.turn == 0  # the track's frame is ruled out by this cloud: the raw is published


def test_a_gap_longer_than_max_gap_starts_a_new_track_and_tracks_are_bounded():
    tracker = PoseTracker(TrackerSettings(max_gap_s=0.5, max_tracks=3))
    _decide(tracker, "a", 0.0, _obs(np.eye(3), OPEN))
    d = _decide(tracker, "a", 1.0, _obs(TURNS[2], OPEN))[0]  # gap 1 s > 0.5 s
    assert d.new_track and not d.replaced and d.turn == 0
    for k in range(5):
        _decide(tracker, f"s{k}", 1.0 + 0.01 * k, _obs(np.eye(3), OPEN))
    _decide(tracker, "s2", 1.1, _obs(np.eye(3), OPEN))  # s2 seen last: the newest
    assert list(tracker.tracks) == ["s3", "s4", "s2"]


def test_smoothing_averages_small_changes_and_restarts_beyond_the_gate():
    tracker = PoseTracker(TrackerSettings(smoothing=0.5, smoothing_gate=0.1))
    kp = np.zeros((4, 3))
    (_, track), = tracker.update("a", 0.0, [_obs(np.eye(3), SURE)])
    assert tracker.smooth(track, kp, 1.0)[0] is kp  # first frame: as it comes
    np.testing.assert_allclose(tracker.smooth(track, kp + 0.02, 1.0)[0], kp + 0.01)  # half way
    far = kp + 1.0  # a real move: taken as it comes, the average restarts
    assert tracker.smooth(track, far, 1.0)[0] is far
    np.testing.assert_allclose(tracker.smooth(track, far + 0.04, 1.0)[0], far + 0.02)
    # frame rotations are averaged too, and stay rotations
    R1, R2 = axis_rotation(np.radians(2.0), 1)[0], axis_rotation(np.radians(6.0), 1)[0]
    tracker.smooth(track, far, 1.0, R1)
    _, R = tracker.smooth(track, far, 1.0, R2)
    assert rotation_angle_deg(R, axis_rotation(np.radians(4.0), 1)[0]) < 1e-3
    off = PoseTracker()  # smoothing 0: never averaged
    (_, t2), = off.update("b", 0.0, [_obs(np.eye(3), SURE)])
    off.smooth(t2, kp, 1.0)
    moved = kp + 0.02
    assert off.smooth(t2, moved, 1.0)[0] is moved


def _least_symmetric(records) -> tuple[np.ndarray, int]:
    """The real bathtub (centred) and the TURNS index of the 180-degree turn with the largest
    half-vs-half ratio (symmetry.turn_ratios: the object looks least like itself turned)."""
    best = (0.0, None, 0)
    for rec in records:
        cloud = rec.points.astype(np.float64) - rec.points.mean(0)
        ratios = turn_ratios(cloud[::8], AXIS_TURNS, np.random.default_rng(0))
        if ratios.max() > best[0]:
            best = (float(ratios.max()), cloud, 1 + int(np.argmax(ratios)))
    return best[1], best[2]


def _sampled(cloud, R, part, noise=0.005, seed=0):
    """Every other point of a real cloud (part 0 or 1: two different samplings of one
    surface), turned by R about the object's origin, with sensor noise."""
    pts = cloud[part::2] @ R.T
    return pts + np.random.default_rng(seed).normal(0.0, noise, pts.shape)


def test_the_motion_fit_finds_the_move_that_explains_the_cloud(bathtub_records):
    """Two samplings of the least symmetric real bathtub, the second turned by a known rotation:
    of that move and its 180-degree turns, the true move explains the change best, by a wide
    margin over the turn the object is least symmetric under."""
    cloud, j = _least_symmetric(bathtub_records)
    R = random_rotations(1, "so3", np.random.default_rng(4))[0]
    fits = motion_fit(_sampled(cloud, np.eye(3), 0)[::4], _sampled(cloud, R, 1)[::4],
                      R[None] @ TURNS)
    assert int(np.argmin(fits)) == 0 and fits[j] > 2.0 * fits[0], fits


def test_an_object_replaced_near_a_turn_of_its_last_pose_keeps_its_raw_pose(bathtub_records):
    """The least symmetric real bathtub re-placed 1/15 s later in an orientation 4 degrees from
    a 180-degree turn of its last pose, the frame evidence split evenly between the raw
    estimate and that turn:
    the motion prior alone would turn the exact raw pose (motion_check 0); the cloud's change
    shows a re-placement, and the raw estimate stands. A flipped raw estimate of an object
    that did turn smoothly is still turned back with the check on."""
    cloud, j = _least_symmetric(bathtub_records)
    open_j = np.full(4, 1e-3)
    open_j[[0, j]] = 0.5
    R0 = random_rotations(1, "so3", np.random.default_rng(5))[0]
    small = axis_rotation(np.radians(4.0), 0)[0]
    at = lambda R, part: Observation(R, np.zeros(3), 1.0, open_j,  # noqa: E731
                                     _sampled(cloud, R, part, seed=part)[::4])
    replaced = R0 @ TURNS[j] @ small  # its turn j lies 4 degrees from R0
    turned = small @ R0  # a smooth 4-degree turn of the object
    default = TrackerSettings().motion_check
    for check, expected in ((default, 0), (0.0, j)):
        tracker = PoseTracker(TrackerSettings(motion_check=check))
        _decide(tracker, "cam", 0.0, at(R0, 0))
        d = _decide(tracker, "cam", 1 / 15, at(replaced, 1))[0]
        assert d.turn == expected, check
        assert d.replaced == (check > 0)
        if check:  # the new track keeps the object's re-placement share, one more seen
            start = TrackerSettings().replace_rate
            memory = TrackerSettings().replace_memory
            assert tracker.tracks["cam"][0].replace_rate == pytest.approx(
                start + (1.0 - start) / memory)
    tracker = PoseTracker()
    _decide(tracker, "cam", 0.0, at(R0, 0))
    flipped = Observation(turned @ TURNS[j], np.zeros(3), 1.0, open_j,
                          _sampled(cloud, turned, 1, seed=1)[::4])
    d = _decide(tracker, "cam", 1 / 15, flipped)[0]
    assert d.turn == j and not d.new_track
    assert rotation_angle_deg(d.R, turned) < 1e-6


def test_a_part_seen_turning_keeps_its_track_when_the_scores_flip_confidently(
        bathtub_records):
    """Twenty consecutive partial views of a real bathtub on a turntable (1 degree apart,
    fresh samplings, 1/15 s): the first fifteen estimated right, so the track has seen a part
    turning smoothly (its re-placement share falls to the floor); the last five raw estimates
    are flipped by the 180-degree turn about the object's x axis, and their scores rule the
    right pose out (0.999 against 1e-6). Each cloud's change says the object barely moved (the
    1-degree move explains it several times better than the flip's), so the track's
    continuation, the right pose, is published on all five (a held cloud counts as smooth
    motion, so the next hold needs no more). With the motion check off the scores decide, and
    the flips are published; on a new track's second cloud (the share still at its start)
    the change is not enough to overrule the scores."""
    views = turntable_views(bathtub_records[1].points, 20, True, np.random.default_rng(3))
    e = np.radians(40.0)  # turntable_views' camera: the object's pose in it is truth_k @ C
    C = look_at(2.5 * np.array([0.0, np.sin(e), np.cos(e)]), np.array([0.0, 1.0, 0.0]))
    x_turn = 1  # TURNS[1]: 180 degrees about the object's x

    def seen(view, R):
        pts = view.astype(np.float64)[::6]
        return Observation(R, view.mean(0).astype(np.float64), 1.0, SURE, pts - pts.mean(0))
    for check in (TrackerSettings().motion_check, 0.0):
        tracker = PoseTracker(TrackerSettings(motion_check=check))
        for k, (v, truth) in enumerate(views[:15]):
            _decide(tracker, "cam", k / 15, seen(v, truth @ C))
        assert tracker.tracks["cam"][0].replace_rate == REPLACE_MIN
        for k, (v, truth) in enumerate(views[15:], start=15):
            d = _decide(tracker, "cam", k / 15, seen(v, truth @ C @ TURNS[x_turn]))[0]
            published = truth @ C if check else truth @ C @ TURNS[x_turn]
            assert rotation_angle_deg(d.R, published) < 1e-4, (check, k)
            assert d.turn == (x_turn if check else 0) and not d.new_track, (check, k)
        if check:
            assert tracker.tracks["cam"][0].replace_rate == REPLACE_MIN
    tracker = PoseTracker()
    (v0, truth0), (v1, truth1) = views[14], views[15]
    _decide(tracker, "cam", 0.0, seen(v0, truth0 @ C))
    d = _decide(tracker, "cam", 1 / 15, seen(v1, truth1 @ C @ TURNS[x_turn]))[0]
    assert d.turn == 0 and not d.new_track and not d.replaced
    assert rotation_angle_deg(d.R, truth1 @ C @ TURNS[x_turn]) < 1e-4


@pytest.fixture(scope="module")
def est():
    return KeypointEstimator.from_checkpoint(device="cpu")


def _stream(est, cloud, partial, frames, tracked, smoothing=0.0):
    """A turntable stream through the estimator (and the tracker)."""
    tracker = PoseTracker(TrackerSettings(smoothing=smoothing))
    rotations, truths = [], []
    views = turntable_views(cloud, frames, partial, np.random.default_rng(1))
    for k, (view, truth) in enumerate(views):
        prepared = est.prepare(view)
        e, = est.estimate_many([prepared])
        if tracked:  # with the cloud: the motion check runs as in the node
            (e,), _ = track_estimates(tracker, est.poses, "cam", k / 15.0, [e], [prepared])
        rotations.append(e.pose.R)
        truths.append(truth)
    return stream_pose_errors(rotations, truths, list(range(frames)), lock_in=16)


def test_turntable_streams_hold_their_frame_when_tracked(est, bathtub_records):
    """Real bathtubs, fresh noisy resampled views, the node's default smoothing: the tracked
    streams, whole and partial, have no flip after lock-in and no jump a gripper could not
    follow."""
    from sc3k_ros.node.params import SMOOTHING_DEFAULT
    for rec in bathtub_records[:2]:
        for partial in (False, True):
            tracked = _stream(est, rec.points, partial, 60, True, SMOOTHING_DEFAULT)
            assert tracked["flips"] == 0, (rec.name, partial)
            assert tracked["jump_p95_deg"] <= 5.0


def test_a_reoriented_object_keeps_its_exact_pose(est, bathtub_records):
    """One real bathtub, whole and clean, re-oriented at random between clouds at the same
    place 1/15 s apart: tracked poses are the untracked ones (the cloud determines the pose;
    no turn is carried over from the previous orientation)."""
    tracker = PoseTracker()
    cloud = bathtub_records[0].points.astype(np.float64)
    for k, R in enumerate(random_rotations(12, "so3", np.random.default_rng(8))):
        prepared = est.prepare((cloud @ R.T + 2.0).astype(np.float32))
        e, = est.estimate_many([prepared])
        (out,), (d,) = track_estimates(tracker, est.poses, "cam", k / 15.0, [e], [prepared])
        assert d.turn == 0, k
        np.testing.assert_allclose(out.pose.R, e.pose.R, atol=1e-12)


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


@pytest.mark.parametrize("pose_rotation", ["frame", "keypoints"])
@pytest.mark.parametrize("taught", [False, True])
def test_a_turned_pose_is_the_pose_refitted_to_the_turned_keypoints(est, bathtub_records,
                                                                    pose_rotation, taught):
    """turned_many moves each pose with its keypoints instead of refitting it: on real
    bathtub views, whole and partial, with frame-based and keypoint (Procrustes) rotations,
    against the checkpoint's reference and a taught one, a refit of the turned keypoints
    gives the same pose (to 1e-5 for Procrustes: its SVD jitter, geometry._SVD_JITTER, is
    fixed in the frame of the data, so the refit itself is exact only to that)."""
    rng = np.random.default_rng(5)
    views = [turntable_views(rec.points, 1, k % 2 == 1, rng)[0][0]
             for k, rec in enumerate(bathtub_records[:4])]
    default = est.settings
    try:
        est.configure(pose_rotation=pose_rotation)
        if taught:
            seen = est(views[0])
            est.poses.teach(seen.keypoints, seen.rotation)
        estimates = est.estimate_many([est.prepare(v) for v in views])
        assert (estimates[0].rotation is None) == (pose_rotation == "keypoints")
        turns = [TURNS[1 + k % 3] for k in range(len(estimates))]
        turned = est.poses.turned_many(estimates, turns)
        tol = 1e-9 if pose_rotation == "frame" else 1e-5
        for moved, refitted in zip(turned, est.poses.refit(turned)):
            np.testing.assert_allclose(moved.pose.R, refitted.pose.R, atol=tol)
            np.testing.assert_allclose(moved.pose.t, refitted.pose.t, atol=tol)
            assert moved.pose.scale == pytest.approx(refitted.pose.scale, rel=tol)
            assert moved.pose.residual == pytest.approx(refitted.pose.residual, abs=tol)
        for e, moved in zip(estimates, turned):  # and they are real turns of the raw poses
            assert rotation_angle_deg(moved.pose.R, e.pose.R) > 170.0
    finally:
        est.poses.reset()
        est.set_settings(default)


def test_turned_many_turns_each_estimate_as_turned_does(est, bathtub_records):
    """Several real bathtub views of one message turned in one call, one
    of them without a frame: each is the estimate turned on its own (keypoints, pose,
    confidences), and the frameless one keeps its confidences."""
    rng = np.random.default_rng(2)
    views = [turntable_views(rec.points, 1, k % 2 == 1, rng)[0][0]
             for k, rec in enumerate(bathtub_records[:4])]
    estimates = est.estimate_many([est.prepare(v) for v in views])
    estimates[3] = estimates[3]._replace(frame=None)
    turns = [TURNS[1 + k % 3] for k in range(len(estimates))]
    for e, turn, many in zip(estimates, turns, est.poses.turned_many(estimates, turns)):
        one = est.poses.turned(e, turn)
        np.testing.assert_allclose(many.keypoints, one.keypoints, atol=1e-12)
        np.testing.assert_allclose(many.pose.R, one.pose.R, atol=1e-9)
        np.testing.assert_allclose(many.pose.t, one.pose.t, atol=1e-9)
        assert (many.confidence, many.pose_confidence) == pytest.approx(
            (one.confidence, one.pose_confidence), abs=1e-9)
        assert rotation_angle_deg(many.pose.R, e.pose.R @ turn) < 1e-3
    frameless = est.poses.turned_many(estimates[3:], turns[3:])[0]
    expected = (estimates[3].confidence, estimates[3].pose_confidence)
    assert (frameless.confidence, frameless.pose_confidence) == expected
