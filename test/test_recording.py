"""Your own objects, end to end on a real recording: the generator writes a real rosbag2
(mcap) as a robot records it; sc3k-train trains from the bag through the real bag reader with
no alignment given (the clouds get a consensus frame); the model's frame is consistent between
two views of one object; and sc3k-eval's label-free check runs on the recording and says what
it cannot measure. The fixture: test/fixtures/recording (made by the generator from the real
KeypointNet bathtubs of test/fixtures/keypointnet)."""
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import FIXTURES, KEYPOINTNET, ROOT
from sc3k_core.data.readers import read_bag, read_keypointnet, source_of
from sc3k_core.data.recording import read_truth, record_views, write_bag
from sc3k_core.geometry import rotation_angle_deg
from sc3k_core.preprocess import normalization_of

pytestmark = pytest.mark.timeout(900)
BAG = FIXTURES / "recording" / "bathtubs"
TOPIC = "/segmentation/object_cloud"


def test_the_generator_writes_a_bag_a_robot_would_record(tmp_path):
    """Partial views in random camera frames at metric scale, one PointCloud2 topic in an
    mcap bag; each cloud is its object turned by the recorded truth, scaled and moved."""
    recs = read_keypointnet(KEYPOINTNET, "bathtub", "val")
    clouds = [(r.name, normalization_of(r.points).apply(r.points)) for r in recs]
    views = record_views(clouds, np.random.default_rng(3), views_per_object=2, track=3)
    bag = write_bag(tmp_path / "rec", views, TOPIC)
    assert (bag / "rec.mcap").is_file() and source_of(bag) == "bag"
    back = read_bag(bag, TOPIC)
    assert len(back) == len(views) == len(recs) * 2 * 3
    truth = read_truth(bag)
    by_name = dict(clouds)
    for rec, v, t in zip(back, views, truth):
        np.testing.assert_allclose(rec.points, v.points)
        canonical = (rec.points - t["offset"]) @ t["rotation"] / t["radius"]
        # on the object's surface (noise 0.005 radii), and partial: under its whole cloud
        from scipy.spatial import cKDTree
        d, _ = cKDTree(by_name[t["source"]]).query(canonical)
        assert np.median(d) < 0.03 and len(rec.points) <= 1500
        assert 0.15 <= t["radius"] <= 0.5 and 1.0 < np.linalg.norm(t["offset"]) < 3.5
    # a track's frames share their camera and turn 2 degrees a frame about the object's up
    a, b = truth[0], truth[1]
    assert a["track"] == b["track"]
    step = a["rotation"].T @ b["rotation"]
    assert rotation_angle_deg(step) == pytest.approx(2.0, abs=1e-6)


def _train(out, *extra):
    args = ["--quiet", "data.source=bag", f"data.root={BAG}", f"data.bag_topic={TOPIC}",
            "model.num_points=256", "train.batch_size=8", "train.threads=1",
            f"train.out_dir={out}", *extra]
    code = "import sys; from sc3k_core.training.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code] + args, cwd=ROOT, capture_output=True,
                          text=True, timeout=800)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec_run")
    proc = _train(out, "train.epochs=30")
    assert proc.returncode == 0, proc.stderr
    return out / "best.safetensors"


def _relative_errors(est, truth, views) -> np.ndarray:
    """For each object seen by two cameras: the angle between the model's relative rotation
    of the two views and the true one, modulo the turns the model declares (degrees). A view
    turned by R gets the pose R G T, G the model's frame, T a declared turn; the relative
    pose Pb T Pa^T is then the true Rb Ra^T for T = Tb Ta."""
    from sc3k_core.turns import TURNS, group_indices
    group = TURNS[list(group_indices(est.symmetric_turns))]
    by_object: dict = {}
    for k, t in enumerate(truth):
        by_object.setdefault(t["source"], {}).setdefault(t["track"], k)
    errors = []
    for tracks in by_object.values():
        if len(tracks) < 2:
            continue
        a, b = list(tracks.values())[:2]
        Pa = est.poses.object_pose(est(views[a].points)).R
        Pb = est.poses.object_pose(est(views[b].points)).R
        true = truth[b]["rotation"] @ truth[a]["rotation"].T
        errors.append(min(float(rotation_angle_deg(Pb @ T @ Pa.T, true)) for T in group))
    return np.array(errors)


def test_a_model_trained_from_the_bag_keeps_one_frame_across_views(trained):
    """Trained from the bag alone (no alignment, no labels): its checkpoint says its frame
    is a consensus over the unaligned clouds, its turns cross-fitted, and which turns its
    promise is modulo (a few epochs on 12 objects do not settle which way round a tub lies:
    its halves' models disagree on it, so it says so), and the relative pose it gives two
    views of one object from two cameras is the true one modulo those turns far more often
    than chance: at least two thirds of the objects within 45 degrees, where
    a frame that knew nothing would put under a third (the share of SO(3) within 45 degrees
    of a rotation is (t - sin t) / pi = 7.4 %, of any of four turns of it under 4 x 7.4 %)."""
    from sc3k_core.inference.estimator import KeypointEstimator
    est = KeypointEstimator.from_checkpoint(trained, device="cpu")
    assert est.meta["data"]["frame"].startswith("a consensus frame over")
    assert est.meta["data"]["source"] == "bag"
    assert est.meta["symmetry"]["source"].startswith("the consensus views of")
    # the turns came from models trained on each half of the recording: one chosen for
    # every training view, kept beside the checkpoint
    assert "turns cross-fitted" in est.meta["data"]["frame"]
    with np.load(trained.parent / "crossfit_turns.npz") as f:
        assert len(f["train"]) == 43 and len(f["val"]) == 5 and f["rotations"].shape == \
            (43, 3, 3)
        said = ", ".join(f"{a} {100 * d:.1f} %" for a, d in zip("xyz", f["disagreement"]))
    # the declaration says what the halves' models chose differently, as saved
    assert f"the cross-fitted halves' models chose differently by {said} of the val" in \
        est.meta["symmetry"]["source"]
    truth, views = read_truth(BAG), read_bag(BAG, TOPIC)
    errors = _relative_errors(est, truth, views)
    assert len(errors) == 12
    assert np.mean(errors <= 45.0) >= 2 / 3, np.round(errors, 1)


def test_the_model_reads_its_up_from_the_recording_and_the_truth_agrees(trained):
    """A frame learned from a recording has an up of its own: the run reads it from where the
    cameras were (they look down on a table's parts) and writes it as model.up_axis /
    up_sign. Against the generator's truth, most table views' true up lies within 30 degrees
    of that signed axis in the model's frame (the other sign: the tub read upside down)."""
    import torch
    from sc3k_core.data.readers import prepare_clouds
    from sc3k_core.inference.model_io import load_model
    loaded = load_model(trained)
    cfg = loaded.model.cfg
    assert loaded.meta["canonical_up"].startswith("canonical up: ")
    assert cfg.up_sign in (1, -1), loaded.meta["canonical_up"]
    assert f"canonical up: {'+' if cfg.up_sign > 0 else '-'}{'xyz'[cfg.up_axis]} " in \
        loaded.meta["canonical_up"]
    truth, views = read_truth(BAG), read_bag(BAG, TOPIC)
    clouds = prepare_clouds(views, cfg.num_points, 0)
    with torch.inference_mode():
        Q = loaded.model(torch.as_tensor(clouds)).rotation.double().numpy()
    # the true up in the sensor's frame is R e_y (KeypointNet's up); in the model's: @ Q
    up = np.einsum("vj,vjk->vk", np.stack([t["rotation"][:, 1] for t in truth]), Q)
    table = np.array([t["kind"] == "table" for t in truth])
    along = cfg.up_sign * up[table, cfg.up_axis]
    assert np.mean(along >= np.cos(np.radians(30))) > 0.5, np.round(along, 2)


def test_the_frames_the_run_trained_on_are_measured_against_the_bags_truth(trained):
    """python -m sc3k_core.training.frame_truth --run on the trained run: its 43 training
    views (the 5 held out first skipped), in the consensus' frame and after the cross-fit's
    turns, each against the bag's truth.json: the table views placed right modulo every turn
    more often than chance (under 1 % of SO(3) lies within 10 degrees of one of four
    rotations); the held-out count is the run's, and a run that does not fit the bag is
    refused."""
    code = ("import sys; from sc3k_core.training.frame_truth import main; "
            "sys.exit(main(sys.argv[1:]))")
    proc = subprocess.run([sys.executable, "-c", code, "--bag", str(BAG), "--run",
                           str(trained.parent)], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert [ln.split(": ")[0] for ln in lines] == [
        f"{trained.parent} consensus", f"{trained.parent} after the cross-fit's turns"]
    for ln in lines:
        assert "all (43) " in ln, ln
        table = ln.split("table (")[1].split(") ")[1]
        assert float(table.split(" / ")[2]) >= 25.0, ln
    # the training views are the bag's after the run's held-out 5 (data.val_fraction 0.1),
    # and the consensus' frames are the turned ones turned back
    from sc3k_core.training.frame_truth import run_frames
    from sc3k_core.turns import TURNS
    first, consensus, turned = run_frames(trained.parent, 48)
    assert first == 5 and consensus.shape == turned.shape == (43, 3, 3)
    with np.load(trained.parent / "crossfit_turns.npz") as f:
        np.testing.assert_allclose(consensus @ TURNS[f["train"]], turned, atol=1e-6)
    with pytest.raises(ValueError, match="the bag has 60"):
        run_frames(trained.parent, 60)


def test_a_resumed_run_applies_the_turns_it_chose(trained, tmp_path):
    """--resume of a cross-fitted run trains no halves again: it applies the saved turns,
    even with train.crossfit_share=0 now, and declares as the run did."""
    import shutil
    out = tmp_path / "run"
    shutil.copytree(trained.parent, out)
    half = out / "crossfit_a" / "last.safetensors"
    before = half.stat().st_mtime_ns
    # a turns file without the halves' disagreement: it is measured again from their
    # checkpoints, to the same declaration
    saved = dict(np.load(out / "crossfit_turns.npz"))
    np.savez(out / "crossfit_turns.npz", **{k: v for k, v in saved.items()
                                            if k != "disagreement"})
    proc = _train(out, "train.epochs=31", "train.crossfit_share=0", "--resume")
    assert proc.returncode == 0, proc.stderr
    assert half.stat().st_mtime_ns == before  # no half trained again
    from sc3k_core.inference.model_io import load_model
    frame = load_model(out / "last.safetensors").meta["data"]["frame"]
    assert frame == load_model(trained).meta["data"]["frame"]
    assert "turns cross-fitted" in frame
    np.testing.assert_allclose(np.load(out / "crossfit_turns.npz")["disagreement"],
                               saved["disagreement"])
    assert load_model(out / "best.safetensors").meta["symmetry"] == \
        load_model(trained).meta["symmetry"]
    # a resume that trains no epoch only finalises: its command is kept with the others
    proc = _train(out, "train.epochs=31", "--resume")
    assert proc.returncode == 0, proc.stderr
    commands = load_model(out / "best.safetensors").meta["commands"]
    assert len(commands) == 3 and "train.crossfit_share=0" in commands[1], commands
    assert json.loads((out / "log.jsonl").read_text().splitlines()[-1])["epoch"] == 31


def test_the_label_free_check_runs_on_the_recording_and_says_what_it_cannot_measure(
        trained, tmp_path):
    code = "import sys; from sc3k_core.evaluation.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.run([sys.executable, "-c", code, "--model", str(trained), "--data",
                           str(BAG), "--data-topic", TOPIC, "--split", "all", "--rotations",
                           "2", "--streams", "--out", str(tmp_path), "--quiet"], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / "results.json").read_text())
    assert report["label_free"] and report["dataset"]["clouds"] == 48
    whole = report["results"]["so3_whole"]
    # the recorded clouds turned at random: the keypoints follow (the learned frame is
    # chosen from a grid about the cloud's principal frame, so nearly equivariant on a given
    # point set) and stay on the clouds
    assert whole["me_mean"] < 0.1 and whole["within_10_sym"] > 80
    assert whole["inclusivity_0.1"] > 80
    assert not any(k.startswith(("view_", "trust_", "das_")) for k in whole)
    assert report["stream"]["answered"] == 48
    assert "das" in report["not_measured"]
    assert "Not measured" in proc.stdout and "needs annotated keypoints" in proc.stdout
    # what the model read of its frame's up, as the checkpoint says it
    from sc3k_core.inference.model_io import load_model
    said = load_model(trained).meta["canonical_up"]
    assert report["canonical_up"] == said and f"The model's frame: {said}." in proc.stdout
    # what a published pose promises: modulo the declaration, with up_axis its turn about up
    from sc3k_core.evaluation.report import promise_line
    from sc3k_core.turns import upright_turns
    cfg = load_model(trained).model.cfg
    declared = report["promise"]["turns"]
    assert report["promise"]["turns_up"] == list(
        upright_turns(declared, cfg.up_axis) if cfg.up_sign else declared)
    assert f"A published pose promises: {promise_line(declared, report['promise']['turns_up'])}." \
        in proc.stdout


def test_the_run_fits_its_gate_without_labels_and_sc3k_eval_fits_the_same(trained, tmp_path):
    """No recorded cloud has a pose in the model's frame: the run's gate is fitted on views
    of the held-out clouds scored against the model's own pose of each, and sc3k-eval
    --fit-trust on the bag fits the same gate (the same held-out part, views and seed)."""
    from sc3k_core.checkpoint import load_checkpoint
    from sc3k_core.inference.estimator import KeypointEstimator
    meta = load_checkpoint(trained)[1]
    gate = meta["trust"]
    assert gate["fitted_on"].startswith("label-free (each view against the model's pose")
    # the frame's up was read from the cameras, so the placed clouds stand on a table too
    est = KeypointEstimator.from_checkpoint(trained, device="cpu")
    assert est.model.knows_up and "table_partial_n0.005_up" in gate["fitted_on"]
    assert est.calibration is not None
    assert 0.5 <= est.threshold_for(up_prior=True) <= est.threshold_for(up_prior=False) < 1.0
    out = tmp_path / "gated.safetensors"
    code = "import sys; from sc3k_core.evaluation.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.run([sys.executable, "-c", code, "--model", str(trained), "--data",
                           str(BAG), "--data-topic", TOPIC, "--fit-trust", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "trust gate without labels: each view of 5 held-out clouds" in proc.stdout
    # whole views of a placed cloud keep its pose: none is off at any threshold
    assert "so3_whole: threshold 0: published 100.0 %, risk 0.00 %" in proc.stdout
    again = load_checkpoint(out)[1]
    assert again["symmetry"] == meta["symmetry"]  # the run's declaration, not declared anew

    def fitted(calibrations):  # what the node reads: weights and thresholds, not the note
        return {k: {f: v for f, v in c.items() if f != "fitted_on"}
                for k, c in calibrations.items()}
    assert fitted(again["trust"]["calibrations"]) == fitted(gate["calibrations"])


def test_an_aligned_model_gets_a_gate_without_labels_on_a_recording(bundled_model_path,
                                                                    tmp_path):
    """A recording is never aligned: the bundled (aligned) model's gate fitted on the bag is
    the label-free one, and its declaration is the checkpoint's, not one read from clouds
    in their camera frames."""
    from sc3k_core.checkpoint import load_checkpoint
    out = tmp_path / "gated.safetensors"
    code = "import sys; from sc3k_core.evaluation.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.run([sys.executable, "-c", code, "--data", str(BAG), "--data-topic",
                           TOPIC, "--fit-trust", str(out)], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "trust gate without labels: each view of 5 held-out clouds" in proc.stdout
    meta = load_checkpoint(out)[1]
    assert meta["trust"]["fitted_on"].startswith("label-free")
    assert meta["symmetry"] == load_checkpoint(bundled_model_path)[1]["symmetry"]
