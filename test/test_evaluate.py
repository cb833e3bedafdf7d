"""sc3k-eval and sc3k_core.evaluation.evaluate on real KeypointNet fixture clouds with the shipped
checkpoint (and one made degenerate from it)."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import KEYPOINTNET, ROOT
from sc3k_core.data.views import dense_resample
from sc3k_core.evaluation import evaluate as ev
from sc3k_core.evaluation import metrics
from sc3k_core.geometry import random_rotations, rotation_angle_deg
from sc3k_core.inference.estimator import DEFAULT_MODEL, KeypointEstimator


EVAL = "import sys; from sc3k_core.evaluation.cli import main; sys.exit(main(sys.argv[1:]))"


def _sc3k_eval(*args, timeout=300):
    return subprocess.run([sys.executable, "-c", EVAL, "--data", str(KEYPOINTNET),
                           *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def est(bundled_model_path):
    return KeypointEstimator.from_checkpoint(bundled_model_path, device="cpu")


@pytest.fixture(scope="module")
def objects(bathtub_records):
    return ev.prepare_objects(bathtub_records[:4])


def test_an_objects_symmetries_do_not_depend_on_the_others(bathtub_records, monkeypatch):
    """The symmetry test of each object draws from its own random stream (seed, name): the same
    draws whether it is evaluated after other objects (--limit 4) or first."""
    states = []  # the RNG state each symmetry test starts from, in call order
    real = ev.self_symmetries

    def spy(points, rng=None, **kw):
        states.append(rng.bit_generator.state["state"]["state"])
        return real(points, rng=rng, **kw)

    monkeypatch.setattr(ev, "self_symmetries", spy)
    later = ev.prepare_objects(bathtub_records[2:4])
    first = states[:]
    objects = ev.prepare_objects(bathtub_records[:4])
    after = states[len(first):]
    assert first == after[2:]  # objects 2 and 3 start from the same state either way
    assert len(set(after)) == 4  # and each object has a stream of its own
    for o, state in zip(objects, after):
        assert state == ev.condition_seed(0, o.name).bit_generator.state["state"]["state"]
    for a, b in zip(objects[2:], later):
        np.testing.assert_array_equal(a.turns, b.turns)


def test_evaluation_keypoints_are_the_nodes_answer(est, objects):
    """view_estimates (what every condition uses) gives exactly est(cloud).keypoints, the node's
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
    kp = ev.view_estimates(est, views, axes=False).keypoints
    node = np.stack([est(v).keypoints for v in views])
    assert kp.shape == (4, est.num_keypoints, 3)
    np.testing.assert_allclose(kp, node, rtol=0, atol=1e-6)
    # the comparison can fail: another decimation (not the node's) moves the dense view's
    # keypoints; the estimator's own settings are back afterwards
    settings = est.settings
    other = ev.view_estimates(est, views, decimation="random", axes=False).keypoints
    assert np.abs(other[2] - node[2]).max() > 1e-3 and est.settings is settings


def test_condition_names_round_trip_and_bad_names_are_refused():
    for name in ("table_partial_n0.005", "so3_whole_n0.01_p1024", "so3_whole", "upright_partial",
                 "none_whole_r50000", "so3_partial_n0.02_p800_r20000", "table_partial_n0.005_up",
                 "upright_whole_p500_up"):
        assert ev.parse_condition(name).name == name
    c = ev.parse_condition("so3_whole_n0.01_p1024")
    assert (c.protocol, c.partial, c.noise, c.subset, c.resample) == ("so3", False, 0.01, 1024, 0)
    assert ev.parse_condition("table_partial_n0.005_up").up_prior
    assert ev.parse_condition("table_partial_n0.005_up").view_name == "table_partial_n0.005"
    for bad in ("table", "cube_whole", "so3_side", "so3_whole_x3", "so3_whole_n0.1_n0.2",
                "so3_whole_p-5", "so3_whole_pten", "so3_whole_up", "table_up_partial",
                "table_whole_up_up"):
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
    # the node's default gate: the checkpoint's threshold, counted as the sweep's points are;
    # with the up prior, the one fitted on views with it
    assert part["trust_default"]["threshold"] == est.calibrated_threshold > 0.5
    up = ev.run_condition(est, objects, ev.parse_condition("table_partial_n0.005_up"), 3, seed=0)
    assert up["trust_default"]["threshold"] == est.threshold_for(up_prior=True)
    assert est.threshold_for(up_prior=True) != est.calibrated_threshold
    cond = ev.parse_condition("table_partial_n0.005")
    views, R = ev.condition_views(objects, cond, 3, 0)
    answers = ev.view_estimates(est, views, cond.decimation, None)
    m = ev.view_pose_metrics(answers, R.reshape(len(objects), 3, 3, 3), objects, 0.5,
                             est.symmetric_turns)
    default = dict(m["trust_default"])
    strict_risk, turned_only = default.pop("strict_risk"), default.pop("turned_only")
    assert default == {"threshold": 0.5, **m["trust_sweep"]["0.5"]}
    # strict front / back judges the same published poses: never a smaller risk, and what it
    # adds is the poses off by a declared turn only
    assert strict_risk >= default["risk"] and 0.0 <= turned_only <= strict_risk
    assert m["trust_sweep"] == part["trust_sweep"]  # the same views as run_condition's
    assert 0 < m["trust_default"]["published"] <= len(views)
    # the most a gate could publish at 1 % risk on these views: no swept threshold does more
    best = m["trust_best"]
    assert best["max_risk"] == 1.0 and set(best) == {
        "max_risk", "pose_confidence", "frame_confidence", "proposal_mass", "keypoint_residual"}
    assert all(s["coverage"] <= best["pose_confidence"]["coverage"] + 1e-9
               for s in m["trust_sweep"].values() if s["risk"] <= 1.0)
    assert all(0 <= b["risk"] <= 1.0 and 0 <= b["coverage"] <= 100 for k, b in best.items()
               if k != "max_risk")
    assert part["trust_best"] == best


def _angles_deg(estimates, directions: np.ndarray, up_axis: int) -> np.ndarray:
    """Angle between each estimate's canonical up in the view frame, pose.R[:, up_axis] (pose.R
    maps the reference's frame into the view's), and directions (V, 3)."""
    cos = [e.pose.R[:, up_axis] @ d for e, d in zip(estimates, directions)]
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def test_up_prior_row_sees_the_same_views_and_follows_the_given_up(est, objects):
    i = ev.DEPLOYMENT.index("table_partial_n0.005")
    assert ev.DEPLOYMENT[i + 1] == "table_partial_n0.005_up"
    plain, with_up = (ev.parse_condition(n) for n in ev.DEPLOYMENT[i:i + 2])
    views, R = ev.condition_views(objects, plain, 3, seed=0)
    views_up, R_up = ev.condition_views(objects, with_up, 3, seed=0)
    assert np.array_equal(R, R_up) and all(np.array_equal(a, b) for a, b in zip(views, views_up))
    up_axis = est.model.cfg.up_axis
    ups = R[:, :, up_axis]  # table_view: the view's gravity up
    kp = ev.view_estimates(est, views, axes=False).keypoints
    kp_up = ev.view_estimates(est, views, ups=ups, axes=False).keypoints
    assert np.abs(kp_up - kp).max() > 0.05  # partial views: the prior changes the answer
    # the true up: the estimated canonical up lands on it (measured: at most 6.5 deg)
    estimates = est.estimate_many([est.prepare(v) for v in views], up=ups)
    assert _angles_deg(estimates, ups, up_axis).max() < 8.0
    # a wrong up (the view's canonical x) is followed too: the prior is used, not ignored
    sideways = R[:, :, (up_axis + 1) % 3]
    fooled = est.estimate_many([est.prepare(v) for v in views], up=sideways)
    assert _angles_deg(fooled, ups, up_axis).min() > 60.0
    assert _angles_deg(fooled, sideways, up_axis).max() < 30.0
    r_plain = ev.run_condition(est, objects, plain, 3, seed=0)
    r_up = ev.run_condition(est, objects, with_up, 3, seed=0)
    assert r_up["points_per_view_mean"] == r_plain["points_per_view_mean"]
    assert r_up["pose_err_mean_deg"] != r_plain["pose_err_mean_deg"]


def test_flip_marking_matches_the_views_own_marks(est, objects):
    """flips_marked_pct of a real condition, recomputed from the per-view answers by hand: the
    pair bookkeeping (object-major views, pairs within an object) is the one pair_metrics uses."""
    cond, n_views = ev.parse_condition("table_partial_n0.005_up"), 3
    views, R = ev.condition_views(objects, cond, n_views, seed=0)
    answers = ev.view_estimates(est, views, ups=R[:, :, est.model.cfg.up_axis])
    # The median confidence as the threshold: some views marked, some not, whatever the model.
    threshold = float(np.median(answers.confidence)) + 1e-9
    r = ev.run_condition(est, objects, cond, n_views, seed=0, confidence_threshold=threshold)
    marked = ev.ambiguous_views(answers, threshold).reshape(len(objects), n_views)
    kp = answers.keypoints.reshape(len(objects), n_views, -1, 3)
    R = R.reshape(len(objects), n_views, 3, 3)
    flips, flips_marked, pairs_marked = 0, 0, 0
    flipped = []  # per pair, in the sweep's order below
    for o in range(len(objects)):
        for a, b in ((0, 1), (0, 2), (1, 2)):
            err = metrics.pose_errors_deg(kp[o, a][None], kp[o, b][None], R[o, a][None],
                                          R[o, b][None])[0]
            either = bool(marked[o, a] or marked[o, b])
            flipped.append(err > 90.0)
            flips += err > 90.0
            flips_marked += err > 90.0 and either
            pairs_marked += either
    assert 0 < flips == r["flips"] and r["flips"] == round(r["flip_rate"] * r["pairs"] / 100)
    assert r["flips_marked_pct"] == pytest.approx(100.0 * flips_marked / flips)
    assert r["pairs_marked_pct"] == pytest.approx(100.0 * pairs_marked / r["pairs"])
    assert 0 <= r["flips_marked_pct"] <= 100
    assert r["marked_pct"] == pytest.approx(100.0 * marked.mean())
    assert 0 < r["marked_pct"] < 100  # this threshold gives a mix: the test sees both sides
    # a marked view marks all its pairs, so pairs are marked at least as often as views
    assert r["pairs_marked_pct"] >= r["marked_pct"] - 1e-9
    assert r["confidence_median"] == pytest.approx(np.median(answers.confidence))
    assert 0 < r["confidence_median"] <= 1
    # the threshold sweep: each entry is the same bookkeeping at its own threshold
    sweep = r["marking_sweep"]
    assert sorted(float(t) for t in sweep) == list(ev.MARKING_SWEEP)
    for th in ev.MARKING_SWEEP:
        m = ev.ambiguous_views(answers, th).reshape(len(objects), n_views)
        either = np.array([bool(m[o, a] or m[o, b]) for o in range(len(objects))
                           for a, b in ((0, 1), (0, 2), (1, 2))])
        assert sweep[f"{th:g}"]["pairs_marked_pct"] == pytest.approx(100.0 * np.mean(either))
        assert sweep[f"{th:g}"]["flips"] == flips
        assert sweep[f"{th:g}"]["flips_marked_pct"] == pytest.approx(
            100.0 * either[flipped].sum() / flips)
    marked_shares = [sweep[f"{th:g}"]["pairs_marked_pct"] for th in ev.MARKING_SWEEP]
    assert marked_shares == sorted(marked_shares)  # a higher threshold marks more


def test_eval_command_writes_numbers_tables_and_pictures(tmp_path):
    out = tmp_path / "eval"
    proc = _sc3k_eval("--split", "test", "--rotations", "2", "--sweeps", "noise,partial,dense",
                      "--out", out, "--pictures", "2", "--quiet", timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "| so3 |" in proc.stdout and "| upright |" in proc.stdout and "flip %" in proc.stdout
    report = json.loads((out / "results.json").read_text())
    res = report["results"]
    assert report["dataset"]["objects"] == 9 and report["degenerate"] is False
    assert report["symmetries"]["objects"] == 9 and report["symmetries"]["turn_y"] >= 6
    assert report["model_sha256"] and report["machine"]["cpu_model"]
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
                      "--up-prior", "--confidence-threshold", "0.6", "--out", out,
                      "--pictures", "0", "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert "warning" not in proc.stderr
    report = json.loads((out / "results.json").read_text())
    res = report["results"]
    assert list(res) == list(ev.DEPLOYMENT) + ["table_partial_n0.01_p800_up"]
    assert "table_partial_n0.005_up" in res and report["confidence_threshold"] == 0.6
    assert ev.CONFIDENCE_THRESHOLD != 0.6  # the flag, not the default, set it
    assert res["table_partial_n0.01_p800_up"]["points_per_view_mean"] <= 800
    for r in res.values():
        assert r["flips_marked_pct"] is None if r["flips"] == 0 else \
            0 <= r["flips_marked_pct"] <= 100
    header = (out / "results.md").read_text().splitlines()[0]
    assert "flips marked %" in header and "marked %" in header and "conf median" in header
    assert (out / "pose_conditions.png").is_file()


def test_collapsed_model_is_flagged_never_perfect(tmp_path, bundled_model_path):
    """Every keypoint the same point (final layer zeroed: uniform softmax -> the centroid):
    ME reads 0, so sc3k-eval must say on stderr and in results.json that it is degenerate."""
    from sc3k_core.config import Config
    from sc3k_core.inference.model_io import load_model, save_model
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
    from sc3k_core.evaluation.cli import main as eval_main
    for args, msg in ((["--rotations", "1"], "--rotations"), (["--sweeps", "magic"], "sweep"),
                      (["--conditions", "table_sideways"], "condition"),
                      (["--conditions", "so3_whole,so3_whole"], "twice"),
                      (["--protocol", "so3", "--noise", "-1"], ">= 0"),
                      (["--protocol", "so3", "--up-prior"], "up prior"),
                      (["--conditions", "so3_whole", "--up-prior"], "--up-prior"),
                      (["--confidence-threshold", "1.5"], "--confidence-threshold"),
                      (["--frame-rescore", "25"], "frame_rescore must be in [0, 24]"),
                      (["--icp-iters", "51"], "--icp-iters must be in [0, 50]"),
                      (["--streams", "--tracking", "magic=1"], "NAME one of"),
                      (["--streams", "--tracking", "noise_deg=lots"], "not a number"),
                      (["--streams", "--tracking", "motion_check=-1"], ">= 0"),
                      (["--data", str(tmp_path), "--source", "keypointnet"], "annotation"),
                      (["--data", str(tmp_path)], "no .pcd, .ply, .npy files")):
        code = eval_main(["--data", str(KEYPOINTNET), "--limit", "2", "--out", str(tmp_path / "o"),
                          "--pictures", "0", "--quiet", *args])
        err = capsys.readouterr().err
        assert code == 2 and msg in err and err.count("\n") == 1 and "Traceback" not in err


def test_fit_trust_writes_a_calibrated_checkpoint_with_its_inference_choices(tmp_path,
                                                                             bathtub_records):
    """--fit-trust on real test clouds: the written checkpoint holds the bundled weights, the
    calibration and the min_pose_confidence printed, the ICP choice it was fitted with, and
    its estimator's pose confidence is the calibration's probability (in [0, 1], not the raw
    frame confidence). With a condition that has the gravity prior, each group also has the
    threshold fitted on those views alone, and an estimator given an up reads it."""
    from sc3k_core.checkpoint import content_meta, load_checkpoint
    from sc3k_core.config import Config
    from sc3k_core.inference.model_io import load_model, save_model
    from sc3k_core.inference.trust import FEATURES, Signals, TrustGate
    # the bundled model as if trained on the first 6 train clouds (train.max_train_samples)
    loaded = load_model(DEFAULT_MODEL)
    meta = content_meta(loaded.meta)
    meta["config"]["train"]["max_train_samples"] = 6
    source = tmp_path / "six.safetensors"
    save_model(source, loaded.model, Config.from_dict(meta["config"]), loaded.reference, meta)
    out = tmp_path / "trusted.safetensors"
    proc = _sc3k_eval("--model", source, "--split", "test", "--rotations", "2", "--conditions",
                      "table_partial_n0.005,so3_partial_n0.005,table_partial_n0.005_up",
                      "--icp-iters", "2", "--fit-trust", out, timeout=600)
    assert proc.returncode == 0, proc.stderr
    tensors, meta = load_checkpoint(out)
    bundled, _ = load_checkpoint(DEFAULT_MODEL)
    assert set(tensors) == set(bundled)
    assert all(torch.equal(tensors[k], bundled[k]) for k in tensors)  # weights unchanged
    # the declaration from the clouds the model trained on (6 of the fixtures' 8 train
    # clouds), every group's calibration
    assert meta["symmetry"]["declared"] == ["y"] and meta["symmetry"]["clouds"] == 6
    gate = TrustGate.from_meta(meta["trust"])
    assert set(gate.calibrations) == {"", "x", "y", "z", "xyz"} and gate.max_risk_pct == 1.0
    assert all(c.model.features == FEATURES and 0.0 <= c.threshold <= 1.0
               for c in gate.calibrations.values())
    assert all(0.0 <= c.threshold_up <= 1.0 for c in gate.calibrations.values())
    y = gate.for_group("y")
    assert (f"min_pose_confidence {y.threshold:g}, {y.threshold_up:g} with a gravity prior"
            in proc.stdout)
    # each threshold is the lowest meeting the risk on its own views: the up prior's line
    # reports the up threshold, the others the one without
    assert "table_partial_n0.005_up: threshold 0: " in proc.stdout
    assert f"; threshold {y.threshold_up:g}: published" in proc.stdout.split(
        "table_partial_n0.005_up:")[1].splitlines()[0]
    assert f"; threshold {y.threshold:g}: published" in proc.stdout.split(
        "so3_partial_n0.005:")[1].splitlines()[0]
    assert meta["trust"]["calibrations"]["y"]["min_pose_confidence_up"] == y.threshold_up
    assert meta["config"]["model"]["icp_iters"] == 2
    est = KeypointEstimator.from_checkpoint(out, device="cpu")
    assert est.model.cfg.icp_iters == 2 and est.symmetric_turns == ("y",)
    assert est.calibrated_threshold == gate.for_group("y").threshold
    est.configure(up=(0.0, 1.0, 0.0))
    assert est.calibrated_threshold == est.threshold_for(up_prior=True) == y.threshold_up
    est.configure(up=None)
    assert est.threshold_for(up_prior=True) == y.threshold_up
    r = est(bathtub_records[0].points)
    calibration = gate.for_group("y").model
    assert r.pose_confidence == pytest.approx(float(calibration.of(Signals.of([r]), "y")[0]))
    assert 0.0 <= r.pose_confidence <= 1.0
    # the strict promise (the node's symmetric_turns: []) reads the empty group's calibration
    est.configure(symmetric_turns=())
    assert est.calibrated_threshold == gate.for_group("").threshold
    strict = est(bathtub_records[0].points)
    assert strict.pose_confidence == pytest.approx(
        float(gate.for_group("").model.of(Signals.of([strict]), "")[0]))


def test_any_viewpoint_partial_views_on_real_clouds_beat_the_principal_axes(
        tmp_path, pca_learned_model_path):
    """A short any-viewpoint evaluation on the 9 real test bathtubs (4 views each, sigma
    0.005, seed 0): the bundled grid_learned model puts more single views within 10 degrees
    (modulo self-symmetry) than the pca_learned checkpoint on the same views, whose principal
    axes a partial view from below or the side moves. Measured with bathtub-v4: 86.1 %
    against 36.1 % (medians 2.5 and 19.9 degrees); the floors leave room for another CPU's
    rounding and for a retrained model."""
    shares = {}
    for name, model in (("grid", None), ("pca", pca_learned_model_path)):
        out = tmp_path / name
        extra = ["--model", model] if model else []
        proc = _sc3k_eval("--split", "test", "--rotations", "4", "--conditions",
                          "so3_partial_n0.005", "--out", out, "--pictures", "0", "--quiet",
                          *extra, timeout=600)
        assert proc.returncode == 0, proc.stderr
        r = json.loads((out / "results.json").read_text())["results"]["so3_partial_n0.005"]
        shares[name] = (r["view_within_10_sym"], r["view_error_median_deg_sym"])
    assert shares["grid"][0] >= 40.0 and shares["grid"][1] <= 12.0, shares
    assert shares["grid"][0] >= shares["pca"][0] + 10.0, shares


def test_tracking_settings_of_the_stream_evaluation_are_the_nodes_unless_changed():
    from sc3k_core.evaluation.cli import tracking_of
    from sc3k_core.evaluation.stream_eval import NODE_TRACKING
    assert tracking_of([]) == NODE_TRACKING
    changed = tracking_of(["motion_check=0", "noise_deg=10", "motion_points=128"])
    assert (changed.motion_check, changed.noise_deg, changed.motion_points) == (0.0, 10.0, 128)
    assert isinstance(changed.motion_points, int) and changed.smoothing == 0.5


def test_frame_offset_finds_the_rotation_between_a_models_frame_and_the_datasets(
        est, bathtub_records):
    """A dataset whose canonical frame is the model's turned by a known Q (every cloud and
    keypoint turned by it): frame_offset finds G = Q (modulo the model's declared turns), and
    the per-view errors read in it match those of the model's own frame."""
    import dataclasses
    from sc3k_core.turns import TURNS, group_indices
    Q = random_rotations(1, rng=np.random.default_rng(5))[0].astype(np.float64)
    turned = [dataclasses.replace(r, points=(r.points @ Q.T).astype(np.float32),
                                  keypoints=r.keypoints @ Q.T) for r in bathtub_records[:4]]
    objects, moved = ev.prepare_objects(bathtub_records[:4]), ev.prepare_objects(turned)
    G, share = ev.frame_offset(est, moved, seed=1)
    group = TURNS[list(group_indices(est.symmetric_turns))]
    assert min(float(rotation_angle_deg(G, Q @ T)) for T in group) < 10.0
    assert share >= 0.5
    own = ev.run_condition(est, objects, ev.parse_condition("so3_whole"), 4, 2)
    read = ev.run_condition(est, moved, ev.parse_condition("so3_whole"), 4, 2, offset=G)
    blind = ev.run_condition(est, moved, ev.parse_condition("so3_whole"), 4, 2)
    key = "view_within_10_promise"
    assert abs(read[key] - own[key]) <= 25.0 and blind[key] < read[key] - 25.0
