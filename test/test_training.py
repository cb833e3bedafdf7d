"""Real (short) trainings on the real KeypointNet fixture: logs, checkpoints, resume, two-process
DDP on gloo, SIGKILL at random moments, and the estimator loading the result."""
import json
import os
import random
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from conftest import KEYPOINTNET, ROOT
from sc3k_core.checkpoint import CheckpointError
from sc3k_core.config import ConfigError, load_config, TrainConfig
from sc3k_core.inference.estimator import KeypointEstimator
from sc3k_core.inference.model_io import load_model
from sc3k_core.training import trainer
from sc3k_core.training.trainer import (finalise, in_low_rate_phase, init_or_resume, load_data,
                                        LOSS_KEYS, make_loaders, save_epoch, setup_run, train,
                                        train_one_epoch, TrainingError, validate)


pytestmark = pytest.mark.timeout(900)

TINY = [f"data.root={KEYPOINTNET}", "model.num_points=256", "train.batch_size=4",
        "train.max_train_samples=8", "train.max_val_samples=4", "train.threads=1"]


def _read_log(folder) -> list[dict]:
    """A run's log.jsonl, one dict per epoch line."""
    return [json.loads(line) for line in (folder / "log.jsonl").read_text().splitlines()]


def _cli(args, **kw):
    code = "import sys; from sc3k_core.training.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code] + args, cwd=ROOT, capture_output=True,
                          text=True, timeout=600, **kw)


def test_train_resume_and_load(tmp_path):
    out = tmp_path / "run"
    cfg = load_config(None, TINY + ["train.epochs=2", f"train.out_dir={out}"])
    best = train(cfg, show_progress=False)
    log = _read_log(out)
    assert [r["epoch"] for r in log] == [1, 2]
    for r in log:
        assert {"total", "sep", "shape", "vol", "ovr", "con", "pose", "frame"} <= set(r["train"])
        assert {"total", "con", "pose", "frame_acc"} <= set(r["val"])
        assert all(np.isfinite(v) for v in r["train"].values())
    model, ref, meta, optim = load_model(out / "last.safetensors")
    assert meta["epoch"] == 2 and optim is not None and len(optim["state"]) > 0
    assert meta["config"]["train"]["epochs"] == 2  # the config travels with the model
    # resume continues with the same optimiser state and epoch counter
    cfg2 = load_config(None, TINY + ["train.epochs=3", f"train.out_dir={out}"])
    train(cfg2, resume=True, show_progress=False)
    log = _read_log(out)
    assert [r["epoch"] for r in log] == [1, 2, 3]
    _, _, meta3, optim3 = load_model(out / "last.safetensors")
    step = lambda o: int(next(iter(o["state"].values()))["step"])  # noqa: E731
    assert step(optim3) == step(optim) + 2  # 8 samples / batch 4: two more steps
    assert optim3["param_groups"][0]["lr"] == cfg.train.lr
    # a resume with another train.lr continues the run at that rate (with the automatic
    # low-rate phase off, which would begin at epoch 4 of 4)
    cfg4 = load_config(None, TINY + ["train.epochs=4", "train.lr=1e-4", "train.low_lr_share=0",
                                     f"train.out_dir={out}"])
    train(cfg4, resume=True, show_progress=False)
    _, _, meta4, optim4 = load_model(out / "last.safetensors")
    assert meta4["epoch"] == 4 and optim4["param_groups"][0]["lr"] == 1e-4
    assert step(optim4) == step(optim3) + 2
    # train.select=last: the best checkpoint is the run's last epoch, finalised
    cfg5 = load_config(None, TINY + ["train.epochs=6", "train.lr=1e-4", "train.select=last",
                                     "train.low_lr_share=0", f"train.out_dir={out}"])
    train(cfg5, resume=True, show_progress=False)
    best5, _, meta5, _ = load_model(out / "best.safetensors")
    last5 = load_model(out / "last.safetensors").model
    assert meta5["epoch"] == meta5["best_epoch"] == 6 and meta5["selection"] == "last_epoch"
    assert not meta5["reference"].startswith("provisional")
    for (name, a), b in zip(best5.state_dict().items(), last5.state_dict().values()):
        assert torch.equal(a, b), name
    # the best checkpoint carries the pose reference and loads in the estimator
    est = KeypointEstimator.from_checkpoint(best, device="cpu")
    cloud = next(iter((KEYPOINTNET / "pcds" / "02808440").glob("*.pcd")))
    from sc3k_core.data.readers import read_cloud_file
    r = est(read_cloud_file(cloud))
    assert r.keypoints.shape == (10, 3) and np.isfinite(r.pose.R).all()
    assert "reference" in est.meta
    # ... and the gate the run fitted at its end: the turns its 8 training bathtubs declare
    # (the turn about up: most are symmetric under it) and every group's trust calibration
    # on its 4 val clouds, so the model's node publishes with a calibrated promise
    assert est.symmetry.turns == ("y",) and est.symmetry.clouds == 8
    assert set(est.gate.calibrations) == {"", "x", "y", "z", "xyz"}
    assert est.calibration is not None and 0.0 <= est.calibrated_threshold <= 1.0
    assert "4 objects x 4 views" in est.gate.fitted_on
    assert 0.0 <= r.pose_confidence <= 1.0


def test_low_rate_phase_ends_the_budget_of_epochs_or_minutes():
    t = TrainConfig(epochs=100)  # the defaults: the last quarter at a tenth of the rate
    assert not in_low_rate_phase(t, 75, 0.0) and in_low_rate_phase(t, 76, 0.0)
    timed = TrainConfig(epochs=100000, max_minutes=60)  # the time budget comes first
    assert not in_low_rate_phase(timed, 50, 44.9 * 60) and in_low_rate_phase(timed, 50, 45 * 60)
    assert not in_low_rate_phase(TrainConfig(epochs=100000), 50, 1e6)  # no time budget
    off = TrainConfig(epochs=100, max_minutes=60, low_lr_share=0.0)
    assert not in_low_rate_phase(off, 100, 3600.0)
    seven = TrainConfig(epochs=10, low_lr_share=0.7)  # 0.7 * 10 is not exactly 7 in floats
    assert [e for e in range(1, 11) if in_low_rate_phase(seven, e, 0.0)] == list(range(4, 11))
    short = TrainConfig(epochs=3)  # a quarter of 3 epochs is no whole epoch: no phase
    assert not any(in_low_rate_phase(short, e, 0.0) for e in (1, 2, 3))
    for bad, message in (("train.low_lr_share=1", "train.low_lr_share must be in [0, 1)"),
                         ("train.low_lr_factor=0", "train.low_lr_factor must be in (0, 1]"),
                         ("train.crossfit_share=0.5",
                          "train.crossfit_share must be in [0, 0.5)")):
        with pytest.raises(ConfigError, match=re.escape(message)):
            load_config(None, [bad])


def test_low_rate_phase_in_a_run_and_after_resume(tmp_path, monkeypatch):
    """Epochs 3-4 of 4 at lr * 0.1; best.safetensors is the phase's best even when an earlier
    epoch scored lower; a resume with a larger epoch budget stays in the phase the run has
    begun, and train.low_lr_share=0 ends it."""
    real_validate = trainer.validate
    scores = iter([1.0, 0.5, 2.0, 3.0])  # epoch 2 is the best before the phase, 3 in it

    def validate_with_scores(run):
        return dict(real_validate(run), sc3k=next(scores))

    monkeypatch.setattr(trainer, "validate", validate_with_scores)
    out = tmp_path / "run"
    cfg = load_config(None, TINY + ["train.epochs=4", "train.low_lr_share=0.5",
                                    f"train.out_dir={out}"])
    train(cfg, show_progress=False)
    monkeypatch.undo()
    log = _read_log(out)
    assert [r["lr"] for r in log] == pytest.approx([1e-3, 1e-3, 1e-4, 1e-4])
    _, _, meta, _ = load_model(out / "best.safetensors")
    assert meta["low_rate_since"] == 3 and meta["best_epoch"] == 3
    _, _, last, optim = load_model(out / "last.safetensors")
    assert optim["param_groups"][0]["lr"] == pytest.approx(1e-4)
    cfg2 = load_config(None, TINY + ["train.epochs=5", "train.low_lr_share=0.1",
                                     f"train.out_dir={out}"])  # by epochs alone: epoch 5 high
    train(cfg2, resume=True, show_progress=False)
    log = _read_log(out)
    assert log[-1]["epoch"] == 5 and log[-1]["lr"] == pytest.approx(1e-4)
    cfg3 = load_config(None, TINY + ["train.epochs=6", "train.low_lr_share=0",
                                     f"train.out_dir={out}"])
    train(cfg3, resume=True, show_progress=False)
    log = _read_log(out)
    assert log[-1]["epoch"] == 6 and log[-1]["lr"] == pytest.approx(1e-3)


def test_resume_restores_the_log_line_a_kill_left_unwritten(tmp_path):
    """A kill between writing an epoch's checkpoint and appending its log line: the resume
    adds that line back from the checkpoint's metadata, so the log has every epoch once."""
    out = tmp_path / "run"
    train(load_config(None, TINY + ["train.epochs=2", f"train.out_dir={out}"]),
          show_progress=False)
    lines = (out / "log.jsonl").read_text().splitlines()
    (out / "log.jsonl").write_text(lines[0] + "\n")  # epoch 2's line lost, its checkpoint kept
    train(load_config(None, TINY + ["train.epochs=3", f"train.out_dir={out}"]), resume=True,
          show_progress=False)
    log = _read_log(out)
    assert [r["epoch"] for r in log] == [1, 2, 3]
    assert log[1] == json.loads(lines[1])  # the restored line is the one that was written


def test_cli_progress_and_one_line_errors(tmp_path):
    out = _cli(["--quiet", "train.epochs=0", f"train.out_dir={tmp_path}"])
    assert out.returncode == 2 and "train.epochs must be >= 1" in out.stderr
    assert "Traceback" not in out.stderr
    out = _cli(["--quiet", "train.select=best", f"train.out_dir={tmp_path}"])
    assert out.returncode == 2 and "train.select must be one of 'val', 'last'" in out.stderr
    out = _cli(["--quiet", "data.viewpoint=camera", f"train.out_dir={tmp_path}"])
    assert out.returncode == 2 and "data.viewpoint must be sensor or none" in out.stderr
    out = _cli(["data.root=/nonexistent", f"train.out_dir={tmp_path}"])
    assert out.returncode == 2 and "annotation file not found" in out.stderr
    out = _cli(["model.arch=resnet"])
    assert out.returncode == 2 and "model.arch" in out.stderr
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text("train:\n  epochs: 1\n  bogus: 3\n")
    out = _cli(["--config", str(cfg_file)])
    assert out.returncode == 2 and "train.bogus" in out.stderr


def test_unaligned_clouds_train_in_a_consensus_frame(tmp_path, capsys):
    """data.aligned=false with the learned frame family: the clouds get a shared frame by
    consensus first (said on stdout, kept in the checkpoint), and the recorded views are
    neither cut again nor drawn as table views. Its turns are cross-fitted: a model on each
    half for a quarter of the epochs (1 of 4), then the first one continues (epochs 2 to 4);
    a run too short to share trains on the consensus frames as found."""
    cfg = load_config(None, TINY + ["data.aligned=false", "train.epochs=4",
                                    f"train.out_dir={tmp_path}"])
    best = train(cfg, show_progress=True)
    out = capsys.readouterr().out
    assert "a shared frame by consensus over 8 training clouds (normals toward the camera" in out
    assert "cross-fit: a model on each half of the 8 training clouds (4 and 4; 1 epochs" in out
    assert "view turns tolerated" not in out  # train.tolerate_view_turns is off by default
    epochs = [json.loads(line)["epoch"] for line in (tmp_path / "log.jsonl").read_text()
              .splitlines()]
    assert epochs == [2, 3, 4] and (tmp_path / "crossfit_b" / "best.safetensors").is_file()
    # KeypointNet's clouds are centred on the origin: no camera's frame, and the trainer says so
    assert "likely not in the sensor's frame (set data.viewpoint=none if so)" in out
    meta = load_model(best).meta
    assert meta["data"]["frame"].startswith("a consensus frame over 8 unaligned training")
    aug = meta["config"]["augment"]
    assert (aug["partial_prob"], aug["table_prob"], aug["up_prior_prob"]) == (0.0, 0.0, 0.0)
    # the val clouds have no pose in the model's frame: the gate is fitted without labels,
    # each view against the model's own pose of the val cloud it was drawn from; the frame's
    # up is not known here, so no view stands on a table
    assert "trust gate without labels: each view of 4 held-out clouds" in out
    est = KeypointEstimator.from_checkpoint(best, device="cpu")
    assert est.calibration is not None and 0.5 <= est.calibrated_threshold < 1.0
    fitted_on = load_model(best).meta["trust"]["fitted_on"]
    assert fitted_on.startswith("label-free (each view against the model's pose of the cloud")
    assert "so3_partial_n0.005" in fitted_on and "table" not in fitted_on
    assert "turns cross-fitted" in meta["data"]["frame"]
    assert meta["symmetry"]["source"].startswith("the consensus views of")
    cfg.train.epochs, cfg.train.out_dir = 1, str(tmp_path / "short")
    train(cfg, show_progress=True)
    assert "train.epochs=1 leaves the halves no epoch" in capsys.readouterr().out
    assert not (tmp_path / "short" / "crossfit_turns.npz").exists()
    # tolerated view turns: measured after the consensus and again against the template the
    # cross-fit rebuilt
    cfg.train.epochs, cfg.train.out_dir = 4, str(tmp_path / "tolerant")
    cfg.train.tolerate_view_turns = True
    train(cfg, show_progress=True)
    assert capsys.readouterr().out.count("view turns tolerated: a turn is left open in the "
                                         "frame losses for x") == 2


def test_views_cut_again_draw_no_gravity_in_a_consensus_frame(tmp_path, capsys):
    """data.recording_views=false keeps augment.partial_prob (views cut again), but the shared
    frame's up is unknown while it trains: table views and the gravity prior are off whatever
    they are set to, and the run says so."""
    cfg = load_config(None, TINY + ["data.aligned=false", "data.recording_views=false",
                                    "augment.partial_prob=0.4", "augment.table_prob=0.3",
                                    "augment.up_prior_prob=0.5", f"train.out_dir={tmp_path}"])
    load_data(setup_run(cfg))
    a = cfg.augment
    assert (a.partial_prob, a.table_prob, a.up_prior_prob) == (0.4, 0.0, 0.0)
    assert ("views cut again (augment.partial_prob 0.4: a part seen from a random direction), "
            "no gravity in the shared frame") in capsys.readouterr().out


def test_two_process_ddp_on_gloo(tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
         "-m", "sc3k_core.training", "--quiet", "train.epochs=4", "train.low_lr_share=0.5",
         "train.max_minutes=600", "train.device=cpu", f"train.out_dir={out}"] + TINY,
        cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    log = _read_log(out)
    assert [r["epoch"] for r in log] == [1, 2, 3, 4]  # rank 0 alone writes
    # the ranks enter the low-rate phase together and stop together (collective decisions)
    assert [r["lr"] for r in log] == pytest.approx([1e-3, 1e-3, 1e-4, 1e-4])
    model, ref, meta, _ = load_model(out / "best.safetensors")
    assert ref.shape == (10, 3)
    KeypointEstimator.from_checkpoint(out / "best.safetensors", device="cpu")


def _checkpoint_version(path) -> tuple | None:
    """Identity of the file now at path (a new inode at every atomic rename), None if absent."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns


def _wait(condition, what: str, timeout: float = 300.0, poll: float = 0.002) -> None:
    """Poll condition() until true; the deadline only guards against a hung run."""
    end = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > end:
            pytest.fail(f"training made no progress within {timeout:.0f} s: {what}")
        time.sleep(poll)


def test_sigkill_at_random_moments_then_resume(tmp_path):
    """Each attempt (a fresh process, resumed from the last one's checkpoint) is killed at a
    moment defined by the run's own progress, never by a wall-clock guess: right after a
    checkpoint was written, mid-epoch (a random share of the epoch time measured in that
    attempt), or while a checkpoint's temporary file exists (mid-write). Whatever the
    host's speed, what is at a checkpoint's path stays complete and loadable, and every resume
    continues from the last complete epoch."""
    out = tmp_path / "crash"
    last = out / "last.safetensors"
    rng = random.Random(1234)
    args = ["--quiet", "train.epochs=400", f"train.out_dir={out}", "train.max_val_samples=2",
            "train.max_train_samples=4"] + TINY[:3] + ["train.threads=1"]
    moments = ["after_write", "mid_epoch", "mid_write", "mid_epoch", "after_write", "mid_write"]
    completed_epochs, killed_mid_write = [], 0
    for attempt, moment in enumerate(moments):
        resume = ["--resume"] if attempt else []
        before = _checkpoint_version(last)
        proc = subprocess.Popen([sys.executable, "-c",
                                 "import sys; from sc3k_core.training.cli import main; "
                                 "sys.exit(main(sys.argv[1:]))"] + resume + args,
                                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # progress first: this attempt writes its own checkpoint (start-up may take seconds)
        _wait(lambda: _checkpoint_version(last) not in (None, before), "first checkpoint")
        first_write = time.monotonic()
        if moment == "mid_epoch":
            seen = _checkpoint_version(last)
            _wait(lambda: _checkpoint_version(last) != seen, "second checkpoint")
            epoch_s = time.monotonic() - first_write  # this attempt's own epoch time
            time.sleep(rng.uniform(0.1, 0.9) * epoch_s)
        elif moment == "mid_write":
            try:
                _wait(lambda: any(out.glob(".*.tmp")), "a checkpoint being written", 60.0,
                      poll=0.0005)
                killed_mid_write += 1
            except pytest.fail.Exception:
                pass  # never caught in the act within a minute: killed after a write instead
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        # what is where a checkpoint is expected is always complete and loadable
        for name in ("last.safetensors", "best.safetensors"):
            if (out / name).exists():
                try:
                    _, _, meta, _ = load_model(out / name)
                except CheckpointError as exc:
                    pytest.fail(f"attempt {attempt} ({moment}): {name} unreadable after "
                                f"SIGKILL: {exc}")
        _, _, meta, _ = load_model(last)
        completed_epochs.append(meta["epoch"])
    # every attempt wrote at least one epoch, and each resume continued where the last
    # complete checkpoint left off
    assert completed_epochs == sorted(set(completed_epochs)), completed_epochs
    assert killed_mid_write >= 1, "no attempt was killed during a checkpoint write"
    final = _cli(["--resume"] + args[:1] + [f"train.epochs={completed_epochs[-1] + 1}"]
                 + args[2:])
    assert final.returncode == 0, final.stderr
    assert not list(out.glob(".*.tmp"))
    log = _read_log(out)
    assert log[-1]["epoch"] == completed_epochs[-1] + 1
    assert [r["epoch"] for r in log] == list(range(1, completed_epochs[-1] + 2))


def test_non_finite_steps_are_skipped_and_a_run_that_keeps_them_stops(tmp_path):
    # infinite augmentation noise makes every input non-finite
    cfg = load_config(None, TINY + ["augment.noise_sigma=.inf", "train.max_bad_steps=3",
                                    "train.epochs=3", f"train.out_dir={tmp_path}"])
    with pytest.raises(TrainingError, match="3 consecutive training steps had non-finite"):
        train(cfg, show_progress=False)
    if (tmp_path / "last.safetensors").exists():  # what was saved holds finite weights
        load_model(tmp_path / "last.safetensors")


def test_occasional_non_finite_steps_are_counted_in_the_log(tmp_path):
    # noise on half the views: inf sigma with probability 0.5 -> some steps skipped, some not
    cfg = load_config(None, TINY + ["augment.noise_sigma=.inf", "augment.noise_prob=0.12",
                                    "train.epochs=2", "train.max_train_samples=8",
                                    "train.batch_size=1", "train.max_bad_steps=50",
                                    f"train.out_dir={tmp_path}"])
    train(cfg, show_progress=False)
    log = _read_log(tmp_path)
    assert sum(r["skipped_steps"] for r in log) > 0
    _, _, meta, _ = load_model(tmp_path / "last.safetensors")  # weights stayed finite


def test_training_steps_one_by_one(tmp_path, capsys):
    cfg = load_config(None, TINY + ["train.epochs=1", f"train.out_dir={tmp_path}"])
    run = setup_run(cfg, show_progress=True)
    load_data(run)
    assert capsys.readouterr().out == (
        "data: 8 train clouds, 4 val clouds (keypointnet bathtub, splits train/val, "
        "train.max_train_samples=8, train.max_val_samples=4)\n")
    assert run.train_clouds.shape == (8, 256, 3) and run.val_clouds.shape == (4, 256, 3)
    init_or_resume(run, resume=False)
    # pca_learned's template was fitted: every point of it is a training-cloud point
    union = torch.from_numpy(run.train_clouds.reshape(-1, 3))
    assert (run.model.canonicalizer.template[:, None] == union[None]).all(2).any(1).all()
    make_loaders(run)
    result = train_one_epoch(run, 1)
    assert result.skipped == 0 and set(LOSS_KEYS) | {"frame"} <= set(result.terms)
    val = validate(run)
    assert validate(run) == val  # the same validation pairs every time
    w = cfg.loss  # the selection score leaves out every frame term
    assert val["sc3k"] == pytest.approx(val["total"] - w.w_frame * val["frame"] -
                                        w.w_frame_residual * val["frame_res"] -
                                        w.w_turn * val["turn"])
    assert save_epoch(run, 1, result, val, elapsed=1.0)  # the first epoch always improves
    model, ref, meta, _ = load_model(run.best_path)
    assert meta["best_epoch"] == 1 and meta["data"]["summary"] == run.data_summary
    # per-epoch checkpoints: a provisional reference, the keypoints on the first cloud
    assert meta["reference"].startswith("provisional")
    with torch.inference_mode():
        first = model(torch.from_numpy(run.train_clouds[:1])).keypoints[0].numpy()
        mean = model(torch.from_numpy(run.train_clouds)).keypoints.mean(0).numpy()
    np.testing.assert_allclose(ref, first, atol=1e-6)
    # finalise: the mean keypoints over the training clouds, weights unchanged
    assert finalise(run) == run.best_path
    final, ref, meta, _ = load_model(run.best_path)
    assert meta["reference"] == "mean keypoints over 8 canonical training clouds"
    np.testing.assert_allclose(ref, mean, atol=1e-6)
    for (name, a), b in zip(model.state_dict().items(), final.state_dict().values()):
        assert torch.equal(a, b), name


def test_data_summary_says_how_folder_data_was_split(tmp_path, bathtub_records, capsys):
    folder = tmp_path / "clouds"
    folder.mkdir()
    for i, rec in enumerate(bathtub_records[:5]):
        np.save(folder / f"c{i}.npy", rec.points)
    cfg = load_config(None, ["data.source=folder", f"data.root={folder}", "data.val_fraction=0.2",
                             "model.num_points=256", f"train.out_dir={tmp_path / 'run'}"])
    run = setup_run(cfg, show_progress=False)
    load_data(run)
    assert capsys.readouterr().out == ""  # quiet: the summary goes to the metadata only
    assert run.data_summary == (f"data: 4 train clouds, 1 val clouds (folder {folder}: the "
                                "first 1 of 5 held out, data.val_fraction=0.2)")
    assert {r.name for r in run.train_recs}.isdisjoint(r.name for r in run.val_recs)


def test_rotation_pairs_with_table_views_and_symmetry_masks(bathtub_records):
    """augment.table_prob: a view drawn by the table protocol carries its own rotation (view ~
    cloud @ R.T, the object upright under a camera 15-75 degrees above the horizon); with
    table_prob 0 no view is a table view and none draws a random number for it (the pairs are
    those of the recipe without the option). Each item carries its cloud's self-symmetry
    mask (grid_learned's training terms read it)."""
    from scipy.spatial import cKDTree

    from sc3k_core.config import Config
    from sc3k_core.data.readers import prepare_clouds
    from sc3k_core.symmetry import symmetry_masks
    from sc3k_core.training.trainer import RotationPairs
    clouds = prepare_clouds(bathtub_records[:2], 2048, 0)
    sym = symmetry_masks(clouds, 0)
    cfg = Config()
    cfg.augment.table_prob, cfg.augment.noise_prob = 1.0, 0.0
    va, vb, Ra, Rb, _, _, s = RotationPairs(clouds, cfg, 0, sym=sym)[1]
    assert torch.equal(s, torch.as_tensor(sym[1], dtype=torch.float32))
    for view, R in ((va, Ra), (vb, Rb)):
        R = R.double().numpy()
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert cKDTree(clouds[1] @ R.T).query(view.numpy())[0].max() < 1e-4
        up = R[:, cfg.model.up_axis]  # the canonical up in the view frame, as _train_step reads it
        assert np.sin(np.radians(15)) - 1e-6 <= -up[2] <= np.sin(np.radians(75)) + 1e-6
    assert not np.allclose(Ra.numpy(), Rb.numpy())  # each view its own camera and yaw
    # table_prob 0 draws nothing: a tiny non-zero share, never a table view, still draws and
    # so shifts every later random number; 0 keeps the stream of the recipe without it
    off, tiny = Config(), Config()
    off.augment.table_prob, tiny.augment.table_prob = 0.0, 1e-12
    views_off, views_tiny = RotationPairs(clouds, off, 0)[0], RotationPairs(clouds, tiny, 0)[0]
    assert not torch.equal(views_off[0], views_tiny[0])
