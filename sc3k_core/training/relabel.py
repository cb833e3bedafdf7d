"""Self-relabelling: the training views' frames replaced by the model's own, once, mid-run.

A pseudo-aligned run (trainer.pseudo_align, then crossfit.py) trains on the consensus'
frames, which are imprecise as well as turned: on the generated bathtub recording only about
three in five training views lie within 10 degrees of their truth modulo the object's own
symmetry. A network trained on them averages over many views, and its own frames for the
same training views are better than the labels it learned from (docs/RESULTS.md, "Your own
objects"). So, with train.relabel_at > 0, once that share of the run's budget is spent the
model's canonical frame Q of every training and val view (net_points = view @ Q) becomes the
view's frame: the clouds are turned by Q, the consensus template is rebuilt from them, the
symmetry masks are measured again and the best score starts afresh (val clouds in a new frame
give a val loss no longer comparable). Training then continues on the relabelled views.

The frames are kept in the run's folder (RELABEL_FILE) with the epoch after which they were
taken, so a resumed run past that epoch applies them again instead of asking a model that
has since learned from them.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

RELABEL_FILE = "relabel_frames.npz"


def due(t, epoch: int, elapsed: float) -> bool:
    """Whether epoch (1-based), starting `elapsed` seconds into this invocation, is the first
    one that trains on relabelled views: past train.relabel_at of train.epochs or of
    train.max_minutes (whichever the run reaches first, as the low-rate phase)."""
    if t.relabel_at <= 0:
        return False
    before = math.floor(t.relabel_at * t.epochs + 1e-9)  # 0: the epochs give no share
    by_epochs = before > 0 and epoch > before
    by_time = t.max_minutes > 0 and elapsed >= t.relabel_at * 60.0 * t.max_minutes
    return by_epochs or by_time


@torch.no_grad()
def model_frames(model, clouds: np.ndarray, device, batch: int = 32) -> np.ndarray:
    """(V, 3, 3) float64 rotations: the model's canonical frame Q of each cloud (V, N, 3)
    (its net_points are the normalised cloud @ Q), nearest rotations of the float32 output;
    the identity where the output is not finite."""
    from msg_tools.rotation import nearest_rotations
    model.eval()
    out = []
    for i in range(0, len(clouds), batch):
        x = torch.as_tensor(np.asarray(clouds[i:i + batch], np.float32), device=device)
        out.append(model(x).rotation.double().cpu().numpy())
    Q = np.concatenate(out) if out else np.zeros((0, 3, 3))
    bad = ~np.isfinite(Q).all((1, 2))
    Q[bad] = np.eye(3)
    return nearest_rotations(Q) if len(Q) else Q


def relabel(run, epoch: int) -> None:
    """Before `epoch`: the run's training and val views turned into the model's own frames
    (module doc); rank 0 writes them to RELABEL_FILE. Under torchrun every rank takes rank
    0's frames (two devices need not agree to the bit, and the template rebuilt from the
    frames would differ)."""
    train_frames = _from_rank0(run, model_frames(run.model, run.train_clouds, run.device))
    val_frames = _from_rank0(run, model_frames(run.model, run.val_clouds, run.device))
    if run.rank == 0:
        _save(run.out_dir / RELABEL_FILE, epoch - 1, train_frames, val_frames)
    _apply(run, train_frames, val_frames, epoch - 1)


def _from_rank0(run, frames: np.ndarray) -> np.ndarray:
    """frames as rank 0 has them (one process: as given)."""
    if not run.distributed:
        return frames
    import torch.distributed as dist
    shared = torch.as_tensor(frames, dtype=torch.float64, device=run.device)
    dist.broadcast(shared, 0)
    return shared.cpu().numpy()


def reapply(run, resumed: bool) -> bool:
    """In a resumed run (resumed: the run started from a checkpoint, before the cross-fit
    set its epoch): the frames an earlier invocation took (RELABEL_FILE), applied again when
    the run resumes after the epoch they were taken at -> whether it did. A fresh run removes
    a file an earlier run left."""
    path = run.out_dir / RELABEL_FILE
    if not resumed:
        if run.rank == 0:
            path.unlink(missing_ok=True)
        return False
    if not path.is_file():
        return False
    with np.load(path) as f:
        after, train_frames, val_frames = int(f["after_epoch"]), f["train"], f["val"]
    if run.start_epoch < after:
        return False
    run.say(f"relabel: the views' own frames taken after epoch {after} ({path})")
    # resumed from that very epoch, the checkpoint's template and best score predate them
    _apply(run, train_frames, val_frames, after, fresh=run.start_epoch == after,
           source=f"{path} holds the frames")
    return True


def _apply(run, train_frames: np.ndarray, val_frames: np.ndarray, after: int,
           fresh: bool = True, source: str = "the model's frames") -> None:
    """Turn the clouds by the frames (V, 3, 3) (trainer.reframe_views; source: what holds
    them, for its error on frames of other data) and feed them to the datasets; a fresh
    relabel also refits the canonicaliser's template and starts the best score afresh."""
    from sc3k_core.geometry import rotation_angle_deg
    from sc3k_core.training.trainer import reframe_views
    moved = rotation_angle_deg(train_frames)
    reframe_views(run, train_frames, val_frames, source)
    run.frame_note += (f"; relabelled by the model's own frames after epoch {after} "
                       f"(median change {np.median(moved):.1f} deg)")
    if run.train_set is not None:
        run.train_set.clouds, run.train_set.sym = run.train_clouds, run.train_sym
        run.val_set.clouds, run.val_set.sym = run.val_clouds, run.val_sym
    if fresh:
        run.model.canonicalizer.fit(run.train_clouds, run.cfg, True)
        run.best_val = math.inf
        run.say(f"relabel after epoch {after}: the model's own frames of "
                f"{len(train_frames)} training and {len(val_frames)} val views (median change "
                f"{np.median(moved):.1f} deg, over 90 deg for "
                f"{100 * np.mean(moved > 90):.1f} %); the best score starts afresh")


def _save(path: Path, after: int, train: np.ndarray, val: np.ndarray) -> None:
    """The frames and the epoch after which they were taken, written atomically."""
    from sc3k_core.checkpoint import atomic_write_npz
    atomic_write_npz(path, after_epoch=np.int64(after), train=train, val=val)
