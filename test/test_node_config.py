"""keypoint_node's configuration without a node: one table of limits for the parameter
descriptors and the estimator, a frozen config checked once per change, and the shipped
params file in step with the parameter table."""
import pytest
import yaml

from conftest import ROOT
from sc3k_core.inference.settings import EstimatorSettings, LIMITS, SettingsError
from sc3k_ros.node.config import NodeConfig
from sc3k_ros.node.params import PARAMETERS, ParameterValueError, validate_parameter


def _defaults() -> dict:
    return {name: spec[0] for name, spec in PARAMETERS.items()}


def test_descriptor_ranges_are_the_estimators_limits():
    """num_points, frame_rescore, min_points: the descriptor's integer range is exactly the
    estimator's limit (0 included where it means something), and a value the descriptor lets
    through but the limit refuses gets the estimator's reason."""
    for name, limit in LIMITS.items():
        rng = PARAMETERS[name].extra["integer_range"][0]
        assert (rng.from_value, rng.to_value) == limit.descriptor_range, name
    validate_parameter("num_points", 5)  # inside the descriptor's 0..65536
    with pytest.raises(SettingsError, match=r"num_points must be 0 \(model default\) or in "
                       r"\[16, 65536\]"):
        NodeConfig.from_parameters({**_defaults(), "num_points": 5})
    with pytest.raises(SettingsError, match="num_points"):
        EstimatorSettings(num_points=5)


def test_a_config_is_frozen_and_a_change_is_a_new_checked_config():
    config = NodeConfig.from_parameters(_defaults())
    with pytest.raises(AttributeError):
        config.instance_field = "label"
    with pytest.raises(TypeError):
        config.values["num_points"] = 1024  # read-only mapping
    changed = config.changed({"num_points": 1024, "tracking": False, "not_ours": 3})
    assert changed.estimator.num_points == 1024 and changed.tracking is None
    assert config.estimator.num_points == 0 and config.tracking is not None  # untouched
    assert changed.frame_decision() != config.frame_decision()  # tracking is part of it
    with pytest.raises(ParameterValueError, match="input_reliability"):
        config.changed({"input_reliability": "sometimes"})
    with pytest.raises(SettingsError, match="pose_rotation"):
        config.changed({"pose_rotation": "guess"})


def test_the_shipped_params_file_lists_every_parameter_with_its_default():
    shipped = yaml.safe_load((ROOT / "config" / "keypoint_node.yaml").read_text())
    values = shipped["/**"]["ros__parameters"]
    assert set(values) == set(PARAMETERS)
    for name, value in values.items():
        default = PARAMETERS[name].default
        assert value == default or (value == [] and default == []), (name, value, default)


def test_the_default_node_tracks_as_the_stream_evaluation_measures():
    """sc3k-eval --streams reports the node's default tracker: the same settings."""
    from sc3k_core.evaluation.stream_eval import NODE_TRACKING
    config = NodeConfig.from_parameters(_defaults())
    assert config.tracking is not None and config.tracking.settings == NODE_TRACKING


def test_use_torch_threads_sets_the_calling_threads_count_and_zero_means_torchs_default():
    """The node's inference thread sets its own count per message: a count set in another
    thread applies there (what the node relies on), 0 is torch's default."""
    import threading

    import torch

    from sc3k_core import device
    before = torch.get_num_threads()
    seen = {}

    def worker():
        seen["set"] = device.use_torch_threads(3)
        seen["now"] = torch.get_num_threads()
        seen["zero"] = device.use_torch_threads(0)
        seen["zero_now"] = torch.get_num_threads()
    try:
        assert device.use_torch_threads(1) == 1 and torch.get_num_threads() == 1
        t = threading.Thread(target=worker)
        t.start()
        t.join()
        assert seen["set"] == seen["now"] == 3
        assert seen["zero"] == seen["zero_now"] == device._TORCH_DEFAULT_THREADS >= 1
    finally:
        torch.set_num_threads(before)


def test_the_nodes_defaults_are_the_estimators_and_the_trackers():
    """One source each: the node's estimator parameters default to EstimatorSettings', as
    sc3k-eval's flags do; its tracking parameters to the node's tracker (NODE_TRACKING), which
    the stream evaluation measures."""
    from sc3k_core.evaluation.cli import parser
    from sc3k_core.evaluation.stream_eval import NODE_TRACKING as MEASURED
    from sc3k_core.inference.settings import EstimatorSettings
    from sc3k_core.tracking.filter import NODE_TRACKING
    s = EstimatorSettings()
    for name in ("num_points", "decimation", "precision", "frame_rescore", "pose_rotation",
                 "min_points"):
        assert PARAMETERS[name].default == getattr(s, name), name
    args = parser().parse_args([])
    assert (args.num_points, args.decimation, args.precision, args.frame_rescore,
            args.pose_rotation) == (s.num_points, s.decimation, s.precision, s.frame_rescore,
                                    s.pose_rotation)
    assert MEASURED is NODE_TRACKING
    assert (PARAMETERS["tracking_smoothing"].default, PARAMETERS["tracking_rate_deg_s"].default,
            PARAMETERS["tracking_noise_deg"].default,
            PARAMETERS["tracking_motion_check"].default) == (
        NODE_TRACKING.smoothing, NODE_TRACKING.rate_deg_s, NODE_TRACKING.noise_deg,
        NODE_TRACKING.motion_check)
