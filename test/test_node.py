"""keypoint_node over real DDS: started as `ros2 run` would start it (colcon install + ament
index), fed real KeypointNet clouds."""
import signal
import subprocess
import time

import numpy as np
import pytest
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from sensor_msgs.msg import PointField
from std_srvs.srv import Trigger

from conftest import KEYPOINTNET
from msg_tools.builders import xyz_to_cloud
from msg_tools.cloud_decode import cloud_to_xyz
from ros_helpers import Client, NodeProcess, colcon_install, pose_matrix, ros2_run_executable
from sc3k_core.data import read_cloud_file
from sc3k_core.geometry import random_rotations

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
    """A node with default parameters (sensor-data QoS input, bundled model)."""
    node = NodeProcess(node_exe, install_env, {"diagnostics_period": 0.2}, namespace="/live")
    client = Client(namespace="/live")
    client.wait_for_subscriber()
    yield node, client
    client.close()
    node.stop()


def _angle_deg(R):
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_ros2_run_finds_the_installed_executable(install_env, node_exe):
    from ament_index_python.packages import get_package_share_directory
    import os
    os.environ["AMENT_PREFIX_PATH"] = install_env["AMENT_PREFIX_PATH"]
    share = get_package_share_directory("sc3k_ros")
    assert (node_exe.parent / "train").is_file()
    assert node_exe.is_file() and os.access(node_exe, os.X_OK)
    assert (os.path.join(share, "package.xml"))
    assert os.path.isfile(os.path.join(share, "config", "keypoint_node.yaml"))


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
    srv = client.node.create_client(Trigger, "/live/keypoint_node/set_reference")
    assert srv.wait_for_service(timeout_sec=10)
    future = srv.call_async(Trigger.Request())
    end = time.monotonic() + 10
    while not future.done() and time.monotonic() < end:
        client.spin(0.05)
    assert future.result().success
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
    """One message of every kind the node must reject (DESIGN.md s.7)."""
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


@pytest.fixture(scope="module")
def strict(node_exe, install_env):
    """A node with reliable input QoS and a deep queue, so every message sent is received and
    the diagnostics counts can be compared exactly."""
    node = NodeProcess(node_exe, install_env, {"input_reliability": "reliable",
                                               "input_depth": 100, "diagnostics_period": 0.2,
                                               "warn_throttle_sec": 60.0},
                       name="strict_node", namespace="/strict")
    client = Client("strict_client", reliable_input=True, node_name="strict_node",
                    namespace="/strict")
    client.wait_for_subscriber()
    yield node, client
    client.close()
    rc, out, err = node.stop()
    assert "Traceback" not in err


def _counts_after(client, received_target, timeout=20.0):
    end = time.monotonic() + timeout
    diag = {}
    while time.monotonic() < end and int(diag.get("received", -1)) < received_target:
        client.spin(0.2)
        diag = client.latest_diagnostics()
    return {k: int(v) for k, v in diag.items() if v.lstrip("-").isdigit()}


def _baseline(client):
    client.spin(0.5)
    d = client.latest_diagnostics()
    return {k: int(v) for k, v in d.items() if v.lstrip("-").isdigit()}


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
    msg = xyz_to_cloud(points.astype(np.float32), client.header(f"degenerate_{name}"))
    try:
        kp, pose = client.exchange(msg, resend=False, timeout=5)
    except AssertionError:
        after = _counts_after(client, before.get("received", 0) + 1)
        assert after["rejected"] == before.get("rejected", 0) + 1, f"{name}: neither answered "\
            "nor rejected"
        return
    assert np.isfinite(cloud_to_xyz(kp).xyz).all() and cloud_to_xyz(kp).xyz.shape == (10, 3)
    R, t = pose_matrix(pose)
    assert np.isfinite(R).all() and np.isfinite(t).all()
    assert name not in ("one_point", "two_points", "coincident")


def test_parameters_are_validated_at_runtime(live):
    node, client = live
    srv = client.node.create_client(SetParameters, "/live/keypoint_node/set_parameters")
    assert srv.wait_for_service(timeout_sec=10)

    def set_param(name, value):
        p = Parameter(name=name, value=value)
        fut = srv.call_async(SetParameters.Request(parameters=[p]))
        end = time.monotonic() + 10
        while not fut.done() and time.monotonic() < end:
            client.spin(0.05)
        return fut.result().results[0]

    bad = set_param("decimation", ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                 string_value="magic"))
    assert not bad.successful and "decimation must be one of" in bad.reason
    bad = set_param("min_points", ParameterValue(type=ParameterType.PARAMETER_INTEGER,
                                                 integer_value=1))
    assert not bad.successful
    ok = set_param("decimation", ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                string_value="voxel_fps"))
    assert ok.successful
    ro = set_param("model_path", ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                string_value="/x"))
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
    assert rc != 0
    assert expected in err
    assert "Traceback" not in err


def test_sigterm_shuts_down_cleanly(node_exe, install_env, cloud):
    node = NodeProcess(node_exe, install_env, name="term_node", namespace="/term")
    client = Client("term_client", node_name="term_node", namespace="/term")
    try:
        client.wait_for_subscriber()
        client.exchange(xyz_to_cloud(cloud, client.header("before_term")))
    finally:
        client.close()
    rc, out, err = node.stop(signal.SIGTERM)
    assert rc == 0, err
    assert "Traceback" not in err
