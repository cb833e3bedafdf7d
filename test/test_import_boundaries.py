"""docs/ARCHITECTURE.md, The layers: every module has a declared layer, and each layer's import
rules hold. sc3k_core never imports rclpy or *_msgs; msg_tools never imports torch or rclpy's
node machinery; the node's helpers (configuration, message decoding, the worker, statistics,
the worker's steps) run without rclpy's node machinery; the node imports no training code."""
import subprocess
import sys

import pytest

from conftest import ROOT

# Every module of the three packages, by layer. A module on disk that is missing here fails
# test_every_module_has_a_declared_layer: a new module is placed in a layer on purpose.
LAYERS = {
    "core": {"sc3k_core." + m for m in (
        "augment", "bench", "bench_report", "calibrate", "canonical", "ceiling", "checkpoint", "cli",
        "config", "data", "device", "estimator", "eval_cli", "evaluate", "frame_grid", "geometry",
        "losses", "metrics", "model", "model_io", "network", "pipeline", "plots", "pose",
        "precision", "preprocess", "report", "settings", "stream_eval", "streams", "symmetry",
        "tracking", "trainer", "trust", "trust_fit", "turns")},
    "messages": {"msg_tools." + m for m in (
        "builders", "cloud_decode", "colors", "covariance", "hypotheses", "instances",
        "rotation")},
    "node_helpers": {"sc3k_ros." + m for m in (
        "latest_worker", "message_jobs", "node_config", "node_diagnostics", "node_params",
        "node_stats", "node_work")},
    "node": {"sc3k_ros." + m for m in ("bench", "demo", "harness", "keypoint_node",
                                       "node_outputs")},
}


def _on_disk() -> set[str]:
    return {f"{pkg}.{p.stem}" for pkg in ("sc3k_core", "msg_tools", "sc3k_ros")
            for p in (ROOT / pkg).glob("*.py") if p.stem != "__init__"}


def _loaded_after_import(modules) -> list[str]:
    code = ("import sys\n" + "".join(f"import {m}\n" for m in sorted(modules)) +
            "print('\\n'.join(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    return out.stdout.split()


def _ros(loaded) -> list[str]:
    return [m for m in loaded if m.split(".")[0] in ("rclpy", "rosidl_parser")
            or m.split(".")[0].endswith("_msgs")]


def test_every_module_has_a_declared_layer():
    declared = set().union(*LAYERS.values())
    assert _on_disk() - declared == set(), "modules without a layer: add them to LAYERS"
    assert declared - _on_disk() == set(), "LAYERS names modules that do not exist"


def test_core_does_not_import_ros():
    loaded = _loaded_after_import(LAYERS["core"])
    assert "sc3k_core.trainer" in loaded and "torch" in loaded  # the imports really ran
    assert _ros(loaded) == [], f"sc3k_core pulled in ROS modules: {_ros(loaded)}"


def test_msg_tools_imports_no_torch_and_no_node_machinery():
    loaded = _loaded_after_import(LAYERS["messages"])
    assert "sensor_msgs.msg" in loaded  # the builders really use ROS messages
    assert not [m for m in loaded if m.split(".")[0] == "torch"]
    assert "rclpy.node" not in loaded


@pytest.mark.parametrize("module", sorted(LAYERS["node_helpers"]))
def test_node_helpers_run_without_the_node_machinery(module):
    loaded = _loaded_after_import([module])
    assert module in loaded
    assert "rclpy.node" not in loaded, f"{module} imports rclpy's node machinery"


def test_node_runs_without_training_code():
    loaded = _loaded_after_import(["sc3k_ros.keypoint_node"])
    assert "sc3k_core.estimator" in loaded and "rclpy.node" in loaded
    assert not [m for m in loaded if m in ("sc3k_core.trainer", "sc3k_core.losses",
                                           "sc3k_core.augment")]
