"""docs/ARCHITECTURE.md, The layers: every module belongs to a layer, and each layer imports
only the layers under it. Checked two ways: statically (every import statement of every
module, the ones inside functions too) and in fresh interpreters (what a process really
loads): sc3k_core never loads rclpy or *_msgs, msg_tools never torch or rclpy's node
machinery, the node's parts run without rclpy's node machinery, and a node process loads no
training, evaluation or benchmark code."""
import ast
import subprocess
import sys

import pytest

from conftest import ROOT


PACKAGES = ("sc3k_core", "msg_tools", "sc3k_ros")
# sc3k_core's few shared foundations, by name: a new top-level module is placed on purpose
FOUNDATIONS = {f"sc3k_core.{m}" for m in ("checkpoint", "cli", "config", "device", "geometry",
                                          "preprocess", "symmetry", "turns")}
# layer -> the layers it may import (itself included)
ALLOWED = {
    "foundations": {"foundations"},
    "inference": {"foundations", "inference"},
    "tracking": {"foundations", "inference", "tracking"},
    "evaluation": {"foundations", "inference", "tracking", "evaluation"},
    # a training run ends by fitting its gate (evaluation.calibrate)
    "training": {"foundations", "inference", "evaluation", "training"},
    "bench": {"foundations", "inference", "tracking", "training", "evaluation", "bench"},
    "messages": {"messages"},
    "node": {"foundations", "inference", "tracking", "messages", "node"},
    "tools": {"foundations", "inference", "tracking", "training", "evaluation", "bench",
              "messages", "node", "tools"},
}
# msg_tools' numpy-only modules every layer may use: the decoder reads any object with
# PointCloud2's fields (the bag reader, sc3k_core.data.readers, decodes rosbags' messages with
# it) and the one nearest-rotation projection (the estimator's frames, tracking's smoothing)
SHARED = {"msg_tools.cloud_decode", "msg_tools.rotation"}
# the node's parts that must run without rclpy's node machinery (testable on their own)
NODE_PARTS = {f"sc3k_ros.node.{m}" for m in ("config", "diagnostics", "jobs", "latest_worker",
                                             "params", "stats", "work")}


def layer_of(module: str) -> str | None:
    """The layer of a module (dotted name), None when it belongs to none."""
    parts = module.split(".")
    if parts[0] == "msg_tools":
        return "messages"
    if parts[0] == "sc3k_ros":
        return {"node": "node", "tools": "tools"}.get(parts[1] if len(parts) > 1 else "")
    if parts[0] == "sc3k_core":
        if module in FOUNDATIONS or (len(parts) > 1 and parts[1] == "data"):
            return "foundations"
        if len(parts) > 1 and parts[1] in ("inference", "tracking", "training", "evaluation",
                                           "bench"):
            return parts[1]
    return None


def modules() -> dict:
    """Every module on disk (dotted name -> path); packages' __init__ under their own name."""
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def imports_of(path) -> set[str]:
    """The project modules an import statement of this file names (sc3k_core, msg_tools,
    sc3k_ros; `from .x import y` resolved against the file's package)."""
    tree = ast.parse(path.read_text())
    rel = path.relative_to(ROOT).with_suffix("")
    package = list(rel.parts[:-1])
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}  # `from pkg import module`
    known = modules()
    return {m for m in out if m.split(".")[0] in PACKAGES and m in known}


def test_every_module_has_a_layer():
    homeless = sorted(m for m in modules() if layer_of(m) is None and m not in PACKAGES)
    assert homeless == [], f"modules in no layer (ARCHITECTURE.md, The layers): {homeless}"


@pytest.mark.parametrize("module", sorted(modules()))
def test_each_module_imports_only_the_layers_under_it(module):
    own = layer_of(module)
    if own is None:  # a top-level package's __init__: imports nothing of the project
        assert imports_of(modules()[module]) <= {module}
        return
    bad = sorted(m for m in imports_of(modules()[module]) - SHARED
                 if layer_of(m) is not None and layer_of(m) not in ALLOWED[own])
    assert bad == [], f"{module} ({own}) imports {bad}"


def test_the_layer_rules_catch_a_violation(tmp_path):
    """The static check is no rubber stamp: an inference module importing training is found."""
    fake = ROOT / "sc3k_core" / "inference" / "_boundary_probe.py"
    fake.write_text("def f():\n    from sc3k_core.training.trainer import train\n")
    try:
        named = imports_of(fake)
        assert "sc3k_core.training.trainer" in named
        assert layer_of("sc3k_core.training.trainer") not in ALLOWED["inference"]
    finally:
        fake.unlink()


def _loaded_after_import(names) -> list[str]:
    code = ("import sys\n" + "".join(f"import {m}\n" for m in sorted(names)) +
            "print('\\n'.join(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    return out.stdout.split()


def _ros(loaded) -> list[str]:
    return [m for m in loaded if m.split(".")[0] in ("rclpy", "rosidl_parser")
            or m.split(".")[0].endswith("_msgs")]


def _importable(names) -> list[str]:
    """Modules that can be imported for a look at what they load: a package's __main__ runs
    its command on import."""
    return [m for m in names if not m.endswith(".__main__")]


def test_core_does_not_import_ros():
    loaded = _loaded_after_import(_importable(m for m in modules() if m.startswith("sc3k_core")))
    assert "sc3k_core.training.trainer" in loaded and "torch" in loaded  # the imports ran
    assert _ros(loaded) == [], f"sc3k_core pulled in ROS modules: {_ros(loaded)}"


def test_the_shared_decoder_loads_no_ros():
    assert _ros(_loaded_after_import(SHARED)) == []


def test_msg_tools_imports_no_torch_and_no_node_machinery():
    loaded = _loaded_after_import(m for m in modules() if layer_of(m) == "messages")
    assert "sensor_msgs.msg" in loaded  # the builders really use ROS messages
    assert not [m for m in loaded if m.split(".")[0] == "torch"]
    assert "rclpy.node" not in loaded


@pytest.mark.parametrize("module", sorted(NODE_PARTS))
def test_node_parts_run_without_the_node_machinery(module):
    loaded = _loaded_after_import([module])
    assert module in loaded
    assert "rclpy.node" not in loaded, f"{module} imports rclpy's node machinery"


def test_a_node_process_loads_no_training_evaluation_or_benchmark_code():
    loaded = _loaded_after_import(["sc3k_ros.node.keypoint_node"])
    assert "sc3k_core.inference.estimator" in loaded and "rclpy.node" in loaded
    tooling = [m for m in loaded if layer_of(m) in ("training", "evaluation", "bench", "tools")]
    assert tooling == [], f"the node process loads {tooling}"


def test_inference_never_loads_training():
    loaded = _loaded_after_import(_importable(m for m in modules() if layer_of(m) == "inference"))
    assert not [m for m in loaded if layer_of(m) in ("training", "evaluation", "bench")]
