"""Helpers for tests that talk to a live keypoint_node over real DDS: thin test-flavoured uses
of sc3k_ros.tools.harness (failures raise AssertionError), plus the colcon / `ros2 run` set-up."""
from __future__ import annotations

import os
from pathlib import Path
import subprocess
import sys

from conftest import ROOT
from sc3k_ros.tools import harness
from sc3k_ros.tools.harness import pose_matrix  # noqa: F401  (re-exported for the tests)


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


class NodeProcess(harness.NodeProcess):
    """keypoint_node started from an installed executable (what `ros2 run` runs)."""

    def __init__(self, exe: Path, env: dict, params: dict | None = None, name: str = "",
                 namespace: str = "", args=()):
        # namespace: own topics, so a client never talks to another test's node by mistake
        super().__init__(exe, params, name, namespace, env, args=args)


class Client(harness.Client):
    """The harness client with the tests' defaults; waits that fail are assertion failures."""

    def __init__(self, name: str = "sc3k_test_client", reliable_input: bool = False,
                 node_name: str = "keypoint_node", namespace: str = ""):
        super().__init__(name, namespace, reliable_input, node_name)

    def wait_for_subscriber(self, timeout: float = 20.0) -> None:
        try:
            super().wait_for_subscriber(timeout)
        except harness.NotReady:
            raise AssertionError("keypoint_node never subscribed to cloud_in") from None

    def exchange(self, msg, timeout: float = 30.0, need_pose: bool = True,
                 resend: bool = True):
        """Publish msg (re-sent every second unless resend=False: best-effort QoS may drop
        one) until keypoints (and pose) with its frame_id come back, at most timeout seconds.
        -> (keypoints msg, pose msg or None)."""
        need = ("keypoints", "pose") if need_pose else ("keypoints",)
        answer = super().exchange(msg, need, timeout, resend_every=1.0 if resend else None)
        if answer is None:
            raise AssertionError(f"no keypoints/pose for frame {msg.header.frame_id!r} "
                                 f"within {timeout}s")
        frame = msg.header.frame_id
        return answer.messages["keypoints"], self.poses.get(frame)
