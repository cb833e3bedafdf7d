"""keypoint_node over real DDS: started as `ros2 run` would start it (colcon install + ament
index), fed real KeypointNet clouds."""
import re
import signal
import subprocess
import sys

import numpy as np
import pytest
from sensor_msgs.msg import PointField
from std_srvs.srv import Trigger
import yaml

from conftest import KEYPOINTNET, ROOT
from msg_tools.builders import xyz_to_cloud
from msg_tools.cloud_decode import cloud_to_xyz
from ros_helpers import Client, colcon_install, NodeProcess, pose_matrix, ros2_run_executable
from sc3k_core.data.readers import read_cloud_file
from sc3k_core.geometry import random_rotations
from sc3k_ros.tools.harness import call_service, set_parameters


pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def install_env(tmp_path_factory):
    return colcon_install(tmp_path_factory.mktemp("colcon_ws"))


@pytest.fixture(scope="module")
def node_exe(install_env):
    return ros2_run_executable(install_env, "sc3k_ros", "keypoint_node")


@pytest.fixture(scope="module")
def cloud():
    path = sorted((KEYPOINTNET / "pcds" / "02808440").glob("*.pcd"))[0]
    return read_cloud_file(path)


@pytest.fixture(scope="module")
def live(node_exe, install_env):
    """A node with default parameters (sensor-data QoS input, bundled model), except that
    every pose is published (min_pose_confidence 0): these tests check poses of views the
    trust gate may withhold (the gate: test_a_default_node_gates_on_the_checkpoints_threshold)."""
    node = NodeProcess(node_exe, install_env, {"diagnostics_period": 0.2,
                                               "min_pose_confidence": 0.0}, namespace="/live")
    client = Client(namespace="/live")
    client.wait_for_subscriber()
    yield node, client
    client.close()
    node.stop()


def _angle_deg(R):
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_ros2_run_finds_the_installed_executable(install_env, node_exe):
    import os

    from ament_index_python.packages import get_package_share_directory
    os.environ["AMENT_PREFIX_PATH"] = install_env["AMENT_PREFIX_PATH"]
    share = get_package_share_directory("sc3k_ros")
    # what `ros2 pkg executables sc3k_ros` lists: one name per command
    assert sorted(p.name for p in node_exe.parent.iterdir()) == \
        ["bench", "demo", "eval", "keypoint_node", "train"]
    assert node_exe.is_file() and os.access(node_exe, os.X_OK)
    assert os.path.isfile(os.path.join(share, "package.xml"))
    assert os.path.isfile(os.path.join(share, "config", "keypoint_node.yaml"))


def test_pip_install_gets_the_sc3k_names(tmp_path):
    """The metadata pip installs from (`pip install -e .`, make setup): the venv's bin/ gets
    sc3k-train/-eval/-bench/-demo (what the Makefile and README call) and keypoint_node."""
    subprocess.run([sys.executable, "setup.py", "-q", "dist_info", "--output-dir",
                    str(tmp_path)], cwd=ROOT, check=True, capture_output=True, timeout=120)
    text = next(tmp_path.glob("*.dist-info")).joinpath("entry_points.txt").read_text()
    names = sorted(line.split("=")[0].strip() for line in text.splitlines() if "=" in line)
    assert names == ["keypoint_node", "sc3k-bench", "sc3k-demo", "sc3k-eval", "sc3k-train"]
    # one version everywhere: the wheel's metadata, package.xml and sc3k_core.__version__
    import sc3k_core
    version = next(tmp_path.glob("*.dist-info")).name.split("-")[1].removesuffix(".dist")
    assert f"<version>{version}</version>" in (ROOT / "package.xml").read_text()
    assert sc3k_core.__version__ == version


def test_keypoints_and_pose_carry_the_input_header(live, cloud):
    node, client = live
    msg = xyz_to_cloud(cloud, client.header("camera_optical_frame"))
    kp_msg, pose_msg = client.exchange(msg)
    assert [f.name for f in kp_msg.fields] == ["x", "y", "z", "id"]
    assert kp_msg.width == 10 and kp_msg.height == 1
    assert kp_msg.header.frame_id == "camera_optical_frame"
    assert kp_msg.header.stamp == msg.header.stamp
    assert pose_msg.header.stamp == msg.header.stamp
    kp = cloud_to_xyz(kp_msg).xyz
    assert np.isfinite(kp).all()
    # keypoints lie within the object's bounding box
    assert (kp >= cloud.min(0) - 1e-3).all() and (kp <= cloud.max(0) + 1e-3).all()


def test_rigid_transform_moves_pose_and_keypoints_with_it(live, cloud):
    node, client = live
    kp_a_msg, pose_a = client.exchange(xyz_to_cloud(cloud, client.header("view_a")))
    Ra, ta = pose_matrix(pose_a)
    errors = []
    for i, R in enumerate(random_rotations(3, "so3", np.random.default_rng(7))):
        t = np.array([0.5, -1.0, 2.0]) * (i + 1)
        moved = (cloud.astype(np.float64) @ R.T + t).astype(np.float32)
        kp_b_msg, pose_b = client.exchange(xyz_to_cloud(moved, client.header(f"view_b{i}")))
        Rb, tb = pose_matrix(pose_b)
        errors.append(_angle_deg(Rb @ Ra.T @ R.T))
        # same keypoint order: keypoint i moved by exactly the transform
        kp_a = cloud_to_xyz(kp_a_msg).xyz.astype(np.float64)
        kp_b = cloud_to_xyz(kp_b_msg).xyz.astype(np.float64)
        np.testing.assert_allclose(kp_b, kp_a @ R.T + t, atol=2e-3)
        np.testing.assert_allclose(tb, R @ ta + t, atol=2e-3)
    # Measured: < 0.01 degrees (the pipeline is equivariant to rotation by construction).
    assert max(errors) < 0.5, errors


def test_set_reference_makes_the_next_pose_identity(live, cloud):
    node, client = live
    assert call_service(client, Trigger, "/live/keypoint_node/set_reference",
                        Trigger.Request()).success
    R = random_rotations(1, "so3", np.random.default_rng(3))[0]
    moved = (cloud @ R.T + 1.0).astype(np.float32)
    _, pose = client.exchange(xyz_to_cloud(moved, client.header("teach")))
    Rp, tp = pose_matrix(pose)
    assert _angle_deg(Rp) < 0.1
    np.testing.assert_allclose(tp, 0.0, atol=1e-3)
    # the reference stays: the original pose is now that moved cloud's inverse
    _, pose2 = client.exchange(xyz_to_cloud(cloud, client.header("after_teach")))
    assert abs(_angle_deg(pose_matrix(pose2)[0]) - _angle_deg(R)) < 0.5


def malformed_messages(cloud, client):
    """One message of every kind the node must reject (the input contract, README "Topics")."""
    out = {}
    good = xyz_to_cloud(cloud[:100], client.header("bad"))
    m = xyz_to_cloud(np.zeros((0, 3)), client.header("bad"))
    out["empty"] = m
    out["too_few_points"] = xyz_to_cloud(cloud[:5], client.header("bad"))
    out["all_nan"] = xyz_to_cloud(np.full((500, 3), np.nan), client.header("bad"))
    m = xyz_to_cloud(cloud[:100], client.header("bad"))
    m.fields = [f for f in m.fields if f.name != "z"]
    out["missing_z"] = m
    m = xyz_to_cloud(cloud[:100], client.header("bad"))
    m.fields[0].datatype = 13
    out["unknown_datatype"] = m
    m = xyz_to_cloud(cloud[:100], client.header("bad"))
    m.data = bytes(m.data)[:-3]
    out["short_data"] = m
    m = xyz_to_cloud(cloud[:100], client.header("bad"))
    m.row_step = 7
    out["row_step_too_small"] = m
    m = xyz_to_cloud(cloud[:100], client.header("bad"))
    m.point_step = 4
    out["point_step_too_small"] = m
    m = xyz_to_cloud(cloud[:100], client.header("bad"))
    m.width = 10 ** 9
    out["width_overflows_data"] = m
    out["coincident_points"] = xyz_to_cloud(np.ones((500, 3)), client.header("bad"))
    m = xyz_to_cloud(cloud[:100], client.header("bad"))
    m.fields.append(PointField(name="x", offset=0, datatype=7, count=1))
    out["duplicate_field"] = m
    assert good.width == 100
    return out


def _reliable_node(node_exe, install_env, tag: str, params: dict | None = None):
    """A node `<tag>_node` in namespace /<tag> with reliable input and a deep queue (every
    message sent is received, so counts compare exactly) and its client; yields (node,
    client), then checks the node stopped without a traceback."""
    node = NodeProcess(node_exe, install_env, {"input_reliability": "reliable",
                                               "input_depth": 100, "diagnostics_period": 0.2,
                                               "warn_throttle_sec": 60.0,
                                               "min_pose_confidence": 0.0, **(params or {})},
                       name=f"{tag}_node", namespace=f"/{tag}")
    client = Client(f"{tag}_client", reliable_input=True, node_name=f"{tag}_node",
                    namespace=f"/{tag}")
    client.wait_for_subscriber()
    yield node, client
    client.close()
    rc, out, err = node.stop()
    assert "Traceback" not in err


@pytest.fixture(scope="module")
def strict(node_exe, install_env):
    """A node with reliable input QoS and a deep queue, so every message sent is received and
    the diagnostics counts can be compared exactly."""
    yield from _reliable_node(node_exe, install_env, "strict")


def _counts(diag: dict) -> dict:
    return {k: int(v) for k, v in diag.items() if v.lstrip("-").isdigit()}


def _fresh_diagnostics(client, predicate=lambda d: True, timeout=20.0) -> dict:
    """The newest /diagnostics satisfying predicate, from the second message published after
    this call: the first may have been taken before the worker counted a message whose
    answer has already arrived (it publishes, then counts)."""
    seen = client.diagnostics_count
    client.wait_for(lambda: client.diagnostics_count >= seen + 2
                    and predicate(client.latest_diagnostics()), timeout)
    assert client.diagnostics_count >= seen + 2, "no fresh /diagnostics"
    return client.latest_diagnostics()


def _counts_after(client, received_target, timeout=20.0):
    return _counts(_fresh_diagnostics(
        client, lambda d: int(d.get("received", -1)) >= received_target, timeout))


def _baseline(client):
    return _counts(_fresh_diagnostics(client))


def test_malformed_burst_is_counted_and_the_node_answers_the_next_cloud(strict, cloud):
    node, client = strict
    before = _baseline(client)
    bad = malformed_messages(cloud, client)
    for _ in range(3):
        for msg in bad.values():
            client.pub.publish(msg)
            client.spin(0.01)
    kp, pose = client.exchange(xyz_to_cloud(cloud, client.header("good_after_burst")),
                               resend=False)
    assert kp.width == 10
    n_bad = 3 * len(bad)
    after = _counts_after(client, before.get("received", 0) + n_bad + 1)
    assert node.alive()
    delta = {k: after.get(k, 0) - before.get(k, 0) for k in after}
    assert delta["received"] == n_bad + 1
    # every malformed message is rejected on arrival (exact count), none displaces a cloud
    assert delta["rejected"] == n_bad
    assert delta["dropped"] == 0 and delta["processed"] == 1 and delta["errors"] == 0
    assert delta["rejected_format"] > 0 and delta["rejected_input"] > 0


def _mutants(cloud, client, rng, n):
    """n messages that are certainly unusable: random mutations of a valid cloud, each checked
    against msg_tools before it is sent."""
    from msg_tools.cloud_decode import CloudFormatError
    kinds = list(malformed_messages(cloud, client).values())
    out = []
    while len(out) < n:
        base = xyz_to_cloud(cloud[rng.integers(0, len(cloud), 200)], client.header("fuzz"))
        k = rng.integers(0, 8)
        if k == 0:
            base.data = bytes(base.data)[:int(rng.integers(0, len(base.data)))]
        elif k == 1:
            base.width = int(base.width + rng.integers(1, 10 ** 6))
        elif k == 2:
            base.fields[int(rng.integers(0, 3))].datatype = int(rng.choice([0, 9, 77, 255]))
        elif k == 3:
            base.fields[int(rng.integers(0, 3))].offset = int(rng.integers(9, 2 ** 31))
        elif k == 4:
            base.row_step = int(rng.integers(0, base.row_step))
        elif k == 5:
            base.fields = [f for f in base.fields if f.name != "xyz"[int(rng.integers(0, 3))]]
        elif k == 6:
            base.height = int(rng.integers(2, 2 ** 16))
        else:
            base = kinds[int(rng.integers(0, len(kinds)))]
        try:
            xyz = cloud_to_xyz(base).xyz
            usable = len(xyz) >= 32 and np.ptp(xyz, axis=0).max() > 0
        except CloudFormatError:
            usable = False
        if not usable:
            out.append(base)
    return out


def test_1000_malformed_messages_interleaved_with_valid_clouds(strict, cloud):
    node, client = strict
    rng = np.random.default_rng(99)
    before = _baseline(client)
    sent_bad, answered = 0, 0
    for round_ in range(20):
        for msg in _mutants(cloud, client, rng, 50):
            client.pub.publish(msg)
            sent_bad += 1
        client.spin(0.05)
        good = (cloud @ random_rotations(1, "so3", rng)[0].T).astype(np.float32)
        kp, pose = client.exchange(xyz_to_cloud(good, client.header(f"fuzz_good_{round_}")),
                                   resend=False, timeout=20)
        assert np.isfinite(cloud_to_xyz(kp).xyz).all()
        answered += 1
    after = _counts_after(client, before.get("received", 0) + sent_bad + answered)
    delta = {k: after.get(k, 0) - before.get(k, 0) for k in after}
    assert node.alive() and answered == 20 and sent_bad == 1000
    assert delta["received"] == 1020
    assert delta["rejected"] == 1000  # exactly the malformed ones
    assert delta["processed"] == 20 and delta["errors"] == 0


@pytest.mark.parametrize("name,points", [
    ("one_point", np.array([[1.0, 2.0, 3.0]])),
    ("two_points", np.array([[0.0, 0, 0], [1, 1, 1]])),
    ("coincident", np.ones((300, 3))),
    ("collinear", np.linspace(0, 1, 300)[:, None] * np.array([1.0, 2.0, 3.0])),
    ("planar", np.c_[np.random.default_rng(0).uniform(size=(300, 2)), np.zeros(300)]),
    ("huge", np.random.default_rng(1).normal(size=(300, 3)) + 1e6),
    ("tiny", np.random.default_rng(2).normal(size=(300, 3)) * 1e-6),
])
def test_degenerate_clouds_never_publish_nan(strict, name, points):
    node, client = strict
    before = _baseline(client)
    frame = f"degenerate_{name}"
    msg = xyz_to_cloud(points.astype(np.float32), client.header(frame))
    client.publish(msg)  # reliable input: it arrives; then it is either answered or rejected

    def settled():
        answered = frame in client.keypoints and frame in client.poses
        rejected = int(client.latest_diagnostics().get("rejected", 0)) > before.get("rejected", 0)
        return answered or rejected
    assert client.wait_for(settled, 120.0), f"{name}: neither answered nor rejected"
    if frame not in client.keypoints:
        after = _counts_after(client, before.get("received", 0) + 1)
        assert after["rejected"] == before.get("rejected", 0) + 1
        return
    kp, pose = client.keypoints[frame], client.poses[frame]
    assert np.isfinite(cloud_to_xyz(kp).xyz).all() and cloud_to_xyz(kp).xyz.shape == (10, 3)
    R, t = pose_matrix(pose)
    assert np.isfinite(R).all() and np.isfinite(t).all()
    assert name not in ("one_point", "two_points", "coincident")


def test_parameters_are_validated_at_runtime(live):
    node, client = live

    def set_param(name, value):
        return set_parameters(client, "/live/keypoint_node", {name: value})[0]

    # The estimator's own checks (EstimatorSettings.validate) give the reason.
    bad = set_param("decimation", "magic")
    assert not bad.successful and "decimation must be one of" in bad.reason
    bad = set_param("num_points", 5)
    assert not bad.successful and "num_points must be 0 (model default) or in [16, 65536]" \
        in bad.reason, bad.reason
    bad = set_param("min_points", 1)
    assert not bad.successful
    bad = set_param("precision", "float16")
    assert not bad.successful and "precision must be one of float32, bfloat16" in bad.reason
    assert set_param("precision", "bfloat16").successful
    assert set_param("precision", "float32").successful
    assert not set_param("frame_rescore", 25).successful  # the descriptor's range: 0..24
    assert set_param("frame_rescore", 4).successful
    assert set_param("frame_rescore", 0).successful  # back to the default
    assert set_param("decimation", "voxel_fps").successful
    assert set_param("decimation", "random_fps").successful  # back: the module's node is shared
    ro = set_param("model_path", "/x")
    assert not ro.successful  # read-only


@pytest.mark.parametrize("params,expected", [
    ({"model_path": "/nonexistent/model.safetensors"}, "checkpoint not found"),
    ({"num_points": 5}, "num_points"),
    ({"decimation": "magic"}, "decimation must be one of"),
])
def test_bad_start_up_ends_with_one_clear_line(node_exe, install_env, params, expected):
    node = NodeProcess(node_exe, install_env, params, name="doomed", namespace="/doomed")
    try:
        node.proc.wait(60)
    except subprocess.TimeoutExpired:
        node.stop()
        pytest.fail("node with a bad start-up kept running")
    rc, out, err = node.stop()
    assert rc == 1
    assert "keypoint_node: error: " in err and expected in err  # the one stderr line
    fatal = [line for line in err.splitlines() if "[FATAL]" in line]
    assert fatal and "start-up failed" in fatal[0] and expected in fatal[0]  # node's logger
    assert re.search(r"\[(doomed\.)?doomed\]", fatal[0])  # the node's own (remapped) name
    assert "Traceback" not in err


def test_sigterm_shuts_down_cleanly(node_exe, install_env, cloud):
    node = NodeProcess(node_exe, install_env, {"min_pose_confidence": 0.0}, name="term_node",
                       namespace="/term")
    client = Client("term_client", node_name="term_node", namespace="/term")
    try:
        client.wait_for_subscriber()
        client.exchange(xyz_to_cloud(cloud, client.header("before_term")))
    finally:
        client.close()
    rc, out, err = node.stop(signal.SIGTERM)
    assert rc == 0, err
    assert "Traceback" not in err


def _keypoint_rows(msg) -> np.ndarray:
    """Keypoint cloud -> structured rows (x, y, z, id, instance), read independently."""
    dtype = np.dtype({"names": ["x", "y", "z", "id", "instance"],
                      "formats": ["<f4", "<f4", "<f4", "<u4", "<u4"],
                      "offsets": [0, 4, 8, 12, 16], "itemsize": msg.point_step})
    return np.frombuffer(bytes(msg.data), dtype)


def test_params_file_applies_to_a_renamed_node(node_exe, install_env, tmp_path):
    """The shipped file is keyed /**, so `-r __node:=kp2` picks it up (up_axis, an array
    declared with dynamic typing, included); changes are logged."""
    from rcl_interfaces.srv import GetParameters
    share = install_env["AMENT_PREFIX_PATH"].split(":")[0] + "/share/sc3k_ros/config"
    shipped = yaml.safe_load(open(share + "/keypoint_node.yaml"))
    assert list(shipped) == ["/**"]
    assert shipped["/**"]["ros__parameters"]["up_axis"] == []  # unknown: rclpy reads NOT_SET
    shipped["/**"]["ros__parameters"].update(num_points=512, diagnostics_period=0.2,
                                             up_axis=[0.0, -1.0, 0.0])
    params_file = tmp_path / "kp2.yaml"
    params_file.write_text(yaml.safe_dump(shipped))
    node = NodeProcess(node_exe, install_env, name="kp2", namespace="/pf",
                       args=["--params-file", params_file])
    client = Client("pf_client", node_name="kp2", namespace="/pf")
    client.watch(node)
    try:
        client.wait_for_subscriber()
        got = call_service(client, GetParameters, "/pf/kp2/get_parameters",
                           GetParameters.Request(names=["num_points", "diag_window_sec"]))
        assert got.values[0].integer_value == 512 and got.values[1].double_value == 10.0
        d = client.diagnostics_when(lambda d: d.get("num_points") == "512", 10)
        assert d.get("num_points") == "512"  # the estimator really uses it
        assert d["up_axis"] == "0.000 -1.000 0.000"
        result = set_parameters(client, "/pf/kp2", {"num_points": 1024})[0]
        assert result.successful, result.reason
        d = client.diagnostics_when(lambda d: d.get("num_points") == "1024", 10)
        assert d.get("num_points") == "1024"
    finally:
        client.close()
        rc, out, err = node.stop()
    assert rc == 0, err
    info = [line for line in err.splitlines() if "parameter num_points: 512 -> 1024" in line]
    assert info and "[INFO]" in info[0]


@pytest.fixture(scope="module")
def multi(node_exe, install_env):
    """Many objects per message: instance field 'label', at most 2 instances."""
    yield from _reliable_node(node_exe, install_env, "multi",
                              {"instance_field": "label", "max_instances": 2,
                               "batch_threads": 2})


def _scene(cloud):
    """Two copies of one object (labels 7 and 3), a smaller third (12, over the cap of 2),
    a 10-point fragment (5, below min_points) and unusable labels (NaN, -1, 2.5)."""
    offsets = {7: [2.0, 0, 0], 3: [-2.0, 1.0, 0], 12: [0, 0, 3.0]}
    parts, labels = [], []
    for label, t in offsets.items():
        pts = cloud if label != 12 else cloud[:600]
        parts.append(pts + np.array(t, np.float32))
        labels += [label] * len(pts)
    extra = {5: 10, np.nan: 20, -1.0: 5, 2.5: 4}
    for label, n in extra.items():
        parts.append(cloud[:n] + np.float32(9.0))
        labels += [label] * n
    return np.concatenate(parts).astype(np.float32), np.array(labels, np.float32), offsets


def test_many_objects_one_message(multi, cloud):
    node, client = multi
    before = _baseline(client)
    points, labels, offsets = _scene(cloud)
    msg = xyz_to_cloud(points, client.header("scene"), fields={"label": labels})
    kp_msg, _ = client.exchange(msg, need_pose=False, resend=False)
    assert client.wait_for(lambda: "scene" in client.pose_arrays, 5)
    assert [f.name for f in kp_msg.fields] == ["x", "y", "z", "id", "instance"]
    rows = _keypoint_rows(kp_msg)
    assert rows["instance"].tolist() == [3] * 10 + [7] * 10  # the two largest, ascending
    assert rows["id"].tolist() == list(range(10)) * 2
    arr = client.pose_arrays["scene"]
    assert arr.header.stamp == msg.header.stamp and len(arr.poses) == 2
    # the same object moved by a translation: same keypoints and pose, moved by it
    kp3 = np.c_[rows["x"], rows["y"], rows["z"]][:10].astype(np.float64)
    kp7 = np.c_[rows["x"], rows["y"], rows["z"]][10:].astype(np.float64)
    np.testing.assert_allclose(kp7 - kp3, np.broadcast_to(np.subtract(offsets[7], offsets[3]),
                                                          (10, 3)), atol=2e-3)
    p3, p7 = (np.array([p.position.x, p.position.y, p.position.z]) for p in arr.poses)
    np.testing.assert_allclose(p7 - p3, np.subtract(offsets[7], offsets[3]), atol=2e-3)
    assert "scene" not in client.poses  # multi-object mode: nothing on `pose`
    after = _counts_after(client, before.get("received", 0) + 1)
    delta = {k: after.get(k, 0) - before.get(k, 0) for k in after}
    assert delta["instances_processed"] == 2 and delta["instances_skipped_cap"] == 1
    assert delta["instances_skipped_small"] == 1
    assert delta["label_dropped_nonfinite"] == 20 and delta["label_dropped_out_of_range"] == 5
    assert delta["label_dropped_fractional"] == 4 and delta["rejected"] == 0
    diag = client.latest_diagnostics()
    assert diag["last_instances"] == "3,7" and float(diag["instance_3_residual"]) >= 0
    # found after the poses went out (off their latency), still reported per instance
    assert "instance_3_symmetry_axes" in diag and "instance_7_symmetry_axes" in diag
    # several objects ran on batch_threads, one object runs on threads (1 by default)
    assert diag["torch_threads"] == "2"
    one = xyz_to_cloud(cloud, client.header("one"),
                       fields={"label": np.full(len(cloud), 4, np.uint32)})
    client.exchange(one, need_pose=False, resend=False)
    assert client.wait_for(lambda: "one" in client.pose_arrays, 5)
    assert len(client.pose_arrays["one"].poses) == 1
    diag = client.diagnostics_when(lambda d: d.get("torch_threads") == "1", 5)
    assert diag["torch_threads"] == "1"


def test_objects_all_too_small_publish_empty_outputs_and_bad_labels_are_rejected(multi, cloud):
    node, client = multi
    before = _baseline(client)
    n = 5000  # one point per instance
    msg = xyz_to_cloud(np.resize(cloud, (n, 3)), client.header("dust"),
                       fields={"label": np.arange(n, dtype=np.uint32)})
    kp_msg, _ = client.exchange(msg, need_pose=False, resend=False)
    assert client.wait_for(lambda: "dust" in client.pose_arrays, 5)
    assert kp_msg.width == 0 and len(client.pose_arrays["dust"].poses) == 0
    nan_labels = xyz_to_cloud(cloud, client.header("nan"),
                              fields={"label": np.full(len(cloud), np.nan, np.float32)})
    no_field = xyz_to_cloud(cloud, client.header("nofield"))
    client.pub.publish(nan_labels)
    client.pub.publish(no_field)
    after = _counts_after(client, before.get("received", 0) + 3)
    delta = {k: after.get(k, 0) - before.get(k, 0) for k in after}
    assert delta["instances_skipped_small"] == n and delta["processed"] == 1
    assert delta["rejected_label"] == 1 and delta["rejected_format"] == 1
    assert node.alive()
