"""Self-supervised SC3K training: rotation pairs, the paper's losses, safe checkpoints.

Single process or torchrun (DistributedDataParallel; gloo on CPU, nccl on CUDA); only rank 0
writes. ``out_dir`` receives last.safetensors (every epoch, with optimiser state), best.safetensors
(lowest validation loss, among the low-rate phase's epochs once the run has reached it) and
log.jsonl (one line per epoch with every loss term and the rate).

``train`` runs these steps in order; each is a function of one ``TrainingRun``:
setup_run (device, processes, seed, stale temporary files) -> load_data (clouds per split) ->
init_or_resume (model + optimiser: a fitted canonicaliser, or the last checkpoint) ->
make_loaders -> per epoch: set_epoch_rate (the low-rate phase at the end of the budget),
train_one_epoch, validate, save_epoch -> finalise (the pose reference of the best checkpoint).
"""
from __future__ import annotations

from dataclasses import dataclass, field
import json
import math
import os
from pathlib import Path
import time
from typing import NamedTuple

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler, RandomSampler
from tqdm import tqdm

from sc3k_core.checkpoint import CheckpointError, content_meta, load_checkpoint
from sc3k_core.config import Config, SELECTIONS, TrainConfig
from sc3k_core.data.readers import CloudRecord, prepare_clouds, split_records
from sc3k_core.data.views import augment_view, axis_scaled, table_training_view
from sc3k_core.device import DeviceError, resolve_device, use_torch_threads
from sc3k_core.geometry import random_rotations, small_rotations
from sc3k_core.inference.canonical import CanonicalizerError
from sc3k_core.inference.model import KeypointModel
from sc3k_core.inference.model_io import load_model, save_model
from sc3k_core.preprocess import model_input, prepare_cloud
from sc3k_core.symmetry import symmetry_masks
from sc3k_core.training.losses import LossTerms, pair_loss


# The best checkpoint: config.SELECTIONS (train.select "val": the lowest validation SC3K loss,
# the paper's terms; the frame head's cross-entropy is left out: it overfits early (train 0.2
# vs val 1.1 on the bathtubs) and would otherwise pick an early epoch whose keypoints are
# worse. The score starts afresh when the low-rate phase begins (set_epoch_rate), so a run
# that reaches it keeps one of its epochs. train.select "last" takes the run's last epoch.)


def _selection(cfg: Config) -> str:
    """The name of the run's selection rule, stored in every checkpoint's metadata."""
    return SELECTIONS[cfg.train.select]


LOSS_KEYS = ("total", "sep", "shape", "vol", "ovr", "con", "pose")


class TrainingError(RuntimeError):
    """Training cannot go on; the message says why."""


class RotationPairs(Dataset):
    """Item i of epoch e: two augmented views of cloud i, deterministic in (seed, e, i).

    Returns view_a, view_b: (N, 3); R_a, R_b: (3, 3); J_a, J_b: (3, 3) canonical-frame jitter;
    sym: (3,) the cloud's self-symmetry turns (1.0 = a self-symmetry; all 0 when not given).
    """

    def __init__(self, clouds: np.ndarray, cfg: Config, seed: int, jitter: bool = True,
                 sym: np.ndarray | None = None):
        """jitter: the training set's augmentations that val does without (canonical-frame
        jitter, augment.axis_scale)."""
        self.clouds, self.cfg, self.seed, self.epoch = clouds, cfg, seed, 0
        self.jitter = jitter
        self.sym = np.zeros((len(clouds), 3), bool) if sym is None else np.asarray(sym, bool)

    def __len__(self) -> int:
        return len(self.clouds)

    def _decimation_target(self, rng: np.random.Generator) -> int:
        """Points to decimate a view to before resampling (0: keep all): uniform in
        [decimate_min_points, num_points) for a decimate_prob share of the views."""
        a, n = self.cfg.augment, self.cfg.model.num_points
        if rng.random() >= a.decimate_prob or a.decimate_min_points >= n:
            return 0
        return int(rng.integers(a.decimate_min_points, n))

    def __getitem__(self, i: int):
        a = self.cfg.augment
        rng = np.random.default_rng([self.seed, self.epoch, i])
        R = random_rotations(2, a.rotation, rng, a.up_axis, a.elevation_deg)
        cloud = self.clouds[i]
        if self.jitter and a.axis_scale > 0:  # its own stream; 0 draws nothing
            cloud = axis_scaled(cloud, a.axis_scale,
                                np.random.default_rng([self.seed, self.epoch, i, 1]))
        views = []
        for k in range(2):
            noise = a.noise_sigma if rng.random() < a.noise_prob else 0.0
            # (table_prob 0 draws nothing: the default recipe's random stream is unchanged)
            if a.table_prob > 0 and rng.random() < a.table_prob:  # its own rotation
                view, R[k] = table_training_view(cloud, rng, self.cfg.model.num_points,
                                                 noise, self._decimation_target(rng), a.up_axis)
            else:
                view = augment_view(cloud, R[k], rng, self.cfg.model.num_points,
                                    noise_sigma=noise, partial=rng.random() < a.partial_prob,
                                    decimate_to=self._decimation_target(rng))
            views.append(view)
        J = small_rotations(2, a.canon_jitter_deg if self.jitter else 0.0, rng)
        f = lambda x: torch.as_tensor(np.asarray(x, np.float32))  # noqa: E731
        return f(views[0]), f(views[1]), f(R[0]), f(R[1]), f(J[0]), f(J[1]), f(self.sym[i])


@dataclass
class TrainingRun:
    """The state one training run works with, filled in step by step (see the module doc)."""

    cfg: Config
    device: torch.device
    rank: int = 0
    world: int = 1
    show_progress: bool = True
    # load_data
    train_recs: list = field(default_factory=list)
    val_recs: list = field(default_factory=list)
    train_clouds: np.ndarray | None = None  # (R, N, 3)
    val_clouds: np.ndarray | None = None  # (V, N, 3)
    train_sym: np.ndarray | None = None  # (R, 3) bool self-symmetry turns (symmetry_masks)
    val_sym: np.ndarray | None = None  # (V, 3)
    data_summary: str = ""
    reference_clouds: np.ndarray | None = None  # (C, N, 3) that define the pose reference
    reference_note: str = ""
    # the consensus frame given to unaligned clouds (pseudo_align): its Consensus, or None
    consensus: object = None
    view_masks: np.ndarray | None = None  # (R, 3) bool: consensus.view_turn_masks of train
    # (3,) the share of the val views the cross-fitted halves' models turned differently
    # about x, y, z (crossfit.disagreement_by_turn), or None
    crossfit_disagreement: np.ndarray | None = None
    relabelled: bool = False  # the views' frames are the model's own (relabel.py)
    frame_note: str = "the dataset's canonical pose"
    # init_or_resume
    model: KeypointModel | None = None
    optimizer: torch.optim.Optimizer | None = None
    start_epoch: int = 0
    best_val: float = math.inf
    low_rate_since: int = 0  # the first epoch of the low-rate phase; 0: not reached
    # make_loaders
    net: torch.nn.Module | None = None  # the model, or its DistributedDataParallel wrapper
    train_set: RotationPairs | None = None
    val_set: RotationPairs | None = None
    sampler: object = None
    loader: DataLoader | None = None
    val_loader: DataLoader | None = None
    bad_streak: int = 0  # consecutive skipped steps, across epochs
    # provenance, kept in every checkpoint: the command lines of this run and the runs it
    # resumed, and the wall time of the epochs before this one started
    command: str = ""
    commands: list = field(default_factory=list)
    prior_seconds: float = 0.0

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def out_dir(self) -> Path:
        return Path(self.cfg.train.out_dir)

    @property
    def last_path(self) -> Path:
        return self.out_dir / "last.safetensors"

    @property
    def best_path(self) -> Path:
        return self.out_dir / "best.safetensors"

    @property
    def log_path(self) -> Path:
        return self.out_dir / "log.jsonl"

    def say(self, text: str) -> None:
        """A progress line on stdout (rank 0, when progress is shown)."""
        if self.show_progress and self.rank == 0:
            print(text, flush=True)

    @property
    def shared_pose(self) -> bool:
        """The clouds share a canonical pose: the dataset's, or the consensus frame."""
        return self.cfg.data.is_aligned() or self.consensus is not None


class EpochResult(NamedTuple):
    terms: dict  # loss name -> mean over the epoch's applied steps
    skipped: int  # steps skipped for non-finite inputs, losses or gradients


def train(cfg: Config, resume: bool = False, show_progress: bool = True,
          command: str = "") -> Path:
    """Run training; returns the path of the best checkpoint. command: the command line that
    started it (kept in every checkpoint, with the training's wall time)."""
    run = setup_run(cfg, show_progress)
    run.command = command
    try:
        load_data(run)
        init_or_resume(run, resume)
        started = time.monotonic()  # the budget counts the cross-fitted halves too
        if run.consensus is not None:  # trains the halves, or reapplies their turns
            from sc3k_core.training.crossfit import crossfit
            from sc3k_core.training.relabel import reapply
            resumed = bool(run.start_epoch)  # the halves set it in a fresh run
            crossfit(run, started)
            run.relabelled = reapply(run, resumed)
        make_loaders(run)
        run_epochs(run, started)
        return finalise(run)
    finally:
        if run.distributed and dist.is_initialized():
            dist.destroy_process_group()


def run_epochs(run: TrainingRun, started: float) -> int:
    """The epochs after run.start_epoch up to train.epochs, or until the first one that ends
    more than train.max_minutes after `started` (time.monotonic()) -> the last epoch done."""
    t = run.cfg.train
    epoch = run.start_epoch
    for epoch in range(run.start_epoch + 1, t.epochs + 1):
        _relabel_if_due(run, epoch, time.monotonic() - started)
        set_epoch_rate(run, epoch, time.monotonic() - started)
        result = train_one_epoch(run, epoch)
        val_terms = validate(run)
        elapsed = time.monotonic() - started
        save_epoch(run, epoch, result, val_terms, elapsed)
        # Every rank stops after the same epoch (the clocks differ a little, and a rank
        # that stopped alone would leave the others waiting in a collective).
        if _all_ranks(run, t.max_minutes > 0 and elapsed > 60 * t.max_minutes):
            break
    return epoch


def _relabel_if_due(run: TrainingRun, epoch: int, elapsed: float) -> None:
    """A pseudo-aligned run's views relabelled by the model's own frames before the first
    epoch past train.relabel_at of the budget (relabel.py); once per run, and not before
    this invocation has trained an epoch on all the views (the cross-fit's first model saw
    only its half)."""
    from sc3k_core.training.relabel import due, relabel
    if run.relabelled or epoch <= run.start_epoch + 1 or \
            not _all_ranks(run, due(run.cfg.train, epoch, elapsed)):
        return
    run.relabelled = True
    if run.consensus is None:
        run.say("train.relabel_at: the clouds' frames are the dataset's own; not relabelled")
        return
    relabel(run, epoch)


def setup_run(cfg: Config, show_progress: bool = True) -> TrainingRun:
    """Device, process group (under torchrun), threads and seed; removes the temporary files
    of a checkpoint write that a crash interrupted."""
    t = cfg.train
    try:
        device = resolve_device(t.device)
    except DeviceError as exc:
        raise TrainingError(str(exc)) from None
    rank, world = 0, 1
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        rank, world = dist.get_rank(), dist.get_world_size()
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
            torch.cuda.set_device(device)
    use_torch_threads(t.threads)
    torch.manual_seed(t.seed + rank)
    run = TrainingRun(cfg, device, rank, world, show_progress)
    if rank == 0 and run.out_dir.is_dir():
        # The checkpoints beside these are complete: writes are atomic renames.
        for stale in run.out_dir.glob(".*.tmp"):
            stale.unlink(missing_ok=True)
    return run


def load_data(run: TrainingRun) -> None:
    """Records of both splits -> model-input clouds, the reference clouds, a one-line summary
    (stdout with progress; always in the checkpoints' data metadata)."""
    cfg, t = run.cfg, run.cfg.train
    run.train_recs, run.val_recs, how = split_records(cfg.data, t.max_train_samples,
                                                      t.max_val_samples)
    run.train_clouds = prepare_clouds(run.train_recs, cfg.model.num_points, t.seed)
    run.val_clouds = prepare_clouds(run.val_recs, cfg.model.num_points, t.seed + 1)
    run.data_summary = (f"data: {len(run.train_recs)} train clouds, {len(run.val_recs)} val "
                        f"clouds ({how})")
    run.say(run.data_summary)
    if not cfg.data.is_aligned():
        # an unaligned run's frame is its own: its up is read when it is final (finalise)
        cfg.model.up_sign = 0
    if not cfg.data.is_aligned() and cfg.model.canonicalizer in LEARNED_FRAMES:
        pseudo_align(run)
    symmetry_of_clouds(run)
    # Read now rather than after training, so a bad data.reference_cloud fails at once.
    run.reference_clouds, run.reference_note = _reference_clouds(cfg, run.train_recs,
                                                                 run.train_clouds)


# The frame families that learn the training clouds' shared pose: unaligned clouds get one by
# consensus first (pseudo_align)
LEARNED_FRAMES = ("grid_learned", "pca_learned")


def pseudo_align(run: TrainingRun) -> None:
    """Unaligned clouds (data.aligned false, or auto for a folder or a bag) of a learned
    frame family: a shared frame by consensus over instances (training/consensus.py), the
    train clouds turned into it and the val clouds aligned to its template; the rest of the
    run is the aligned recipe on those clouds. A recording's views are partial and carry no
    gravity (data.recording_views): they are not cut again. Whatever the clouds, the shared
    frame's up is unknown until the run finalises (canonical_up), so no view is drawn as a
    table view or with a gravity prior."""
    from sc3k_core.training.consensus import aligned_to, consensus_frames, rotated
    cfg, t = run.cfg, run.cfg.train
    sensor = cfg.data.viewpoint == "sensor"
    run.say(f"unaligned clouds: a shared frame by consensus over {len(run.train_clouds)} "
            "training clouds (" + ("normals toward the camera at the sensor frame's origin"
                                   if sensor else "positions only: data.viewpoint none") + ")")
    cameras = _cameras(run.train_recs) if sensor else None
    if sensor and np.median(np.linalg.norm(cameras, axis=1)) < 1.5:
        # a camera sees a part from outside it and from further than half its size: an
        # origin within 1.5 radii of most clouds is no camera
        run.say("data.viewpoint sensor: the origin lies within 1.5 radii of most clouds, so "
                "they are likely not in the sensor's frame (set data.viewpoint=none if so)")
    found = consensus_frames(run.train_clouds, t.seed, progress=run.say, cameras=cameras,
                             seen_side=t.consensus_seen_side)
    run.train_clouds = rotated(run.train_clouds, found.rotations)
    if len(run.val_clouds):
        val_rotations, _ = aligned_to(run.val_clouds, found, t.seed + 1,
                                      _cameras(run.val_recs) if sensor else None,
                                      t.consensus_seen_side)
        run.val_clouds = rotated(run.val_clouds, val_rotations)
    run.consensus = found
    run.frame_note = (f"a consensus frame over {len(run.train_clouds)} unaligned training "
                      f"clouds ({found.rounds} rounds, median fit {np.median(found.fit):.4f})")
    a = cfg.augment
    # a table view stands augment.up_axis along gravity: in the consensus frame that axis is
    # no more up than any other
    a.table_prob, a.up_prior_prob = 0.0, 0.0
    if cfg.data.recording_views:
        a.partial_prob = 0.0
        run.say("recorded views: partial already, no gravity in the shared frame "
                "(augment.partial_prob, table_prob and up_prior_prob set to 0)")
    else:
        run.say(f"views cut again (augment.partial_prob {a.partial_prob:g}: a part seen "
                "from a random direction), no gravity in the shared frame (augment.table_prob "
                "and up_prior_prob set to 0)")


def symmetry_of_clouds(run: TrainingRun) -> None:
    """run.train_sym, run.val_sym: the self-symmetry turns about the canonical axes of the
    clouds in their shared frame, and in a pseudo-aligned run the training views' tolerated
    turns (tolerate_view_turns). Again whenever the clouds or the consensus change."""
    t = run.cfg.train
    run.train_sym = symmetry_masks(run.train_clouds, t.seed)
    run.val_sym = symmetry_masks(run.val_clouds, t.seed + 1)
    if run.consensus is not None:
        tolerate_view_turns(run)


def reframe_views(run: TrainingRun, train_rotations: np.ndarray, val_rotations: np.ndarray,
                  source: str) -> None:
    """A pseudo-aligned run's training and val clouds each turned further by its rotation
    (R, 3, 3) and (V, 3, 3) in the shared frame (cloud @ rotation), the consensus template
    rebuilt from the turned training clouds (consensus.rebuilt), their symmetry masks and the
    reference clouds taken again: the cross-fit's turns and the relabel's frames. Rotations
    of other data (a saved file of another run) raise TrainingError "<source> of other
    data"."""
    from sc3k_core.training.consensus import rebuilt, rotated
    if len(train_rotations) != len(run.train_clouds) or \
            len(val_rotations) != len(run.val_clouds):
        raise TrainingError(f"{source} of other data ({len(train_rotations)} train / "
                            f"{len(val_rotations)} val views, the run has "
                            f"{len(run.train_clouds)} / {len(run.val_clouds)})")
    cfg = run.cfg
    sensor = cfg.data.viewpoint == "sensor"
    # the clouds as the consensus saw them (each in its own frame): cloud @ R^T
    own = np.einsum("vnk,vjk->vnj", run.train_clouds, run.consensus.rotations)
    run.consensus = rebuilt(own, run.consensus, train_rotations, cfg.train.seed,
                            _cameras(run.train_recs) if sensor else None)
    run.train_clouds = rotated(run.train_clouds, train_rotations)
    if len(val_rotations):
        run.val_clouds = rotated(run.val_clouds, val_rotations)
    symmetry_of_clouds(run)  # of the turned clouds, against the rebuilt template
    run.reference_clouds, run.reference_note = _reference_clouds(cfg, run.train_recs,
                                                                 run.train_clouds)


def tolerate_view_turns(run: TrainingRun) -> None:
    """With train.tolerate_view_turns, in a pseudo-aligned run: each training view's turns
    under which it fits the consensus template as well turned (consensus.view_turn_masks,
    kept in run.view_masks, which the declaration then reads) joined to its own symmetry
    masks, so the frame losses accept either frame for it. The idea: where a partial view's
    shape cannot tell a turn apart, the consensus picks one by a small margin of fit, and
    left open the turn is decided by what the network learned from the views that can tell
    it. Measured on the generated bathtub recording, it turned more whole views of unseen
    objects than it righted partial ones (docs/RESULTS.md), so it is off by default. Only
    grid_learned's frame losses read the masks (pca_learned's frame head does not); the val
    loss that selects best.safetensors keeps the val views' consensus turns."""
    if not run.cfg.train.tolerate_view_turns:
        return
    if run.cfg.model.canonicalizer != "grid_learned":
        run.say("train.tolerate_view_turns: only grid_learned's frame losses read the views' "
                f"turns; {run.cfg.model.canonicalizer} trains as without it")
        return
    from sc3k_core.training.consensus import view_turn_masks
    run.view_masks = view_turn_masks(run.consensus)
    run.train_sym = run.train_sym | run.view_masks
    run.say("view turns tolerated: a turn is left open in the frame losses for "
            + ", ".join(f"{a} {100 * m:.1f} %" for a, m in zip("xyz", run.view_masks.mean(0)))
            + " of the training views (train.tolerate_view_turns)")


def _cameras(records) -> np.ndarray:
    """(V, 3): each record's camera (the sensor frame's origin) in the unit sphere its
    training cloud is normalised to (prepare_clouds)."""
    from sc3k_core.training.consensus import viewpoints
    return viewpoints([prepare_cloud(r.points).normalization for r in records])


def init_or_resume(run: TrainingRun, resume: bool) -> None:
    """A new model with its canonicaliser fitted to the training clouds, or, with resume and
    a last.safetensors, the model, optimiser state, epoch and best score it holds (the log is
    cut back to that epoch)."""
    cfg = run.cfg
    if resume and run.last_path.is_file():
        _resume(run)
    else:
        run.model = KeypointModel(cfg.model)  # its initial weights: the seed set by setup_run
        run.optimizer = torch.optim.Adam(run.model.parameters(), lr=cfg.train.lr)
        try:
            run.model.canonicalizer.fit(run.train_clouds, cfg, run.shared_pose)
        except CanonicalizerError as exc:
            raise TrainingError(str(exc)) from None
    run.model.to(run.device)
    for state in run.optimizer.state.values():  # a resumed state comes in on the CPU
        for k, v in state.items():
            if torch.is_tensor(v) and k != "step":
                state[k] = v.to(run.device)


def _resume(run: TrainingRun) -> None:
    loaded = load_model(run.last_path)
    run.model = loaded.model
    run.optimizer = torch.optim.Adam(run.model.parameters(), lr=run.cfg.train.lr)
    if loaded.optimizer_state is not None:
        run.optimizer.load_state_dict(loaded.optimizer_state)
        # The state keeps Adam's moments; the rate is this invocation's (set_epoch_rate, per
        # epoch, from train.lr and the low-rate phase).
    run.start_epoch = int(loaded.meta.get("epoch", 0))
    run.low_rate_since = int(loaded.meta.get("low_rate_since", 0))  # a phase, once begun, stays
    run.commands = list(loaded.meta.get("commands", []))
    run.prior_seconds = float(loaded.meta.get("train_seconds", 0.0))
    # A best score under another selection metric is not comparable: start the best afresh.
    if loaded.meta.get("selection") == _selection(run.cfg):
        run.best_val = float(loaded.meta.get("best_val_loss", math.inf))
    if run.rank == 0:
        _restore_log(run, loaded.meta.get("log_record"))
    if run.rank == 0:
        print(f"resuming from {run.last_path} after epoch {run.start_epoch}", flush=True)


def make_loaders(run: TrainingRun) -> None:
    """Rotation-pair datasets and loaders (DistributedSampler shards under torchrun), and the
    network the steps run (DDP-wrapped under torchrun)."""
    cfg, t = run.cfg, run.cfg.train
    run.net = torch.nn.parallel.DistributedDataParallel(run.model) if run.distributed \
        else run.model
    run.train_set = RotationPairs(run.train_clouds, cfg, t.seed, sym=run.train_sym)
    run.val_set = RotationPairs(run.val_clouds, cfg, t.seed + 10_000, jitter=False,
                                sym=run.val_sym)
    if run.distributed:
        run.sampler = DistributedSampler(run.train_set, run.world, run.rank, shuffle=True,
                                         seed=t.seed)
    else:
        run.sampler = RandomSampler(run.train_set,
                                    generator=torch.Generator().manual_seed(t.seed))
    bs = max(1, t.batch_size // run.world)
    run.loader = DataLoader(run.train_set, batch_size=bs, sampler=run.sampler,
                            drop_last=len(run.train_set) > bs)
    val_sampler = DistributedSampler(run.val_set, run.world, run.rank, shuffle=False) \
        if run.distributed else None
    run.val_loader = DataLoader(run.val_set, batch_size=bs, sampler=val_sampler)


def in_low_rate_phase(t: TrainConfig, epoch: int, elapsed: float) -> bool:
    """Whether `epoch` (1-based), starting `elapsed` seconds into this invocation, falls in the
    run's last train.low_lr_share of train.epochs (floor(share * epochs) epochs: none for a
    run of fewer than 1 / share epochs) or of this invocation's train.max_minutes (whichever
    budget ends the run first: a time-bound run gets its phase too)."""
    if t.low_lr_share <= 0:
        return False
    phase_epochs = math.floor(t.low_lr_share * t.epochs + 1e-9)  # 0.7 * 10 is 7.000...01
    by_epochs = phase_epochs > 0 and epoch > t.epochs - phase_epochs
    by_time = t.max_minutes > 0 and elapsed >= (1.0 - t.low_lr_share) * 60.0 * t.max_minutes
    return by_epochs or by_time


def set_epoch_rate(run: TrainingRun, epoch: int, elapsed: float) -> None:
    """Set the optimiser's rate for `epoch`: train.lr, then train.lr *
    train.low_lr_factor from the first epoch of the low-rate phase on. At that epoch the best
    score starts afresh, so best.safetensors (select "val") is one of the phase's epochs: at
    the high rate the val loss ranks epoch-to-epoch swings of the front / back decisions, not
    better models (docs/RESULTS.md, "The low-rate phase")."""
    t = run.cfg.train
    # Every rank decides alike (the time differs a little between processes).
    if not run.low_rate_since and _all_ranks(run, in_low_rate_phase(t, epoch, elapsed)):
        run.low_rate_since = epoch
        run.best_val = math.inf
        run.say(f"epoch {epoch}: low-rate phase, lr {t.lr * t.low_lr_factor:g}")
    # low_lr_share 0 turns the phase off, also in a run that had begun it
    low = t.low_lr_share > 0 and run.low_rate_since
    for group in run.optimizer.param_groups:
        group["lr"] = t.lr * (t.low_lr_factor if low else 1.0)


def train_one_epoch(run: TrainingRun, epoch: int) -> EpochResult:
    """One pass over the training pairs of `epoch` (views and order fixed by seed and epoch);
    steps with non-finite inputs, losses or gradients are skipped and counted."""
    t = run.cfg.train
    run.train_set.epoch = epoch
    if run.distributed:
        run.sampler.set_epoch(epoch)
    else:
        run.sampler.generator.manual_seed(t.seed * 1000 + epoch)
    run.net.train()
    sums: dict[str, float] = {}
    steps = skipped = 0
    bar = tqdm(run.loader, desc=f"epoch {epoch}/{t.epochs}", leave=False, dynamic_ncols=True,
               disable=not run.show_progress or run.rank != 0)
    # Which batches train the gravity-prior path: fixed by seed and epoch, like the views.
    # None while the frame has no known up (an unaligned run's, until finalise reads it): a
    # prior along an axis that is not up would teach the wrong thing.
    up_rng = np.random.default_rng([t.seed, epoch, 31])
    for batch in bar:
        with_up = bool(up_rng.random() < run.cfg.augment.up_prior_prob)
        loss = _train_step(run, batch, with_up and run.model.knows_up)
        if loss is None:
            skipped += 1
            run.bad_streak += 1
            _check_bad(run.bad_streak, t.max_bad_steps)
            continue
        run.bad_streak = 0
        steps += 1
        for k, v in [("total", loss.total)] + list(loss.terms.items()):
            sums[k] = sums.get(k, 0.0) + float(v.detach())
        bar.set_postfix({k: f"{sums[k] / steps:.3f}" for k in ("total", "shape", "con", "pose")})
    return EpochResult({k: v / max(steps, 1) for k, v in sums.items()}, skipped)


def _train_step(run: TrainingRun, batch, with_up: bool = False) -> LossTerms | None:
    """One optimiser step on a batch of pairs; None (and no step) when the inputs, the loss or
    a gradient is non-finite on any rank. Teacher forcing: the network learns on true frames.
    with_up: the canonicaliser is given each view's true up direction (gravity prior)."""
    va, vb, Ra, Rb, Ja, Jb, sym = (x.to(run.device) for x in batch)
    axis = run.cfg.model.up_axis
    # view = canonical @ R.T, so the canonical up axis lies along column `axis` of R.
    up_a, up_b = (Ra[:, :, axis], Rb[:, :, axis]) if with_up else (None, None)
    inputs_ok = bool(torch.isfinite(va).all() and torch.isfinite(vb).all())
    # Every rank must agree before the forward: DDP's backward is a collective.
    if not _all_ranks(run, inputs_ok):
        return None
    oa, ob = run.net(va, Ja, Ra, True, up_a), run.net(vb, Jb, Rb, True, up_b)
    loss = pair_loss(oa, ob, Ra, Rb, run.cfg, sym, _grid(run.model))
    run.optimizer.zero_grad(set_to_none=True)
    finite = bool(torch.isfinite(loss.total))
    if finite:
        loss.total.backward()
        finite = all(p.grad is None or torch.isfinite(p.grad).all()
                     for p in run.model.parameters())
    if not _all_ranks(run, finite):  # all ranks step or skip together
        run.optimizer.zero_grad(set_to_none=True)
        return None
    run.optimizer.step()
    return loss


def _grid(model: KeypointModel) -> torch.Tensor | None:
    """The grid_learned canonicaliser's cells (G, 3, 3), None for the others."""
    return getattr(model.canonicalizer, "grid", None)


def _all_ranks(run: TrainingRun, flag: bool) -> bool:
    """flag on every rank (the minimum over the process group); flag itself in one process."""
    if not run.distributed:
        return flag
    value = torch.tensor([float(flag)], device=run.device)
    dist.all_reduce(value, op=dist.ReduceOp.MIN)
    return bool(value.item())


def _check_bad(streak: int, limit: int) -> None:
    if streak >= limit:
        raise TrainingError(f"{streak} consecutive training steps had non-finite inputs, losses "
                            "or gradients; stopping (check the data and learning rate)")


@torch.no_grad()
def validate(run: TrainingRun) -> dict:
    """Mean loss terms over the validation pairs (the same pairs every epoch, all ranks
    together), plus frame_acc (pca_learned) and "sc3k", the selection score."""
    run.net.eval()
    run.val_set.epoch = 0  # the same validation pairs every epoch
    sums, count = {}, 0
    for batch in run.val_loader:
        va, vb, Ra, Rb, Ja, Jb, sym = (x.to(run.device) for x in batch)
        keep = torch.isfinite(va).all(2).all(1) & torch.isfinite(vb).all(2).all(1)
        if not keep.all():  # non-finite views are skipped here as in training
            va, vb, Ra, Rb, sym = va[keep], vb[keep], Ra[keep], Rb[keep], sym[keep]
            if len(va) == 0:
                continue
        # No teacher forcing: the validation loss scores the pipeline as it runs at inference.
        oa, ob = run.model(va, None, Ra), run.model(vb, None, Rb)
        loss = pair_loss(oa, ob, Ra, Rb, run.cfg, sym, _grid(run.model))
        if oa.frame_logits is not None:
            acc = ((oa.frame_logits.argmax(1) == oa.frame_target).float().mean()
                   + (ob.frame_logits.argmax(1) == ob.frame_target).float().mean()) / 2
            loss.terms["frame_acc"] = acc
        n = va.shape[0]
        for k, v in [("total", loss.total)] + list(loss.terms.items()):
            sums[k] = sums.get(k, 0.0) + float(v) * n
        count += n
    keys = sorted(set(sums) | set(LOSS_KEYS))
    vec = torch.tensor([sums.get(k, 0.0) for k in keys] + [count], dtype=torch.float64,
                       device=run.device)
    if run.distributed:
        dist.all_reduce(vec)
    if vec[-1] == 0:  # every validation view was non-finite
        out = {k: float("nan") for k in keys}
    else:
        out = {k: float(vec[i] / vec[-1]) for i, k in enumerate(keys)}
    w = run.cfg.loss  # the selection score: the total without the frame heads' terms
    out["sc3k"] = out["total"] - sum(weight * out.get(term, 0.0) for term, weight in (
        ("frame", w.w_frame), ("frame_res", w.w_frame_residual), ("turn", w.w_turn)))
    return out


def _restore_log(run: TrainingRun, record: dict | None) -> None:
    """The log as of the checkpoint a resume continues from: lines of later epochs dropped,
    and the checkpoint's own epoch line added back from its metadata when the run was killed
    between writing the checkpoint and logging it (so the log has every epoch once)."""
    lines = run.log_path.read_text().splitlines() if run.log_path.is_file() else []
    kept = [line for line in lines
            if line.strip() and json.loads(line).get("epoch", 0) <= run.start_epoch]
    logged = {json.loads(line).get("epoch") for line in kept}
    if record is not None and record.get("epoch") == run.start_epoch and \
            run.start_epoch not in logged:
        kept.append(json.dumps(record))
    if kept or run.log_path.is_file():
        run.log_path.write_text("".join(line + "\n" for line in kept))


def save_epoch(run: TrainingRun, epoch: int, result: EpochResult, val_terms: dict,
               elapsed: float) -> bool:
    """Rank 0: best.safetensors when the validation score improved, last.safetensors (with the
    optimiser state), then the log line. Returns whether it improved.

    The pose reference proper is computed once, by finalise. These per-epoch checkpoints carry
    a provisional one, the keypoints on the first reference cloud (a single forward pass):
    load_model needs a reference in every checkpoint, and a run stopped before finalise
    (Ctrl-C, SIGKILL, an error) should still leave a best.safetensors whose poses make sense.
    `sc3k-train --resume` on the same out_dir finalises such a run's best checkpoint."""
    if run.rank != 0:
        return False
    score = val_terms["sc3k"]
    last = run.cfg.train.select == "last"
    improved = last or score < run.best_val
    run.best_val = score if last else min(run.best_val, score)
    record = {"epoch": epoch, "train": result.terms, "val": val_terms,
              "skipped_steps": result.skipped, "seconds": round(elapsed, 1),
              "lr": run.optimizer.param_groups[0]["lr"]}
    run.out_dir.mkdir(parents=True, exist_ok=True)
    ref = _reference_keypoints(run.model, run.reference_clouds[:1], run.device)
    meta = {"epoch": epoch, "best_val_loss": run.best_val, "selection": _selection(run.cfg),
            "val": val_terms, "train": result.terms, "data": _data_meta(run),
            "log_record": record,  # restores the log line if a kill comes before it
            "commands": run.commands + ([run.command] if run.command else []),
            "train_seconds": round(run.prior_seconds + elapsed, 1),
            "low_rate_since": run.low_rate_since,
            "reference": "provisional: keypoints on the first reference cloud (training "
                         "did not finish this checkpoint; sc3k-train --resume does)"}
    if improved:
        save_model(run.best_path, run.model, run.cfg, ref, dict(meta, best_epoch=epoch))
    save_model(run.last_path, run.model, run.cfg, ref, meta, run.optimizer)
    # Logged after the checkpoint, so the log never runs ahead of what a resume continues from.
    with open(run.log_path, "a") as f:
        f.write(json.dumps(record) + "\n")
    tr, v = result.terms, val_terms
    run.say(f"epoch {epoch}: train {tr.get('total', float('nan')):.4f} val {v['total']:.4f} "
            f"con {v['con']:.4f} pose {v['pose']:.4f}{' *' if improved else ''} "
            f"({elapsed:.0f}s)")
    return improved


def finalise(run: TrainingRun) -> Path:
    """Rank 0: store the pose reference in the best checkpoint (reloaded from disk: after a
    resume, the best may come from an earlier run) -- the model's mean keypoints over the
    canonical-pose training clouds, or its keypoints on data.reference_cloud. Returns its path."""
    if run.rank != 0:
        return run.best_path
    if not run.best_path.is_file() and run.last_path.is_file():
        raise TrainingError(f"no best checkpoint was written in {run.out_dir}")
    try:
        loaded = load_model(run.best_path, run.device)
        model, meta = loaded.model, loaded.meta
    except CheckpointError as exc:
        raise TrainingError(str(exc)) from None
    clouds = run.reference_clouds
    ref = _reference_keypoints(model, clouds, run.device, limit=len(clouds))
    meta["reference"] = run.reference_note
    cfg = Config.from_dict(meta["config"])
    if not run.cfg.data.is_aligned():
        up = canonical_up(run, model)
        cfg.model.up_axis, cfg.model.up_sign = up.axis, up.sign
        meta["canonical_up"] = up.line
        run.say(up.line)
    if run.last_path.is_file():  # the whole run's provenance, not only the best epoch's
        last = load_checkpoint(run.last_path)[1]
        meta["commands"], meta["run_train_seconds"] = last.get("commands", []), \
            last.get("train_seconds")
    if run.command and meta.get("commands", [])[-1:] != [run.command]:
        # an invocation that trained no epoch (a resume that only finalises) is provenance too
        meta["commands"] = list(meta.get("commands", [])) + [run.command]
    meta = content_meta(meta)  # save_model writes the format keys anew
    save_model(run.best_path, model, cfg, ref, meta)
    if run.cfg.train.fit_gate:
        fit_run_gate(run)
    return run.best_path


def canonical_up(run: TrainingRun, model: KeypointModel):
    """An unaligned run's canonical up (training/canonical_up.py), read from where the
    cameras of its training and val views were in the model's frame: clouds in the sensor's
    frame only (data.viewpoint sensor), else not known."""
    from sc3k_core.training.canonical_up import camera_directions, not_known, read_up
    if not model.canonicalizes:
        return not_known("model.canonicalizer none: the input's own frame")
    if run.cfg.data.viewpoint != "sensor":
        return not_known("data.viewpoint none: no camera to read it from")
    # from the records, not run.train_clouds / val_clouds: those are turned into the consensus
    # frame, while the cameras (consensus.viewpoints) are in each cloud's sensor frame
    records = run.train_recs + run.val_recs
    clouds = prepare_clouds(records, run.cfg.model.num_points, run.cfg.train.seed)
    return read_up(camera_directions(model, clouds, _cameras(records), run.device))


def fit_run_gate(run: TrainingRun) -> None:
    """Rank 0, after finalise: the best checkpoint's declared turns (from the training
    clouds' own symmetry masks) and trust gate (its val split's deployment views), written
    into it.
    Pseudo-aligned clouds declare the turns under which most of them fit their consensus
    template as well turned (consensus.view_turn_masks; run.view_masks where
    tolerate_view_turns measured them against the final template already), and the turns their
    cross-fitted halves' models could not tell apart (crossfit.declaration_with_halves); clouds
    without any shared pose (pca_template, none) declare nothing. Neither gives the gate a
    truth: the val clouds' own consensus alignments are none (on a generated recording most
    are off by more than the promise, and a gate fitted on them withholds every pose). Such a
    model's gate is fitted without labels on its val clouds (calibrate.fit_gate label_free:
    views scored against the model's own pose of the cloud they were drawn from); a model
    without a frame (model.canonicalizer none) gets none, and publishes every pose with its
    alternatives."""
    from sc3k_core.evaluation.calibrate import declaration, fit_gate, write_gate
    from sc3k_core.inference.estimator import KeypointEstimator
    from sc3k_core.training.consensus import TURN_FIT_RATIO, view_turn_masks
    from sc3k_core.training.crossfit import declaration_with_halves
    from sc3k_core.turns import declare
    cfg = run.cfg
    data = run.data_summary.removeprefix("data: ")
    if run.consensus is not None:
        # the clouds in the consensus frame: a turn is declared when most of them fit its
        # template as well turned
        symmetry = declaration_with_halves(declare(
            run.view_masks if run.view_masks is not None else view_turn_masks(run.consensus),
            f"the consensus views of {data}, each turned against the template",
            ratio=TURN_FIT_RATIO), run.crossfit_disagreement)
    elif run.shared_pose:
        symmetry = declaration(run.train_recs, cfg.train.seed, f"the training clouds of {data}")
    else:
        symmetry = declare(np.zeros((0, 3), bool), "none: the clouds share no pose")
    # only a dataset's own shared pose is a truth for the gate; without one, the model's own
    # poses of the val clouds as they were recorded stand in for it
    est = KeypointEstimator.from_checkpoint(run.best_path, str(run.device))
    label_free = not cfg.data.is_aligned()
    val = run.val_recs if not label_free or est.model.canonicalizes else []
    gate = fit_gate(est, val, symmetry, how=f"the val clouds of {data}: ",
                    label_free=label_free)
    write_gate(run.best_path, run.best_path, gate)
    for line in gate.lines:
        run.say(line)


def _reference_keypoints(model: KeypointModel, clouds: np.ndarray, device, limit: int = 128
                         ) -> np.ndarray:
    """Mean keypoints (K, 3) of the model on (up to `limit` of) canonical-pose clouds
    (R, N, 3): the pose reference."""
    model.eval()
    with torch.inference_mode():
        out = [model(torch.as_tensor(clouds[i:i + 32], device=device)).keypoints
               for i in range(0, min(len(clouds), limit), 32)]
    return torch.cat(out).mean(0).cpu().numpy()


def _reference_clouds(cfg: Config, train_recs: list[CloudRecord], train_clouds: np.ndarray
                      ) -> tuple[np.ndarray, str]:
    """The clouds (C, N, 3) whose keypoints define the pose reference, and how (for the
    checkpoint's metadata): data.reference_cloud (a training record's name or a file), else
    every training cloud."""
    name = cfg.data.reference_cloud
    if not name:
        return train_clouds, f"mean keypoints over {len(train_clouds)} canonical training clouds"
    matches = [i for i, r in enumerate(train_recs)
               if r.name == name or Path(r.name).stem == Path(name).stem]
    if matches:
        clouds = train_clouds[matches[:1]]
    else:
        from sc3k_core.data.readers import read_cloud_file
        clouds = model_input(prepare_cloud(read_cloud_file(name)), cfg.model.num_points,
                             "fps").points[None]
    return clouds, f"keypoints on reference cloud {name}"


def _data_meta(run: TrainingRun) -> dict:
    d = run.cfg.data
    return {"source": d.source, "root": str(d.root), "category": d.category,
            "frame": run.frame_note,
            "train_clouds": len(run.train_recs), "val_clouds": len(run.val_recs),
            "summary": run.data_summary}
