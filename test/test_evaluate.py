"""sc3k-eval and sc3k_core.evaluate on real KeypointNet fixture clouds with the shipped
checkpoint (and one made degenerate from it)."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import KEYPOINTNET, ROOT
from sc3k_core import evaluate as ev
from sc3k_core.augment import dense_resample
from sc3k_core.estimator import KeypointEstimator
from sc3k_core.geometry import random_rotations

EVAL = "import sys; from sc3k_core.cli import eval_main; sys.exit(eval_main(sys.argv[1:]))"


def _sc3k_eval(*args, timeout=300):
    return subprocess.run([sys.executable, "-c", EVAL, "--data", str(KEYPOINTNET), *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def est(bundled_model_path):
    return KeypointEstimator(bundled_model_path, device="cpu")


@pytest.fixture(scope="module")
def objects(bathtub_records):
    return ev.prepare_objects(bathtub_records[:4])


def test_evaluation_keypoints_are_the_nodes_answer(est, objects):
    """view_keypoints (what every condition uses) gives exactly est(cloud).keypoints, the node's
    answer, for raw views of any size and frame: sensor-frame units, partial, dense, sparse."""
    rng = np.random.default_rng(0)
    R = random_rotations(4, "so3", rng)
    views = [objects[0].cloud * 0.37 @ R[0].T + [1.5, -2.0, 0.8],  # metres, off-centre
             ev.make_view(objects[1].cloud, ev.parse_condition("table_partial_n0.005"), rng,
                          R[1])[0],
             dense_resample(objects[2].cloud, 20_000, 0.003, rng) @ R[2].T,  # > 4n: subsampled
             ev.make_view(objects[3].cloud, ev.parse_condition("so3_whole_n0.01_p300"), rng,
                          R[3])[0]]  # < n: padded
    assert sorted(len(v) for v in views)[0] == 300 and max(len(v) for v in views) == 20_000
    kp = ev.view_keypoints(est, views)
    node = np.stack([est(v).keypoints for v in views])
    assert kp.shape == (4, est.num_keypoints, 3)
    np.testing.assert_allclose(kp, node, rtol=0, atol=1e-6)
    # the comparison can fail: another decimation (not the node's) moves the dense view's
    # keypoints; the estimator's own settings are back afterwards
    settings = est.settings
    other = ev.view_keypoints(est, views, decimation="random")
    assert np.abs(other[2] - node[2]).max() > 1e-3 and est.settings is settings


def test_condition_names_round_trip_and_bad_names_are_refused():
    for name in ("table_partial_n0.005", "so3_whole_n0.01_p1024", "so3_whole", "upright_partial",
                 "none_whole_r50000", "so3_partial_n0.02_p800_r20000"):
        assert ev.parse_condition(name).name == name
    c = ev.parse_condition("so3_whole_n0.01_p1024")
    assert (c.protocol, c.partial, c.noise, c.subset, c.resample) == ("so3", False, 0.01, 1024, 0)
    for bad in ("table", "cube_whole", "so3_side", "so3_whole_x3", "so3_whole_n0.1_n0.2",
                "so3_whole_p-5", "so3_whole_pten"):
        with pytest.raises(ValueError, match="condition"):
            ev.parse_condition(bad)


def test_conditions_run_on_the_nodes_pipeline_with_strict_and_sym_pose_metrics(est, objects):
    assert sum(len(o.turns) > 0 for o in objects) >= 3  # near-symmetric bathtubs (turn about y)
    whole = ev.run_condition(est, objects, ev.parse_condition("table_whole"), 3, seed=0)
    # the shipped pipeline is exactly rotation-equivariant on whole clouds: if the views'
    # rotations were undone wrongly, keypoints would leave the surface and pairs disagree
    assert whole["inclusivity_0.1"] > 90 and whole["pose_err_median_deg"] < 0.5
    assert whole["flip_rate"] == 0.0 and whole["within_5"] == 100.0 and whole["pairs"] == 12
    assert not whole["degenerate"] and whole["warnings"] == []
    part = ev.run_condition(est, objects, ev.parse_condition("table_partial_n0.005"), 3, seed=0)
    assert part["points_per_view_mean"] < 0.8 * len(objects[0].cloud)
    for key in ("me_mean", "flip_rate", "within_5", "within_10", "within_20",
                "pose_err_mean_deg", "pose_err_median_deg"):
        assert 0 <= part[key] == part[key] and 0 <= part[key + "_sym"] == part[key + "_sym"]
    # modulo symmetry can only forgive: never a larger error than strict
    assert part["me_mean_sym"] <= part["me_mean"] + 1e-12
    assert part["flip_rate_sym"] <= part["flip_rate"]
    assert all(part[f"within_{d}_sym"] >= part[f"within_{d}"] for d in (5, 10, 20))
    # same seed, same numbers: a condition's draws depend on its name only
    again = ev.run_condition(est, objects, ev.parse_condition("table_partial_n0.005"), 3, seed=0)
    assert again == part


def test_eval_command_writes_numbers_tables_and_pictures(tmp_path):
    out = tmp_path / "eval"
    proc = _sc3k_eval("--split", "test", "--rotations", "2", "--sweeps", "noise,partial,dense",
                      "--out", out, "--pictures", "2", "--quiet", timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "| so3 |" in proc.stdout and "| upright |" in proc.stdout and "flip %" in proc.stdout
    report = json.loads((out / "results.json").read_text())
    res = report["results"]
    assert report["dataset"]["objects"] == 8 and report["degenerate"] is False
    assert report["symmetries"]["objects"] == 8 and report["symmetries"]["turn_y"] >= 6
    assert report["estimator"]["decimation"] == "random_fps"
    assert {"canonical", "upright", "so3", "so3_noise_0.06", "so3_partial"} <= set(res)
    # dense sweep: every sampler on 50k-point resamplings still puts keypoints on the object
    for method in ("fps", "random_fps", "voxel_fps", "random"):
        assert res[f"so3_dense_{method}"]["inclusivity_0.1"] > 80
    for name in ("upright", "so3"):
        r = res[name]
        for key in ("inclusivity_0.05", "inclusivity_0.1", "coverage", "das_das", "das_forward",
                    "das_backward", "me_mean", "me_std", "pose_err_mean_deg",
                    "pose_err_median_deg", "flip_rate", "flip_rate_sym", "within_10",
                    "within_10_sym", "me_mean_sym"):
            assert key in r and r[key] == r[key]  # present and not NaN
        assert 0 <= r["inclusivity_0.1"] <= 100 and 0 <= r["das_das"] <= 100
    for png in ("keypoints.png", "robustness_noise.png", "pose_conditions.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_eval_deployment_preset_and_flag_condition(tmp_path):
    out = tmp_path / "dep"
    proc = _sc3k_eval("--limit", "3", "--rotations", "2", "--conditions", "deployment",
                      "--protocol", "table", "--partial", "--noise", "0.01", "--subset", "800",
                      "--out", out, "--pictures", "0", "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert "warning" not in proc.stderr
    res = json.loads((out / "results.json").read_text())["results"]
    assert list(res) == list(ev.DEPLOYMENT) + ["table_partial_n0.01_p800"]
    assert res["table_partial_n0.01_p800"]["points_per_view_mean"] <= 800
    assert (out / "pose_conditions.png").is_file()


def test_collapsed_model_is_flagged_never_perfect(tmp_path, bundled_model_path):
    """Every keypoint the same point (final layer zeroed: uniform softmax -> the centroid):
    ME reads 0, so sc3k-eval must say on stderr and in results.json that it is degenerate."""
    from sc3k_core.config import Config
    from sc3k_core.model_io import load_model, save_model
    loaded = load_model(bundled_model_path)
    with torch.no_grad():
        loaded.model.network.head[-1].weight.zero_()
        loaded.model.network.head[-1].bias.zero_()
    path = tmp_path / "collapsed.safetensors"
    save_model(path, loaded.model, Config.from_dict(loaded.meta["config"]), loaded.reference)
    proc = _sc3k_eval("--model", path, "--limit", "3", "--rotations", "2", "--conditions",
                      "so3_whole", "--out", tmp_path / "out", "--pictures", "0", "--quiet")
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / "out" / "results.json").read_text())
    r = report["results"]["so3_whole"]
    assert r["me_mean"] < 1e-6 and r["keypoint_spread"] < 1e-6  # what used to read as perfect
    assert r["degenerate"] is True and any("collapsed" in w for w in r["warnings"])
    assert report["degenerate"] is True and report["warnings"][0].startswith("so3_whole:")
    assert "sc3k-eval: warning: so3_whole: degenerate" in proc.stderr
    assert "DEGENERATE" in (tmp_path / "out" / "results.md").read_text()


def test_eval_rejects_bad_arguments_in_one_line(tmp_path, capsys):
    from sc3k_core.cli import eval_main
    for args, msg in ((["--rotations", "1"], "--rotations"), (["--sweeps", "magic"], "sweep"),
                      (["--conditions", "table_sideways"], "condition"),
                      (["--conditions", "so3_whole,so3_whole"], "twice"),
                      (["--protocol", "so3", "--noise", "-1"], ">= 0"),
                      (["--data", str(tmp_path), "--category", "bathtub"], "annotation")):
        code = eval_main(["--data", str(KEYPOINTNET), "--limit", "2", "--out", str(tmp_path / "o"),
                          "--pictures", "0", "--quiet", *args])
        err = capsys.readouterr().err
        assert code == 2 and msg in err and err.count("\n") == 1 and "Traceback" not in err
