"""Cross-fitted turns: which 180-degree turn of its consensus frame each recorded view is in.

The consensus (consensus.py) aligns each view to a category template by shape alone. Where
the shape is nearly the same under a 180-degree turn (a tub's front and back; its inside seen
from above and its outside seen from below), many views enter the frame turned: on the
generated bathtub recording two fifths of them. The template then averages both sides,
declares the turn, and the model's promise is modulo it. A network trained on those frames
still learns one frame that generalises (strictly right on about 9 in 10 unseen views), but
on its own training views it keeps their turned labels. A model that has not seen a view can
tell which turn it is in; one that has cannot.

So the recording is cut in two halves in message order (a robot records one part after
another, so the halves share few parts). A model trained on each half for
train.crossfit_share of the run's budget chooses, for each view of the other half and of
the val split, which of the four (the identity or a 180-degree turn about x, y or z) its
pose is nearest to. The two models' frames can differ by a turn: the one they differ by on
most val views (which neither saw) puts both into the first model's frame. Every cloud is
turned accordingly, the template is rebuilt from the turned clouds and the turns are
declared again against it (consensus.turn_masks: a turn is declared when most views fit the
template as well turned; once the views agree, only the shape's own near-symmetries are),
and training continues the first model on all the clouds, within the same budget. The turns
chosen are kept in the run's folder (TURNS_FILE), so a resumed run applies them again.

What it measures on a generated recording is in docs/RESULTS.md ("Your own objects").
"""
from __future__ import annotations

import copy
import math
import os
from pathlib import Path
import time

import numpy as np

from sc3k_core.symmetry import symmetry_masks
from sc3k_core.turns import TURNS

TURNS_FILE = "crossfit_turns.npz"
# A turn the two halves' models choose differently on at least this share of the val views
# (which neither saw) is one the model cannot yet tell apart at this amount of data: it is
# declared with the shape's own (declaration_with_halves), so the promise does not hide it
CONFUSED_LEVEL = 0.05


def fold_budget(cfg) -> tuple[int, float]:
    """(epochs, minutes) each half's model trains: train.crossfit_share of the run's (whole
    epochs, rounded down: 0 when the run is too short to share)."""
    t = cfg.train
    return math.floor(t.crossfit_share * t.epochs + 1e-9), t.crossfit_share * t.max_minutes


def halves(count: int) -> tuple[np.ndarray, np.ndarray]:
    """The two halves of `count` views in message order: indices (A,), (B,)."""
    cut = count // 2
    return np.arange(cut), np.arange(cut, count)


def nearest_turns(poses: np.ndarray, group: tuple) -> np.ndarray:
    """(V,) for poses (V, 3, 3): the index into TURNS of the group member (indices into
    TURNS) each pose is nearest to by rotation angle. A turn is its own inverse, so the pose's
    direction of composition does not matter."""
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
    """Resolve the turns of a pseudo-aligned run's clouds by cross-fitted models
    (module doc), or apply the turns a resumed run already chose. Leaves the run with its
    clouds, symmetry masks, reference clouds and consensus turned and rebuilt, and, when it
    trained the halves, with the first half's model, optimiser and epoch to continue from."""
    from sc3k_core.training.trainer import _reference_clouds
    cfg = run.cfg
    saved = run.out_dir / TURNS_FILE
    if run.start_epoch:  # a resumed run: its own turns, or the frames it trained on as found
        if not saved.is_file():
            run.say(f"cross-fit: the resumed run chose no turns ({saved} is absent); its "
                    "consensus frames as found")
            return
        with np.load(saved) as f:
            train_turns, val_turns, rotations = f["train"], f["val"], f["rotations"]
            split = f["disagreement"] if "disagreement" in f else None
        if split is None:  # saved without the halves' disagreement: from their checkpoints
            split = _disagreement_of(run)
            _save_turns(saved, train_turns, val_turns, rotations, split)
        run.say(f"cross-fit: the turns chosen before ({saved})")
    elif fold_budget(cfg)[0] < 1:
        run.say(f"cross-fit: {cfg.train.epochs} epochs leave the halves none "
                "(train.crossfit_share x train.epochs < 1); the consensus frames as found")
        return
    else:
        train_turns, val_turns, split = _train_halves(run, started)
        _save_turns(saved, train_turns, val_turns, run.consensus.rotations @ TURNS[train_turns],
                    split)
    run.crossfit_disagreement = split
    _apply(run, train_turns, val_turns, split)
    run.reference_clouds, run.reference_note = _reference_clouds(cfg, run.train_recs,
                                                                 run.train_clouds)


def _train_halves(run, started: float) -> tuple[np.ndarray, np.ndarray]:
    """Train a model on each half, choose every view's turn (any of the four: which ones
    the category's shape cannot tell apart is not known until the views agree) with the model
    that did not see it -> (train turns (R,), val turns (V,)) as indices into TURNS, in the
    first model's frame, and disagreement_by_turn of the two models on the val views (None
    without val views); run.model, optimizer and start_epoch become the
    first model's."""
    a, b = halves(len(run.train_clouds))
    group = tuple(range(len(TURNS)))
    epochs, minutes = fold_budget(run.cfg)
    run.say(f"cross-fit: a model on each half of the {len(run.train_clouds)} training clouds "
            f"({len(a)} and {len(b)}; {epochs} epochs" +
            (f" or {minutes:.1f} min" if minutes else "") + " each) chooses the other half's "
            "180-degree turns")
    first, est_a = _half_model(run, a, "a")
    _, est_b = _half_model(run, b, "b")
    on_b = nearest_turns(_poses(est_a, run.train_clouds[b]), group)
    on_a = nearest_turns(_poses(est_b, run.train_clouds[a]), group)
    if len(run.val_clouds):
        val_a = nearest_turns(_poses(est_a, run.val_clouds), group)
        val_b = nearest_turns(_poses(est_b, run.val_clouds), group)
        offset, share = frame_offset(val_a, val_b)
        split = disagreement_by_turn(val_a, val_b, offset)
        run.say(f"cross-fit: the two models' frames differ by turn {offset} "
                f"(index into turns.TURNS; {100 * share:.1f} % of {len(val_a)} val views)")
    else:  # no val view: the models' choices on the views both had labels for cannot
        # compare (each saw its own); take their frames as the same
        val_a, offset, split = np.zeros(0, np.int64), 0, None
    train_turns = np.zeros(len(run.train_clouds), np.int64)
    train_turns[b] = on_b
    train_turns[a] = np.bitwise_xor(on_a, offset)
    turned = 100 * np.mean(train_turns != 0)
    run.say(f"cross-fit: {turned:.1f} % of the training views and "
            f"{100 * np.mean(val_a != 0) if len(val_a) else 0:.1f} % of the val views turned "
            f"({time.monotonic() - started:.0f}s)")
    run.model, run.optimizer = first.model, first.optimizer
    run.start_epoch, run.low_rate_since, run.best_val = first.start_epoch, 0, math.inf
    return train_turns, val_a, split


def _disagreement_of(run) -> np.ndarray | None:
    """disagreement_by_turn of the halves' checkpoints in the run's folder on its val clouds
    (in the consensus frame); None without them or without val clouds."""
    from sc3k_core.inference.estimator import KeypointEstimator
    paths = [run.out_dir / f"crossfit_{n}" / "best.safetensors" for n in ("a", "b")]
    if not len(run.val_clouds) or not all(p.is_file() for p in paths):
        return None
    group = tuple(range(len(TURNS)))
    first, second = (nearest_turns(_poses(KeypointEstimator.from_checkpoint(
        p, str(run.device)), run.val_clouds), group) for p in paths)
    return disagreement_by_turn(first, second, frame_offset(first, second)[0])


def _half_model(run, index: np.ndarray, name: str):
    """A run on the training clouds at index (the val split as the parent's), trained for
    the fold budget in out_dir/crossfit_<name> -> (its finished run, its estimator)."""
    from sc3k_core.inference.estimator import KeypointEstimator
    from sc3k_core.training.trainer import TrainingRun, finalise, init_or_resume, \
        make_loaders, run_epochs
    cfg = copy.deepcopy(run.cfg)
    cfg.train.epochs, cfg.train.max_minutes = fold_budget(run.cfg)
    cfg.train.out_dir = str(run.out_dir / f"crossfit_{name}")
    cfg.train.select, cfg.train.fit_gate = "last", False  # the model to continue from
    half = TrainingRun(cfg, run.device, run.rank, run.world, run.show_progress)
    half.train_recs = [run.train_recs[i] for i in index]
    half.val_recs = run.val_recs
    half.train_clouds, half.val_clouds = run.train_clouds[index], run.val_clouds
    half.train_sym, half.val_sym = run.train_sym[index], run.val_sym
    half.data_summary, half.consensus, half.frame_note = \
        run.data_summary, run.consensus, run.frame_note
    half.reference_clouds = half.train_clouds
    half.reference_note = f"mean keypoints over {len(index)} canonical training clouds"
    half.command = f"{run.command} (cross-fit half {name})".strip()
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


def _apply(run, train_turns: np.ndarray, val_turns: np.ndarray,
           split: np.ndarray | None) -> None:
    """Turn the run's clouds by the chosen turns, rebuild the consensus template from them
    and recompute the clouds' symmetry masks."""
    from sc3k_core.training.consensus import rebuilt
    from sc3k_core.training.trainer import _cameras
    t = run.cfg.train
    if len(train_turns) != len(run.train_clouds) or len(val_turns) != len(run.val_clouds):
        raise ValueError("the saved cross-fit turns are of other data")
    turn = lambda clouds, k: np.einsum("vnj,vjk->vnk", clouds, TURNS[k]).astype(np.float32)  # noqa: E731,E501
    sensor = run.cfg.data.viewpoint == "sensor"
    # the clouds as the consensus saw them (each in its own frame): cloud @ R^T
    own = np.einsum("vnk,vjk->vnj", run.train_clouds, run.consensus.rotations)
    run.consensus = rebuilt(own, run.consensus, TURNS[train_turns], t.seed,
                            _cameras(run.train_recs) if sensor else None)
    run.train_clouds = turn(run.train_clouds, train_turns)
    if len(val_turns):
        run.val_clouds = turn(run.val_clouds, val_turns)
    run.train_sym = symmetry_masks(run.train_clouds, t.seed)
    run.val_sym = symmetry_masks(run.val_clouds, t.seed + 1)
    agree = "" if split is None else \
        f"; the halves' models agree on {100 * (1 - split.sum()):.1f} % of the val views"
    run.frame_note += (f"; turns cross-fitted ({100 * np.mean(train_turns != 0):.1f} % "
                       f"turned{agree})")
    run.model.canonicalizer.fit(run.train_clouds, run.cfg, True)


def _save_turns(path: Path, train: np.ndarray, val: np.ndarray, rotations: np.ndarray,
                split: np.ndarray | None) -> None:
    """The chosen turns, each training view's resulting rotation (rotations (R, 3, 3): cloud
    @ R in the shared frame) and the halves' disagreement by turn, written atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    extra = {} if split is None else {"disagreement": np.asarray(split, np.float64)}
    with open(tmp, "wb") as f:
        np.savez(f, train=train, val=val, rotations=rotations, **extra)
    os.replace(tmp, path)
