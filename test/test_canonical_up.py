"""The canonical up of a frame learned without alignment (training/canonical_up.py), and how a
model uses it: read from where a recording's cameras were, it is KeypointNet's +y on the real
fixture recording in the dataset's own frame and follows that frame when it is turned; views
from any direction name none; a model whose up is -axis puts -axis along gravity; a model
with no known up ignores the gravity prior (its poses, its threshold, and over DDS the node
says so)."""
import numpy as np
import pytest

from conftest import FIXTURES, KEYPOINTNET, with_up_sign
from sc3k_core.data.readers import read_keypointnet
from sc3k_core.data.recording import read_truth, record_views
from sc3k_core.geometry import axis_rotation, random_rotations
from sc3k_core.preprocess import normalization_of
from sc3k_core.training.canonical_up import read_up

BAG = FIXTURES / "recording" / "bathtubs"


def _true_camera_directions(truth) -> np.ndarray:
    """(V, 3) from each recorded object to its camera (the sensor frame's origin), in the
    object's canonical (KeypointNet) frame: points = radius * canonical @ R.T + offset."""
    return np.stack([(-t["offset"] / np.linalg.norm(t["offset"])) @ t["rotation"]
                     for t in truth])


def test_cameras_over_a_table_lean_along_the_up_of_any_frame():
    """The fixture recording (48 views, 36 from a table camera): in KeypointNet's frame the
    cameras lean along +y; in a frame turned so that up is -z, along -z."""
    d = _true_camera_directions(read_truth(BAG))
    up = read_up(d)
    assert (up.axis, up.sign) == (1, 1) and up.views == 48
    assert up.mean[1] > 0.4 and "canonical up: +y" in up.line
    G = axis_rotation(np.pi / 2, 0)[0]  # canonical @ G: y goes to -z
    assert np.allclose(np.array([0.0, 1.0, 0.0]) @ G, [0.0, 0.0, -1.0])
    turned = read_up(d @ G)
    assert (turned.axis, turned.sign) == (2, -1) and "canonical up: -z" in turned.line


def test_views_from_any_direction_name_no_up():
    """The generator's views from any direction (the real val bathtubs, 20 views each): the
    cameras are all round the object, the mean leans along no axis, no up is named; and
    too few views name none either."""
    recs = read_keypointnet(KEYPOINTNET, "bathtub", "val")
    clouds = [(r.name, normalization_of(r.points).apply(r.points)) for r in recs]
    views = record_views(clouds, np.random.default_rng(4), views_per_object=20, kinds=("any",))
    truth = [{"offset": v.offset, "rotation": v.rotation} for v in views]
    up = read_up(_true_camera_directions(truth))
    assert up.views == len(views) == 80 and up.sign == 0, up.line
    assert "canonical up: not known" in up.line and "not used" in up.line
    table = _true_camera_directions(read_truth(BAG))
    assert read_up(table[:10]).sign == 0 and "fewer than 20 views" in read_up(table[:10]).line


def _old_unaligned(path, tmp_path):
    """A copy of a real checkpoint as a run on unaligned clouds wrote it before the frame's up
    was read: data.aligned false, no model.up_sign."""
    import json
    from sc3k_core.checkpoint import load_checkpoint, save_checkpoint
    tensors, meta = load_checkpoint(path)
    meta["config"]["data"]["aligned"] = "false"
    meta["config"]["model"].pop("up_sign", None)
    old = tmp_path / "old_unaligned.safetensors"
    save_checkpoint(old, tensors, json.loads(json.dumps(meta)))
    return old


def test_a_model_puts_its_signed_up_along_gravity(bundled_model_path, bathtub_records,
                                                  tmp_path):
    """The bundled model as if its frame's up were -y: given a view's true gravity, its pose
    puts canonical -y along it (the object read upside down), where the model as shipped puts
    +y; with no known up the prior is not used (the poses without it)."""
    from sc3k_core.inference.estimator import KeypointEstimator
    shipped = KeypointEstimator.from_checkpoint(bundled_model_path, device="cpu")
    reversed_ = KeypointEstimator.from_checkpoint(
        with_up_sign(bundled_model_path, tmp_path / "down.safetensors", -1), device="cpu")
    unknown = KeypointEstimator.from_checkpoint(
        with_up_sign(bundled_model_path, tmp_path / "unknown.safetensors", 0), device="cpu")
    assert shipped.model.knows_up and reversed_.model.knows_up and not unknown.model.knows_up
    rng = np.random.default_rng(8)
    for rec, R in zip(bathtub_records[:3], random_rotations(3, "so3", rng)):
        view = (rec.points @ R.T).astype(np.float32)
        gravity = R[:, 1]
        prepared = [shipped.prepare(view)]
        y_of = {}
        for name, est in (("shipped", shipped), ("reversed", reversed_)):
            pose = est.poses.object_pose(est.estimate_many(prepared, up=gravity)[0]).R
            y_of[name] = float(pose[:, 1] @ gravity)
        assert y_of["shipped"] > 0.95 and y_of["reversed"] < -0.95, y_of
        free = unknown.estimate_many(prepared)[0]
        ignored = unknown.estimate_many(prepared, up=gravity)[0]
        np.testing.assert_allclose(ignored.keypoints, free.keypoints, atol=1e-5)


def test_an_unaligned_checkpoint_written_before_its_up_was_read_has_none(bundled_model_path,
                                                                         tmp_path):
    """A checkpoint of unaligned clouds without model.up_sign (written before the up was
    read) loads with no known up: its default up_axis says nothing of its frame. Its gate
    then keeps the threshold without the prior whatever the node's up_axis."""
    from sc3k_core.checkpoint import load_checkpoint
    from sc3k_core.inference.estimator import KeypointEstimator
    from sc3k_core.inference.settings import EstimatorSettings
    old = _old_unaligned(bundled_model_path, tmp_path)
    assert "up_sign" not in load_checkpoint(old)[1]["config"]["model"]
    est = KeypointEstimator.from_checkpoint(old, device="cpu")
    assert not est.model.knows_up
    y = est.gate.for_group("y")
    assert y.threshold_up is not None and y.threshold_up != y.threshold
    assert est.threshold_for(EstimatorSettings(up=(0.0, 1.0, 0.0))) == y.threshold
    shipped = KeypointEstimator.from_checkpoint(bundled_model_path, device="cpu")
    assert shipped.threshold_for(EstimatorSettings(up=(0.0, 1.0, 0.0))) == y.threshold_up


@pytest.mark.timeout(180)
def test_the_node_says_it_does_not_use_up_axis_with_a_model_that_has_no_up(
        bundled_model_path, tmp_path):
    """Over DDS: a node given up_axis and a model with no known up warns once at start-up,
    its /diagnostics say the prior is not used, and the threshold in effect is the one
    without it."""
    from sc3k_core.inference.estimator import KeypointEstimator
    from sc3k_ros.tools.harness import Client, NodeProcess
    path = with_up_sign(bundled_model_path, tmp_path / "unknown.safetensors", 0)
    y = KeypointEstimator.from_checkpoint(path, device="cpu").gate.for_group("y")
    node = NodeProcess(params={"model_path": str(path), "up_axis": "[0.0,-1.0,0.0]",
                               "diagnostics_period": 0.2}, name="noup", namespace="/noup")
    client = Client("noup_client", "/noup", node_name="noup")
    try:
        client.watch(node)
        d = client.diagnostics_when(lambda d: "up_axis" in d, 60.0)
        assert d["up_axis"].startswith("0.000 -1.000 0.000 (not used: the model's frame has "
                                       "no known up"), d["up_axis"]
        assert d["min_pose_confidence_effective"] == f"{y.threshold:g}"
    finally:
        client.close()
        _, _, err = node.stop()
    assert "up_axis 0.000 -1.000 0.000 is not used: the model's frame has no known up" in err
    assert "Traceback" not in err, err


@pytest.mark.timeout(180)
def test_the_node_says_a_gate_without_labels_needs_up_axis(bundled_model_path, tmp_path):
    """Over DDS: a model whose gate was fitted without labels, run without up_axis, warns
    once at start-up that its threshold withholds most poses, and its /diagnostics say how
    the gate was fitted; the same model given up_axis does not warn."""
    import json
    from sc3k_core.checkpoint import load_checkpoint, save_checkpoint
    from sc3k_ros.tools.harness import LiveNode
    tensors, meta = load_checkpoint(bundled_model_path)
    meta["trust"]["fitted_on"] = "label-free (each view against the model's pose of the " \
        "cloud it was drawn from): the held-out part of a recording"
    path = tmp_path / "label_free.safetensors"
    save_checkpoint(path, tensors, json.loads(json.dumps(meta)))
    threshold = meta["trust"]["calibrations"]["y"]["min_pose_confidence"]
    errs, fitted = {}, {}
    for name, model, params in (("lf", path, {}),
                                ("lfup", path, {"up_axis": "[0.0,-1.0,0.0]"}),
                                ("lab", bundled_model_path, {})):
        node = LiveNode({"model_path": str(model), "diagnostics_period": 0.2, **params},
                        name=name, namespace=f"/{name}", client_name=f"{name}_client")
        try:
            assert node.process.wait_logged("keypoint_node ready", 60.0), \
                node.process.stderr_tail()
            fitted[name] = node.client.diagnostics_when(lambda d: "trust_fitted" in d,
                                                        60.0)["trust_fitted"]
        finally:
            errs[name] = node.close()[2]
    assert fitted == {"lf": "without labels", "lfup": "without labels", "lab": "with labels"}
    warning = (f"the model's trust gate was fitted without labels; without up_axis, "
               f"min_pose_confidence {threshold:g} withholds most poses")
    assert warning in errs["lf"], errs["lf"]
    assert "fitted without labels" not in errs["lfup"] and "Traceback" not in errs["lfup"]


def test_the_up_is_checked_in_the_config():
    """model.up_sign is 1, -1 or 0; for aligned clouds the model's up is the dataset's
    (augment.up_axis, sign 1); an unaligned run's frame may name any signed axis."""
    import re
    from sc3k_core.config import ConfigError, load_config
    for bad, message in (
            (["model.up_sign=2"], "model.up_sign must be 1, -1 or 0 (no known up)"),
            (["model.up_sign=-1"], "model.up_axis and augment.up_axis name the same axis"),
            (["model.up_axis=2"], "model.up_axis and augment.up_axis name the same axis")):
        with pytest.raises(ConfigError, match=re.escape(message)):
            load_config(None, bad)
    cfg = load_config(None, ["data.aligned=false", "model.up_axis=2", "model.up_sign=-1"])
    assert (cfg.model.up_axis, cfg.model.up_sign, cfg.augment.up_axis) == (2, -1, 1)


def test_a_view_without_a_finite_direction_is_left_out():
    """A view whose rotation was not finite says nothing: the up is read from the others."""
    d = _true_camera_directions(read_truth(BAG))
    d[5] = np.nan
    up = read_up(d)
    assert (up.axis, up.sign, up.views) == (1, 1, 47) and np.isfinite(up.mean).all()


def test_camera_directions_are_in_the_model_frame(bundled_model_path, bathtub_records):
    """A camera straight above a turned real bathtub (along its true up in the cloud's frame)
    is along the bundled model's canonical +y, as the model's frame puts it: the direction
    turns with the model's rotation, not against it."""
    import torch
    from sc3k_core.inference.model_io import load_model
    from sc3k_core.training.canonical_up import camera_directions
    model = load_model(bundled_model_path).model
    rng = np.random.default_rng(3)
    Rs = random_rotations(4, "so3", rng)
    views = [rec.points @ R.T for rec, R in zip(bathtub_records[:4], Rs)]
    n = model.cfg.num_points
    clouds = np.stack([normalization_of(v).apply(v)[rng.choice(len(v), n, replace=False)]
                       for v in views]).astype(np.float32)
    # above each object, in its normalised cloud's frame (the object's centre at the origin)
    cameras = np.stack([3.0 * R[:, 1] for R in Rs])
    d = camera_directions(model, clouds, cameras, torch.device("cpu"))
    assert d.shape == (4, 3)
    assert np.all(d[:, 1] >= np.cos(np.radians(15))), np.round(d, 2)


def test_a_gate_written_on_an_old_unaligned_checkpoint_keeps_no_up(bundled_model_path,
                                                                   tmp_path):
    """sc3k-eval --fit-trust writes the checkpoint again: one of unaligned clouds written
    before its up was read stays without a known up (not the config's default +y)."""
    from sc3k_core.checkpoint import load_checkpoint
    from sc3k_core.evaluation.calibrate import GateFit, write_gate
    from sc3k_core.inference.model_io import load_model
    from sc3k_core.turns import DeclaredSymmetry
    old = _old_unaligned(bundled_model_path, tmp_path)
    loaded = load_model(old)
    assert "not known" in loaded.meta["canonical_up"]
    gated = tmp_path / "gated.safetensors"
    write_gate(old, gated, GateFit(DeclaredSymmetry.from_meta(loaded.meta["symmetry"]), None, []))
    assert load_checkpoint(gated)[1]["config"]["model"]["up_sign"] == 0
    again = load_model(gated)
    assert not again.model.knows_up and "not known" in again.meta["canonical_up"]
