"""Cross-fitted halves: which 180-degree turn of its consensus frame each recorded view is in,
and how often the model family turns a view it did not see.

The consensus (consensus.py) aligns each view to a category template by shape alone. Where
the shape is nearly the same under a 180-degree turn (a tub's front and back; its inside seen
from above and its outside seen from below), many views enter the frame turned: on the
generated bathtub recording two fifths of them. A network trained on those frames learns one
frame that generalises to whole views of new objects, but keeps the turned labels of its
training views. The hypothesis here: a model that has not seen a view chooses its turn by
what it learned from the others.

So the recording is cut in two halves in message order (a robot records one part after
another, so the halves share few parts; the val split is the first messages, so at most the
part recorded across that boundary is in both). A model trained on each half for
train.crossfit_share of the run's budget chooses, for each view of the other half and of
the val split, which of the four (the identity or a 180-degree turn about x, y or z) its
pose is nearest to. The two models' frames can differ by a turn: the one they differ by on
most val views (which neither saw) puts both into the first model's frame, and the share of
the val views on which they still choose differently, per turn, is kept: a turn they
disagree on for at least CONFUSED_LEVEL of them is one the model cannot yet tell apart on
this much data, and is declared with the shape's own (declaration_with_halves). Every cloud
is turned by its chosen turn, the template is rebuilt from the turned clouds and the turns
are declared again against it (consensus.view_turn_masks), and training continues the first
model on all the clouds, within the same budget (its log starts at the halves' epoch count
plus one). The turns are kept in the run's folder (TURNS_FILE), so a resumed run applies
them again, under torchrun too (where no halves are trained).

Measured on the generated bathtub recording, the hypothesis failed: the halves repeat the
consensus' turn choice on views they never saw (a consensus label is a function of the
view), so the frames are hardly more consistent; the halves' disagreement is what the
declaration uses.
What it measures on a generated recording is in docs/RESULTS.md ("Your own objects").
"""
from __future__ import annotations

import copy
import math
from pathlib import Path
import time

import numpy as np

from sc3k_core.turns import TURNS

TURNS_FILE = "crossfit_turns.npz"
# A turn the two halves' models choose differently on at least this share of the val views
# (which neither saw) is one the model cannot yet tell apart at this amount of data: it is
# declared with the shape's own (declaration_with_halves), so the promise does not hide it
CONFUSED_LEVEL = 0.05
MIN_HALF = 2  # training clouds each half needs at the least


def fold_budget(cfg) -> tuple[int, float]:
    """(epochs, minutes) each half's model trains: train.crossfit_share of the run's (whole
    epochs, rounded down: 0 when the run is too short to share)."""
    t = cfg.train
    return math.floor(t.crossfit_share * t.epochs + 1e-9), t.crossfit_share * t.max_minutes


def halves(count: int) -> tuple[np.ndarray, np.ndarray]:
    """The two halves of `count` views in message order: indices (A,), (B,)."""
    cut = count // 2
    return np.arange(cut), np.arange(cut, count)


def nearest_turns(poses: np.ndarray, group: tuple = (0, 1, 2, 3)) -> np.ndarray:
    """(V,) for poses (V, 3, 3): the index into TURNS of the group member (indices into
    TURNS; default all four) each pose is nearest to by rotation angle. A turn is its own
    inverse, so the pose's direction of composition does not matter."""
    members = TURNS[list(group)]  # (G, 3, 3)
    cos = np.einsum("vij,gij->vg", np.asarray(poses, np.float64), members)  # trace(P^T T)
    return np.asarray(group)[cos.argmax(1)]


def frame_offset(first: np.ndarray, second: np.ndarray) -> tuple[int, float]:
    """The turn (index into TURNS) the second model's frame is off the first's, from both
    models' turn choices (V,) on the same views: the most common XOR (TURNS[i] @ TURNS[j] is
    TURNS[i ^ j]); and the share of the views it explains."""
    offsets = np.bitwise_xor(np.asarray(first), np.asarray(second))
    counts = np.bincount(offsets, minlength=len(TURNS))
    best = int(counts.argmax())
    return best, float(counts[best] / max(1, len(offsets)))


def disagreement_by_turn(first: np.ndarray, second: np.ndarray, offset: int) -> np.ndarray:
    """(3,): the share of the views (V,) on which the first model's turn choice and the
    second's, put into the first one's frame by offset, differ by the turn about x, y, z."""
    diff = np.bitwise_xor(np.asarray(first), np.bitwise_xor(np.asarray(second), offset))
    return np.bincount(diff, minlength=len(TURNS))[1:] / max(1, len(diff))


def declaration_with_halves(symmetry, split: np.ndarray | None):
    """A turns.DeclaredSymmetry with the turns the halves' models chose differently on at
    least CONFUSED_LEVEL of the val views (split (3,), disagreement_by_turn) added, and said
    in its source; unchanged without a split."""
    from sc3k_core.turns import AXIS_NAMES, parse_turns
    if split is None:
        return symmetry
    confused = [a for a, d in zip(AXIS_NAMES, split) if d >= CONFUSED_LEVEL]
    said = ", ".join(f"{a} {100 * d:.1f} %" for a, d in zip(AXIS_NAMES, split))
    source = (f"{symmetry.source}; the cross-fitted halves' models chose differently by "
              f"{said} of the val views (declared from {100 * CONFUSED_LEVEL:.0f} %)")
    return symmetry._replace(turns=parse_turns(tuple(symmetry.turns) + tuple(confused)),
                             source=source)


def crossfit(run, started: float) -> None:
    """Train the halves of a pseudo-aligned run and apply their turns (module doc), or, in a
    resumed run, apply the turns it chose (whatever train.crossfit_share and the number of
    processes are now). Leaves the run with its clouds, symmetry masks, reference clouds and
    consensus turned and rebuilt, and, when it trained the halves, with the first half's
    model, optimiser and epoch to continue from. A fresh run that does not cross-fit removes
    a turns file an earlier run left in its folder."""
    cfg = run.cfg
    saved = run.out_dir / TURNS_FILE
    resumed = bool(run.start_epoch)
    if resumed:  # its own turns, or the frames it trained on as found
        if not saved.is_file():
            if cfg.train.crossfit_share > 0:
                run.say(f"cross-fit: the resumed run chose no turns ({saved} is absent); its "
                        "consensus frames as found")
            return
        with np.load(saved) as f:
            train_turns, val_turns, rotations = f["train"], f["val"], f["rotations"]
            split = f["disagreement"] if "disagreement" in f else None
        if split is None:  # saved without the halves' disagreement: from their checkpoints
            split = _disagreement_of(run)
            if split is not None and run.rank == 0:
                _save_turns(saved, train_turns, val_turns, rotations, split)
        run.say(f"cross-fit: the turns chosen before ({saved})")
    else:
        skip = _why_not(run)
        if skip:
            if run.rank == 0:
                saved.unlink(missing_ok=True)
            if skip != "off":
                run.say(f"cross-fit: {skip}; the consensus frames as found")
            return
        train_turns, val_turns, split = _train_halves(run, started)
        _save_turns(saved, train_turns, val_turns, run.consensus.rotations @ TURNS[train_turns],
                    split)
    run.crossfit_disagreement = split
    _apply(run, train_turns, val_turns, split, refit=not resumed)


def _why_not(run) -> str:
    """Why a fresh run does not train the halves ("off": train.crossfit_share 0), or ""."""
    cfg = run.cfg
    if cfg.train.crossfit_share <= 0:
        return "off"
    if run.distributed:
        return "the halves train in one process, not under torchrun"
    if fold_budget(cfg)[0] < 1:
        return (f"train.epochs={cfg.train.epochs} leaves the halves no epoch "
                "(train.crossfit_share x train.epochs < 1)")
    if len(run.train_clouds) < 2 * MIN_HALF:
        return f"{len(run.train_clouds)} training clouds are too few to halve"
    if not len(run.val_clouds):
        return "no val clouds to join the two halves' frames on"
    return ""


def _train_halves(run, started: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Train a model on each half, choose every view's turn (any of the four: which ones
    the category's shape cannot tell apart is not known until the views agree) with the model
    that did not see it -> (train turns (R,), val turns (V,)) as indices into TURNS, in the
    first model's frame, and disagreement_by_turn (3,) of the two models on the val views;
    run.model, optimizer and start_epoch become the first model's."""
    a, b = halves(len(run.train_clouds))
    epochs, minutes = fold_budget(run.cfg)
    run.say(f"cross-fit: a model on each half of the {len(run.train_clouds)} training clouds "
            f"({len(a)} and {len(b)}; {epochs} epochs" +
            (f" or {minutes:.1f} min" if minutes else "") + " each) chooses the other half's "
            "180-degree turns")
    first, est_a = _half_model(run, a, "a")
    _, est_b = _half_model(run, b, "b")
    on_b = nearest_turns(_poses(est_a, run.train_clouds[b]))
    on_a = nearest_turns(_poses(est_b, run.train_clouds[a]))
    val_a, offset, share, split = _compared(est_a, est_b, run.val_clouds)
    run.say(f"cross-fit: the two models' frames differ by turn {offset} "
            f"(index into turns.TURNS; {100 * share:.1f} % of {len(val_a)} val views)")
    train_turns = np.zeros(len(run.train_clouds), np.int64)
    train_turns[b] = on_b
    train_turns[a] = np.bitwise_xor(on_a, offset)
    turned = 100 * np.mean(train_turns != 0)
    run.say(f"cross-fit: {turned:.1f} % of the training views and "
            f"{100 * np.mean(val_a != 0):.1f} % of the val views turned "
            f"({time.monotonic() - started:.0f}s)")
    run.model, run.optimizer = first.model, first.optimizer
    run.start_epoch, run.low_rate_since, run.best_val = first.start_epoch, 0, math.inf
    return train_turns, val_a, split


def _compared(first, second, clouds: np.ndarray):
    """Two estimators' turn choices on the same clouds (V, N, 3, which neither saw) ->
    (the first's choices (V,), the turn their frames differ by, the share of the clouds it
    explains, disagreement_by_turn (3,))."""
    mine, theirs = nearest_turns(_poses(first, clouds)), nearest_turns(_poses(second, clouds))
    offset, share = frame_offset(mine, theirs)
    return mine, offset, share, disagreement_by_turn(mine, theirs, offset)


def _disagreement_of(run) -> np.ndarray | None:
    """disagreement_by_turn of the halves' checkpoints in the run's folder on its val clouds
    (in the consensus frame); None without them or without val clouds."""
    from sc3k_core.inference.estimator import KeypointEstimator
    paths = [run.out_dir / f"crossfit_{n}" / "best.safetensors" for n in ("a", "b")]
    if not len(run.val_clouds) or not all(p.is_file() for p in paths):
        return None
    first, second = (KeypointEstimator.from_checkpoint(p, str(run.device)) for p in paths)
    return _compared(first, second, run.val_clouds)[3]


def _half_model(run, index: np.ndarray, name: str):
    """A run on the training clouds at index (the val split as the parent's), trained for
    the fold budget in out_dir/crossfit_<name> -> (its finished run, its estimator)."""
    from sc3k_core.inference.estimator import KeypointEstimator
    from sc3k_core.training.trainer import _reference_clouds, finalise, init_or_resume, \
        make_loaders, run_epochs, TrainingRun
    cfg = copy.deepcopy(run.cfg)
    cfg.train.epochs, cfg.train.max_minutes = fold_budget(run.cfg)
    cfg.train.out_dir = str(run.out_dir / f"crossfit_{name}")
    cfg.train.select, cfg.train.fit_gate = "last", False  # the model to continue from
    cfg.train.relabel_at = 0.0  # the halves choose turns from the consensus frames
    half = TrainingRun(cfg, run.device, run.rank, run.world, run.show_progress)
    half.train_recs = [run.train_recs[i] for i in index]
    half.val_recs = run.val_recs
    half.train_clouds, half.val_clouds = run.train_clouds[index], run.val_clouds
    half.train_sym, half.val_sym = run.train_sym[index], run.val_sym
    half.data_summary, half.consensus, half.frame_note = \
        run.data_summary, run.consensus, run.frame_note
    half.reference_clouds, half.reference_note = _reference_clouds(cfg, half.train_recs,
                                                                   half.train_clouds)
    half.command = f"{run.command} (cross-fit half {name})".strip()
    # a half always trains afresh: what an interrupted run left of it goes
    for stale in [half.log_path, *half.out_dir.glob(".*.tmp")]:
        stale.unlink(missing_ok=True)
    init_or_resume(half, False)
    make_loaders(half)
    half.start_epoch = run_epochs(half, time.monotonic())
    best = finalise(half)
    return half, KeypointEstimator.from_checkpoint(best, str(run.device))


def _poses(est, clouds: np.ndarray, batch: int = 32) -> np.ndarray:
    """(V, 3, 3): the estimator's object pose of each cloud (V, N, 3); the identity where it
    has none (a non-finite result)."""
    out = []
    for i in range(0, len(clouds), batch):
        found = est.estimate_many([est.prepare(c) for c in clouds[i:i + batch]],
                                  skip_nonfinite=True)
        out += [np.eye(3) if e is None or e.pose is None else est.poses.object_pose(e).R
                for e in found]
    return np.stack(out)


def _apply(run, train_turns: np.ndarray, val_turns: np.ndarray, split: np.ndarray | None,
           refit: bool = True) -> None:
    """Turn the run's clouds by the chosen turns (trainer.reframe_views: the consensus
    template rebuilt, the symmetry masks and reference clouds taken again)."""
    from sc3k_core.training.trainer import reframe_views
    reframe_views(run, TURNS[train_turns], TURNS[val_turns],
                  f"{run.out_dir / TURNS_FILE} holds the turns")
    agree = "" if split is None else \
        f"; the halves' models agree on {100 * (1 - split.sum()):.1f} % of the val views"
    run.frame_note += (f"; turns cross-fitted ({100 * np.mean(train_turns != 0):.1f} % "
                       f"turned{agree})")
    if refit:  # a resumed model's template was fitted to these turned clouds already
        run.model.canonicalizer.fit(run.train_clouds, run.cfg, True)


def _save_turns(path: Path, train: np.ndarray, val: np.ndarray, rotations: np.ndarray,
                split: np.ndarray | None) -> None:
    """The chosen turns, each training view's resulting rotation (rotations (R, 3, 3): cloud
    @ R in the shared frame) and the halves' disagreement by turn, written atomically."""
    from sc3k_core.checkpoint import atomic_write_npz
    extra = {} if split is None else {"disagreement": np.asarray(split, np.float64)}
    atomic_write_npz(path, train=train, val=val, rotations=rotations, **extra)
