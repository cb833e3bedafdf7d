"""Self-relabelling (training/relabel.py) on the real KeypointNet bathtubs: when it is due, what
it does to a pseudo-aligned run's clouds and consensus, and that a resumed run applies the
frames it took again."""
import numpy as np
import pytest
import torch

from conftest import KEYPOINTNET
from sc3k_core.config import load_config, TrainConfig
from sc3k_core.geometry import rotation_angle_deg
from sc3k_core.inference.model_io import load_model
from sc3k_core.training.relabel import due, model_frames, reapply, relabel, RELABEL_FILE
from sc3k_core.training.trainer import init_or_resume, load_data, make_loaders, setup_run, train

pytestmark = pytest.mark.timeout(600)

TINY = [f"data.root={KEYPOINTNET}", "model.num_points=256", "train.batch_size=4",
        "train.max_train_samples=8", "train.max_val_samples=4", "train.threads=1",
        "data.aligned=false"]


def test_relabelling_is_due_past_its_share_of_epochs_or_minutes():
    t = TrainConfig(epochs=10, relabel_at=0.7)
    assert [e for e in range(1, 11) if due(t, e, 0.0)] == [8, 9, 10]
    t.max_minutes = 10.0
    assert due(t, 2, 7 * 60.0) and not due(t, 2, 6.9 * 60.0)
    assert not any(due(TrainConfig(epochs=10), e, 1e9) for e in range(1, 11))  # off: 0
    # a share of too few epochs names none (the untrained network's frames are no labels)
    assert not any(due(TrainConfig(epochs=1, relabel_at=0.5), e, 0.0) for e in range(1, 3))


def test_the_views_turn_into_the_models_own_frames(tmp_path):
    """relabel: every training and val cloud @ the model's frame Q of it, the consensus'
    rotations composed with Q, the datasets fed the new clouds, the best score reset and the
    frames written with the epoch they were taken after; a fresh run removes them again."""
    cfg = load_config(None, TINY + ["train.epochs=4", f"train.out_dir={tmp_path}"])
    run = setup_run(cfg, show_progress=False)
    load_data(run)
    init_or_resume(run, False)
    make_loaders(run)
    before_train, before_val = run.train_clouds.copy(), run.val_clouds.copy()
    before_rot = run.consensus.rotations.copy()
    with torch.no_grad():  # the network's own view of each cloud, before the relabel refits
        seen = run.model.eval()(torch.as_tensor(before_train)).net_points.numpy()
    Q_train = model_frames(run.model, before_train, run.device)
    Q_val = model_frames(run.model, before_val, run.device)
    # an untrained network's frames are far from the consensus': the relabel moves the clouds
    assert np.median(rotation_angle_deg(Q_train)) > 10
    run.best_val = 1.0
    relabel(run, 3)
    # each new cloud is the cloud as the network saw it in its frame (centred, unit radius)
    centred = run.train_clouds - run.train_clouds.mean(1, keepdims=True)
    np.testing.assert_allclose(centred / np.linalg.norm(centred, axis=2).max(1)[:, None, None],
                               seen, atol=1e-4)
    np.testing.assert_allclose(run.val_clouds, np.einsum("vnj,vjk->vnk", before_val, Q_val),
                               atol=1e-5)
    np.testing.assert_allclose(run.consensus.rotations, before_rot @ Q_train, atol=1e-9)
    assert run.train_set.clouds is run.train_clouds and run.val_set.sym is run.val_sym
    assert run.best_val == np.inf
    assert "relabelled by the model's own frames after epoch 2" in run.frame_note
    with np.load(tmp_path / RELABEL_FILE) as f:
        assert int(f["after_epoch"]) == 2
        np.testing.assert_allclose(f["train"], Q_train)
    assert reapply(run, False) is False and not (tmp_path / RELABEL_FILE).exists()  # fresh


def test_a_fresh_run_removes_the_frames_an_earlier_run_took(tmp_path, capsys):
    """A relabel file left in the folder is an earlier run's: a fresh run (cross-fitted,
    so its epoch count is the halves' before its first epoch) removes it and applies none."""
    frames = np.stack([np.eye(3)[[1, 0, 2]] * [1, 1, -1]] * 8)  # not the identity
    np.savez(tmp_path / RELABEL_FILE, after_epoch=np.int64(1), train=frames, val=frames[:4])
    cfg = load_config(None, TINY + ["train.epochs=4", f"train.out_dir={tmp_path}"])
    best = train(cfg, show_progress=True)
    assert "relabel" not in capsys.readouterr().out
    assert not (tmp_path / RELABEL_FILE).exists()
    assert "relabelled" not in load_model(best).meta["data"]["frame"]


def test_a_resumed_run_applies_the_frames_it_took(tmp_path, capsys):
    """A run relabelled after epoch 2 of 4 (cross-fitted halves take epoch 1); its best
    checkpoint is one of the epochs after the relabel; resumed for a fifth epoch it applies
    the saved frames instead of taking new ones, and a resume before the relabel's epoch
    does not apply them."""
    cfg = load_config(None, TINY + ["train.epochs=4", "train.relabel_at=0.5",
                                    "train.low_lr_share=0", f"train.out_dir={tmp_path}"])
    best = train(cfg, show_progress=True)
    out = capsys.readouterr().out
    assert "relabel after epoch 2: the model's own frames of 8 training and 4 val views" in out
    meta = load_model(best).meta
    assert meta["best_epoch"] >= 3 and "relabelled by the model's own frames" in \
        meta["data"]["frame"]
    cfg.train.epochs = 5
    train(cfg, resume=True, show_progress=True)
    out = capsys.readouterr().out
    assert "relabel: the views' own frames taken after epoch 2" in out
    assert "relabel after epoch" not in out
    # the frames taken after epoch 2 do not belong to a run resumed from epoch 1
    run = setup_run(cfg, show_progress=False)
    load_data(run)
    run.start_epoch = 1
    assert reapply(run, True) is False and (tmp_path / RELABEL_FILE).exists()
