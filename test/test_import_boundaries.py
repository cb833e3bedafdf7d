"""docs/ARCHITECTURE.md, The layers: sc3k_core never imports rclpy or *_msgs; msg_tools never
imports torch."""
import subprocess
import sys

from conftest import ROOT

def _modules(package: str) -> list[str]:
    """Every module of a package, found on disk: a new module is checked without a list edit."""
    names = sorted(p.stem for p in (ROOT / package).glob("*.py") if p.stem != "__init__")
    return [package] + [f"{package}.{n}" for n in names]


CORE_MODULES = _modules("sc3k_core")
MSG_MODULES = _modules("msg_tools")


def test_every_module_is_checked():
    assert {"sc3k_core.tracking", "sc3k_core.symmetry", "sc3k_core.streams",
            "sc3k_core.bench_report", "sc3k_core.trainer"} <= set(CORE_MODULES)
    assert {"msg_tools.instances", "msg_tools.cloud_decode"} <= set(MSG_MODULES)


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
