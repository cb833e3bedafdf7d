"""Shared test set-up: an own ROS_DOMAIN_ID per run, localhost discovery, real fixtures."""
from __future__ import annotations

import os
from pathlib import Path
import sys

import pytest


ROOT = Path(__file__).resolve().parent.parent
FIXTURES = Path(__file__).resolve().parent / "fixtures"
KEYPOINTNET = FIXTURES / "keypointnet"

if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
# Every test run gets its own DDS domain and stays on this host, so parallel runs never meet.
# Set here, before any test module imports rclpy (the harness imports it only when used).
from sc3k_ros.tools.harness import isolate_dds  # noqa: E402


isolate_dds()
os.environ.setdefault("OMP_NUM_THREADS", "2")


@pytest.fixture(scope="session")
def bathtub_records():
    from sc3k_core.data.readers import read_keypointnet
    return read_keypointnet(KEYPOINTNET, "bathtub", "test")


@pytest.fixture(scope="session")
def bundled_model_path():
    from sc3k_core.inference.estimator import DEFAULT_MODEL
    assert DEFAULT_MODEL.is_file(), f"bundled model missing: {DEFAULT_MODEL}"
    return DEFAULT_MODEL


PCA_LEARNED_MODEL = FIXTURES / "models" / "sc3k_bathtub_pca_learned.safetensors"


@pytest.fixture(scope="session")
def pca_learned_model_path():
    """A real trained checkpoint of the pca_learned frame family (test/fixtures/models)."""
    assert PCA_LEARNED_MODEL.is_file(), f"test checkpoint missing: {PCA_LEARNED_MODEL}"
    return PCA_LEARNED_MODEL


# Copies of a real checkpoint with one thing of its metadata changed (tests of what a model
# declares or knows of its frame, on the real network and gate).
def with_up_sign(path, out, up_sign: int):
    """A copy of a real checkpoint whose frame's up is model.up_sign (and, for 0, trained on
    unaligned clouds: an aligned dataset's up is always +axis)."""
    from sc3k_core.config import Config
    from sc3k_core.inference.model_io import load_model, save_model
    loaded = load_model(path)
    meta = dict(loaded.meta)
    config = meta["config"]
    config["model"]["up_sign"] = up_sign
    if up_sign != 1:
        config["data"]["aligned"] = "false"
    save_model(out, loaded.model, Config.from_dict(config), loaded.reference, meta)
    return out


def declaring(path, out, turns, thresholds_up: dict | None = None):
    """A copy of a real checkpoint whose model declares these turns (its gate, fitted for
    every group, unchanged but for the thresholds with the up prior given per group key, so
    a test can tell which group's is read)."""
    import json
    from sc3k_core.checkpoint import load_checkpoint, save_checkpoint
    tensors, meta = load_checkpoint(path)
    meta["symmetry"]["declared"] = list(turns)
    for key, value in (thresholds_up or {}).items():
        meta["trust"]["calibrations"][key]["min_pose_confidence_up"] = float(value)
    save_checkpoint(out, tensors, json.loads(json.dumps(meta)))
    return out
