"""keypoint_node's frame decision along a stream, gravity prior and pose uncertainty, over real
DDS against the real node process, fed real KeypointNet bathtubs:

- a turntable stream (sc3k_core.evaluation.streams, the same views the core tracking test
  uses) with tracking on holds the frame (no flip after lock-in, small jumps) where the same
  stream with
  tracking off flips front/back;
- ~/set_reference on a frame the tracker turns (a near-symmetric view turned by 180 degrees
  between two clouds): the taught cloud's pose is the identity and the poses after it follow
  the turntable (no 180-degree turn);
- ~/reset_tracking and the per-stream counters in /diagnostics;
- up_axis from the command line, a params file and at run time, and refused values;
- pose_with_covariance: the pose of `pose`, a PSD covariance that is wide about the object's
  near-symmetry axis, and a withheld pose.
"""
import numpy as np
import pytest
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import GetParameters
from std_srvs.srv import Trigger
import yaml

from conftest import declaring, ROOT
from sc3k_core.evaluation.streams import stream_pose_errors, turntable_views
from sc3k_core.geometry import random_rotations, rotation_angle_deg
from sc3k_ros.tools.harness import (call_service, Client, LiveNode, NodeProcess, pose_matrix,
                                    set_parameters, StampedInbox, stream_stamped)


pytestmark = pytest.mark.timeout(300)
NS, NAME = "/trk", "trk_node"
NODE = f"{NS}/{NAME}"
LOCK_IN = 16  # first frame the stream metrics judge (the tracker's lock-in is 15 frames)
# The trust gate is not what these tests test: every pose is published (min_pose_confidence
# 0); the gated case sets its own.
TRACK_PARAMS = {"diagnostics_period": 0.2, "input_depth": 10, "publish_markers": False,
                "tracking_max_gap_sec": 60.0, "min_pose_confidence": 0.0}


@pytest.fixture(scope="module")
def live():
    """One node for the whole file (reliable input, fast diagnostics); each test sets the
    parameters it needs and puts them back. The gap rule is not what these tests test: 60 s,
    so a loaded machine's stall (lockstep waits up to 10 s) never splits a track."""
    with LiveNode(TRACK_PARAMS, name=NAME, namespace=NS, client_name="trk_client") as node:
        inbox = StampedInbox(node.client)
        # Warm-up: torch's first call is slow, and the first reliable sample can race discovery.
        stream_stamped(node.client, [np.random.default_rng(0).normal(size=(500, 3))],
                       "warmup", 1.0, inbox, lockstep=True, drain_timeout=30.0)
        yield node, inbox
        rc, out, err = node.close()
    assert "Traceback" not in err, err


def _stamp_text(header) -> str:
    return f"{header.stamp.sec}.{header.stamp.nanosec:09d}"


def _diagnostics_for(client, header, timeout=10.0) -> dict:
    """The node's /diagnostics once they describe the message with this header."""
    d = client.diagnostics_when(lambda d: d.get("last_frame_id") == header.frame_id
                                and d.get("last_stamp") == _stamp_text(header), timeout)
    assert d.get("last_stamp") == _stamp_text(header), "diagnostics never showed the message"
    return d


def _set(client, **values):
    results = set_parameters(client, NODE, values)
    assert all(r.successful for r in results), [r.reason for r in results]


def _run_stream(live, views, frame_id) -> tuple[dict, int, list]:
    """The views through the node as one camera stream -> (stream pose metrics, frames
    answered, headers)."""
    node, inbox = live
    headers = stream_stamped(node.client, [v for v, _ in views], frame_id, 15.0, inbox,
                             need=("pose",), lockstep=True, drain_timeout=10.0)
    answered = [k for k, h in enumerate(headers) if inbox.get("pose", h) is not None]
    rotations = [pose_matrix(inbox.get("pose", headers[k]))[0] for k in answered]
    metrics = stream_pose_errors(rotations, [views[k][1] for k in answered], answered, LOCK_IN)
    return metrics, len(answered), headers


def test_turntable_stream_tracked_holds_the_frame_raw_flips(live, bathtub_records):
    """Two real bathtubs turning 1 degree per frame, whole noisy resampled views (as in
    test_tracking at core level: its _stream without injected flips measures the raw estimate
    flipping on 20 and 19 of these frames after lock-in; fixture records 0 and 2: record 1,
    used before, stopped flipping when the frame candidates were re-rated, and the tracker had
    nothing to hold).
    Tracked (default smoothing): no flip after lock-in, p95 frame-to-frame jump <= 5 degrees
    (what a gripper can follow), one track through
    the whole stream that really turned frames back. Untracked: the flips are there."""
    node, inbox = live
    frames, raw_flips = 60, 0
    try:
        for i in (0, 2):
            views = turntable_views(bathtub_records[i].points, frames, False,
                                    np.random.default_rng(1))
            _set(node.client, tracking=True)
            tracked, n_tracked, headers = _run_stream(live, views, f"turntable{i}")
            d = _diagnostics_for(node.client, headers[-1])
            _set(node.client, tracking=False)
            raw, n_raw, _ = _run_stream(live, views, f"turntable{i}_raw")
            assert min(n_tracked, n_raw) >= 0.9 * frames, (n_tracked, n_raw)
            assert tracked["frames_evaluated"] >= 0.9 * (frames - LOCK_IN) - 1
            assert tracked["flips"] == 0, tracked
            # Unsmoothed the jitter of fresh noisy views measures 4-6 degrees; the default
            # tracking_smoothing 0.5 brings it to ~2 (docs/RESULTS.md, Streams).
            assert tracked["jump_p95_deg"] <= 5.0, tracked
            label = f"track_turntable{i}"
            assert int(d[f"{label}_tracks"]) == 1 and int(d[f"{label}_frames"]) == n_tracked
            assert int(d[f"{label}_turned"]) > 0  # the tracker, not luck, held the frame
            # a part seen turning smoothly: its track's re-placement share at the floor
            assert float(d[f"{label}_replace_share"]) < 0.1, d
            assert d["tracking"] == "on" and "tracking_ms_p95" in d
            raw_flips += raw["flips"]
    finally:
        _set(node.client, tracking=True)
    assert raw_flips > 0  # the problem tracking solves is real on these clouds


def _turned_about_up(cloud: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple:
    """cloud (N, 3) turned by 180 degrees about the object's own up axis (column 1 of its
    published rotation R) through its origin t -> (turned cloud, the world turn S (3, 3))."""
    S = R @ np.diag([-1.0, 1.0, -1.0]) @ R.T
    return ((cloud.astype(np.float64) - t) @ S.T + t).astype(np.float32), S


def test_set_reference_on_a_turned_frame_teaches_the_published_pose(bathtub_records):
    """A real bathtub that is near-symmetric about its up axis, on the turntable; one frame
    (1/15 s after the last) is that view turned by 180 degrees about the object's up axis, a
    turn no object makes between two clouds, which the frame scorer cannot tell apart (the
    estimate's own hypothesis, turned back, is the best-rated frame of the original view): the
    tracker publishes the turned-back pose, so this is a frame the tracker turns by
    construction, not by a model's chance flip (tracking_motion_check off: the motion check
    would see the real turn in the points). ~/set_reference there teaches the published
    keypoints: that cloud's pose is the identity, and the poses after it (the same turn
    applied to the following views) follow the turntable, none 180 degrees off. Its own node:
    a taught reference cannot be untaught, and the other tests pose against the checkpoint's."""
    with LiveNode(dict(TRACK_PARAMS, tracking_motion_check=0.0), name="teach_node",
                  namespace="/teach", client_name="teach_client") as node:
        c, inbox = node.client, StampedInbox(node.client)
        views = turntable_views(bathtub_records[1].points, LOCK_IN + 12, False,
                                np.random.default_rng(1))
        k, cam = LOCK_IN, "teach_cam"
        headers = stream_stamped(c, [v for v, _ in views[:k + 1]], cam, 15.0, inbox,
                                 need=("pose",), lockstep=True, drain_timeout=10.0)
        R_k, t_k = pose_matrix(inbox.get("pose", headers[-1]))
        turned, S = _turned_about_up(views[k][0], R_k, t_k)
        h = stream_stamped(c, [turned], cam, 15.0, inbox, need=("pose",), lockstep=True)[0]
        assert _diagnostics_for(c, h)["last_turn"] == "y"  # the case under test: about up
        assert rotation_angle_deg(pose_matrix(inbox.get("pose", h))[0], R_k) < 15.0  # held
        answer = call_service(c, Trigger, "/teach/teach_node/set_reference", Trigger.Request())
        assert answer.success
        # The same cloud again: the same raw estimate, so the same turn.
        h = stream_stamped(c, [turned], cam, 15.0, inbox, lockstep=True,
                           drain_timeout=10.0)[0]
        assert _diagnostics_for(c, h)["last_turn"] == "y"
        R, t = pose_matrix(inbox.get("pose", h))
        assert rotation_angle_deg(R, np.eye(3)) < 1.0
        np.testing.assert_allclose(t, 0.0, atol=1e-3)
        after = [_turned_about_up(v, R_k, t_k)[0] for v, _ in views[k + 1:]]
        sent = stream_stamped(c, after, cam, 15.0, inbox, lockstep=True, drain_timeout=10.0)
        errors = [rotation_angle_deg(pose_matrix(inbox.get("pose", hj))[0],
                                     S @ views[j][1] @ views[k][1].T @ S.T)
                  for j, hj in zip(range(k + 1, len(views)), sent)
                  if inbox.get("pose", hj) is not None]
        rc, out, err = node.close()
    assert len(errors) >= 10 and max(errors) < 15.0, errors  # a 180-degree turn: ~180
    assert "Traceback" not in err, err


def test_reset_tracking_starts_a_new_track(live, bathtub_records):
    node, inbox = live
    c = node.client
    cloud = bathtub_records[0].points
    headers = stream_stamped(c, [cloud] * 3, "reset_cam", 15.0, inbox, lockstep=True)
    d = _diagnostics_for(c, headers[-1])
    assert (int(d["track_reset_cam_tracks"]), int(d["track_reset_cam_frames"])) == (1, 3)
    before = {k: int(d[k]) for k in ("tracks_started", "tracking_resets")}
    answer = call_service(c, Trigger, f"{NODE}/reset_tracking", Trigger.Request())
    assert answer.success and "track(s) dropped" in answer.message
    headers = stream_stamped(c, [cloud], "reset_cam", 15.0, inbox, lockstep=True)
    d = _diagnostics_for(c, headers[-1])
    # a new track: its frame count restarts, one more track started, one more reset
    assert (int(d["track_reset_cam_tracks"]), int(d["track_reset_cam_frames"])) == (1, 1)
    assert int(d["tracks_started"]) == before["tracks_started"] + 1
    assert int(d["tracking_resets"]) == before["tracking_resets"] + 1
    headers = stream_stamped(c, [cloud], "reset_cam", 15.0, inbox, lockstep=True)
    assert int(_diagnostics_for(c, headers[-1])["track_reset_cam_frames"]) == 2  # continues


def test_zero_stamps_track_on_arrival_time(live, bathtub_records):
    """A publisher that leaves the stamp zero still gets one track (arrival time)."""
    node, inbox = live
    c = node.client
    from msg_tools.builders import xyz_to_cloud
    sync = stream_stamped(c, [bathtub_records[0].points], "zero_sync", 15.0, inbox,
                          lockstep=True)[0]
    processed = int(_diagnostics_for(c, sync)["processed"])  # exact: same snapshot
    for k in (1, 2):
        msg = xyz_to_cloud(bathtub_records[0].points, c.header("zero_cam"))
        msg.header.stamp.sec, msg.header.stamp.nanosec = 0, 0
        c.publish(msg)
        d = c.diagnostics_when(lambda d: int(d.get("processed", 0)) >= processed + k, 10.0)
    assert int(d["processed"]) == processed + 2 and d["last_frame_id"] == "zero_cam"
    assert (int(d["track_zero_cam_tracks"]), int(d["track_zero_cam_frames"])) == (1, 2)


def test_up_axis_maps_the_canonical_up_to_the_given_up(live, bathtub_records):
    """Each cloud turned at random, its true up (R e_y: ShapeNet's up is y) given at run time:
    the pose maps the canonical up onto it (measured at core level: 0.8-3.5 degrees), and the
    default gate reads the checkpoint's threshold fitted on views with that prior (the one
    without it once the prior is cleared)."""
    from sc3k_core.inference.estimator import KeypointEstimator
    y = KeypointEstimator.from_checkpoint(device="cpu").gate.for_group("y")
    assert y.threshold_up is not None and y.threshold_up != y.threshold
    node, inbox = live
    c = node.client
    rng = np.random.default_rng(5)
    errors = []
    try:
        for i, R in enumerate(random_rotations(3, "so3", rng)):
            up = R[:, 1]
            _set(c, up_axis=[float(v) for v in up])
            cloud = (bathtub_records[i].points @ R.T).astype(np.float32)
            h = stream_stamped(c, [cloud], f"up{i}", 15.0, inbox, lockstep=True)[0]
            d = _diagnostics_for(c, h)
            assert d["up_axis"] == " ".join(f"{v:.3f}" for v in up)
            R_est = pose_matrix(inbox.get("pose", h))[0]
            errors.append(float(np.degrees(np.arccos(np.clip(R_est[:, 1] @ up, -1, 1)))))
        # the file's node publishes every pose (0); the default gate (-1) reads the model's
        _set(c, min_pose_confidence=-1.0)
        d = c.diagnostics_when(lambda d: d.get("min_pose_confidence_effective") != "0")
        assert d["min_pose_confidence_effective"] == f"{y.threshold_up:g}", d["up_axis"]
        _set(c, up_axis=[])
        d = c.diagnostics_when(lambda d: d.get("up_axis") == "none")
        assert d["min_pose_confidence_effective"] == f"{y.threshold:g}"
    finally:
        _set(c, up_axis=[], min_pose_confidence=0.0)
    assert max(errors) < 5.0, errors


def test_with_up_axis_a_model_declaring_a_horizontal_turn_announces_only_the_turn_about_up(
        bundled_model_path, bathtub_records, tmp_path):
    """A node whose model declares the turns about x and y (its up), started with up_axis:
    its start-up line and /diagnostics give the promise modulo the turn about y, the view's
    pose_hypotheses carry the pose and its turn about y alone, and the gate in effect is the
    y calibration's threshold with the prior; with up_axis cleared at run time the promise
    is modulo x and y again (their group: all three turns announced)."""
    from msg_tools.hypotheses import hypotheses_of
    from sc3k_core.inference.estimator import KeypointEstimator
    # the y group's threshold with the prior set apart from every other group's
    path = declaring(bundled_model_path, tmp_path / "xy.safetensors", ("x", "y"), {"y": 0.77})
    gate = KeypointEstimator.from_checkpoint(path, device="cpu").gate
    R = random_rotations(1, "so3", np.random.default_rng(6))[0]
    cloud = (bathtub_records[1].points @ R.T).astype(np.float32)
    up = [float(v) for v in R[:, 1]]
    params = dict(TRACK_PARAMS, model_path=str(path), up_axis=str(up).replace(" ", ""),
                  min_pose_confidence=-1.0)
    with LiveNode(params, name="xy_node", namespace="/xy", client_name="xy_client") as node:
        c = node.client
        inbox = StampedInbox(c, ("pose", "pose_hypotheses"))
        h = stream_stamped(c, [cloud], "xy_cam", 15.0, inbox, need=("pose_hypotheses",),
                           lockstep=True, drain_timeout=30.0)[0]
        rows = hypotheses_of(inbox.get("pose_hypotheses", h))
        assert [(r["hypothesis"], r["turn"]) for r in rows] == [(0, 0), (1, 2)]
        d = c.diagnostics_when(lambda d: d.get("last_frame_id") == "xy_cam", 10.0)
        assert d["symmetric_turns"] == "y"
        assert d["min_pose_confidence_effective"] == "0.77"
        results = set_parameters(c, "/xy/xy_node", {"up_axis": []})
        assert all(r.successful for r in results), [r.reason for r in results]
        c.diagnostics_when(lambda d: d.get("up_axis") == "none", 10.0)
        h = stream_stamped(c, [cloud], "xy_cam", 15.0, inbox, need=("pose_hypotheses",),
                           lockstep=True)[0]
        rows = hypotheses_of(inbox.get("pose_hypotheses", h))
        assert [r["turn"] for r in rows] == [0, 1, 2, 3]
        d = c.diagnostics_when(lambda d: d.get("symmetric_turns") != "y", 10.0)
        assert d["symmetric_turns"] == "x,y"
        assert d["min_pose_confidence_effective"] == f"{gate.for_group('xyz').threshold:g}"
        _, _, err = node.close()
    assert "modulo the object's own symmetry and the turn about y (declared: x, y;" in err
    assert "Traceback" not in err, err


@pytest.mark.parametrize("value,reason", [
    ([0.0, 0.0, 0.0], "not all zero"),
    ([0.0, 1.0], "3 numbers or empty, got 2"),
    ([float("nan"), 1.0, 0.0], "finite"),
    ("up", "array of 3 numbers"),
    ([True, False, True], "3 numbers"),
])
def test_invalid_up_axis_is_refused_with_the_reason(live, value, reason):
    node, _ = live
    result = set_parameters(node.client, NODE, {"up_axis": value})[0]
    assert not result.successful and reason in result.reason, result.reason
    got = call_service(node.client, GetParameters, f"{NODE}/get_parameters",
                       GetParameters.Request(names=["up_axis"])).values[0]
    # still the empty (unknown) value: the refused one left no trace
    empty_types = (ParameterType.PARAMETER_BYTE_ARRAY, ParameterType.PARAMETER_NOT_SET,
                   ParameterType.PARAMETER_DOUBLE_ARRAY)
    assert got.type in empty_types and not got.byte_array_value \
        and not got.double_array_value, got


def test_up_axis_from_the_command_line_and_a_params_file(tmp_path):
    """`-p up_axis:=[0.0,-1.0,0.0]` and params files (the shipped one, whose `up_axis: []`
    rclpy reads as NOT_SET, then one with an integer list) both start the node with that up."""
    override = tmp_path / "up.yaml"
    override.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"up_axis": [0, 0, 1]}}}))
    shipped = ROOT / "config" / "keypoint_node.yaml"
    assert yaml.safe_load(shipped.read_text())["/**"]["ros__parameters"]["up_axis"] == []
    cli = NodeProcess(params={"up_axis": "[0.0,-1.0,0.0]", "diagnostics_period": 0.2},
                      name="up_cli", namespace="/up_cli")
    from_file = NodeProcess(params={"diagnostics_period": 0.2}, name="up_file",
                            namespace="/up_file",
                            args=["--params-file", shipped, "--params-file", override])
    clients = [Client("up_cli_client", "/up_cli", node_name="up_cli"),
               Client("up_file_client", "/up_file", node_name="up_file")]
    try:
        for client, node in zip(clients, (cli, from_file)):
            client.watch(node)  # a node that exits fails the wait at once, with its stderr
        for client, want in zip(clients, ("0.000 -1.000 0.000", "0.000 0.000 1.000")):
            d = client.diagnostics_when(lambda d: "up_axis" in d, 60.0)
            assert d.get("up_axis") == want, d.get("up_axis")
        got = call_service(clients[0], GetParameters, "/up_cli/up_cli/get_parameters",
                           GetParameters.Request(names=["up_axis"])).values[0]
        assert got.type == ParameterType.PARAMETER_DOUBLE_ARRAY
        assert list(got.double_array_value) == [0.0, -1.0, 0.0]
    finally:
        for client in clients:
            client.close()
        _, _, err = from_file.stop()
        _, _, err_cli = cli.stop()
    assert "Traceback" not in err + err_cli, err + err_cli


def _rotation_block(msg) -> np.ndarray:
    cov = np.array(msg.pose.covariance).reshape(6, 6)
    np.testing.assert_allclose(cov, cov.T, atol=1e-12)
    assert np.linalg.eigvalsh(cov).min() >= -1e-12  # positive semi-definite
    return cov


def test_pose_with_covariance_matches_pose_and_is_wide_about_symmetry_axes(live,
                                                                           bathtub_records):
    """The strict promise (symmetric_turns [], no alternative in the covariance: that term is
    test_pose_hypotheses_announce_the_declared_alternative_over_dds's): the pose of `pose`,
    free about the observed near-symmetry axes, the isotropic variance elsewhere."""
    node, inbox = live
    c = node.client
    _set(c, symmetric_turns=[])
    try:
        _pose_with_covariance_about_symmetry_axes(live, bathtub_records)
    finally:
        _set(c, symmetric_turns=["model"])


def _pose_with_covariance_about_symmetry_axes(live, bathtub_records):
    node, inbox = live
    c = node.client
    R = random_rotations(1, "so3", np.random.default_rng(2))[0]
    cloud = (bathtub_records[1].points @ R.T + 0.5).astype(np.float32)
    h = stream_stamped(c, [cloud], "cov_cam", 15.0, inbox, need=("pose", "pose_with_covariance"),
                       lockstep=True)[0]
    pose, pwc = inbox.get("pose", h), inbox.get("pose_with_covariance", h)
    assert pwc is not None and pwc.header == pose.header
    assert pwc.pose.pose == pose.pose  # the very same pose
    cov = _rotation_block(pwc)
    d = _diagnostics_for(c, h)
    text = d["last_symmetry_axes"]
    assert text != "none"  # this bathtub is near-symmetric about its up axis (core: 1 axis)
    axes = np.array([[float(x) for x in a.split()] for a in text.split(";")])
    rot = cov[3:, 3:]
    conf, res = float(d["last_confidence"]), float(d["last_residual"])
    iso = max(res, 1e-3) ** 2 + ((1 - conf) * np.pi / 2) ** 2
    for a in axes:  # free about each symmetry axis (the diagnostics round to 3-4 digits)
        np.testing.assert_allclose(a @ rot @ a, iso + np.pi ** 2, rtol=1e-2)
    if len(axes) < 3:  # perpendicular to every axis: the isotropic variance only
        perp = np.linalg.svd(axes)[2][-1]
        np.testing.assert_allclose(perp @ rot @ perp, iso, rtol=1e-2)
        assert iso < np.pi ** 2 / 4
    assert np.all(np.diag(cov)[:3] > 0)


def test_no_symmetry_term_when_off_and_a_withheld_pose_is_counted_and_inflated(
        live, bathtub_records):
    """report_symmetries off and the strict promise: an isotropic rotation covariance.
    max_pose_residual beyond any
    real alignment: the pose is withheld (counted by reason, no `pose`), the keypoints still
    go out, and pose_with_covariance carries the same pose with no orientation information."""
    node, inbox = live
    c = node.client
    cloud = bathtub_records[1].points
    try:
        _set(c, report_symmetries=False, symmetric_turns=[])  # no alternative's term either
        h = stream_stamped(c, [cloud], "nosym_cam", 15.0, inbox,
                           need=("pose", "pose_with_covariance"), lockstep=True)[0]
        published = _rotation_block(inbox.get("pose_with_covariance", h))
        rot = published[3:, 3:]
        np.testing.assert_allclose(rot, np.eye(3) * rot[0, 0], atol=1e-12)  # isotropic
        assert rot[0, 0] < np.pi ** 2 / 4
        d = _diagnostics_for(c, h)
        assert "last_symmetry_axes" not in d and d["last_withheld"] == "none"
        before = {k: int(d[k]) for k in ("poses_withheld", "poses_withheld_residual")}
        _set(c, max_pose_residual=1e-6)  # no real alignment is this good
        h = stream_stamped(c, [cloud], "gated_cam", 15.0, inbox,
                           need=("keypoints", "pose_with_covariance"), lockstep=True)[0]
        d = _diagnostics_for(c, h)  # processed: every output of the message is out by now
        assert d["last_withheld"] == "residual"
        assert {k: int(d[k]) for k in before} == {k: v + 1 for k, v in before.items()}
        assert inbox.get("keypoints", h) is not None and inbox.get("pose", h) is None
        withheld = _rotation_block(inbox.get("pose_with_covariance", h))
        np.testing.assert_allclose(np.diag(withheld[3:, 3:]) - np.diag(rot), np.pi ** 2,
                                   rtol=1e-2)  # no orientation information
    finally:
        _set(c, report_symmetries=True, max_pose_residual=0.0, symmetric_turns=["model"])


def test_the_default_threshold_is_the_checkpoints_and_withholds_below_it(live,
                                                                         bathtub_records):
    """min_pose_confidence -1 (the node's default): the bundled checkpoint's threshold, fitted
    with its calibration, is the one in effect; a view whose calibrated pose confidence is
    below it is withheld for "confidence" (no `pose`, keypoints and pose_with_covariance
    still out, counted); at 0 the same view's pose is published."""
    from sc3k_core.inference.estimator import KeypointEstimator
    from sc3k_ros.node.params import MIN_POSE_CONFIDENCE_DEFAULT
    assert MIN_POSE_CONFIDENCE_DEFAULT == -1.0
    node, inbox = live
    c = node.client
    est = KeypointEstimator.from_checkpoint(device="cpu")
    cut = est.calibrated_threshold
    assert 0.0 < cut <= 1.0  # the bundled model carries a fitted threshold
    rng = np.random.default_rng(21)
    # a real view the gate withholds: the first rotated copy whose confidence is below it
    view = next(v for v in ((rec.points @ R.T).astype(np.float32) for rec in bathtub_records
                            for R in random_rotations(3, "so3", rng))
                if est(v).pose_confidence < cut)
    try:
        _set(c, min_pose_confidence=-1.0, tracking=False)
        h = stream_stamped(c, [view], "gate_cam", 15.0, inbox,
                           need=("keypoints", "pose_with_covariance"), lockstep=True)[0]
        d = _diagnostics_for(c, h)
        assert float(d["min_pose_confidence_effective"]) == pytest.approx(cut)
        assert d["last_withheld"] == "confidence"
        assert float(d["last_pose_confidence"]) < cut
        assert inbox.get("pose", h) is None and inbox.get("keypoints", h) is not None
        _set(c, min_pose_confidence=0.0)
        h = stream_stamped(c, [view], "gate_cam", 15.0, inbox, need=("pose",), lockstep=True)[0]
        d = _diagnostics_for(c, h)
        assert d["last_withheld"] == "none" and d["min_pose_confidence_effective"] == "0"
        assert inbox.get("pose", h) is not None
    finally:
        _set(c, min_pose_confidence=0.0, tracking=True)


def _asymmetric(bathtub_records):
    """The fixture's test bathtub without any 180-degree self-symmetry (evaluation's test)."""
    from sc3k_core.evaluation.evaluate import prepare_objects
    objects = prepare_objects(bathtub_records, 0)
    return next(r for r, o in zip(bathtub_records, objects) if len(o.turns) == 0)


def test_a_reoriented_object_keeps_its_exact_pose_over_dds(live, bathtub_records):
    """One real test bathtub without self-symmetry, whole and clean, re-placed on the same
    spot in a random orientation before every cloud, at camera rate, tracking on (the node's
    default): every published pose is the untracked estimate's (the cloud determines it; no
    turn towards the previous orientation), and /diagnostics reports the track's re-placement
    share near 1."""
    from sc3k_core.inference.estimator import KeypointEstimator
    node, inbox = live
    est = KeypointEstimator.from_checkpoint(device="cpu")
    rec = _asymmetric(bathtub_records)
    clouds = [(rec.points.astype(np.float64) @ R.T + 1.0).astype(np.float32)
              for R in random_rotations(12, "so3", np.random.default_rng(11))]
    headers = stream_stamped(node.client, clouds, "reorient_cam", 15.0, inbox,
                             need=("pose",), lockstep=True, drain_timeout=10.0)
    errors = [rotation_angle_deg(pose_matrix(inbox.get("pose", h))[0], est(c).pose.R)
              for h, c in zip(headers, clouds) if inbox.get("pose", h) is not None]
    assert len(errors) == len(clouds) and max(errors) < 0.01, errors
    # the stream is seen for what it is: nearly every cloud re-placed the part
    d = _diagnostics_for(node.client, headers[-1])
    assert float(d["track_reorient_cam_replace_share"]) > 0.9, d


def test_labelled_objects_with_shuffled_ids_keep_their_poses_over_dds(bathtub_records):
    """Four copies of a real bathtub in one labelled message, each re-oriented before every
    message and the instance ids shuffled every message (instance_field): the relative poses
    between the instances are the untracked ones (tracks follow positions, not labels)."""
    from msg_tools.builders import xyz_to_cloud
    from sc3k_core.inference.estimator import KeypointEstimator
    est = KeypointEstimator.from_checkpoint(device="cpu")
    cloud = _asymmetric(bathtub_records).points.astype(np.float64)
    rng = np.random.default_rng(12)
    offsets = [np.array([1.5 * i, 0.0, 3.0]) for i in range(4)]
    params = dict(TRACK_PARAMS, instance_field="label")
    with LiveNode(params, name="multi_trk", namespace="/multi_trk",
                  client_name="multi_trk_client") as node:
        c = node.client
        worst = 0.0
        for m in range(5):
            Rs = random_rotations(4, "so3", rng)
            ids = rng.permutation([3, 7, 11, 42])
            objects = [(cloud @ R.T + o).astype(np.float32) for R, o in zip(Rs, offsets)]
            labels = np.concatenate([np.full(len(cloud), i, np.float32) for i in ids])
            msg = xyz_to_cloud(np.concatenate(objects), c.header(f"scene{m}"),
                               fields={"label": labels})
            answer = c.exchange(msg, ("poses",), 30.0, resend_every=2.0)
            assert answer is not None and len(answer.messages["poses"].poses) == 4
            published = {i: pose_matrix(p)[0] for i, p in
                         zip(sorted(ids), answer.messages["poses"].poses)}
            untracked = {i: est(o).pose.R for i, o in zip(ids, objects)}
            for a in ids:
                for b in ids:
                    rel = published[b] @ published[a].T
                    want = untracked[b] @ untracked[a].T
                    worst = max(worst, float(rotation_angle_deg(rel, want)))
        rc, out, err = node.close()
    assert worst < 0.01, worst
    assert "Traceback" not in err


def test_pose_hypotheses_announce_the_declared_alternative_over_dds(live, bathtub_records):
    """The bundled model declares the turn about up: one message gives, on pose_hypotheses
    with the input's header, the pose (row 0, the very pose published on `pose`) and its
    alternative turned 180 degrees about the object's up axis, with probabilities summing to
    1; pose_with_covariance's rotation variance about that axis holds the alternative's share
    of pi^2. With symmetric_turns [] (the strict promise) only the pose is announced and the
    strict calibration's threshold is the one in effect; a turn that is no axis is refused."""
    from msg_tools.hypotheses import hypotheses_of
    from sc3k_core.inference.estimator import KeypointEstimator
    node, inbox = live
    c = node.client
    hyp_inbox = StampedInbox(c, ("pose", "pose_with_covariance", "pose_hypotheses"))
    R = random_rotations(1, "so3", np.random.default_rng(5))[0]
    cloud = (bathtub_records[2].points @ R.T + 0.3).astype(np.float32)
    h = stream_stamped(c, [cloud], "hyp_cam", 15.0, hyp_inbox,
                       need=("pose", "pose_with_covariance", "pose_hypotheses"),
                       lockstep=True)[0]
    msg = hyp_inbox.get("pose_hypotheses", h)
    assert msg.header == h
    rows = hypotheses_of(msg)
    assert [(r["hypothesis"], r["turn"]) for r in rows] == [(0, 0), (1, 2)]
    assert all(r["published"] for r in rows)
    assert sum(r["probability"] for r in rows) == pytest.approx(1.0, abs=1e-6)
    R_pose, t_pose = pose_matrix(hyp_inbox.get("pose", h))
    np.testing.assert_allclose(rows[0]["R"], R_pose, atol=1e-6)
    np.testing.assert_allclose(rows[1]["R"], R_pose @ np.diag([-1.0, 1.0, -1.0]), atol=1e-6)
    np.testing.assert_allclose(rows[1]["t"], t_pose, atol=1e-5)
    cov = _rotation_block(hyp_inbox.get("pose_with_covariance", h))
    up = R_pose[:, 1]
    assert up @ cov[3:, 3:] @ up >= rows[1]["probability"] * np.pi ** 2 - 1e-6
    d = _diagnostics_for(c, h)
    assert d["symmetric_turns"] == "y" and d["last_alternatives"].startswith("y ")
    strict_cut = KeypointEstimator.from_checkpoint(device="cpu").gate.for_group("").threshold
    try:
        _set(c, symmetric_turns=[])
        h = stream_stamped(c, [cloud], "hyp_cam", 15.0, hyp_inbox, need=("pose_hypotheses",),
                           lockstep=True)[0]
        rows = hypotheses_of(hyp_inbox.get("pose_hypotheses", h))
        assert [(r["hypothesis"], r["turn"], r["probability"]) for r in rows] == [(0, 0, 1.0)]
        _set(c, min_pose_confidence=-1.0)
        d = _diagnostics_for(c, stream_stamped(c, [cloud], "hyp_cam", 15.0, hyp_inbox,
                                               need=("pose_hypotheses",), lockstep=True)[0])
        assert d["symmetric_turns"] == "none"
        assert float(d["min_pose_confidence_effective"]) == pytest.approx(strict_cut)
        bad = set_parameters(c, NODE, {"symmetric_turns": ["q"]})[0]
        assert not bad.successful and "'q' is not a turn axis" in bad.reason
    finally:
        _set(c, symmetric_turns=["model"], min_pose_confidence=0.0)
