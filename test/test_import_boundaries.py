"""DESIGN.md s.1: sc3k_core never imports rclpy or *_msgs; msg_tools never imports torch."""
import subprocess
import sys

from conftest import ROOT

CORE_MODULES = ["sc3k_core." + m for m in (
    "augment", "canonical", "checkpoint", "cli", "config", "data", "device", "estimator",
    "evaluate",
    "geometry", "losses", "metrics", "model", "model_io", "network", "plots", "preprocess",
    "trainer", "bench")]
MSG_MODULES = ["msg_tools", "msg_tools.cloud_decode", "msg_tools.builders", "msg_tools.colors",
               "msg_tools.rotation"]


def _loaded_after_import(modules):
    code = ("import sys\n" + "".join(f"import {m}\n" for m in modules) +
            "print('\\n'.join(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    return out.stdout.split()


def test_core_does_not_import_ros():
    loaded = _loaded_after_import(CORE_MODULES)
    ros = [m for m in loaded if m.split(".")[0] in ("rclpy", "rosidl_parser")
           or m.split(".")[0].endswith("_msgs")]
    assert "sc3k_core.trainer" in loaded
    assert ros == [], f"sc3k_core pulled in ROS modules: {ros}"


def test_msg_tools_does_not_import_torch():
    loaded = _loaded_after_import(MSG_MODULES)
    assert "sensor_msgs.msg" in loaded  # the builders really use ROS messages
    assert not [m for m in loaded if m.split(".")[0] == "torch"]


def test_msg_tools_does_not_use_node_machinery():
    loaded = _loaded_after_import(MSG_MODULES)
    assert "rclpy.node" not in loaded


def test_node_runs_without_training_code():
    loaded = _loaded_after_import(["sc3k_ros.keypoint_node"])
    assert "sc3k_core.estimator" in loaded
    assert not [m for m in loaded if m in ("sc3k_core.trainer", "sc3k_core.losses",
                                                  "sc3k_core.augment")]
