"""Helpers for tests that talk to a live keypoint_node over real DDS."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import QoSProfile, QoSReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from conftest import ROOT


def colcon_install(workspace: Path) -> dict:
    """colcon build this package into workspace; returns the environment a sourced
    install/setup.bash would give (AMENT_PREFIX_PATH, PYTHONPATH)."""
    src = workspace / "src"
    src.mkdir(parents=True, exist_ok=True)
    link = src / "sc3k_ros"
    if not link.exists():
        link.symlink_to(ROOT, target_is_directory=True)
    colcon = Path(sys.executable).parent / "colcon"
    subprocess.run([str(colcon), "build", "--base-paths", "src"], cwd=workspace, check=True,
                   capture_output=True, timeout=300)
    prefix = workspace / "install" / "sc3k_ros"
    site = prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / \
        "site-packages"
    env = dict(os.environ)
    env["AMENT_PREFIX_PATH"] = str(prefix) + os.pathsep + env.get("AMENT_PREFIX_PATH", "")
    env["PYTHONPATH"] = str(site) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def ros2_run_executable(env: dict, package: str, executable: str) -> Path:
    """What `ros2 run package executable` executes: <package prefix>/lib/<package>/<exe>,
    the prefix found through the ament index."""
    from ament_index_python.packages import get_package_prefix
    old = os.environ.get("AMENT_PREFIX_PATH")
    os.environ["AMENT_PREFIX_PATH"] = env["AMENT_PREFIX_PATH"]
    try:
        prefix = get_package_prefix(package)
    finally:
        if old is None:
            os.environ.pop("AMENT_PREFIX_PATH")
        else:
            os.environ["AMENT_PREFIX_PATH"] = old
    return Path(prefix) / "lib" / package / executable


class NodeProcess:
    """keypoint_node started as its own process."""

    def __init__(self, exe: Path, env: dict, params: dict | None = None, name: str = "",
                 namespace: str = ""):
        args = [str(exe), "--ros-args"]
        for k, v in (params or {}).items():
            args += ["-p", f"{k}:={v}"]
        if name:
            args += ["-r", f"__node:={name}"]
        if namespace:  # own topics: a client never talks to another test's node by mistake
            args += ["-r", f"__ns:={namespace}"]
        self.proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig=None) -> tuple[int, str, str]:
        import signal
        if self.alive():
            self.proc.send_signal(sig or signal.SIGINT)
        try:
            out, err = self.proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
        return self.proc.returncode, out, err


class Client:
    """A test-side rclpy node: publishes clouds, collects keypoints, poses and diagnostics."""

    def __init__(self, name: str = "sc3k_test_client", reliable_input: bool = False,
                 node_name: str = "keypoint_node", namespace: str = ""):
        if not rclpy.ok():
            rclpy.init()
        self.node = Node(name, namespace=namespace or None)
        self.keypoints: dict = {}
        self.poses: dict = {}
        self.diagnostics: list = []
        self.node.create_subscription(PointCloud2, "keypoints", self._on_kp, 50)
        self.node.create_subscription(PoseStamped, "pose", self._on_pose, 50)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 50)
        qos = QoSProfile(depth=1000, reliability=QoSReliabilityPolicy.RELIABLE) \
            if reliable_input else qos_profile_sensor_data
        self.pub = self.node.create_publisher(PointCloud2, "cloud_in", qos)
        self.node_name = node_name

    def _on_kp(self, msg):
        self.keypoints[msg.header.frame_id] = msg

    def _on_pose(self, msg):
        self.poses[msg.header.frame_id] = msg

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(self.node, timeout_sec=0.02)

    def header(self, frame_id: str) -> Header:
        h = Header(frame_id=frame_id)
        h.stamp = self.node.get_clock().now().to_msg()
        return h

    def wait_for_subscriber(self, timeout: float = 20.0) -> None:
        end = time.monotonic() + timeout
        while self.pub.get_subscription_count() == 0:
            assert time.monotonic() < end, "keypoint_node never subscribed to cloud_in"
            self.spin(0.1)

    def exchange(self, msg: PointCloud2, timeout: float = 30.0, need_pose: bool = True,
                 resend: bool = True):
        """Publish msg (re-sent every second: best-effort QoS may drop one) until keypoints
        (and pose) with its frame_id come back. -> (keypoints msg, pose msg or None)."""
        frame = msg.header.frame_id
        self.keypoints.pop(frame, None)
        self.poses.pop(frame, None)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.pub.publish(msg)
            step_end = time.monotonic() + 1.0
            while time.monotonic() < step_end:
                rclpy.spin_once(self.node, timeout_sec=0.02)
                if frame in self.keypoints and (frame in self.poses or not need_pose):
                    return self.keypoints[frame], self.poses.get(frame)
            if not resend:
                break
        raise AssertionError(f"no keypoints/pose for frame {frame!r} within {timeout}s")

    def latest_diagnostics(self) -> dict:
        for arr in reversed(self.diagnostics):
            for status in arr.status:
                if status.name.startswith(self.node_name):
                    return {kv.key: kv.value for kv in status.values}
        return {}

    def close(self):
        self.node.destroy_node()


def pose_matrix(pose_msg) -> tuple[np.ndarray, np.ndarray]:
    from msg_tools.rotation import quaternion_to_matrix
    o, p = pose_msg.pose.orientation, pose_msg.pose.position
    return quaternion_to_matrix([o.w, o.x, o.y, o.z]), np.array([p.x, p.y, p.z])
