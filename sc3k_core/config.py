"""One typed configuration for training, evaluation and inference.

Loaded from YAML, overridable from the command line with ``section.key=value`` pairs, and
saved (as plain JSON) into every checkpoint so a model always carries how it was made.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import json
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A configuration file or override that cannot be used (message names the key)."""


# train.select -> the name of the selection rule kept in every checkpoint's metadata: "val",
# the epoch with the lowest val SC3K loss; "last", the run's last epoch (training/trainer.py)
SELECTIONS = {"val": "val_sc3k_loss", "last": "last_epoch"}
# The canonicalisers (sc3k_core.inference.model.build_canonicalizer makes them by name).
CANONICALIZERS = ("none", "pca_template", "pca_learned", "grid_learned")


@dataclass
class ModelConfig:
    arch: str = "fast"  # "paper" (PointNet + T-Nets + residual blocks) | "fast"
    num_keypoints: int = 10
    num_points: int = 2048
    # "none": the paper's plain path; "pca_template": principal axes, 24-way choice by Chamfer
    # to an unsupervised template; "pca_learned": the choice learned from aligned training
    # data; "grid_learned": a learned distribution over a grid of frames in the principal
    # frame, then the best frame's 180-degree turns verified (sc3k_core.inference.frame_grid)
    canonicalizer: str = "grid_learned"
    template_points: int = 256
    icp_iters: int = 3
    score_points: int = 128
    # The canonical frame's up, for a gravity prior: the axis (ShapeNet / KeypointNet: y)
    # and its sign (1: +axis is up, -1: -axis is up, 0: the frame has no known up, and the
    # gravity prior is not used). A dataset's alignment gives it; a model trained on
    # unaligned clouds reads it from its training views (training/canonical_up.py).
    up_axis: int = 1
    up_sign: int = 1
    # grid_learned: the super-Fibonacci grid size its cells are cut from (1152 -> 24 x 50
    # cells), points the proposal looks at, and the verifier's training frames: the true
    # frame turned by up to this many degrees (about the proposal's error).
    grid_points: int = 1152
    proposal_points: int = 512
    verify_jitter_deg: float = 15.0
    # grid_learned: the looks of the cloud's principal frame the proposal averages at inference
    # (training draws one per cloud): 4 = the sign choices of its axes; 24 = every signed
    # order of them as well, so that two extents close enough to swap their axes between
    # instances change nothing (6x the proposal's cost)
    proposal_variants: int = 4
    # grid_learned: dropout rate on the verifier's head in training (0 = none), against its
    # memory of the training instances' turns
    verifier_dropout: float = 0.0


@dataclass
class LossConfig:
    w_sep: float = 0.5
    w_shape: float = 6.0
    w_vol: float = 1.0
    w_ovr: float = 0.07
    w_con: float = 1.0
    w_pose: float = 0.05
    tau_overlap: float = 0.05
    min_separation: float = 0.01
    w_frame: float = 1.0  # pca_learned: cross-entropy of the frame head; grid_learned: of the
    # proposal over the grid cells
    w_frame_residual: float = 1.0  # grid_learned: L1 of the cells' residual rotations (rad)
    w_turn: float = 1.0  # grid_learned: cross-entropy of the verifier over the 4 turns


@dataclass
class AugmentConfig:
    rotation: str = "so3"  # "so3" | "upright" | "none"
    up_axis: int = 1  # ShapeNet / KeypointNet: y is up
    elevation_deg: tuple = (20.0, 32.0)
    noise_sigma: float = 0.01
    noise_prob: float = 1.0
    # Train on what the node sees: half the views single-view partial clouds, some decimated
    # (docs/RESULTS.md: the recipe and its measurement).
    partial_prob: float = 0.5
    # Share of the views drawn by the `table` deployment protocol instead (upright object, a
    # camera 15-75 degrees above the horizon, partial): with partial_prob 0.5 the views are
    # 30 % table, 35 % partial from any direction, 35 % whole.
    table_prob: float = 0.3
    decimate_prob: float = 0.2
    # Share of training batches whose canonicaliser is given the true up direction, so the
    # frame scorer also learns to rate the yaw-only candidates of the gravity prior.
    up_prior_prob: float = 0.5
    decimate_min_points: int = 256
    canon_jitter_deg: float = 8.0
    # Shape augmentation: each training cloud stretched along its canonical axes by a factor
    # in [1 / (1 + axis_scale), 1 + axis_scale] per axis (log-uniform, one draw for both views
    # of a pair), then put back in the unit sphere; 0 = off. More shapes than a category's
    # few instances, with the same canonical frame and self-symmetries.
    axis_scale: float = 0.0


@dataclass
class DataConfig:
    source: str = "keypointnet"  # "keypointnet" | "folder" | "bag"
    root: str = "../shared/data/keypointnet"
    category: str = "bathtub"
    train_split: str = "train"
    val_split: str = "val"
    bag_topic: str = ""
    val_fraction: float = 0.1  # for folder / bag data that has no split files
    # Whether the clouds share a canonical pose: "auto" = KeypointNet's do (ShapeNet's
    # alignment), a folder's or a bag's do not (a robot's recording holds each part as it
    # lay); "true" / "false" say so. Unaligned clouds get a shared frame by consensus before a
    # learned frame family trains (training/consensus.py).
    aligned: str = "auto"
    # ... and of such a recording, the views are partial already: its training views are not
    # cut again (augment.partial_prob), whatever that is set to; false: cut as aligned clouds
    # are. Unaligned clouds are never drawn as table views or with a gravity prior
    # (augment.table_prob, up_prior_prob): their shared frame's up is unknown while they train
    recording_views: bool = True
    # Where the camera was for each unaligned cloud: "sensor" = the clouds are in the sensor's
    # frame (the camera at the origin), as a segmentation pipeline publishes them, and the
    # consensus compares surface normals turned toward it; "none" = unknown (another frame):
    # positions only
    viewpoint: str = "sensor"
    reference_cloud: str = ""  # optional: the cloud (path or model id) defining the pose reference

    def is_aligned(self) -> bool:
        """The clouds share a canonical pose (data.aligned resolved)."""
        value = str(self.aligned).strip().lower()
        if value == "auto":
            return self.source == "keypointnet"
        return value in ("true", "1", "yes")


@dataclass
class TrainConfig:
    epochs: int = 100
    batch_size: int = 32
    lr: float = 1e-3
    seed: int = 0
    device: str = "auto"
    threads: int = 0  # 0: leave PyTorch's default
    out_dir: str = "runs/default"
    max_minutes: float = 0.0  # 0: no wall-clock limit; >0 stops after the epoch that passes it
    # The low-rate phase: the run's last share of its budget (of train.epochs, or of this
    # invocation's train.max_minutes when that comes first) trains at lr * low_lr_factor, and
    # best.safetensors is chosen among that phase's epochs. 0: one rate throughout.
    low_lr_share: float = 0.25
    low_lr_factor: float = 0.1
    # best.safetensors: "val" = the epoch with the lowest val SC3K loss, "last" = the last epoch
    # (the end of the low-rate phase)
    select: str = "val"
    max_bad_steps: int = 20  # consecutive non-finite steps before the run stops
    # The run ends by fitting its gate into best.safetensors (calibrate.py): the turns the
    # training clouds declare and the trust calibration on the val split's deployment views.
    fit_gate: bool = True
    # Unaligned clouds of a learned frame family: the share of the run's budget (train.epochs
    # and train.max_minutes) each of two models trained on one half of the recording gets;
    # each tells the other half's views which declared turn of their consensus frame they are
    # in (training/crossfit.py), and training then continues the first one on all the views.
    # 0: train on the consensus frames as found.
    crossfit_share: float = 0.25
    # Unaligned clouds, grid_learned (whose frame losses read each view's symmetry masks):
    # true counts each view's turns under which it fits the consensus template as well turned
    # (consensus.turn_masks) as self-symmetries in the frame losses, so its label is not
    # forced either way. Off by default: on the generated bathtub recording it turned more
    # whole views than it righted partial ones (docs/RESULTS.md, "Your own objects").
    tolerate_view_turns: bool = False
    # Unaligned clouds in the sensor's frame: true makes the consensus' template side of its
    # score ask each placement for the template points its camera would see (consensus.
    # VISIBLE_BACK). Off by default: on the generated recordings it placed more views right
    # (bathtubs from any direction 40.9-44.0 against 27.2-34.5 % modulo up, airplanes 80.8
    # against 43.3 % strictly), but the bathtub model came out level on test by the promise
    # (docs/RESULTS.md, "The seen side"), and on the 48-view CI fixture its frame reads no up.
    consensus_seen_side: bool = False
    # Unaligned clouds of a learned frame family: once this share of the run's budget is
    # spent, every training and val view's frame becomes the model's own frame of it, and
    # training continues on those (training/relabel.py). 0: the consensus frames throughout.
    relabel_at: float = 0.0
    max_train_samples: int = 0  # 0: all (small values make CI runs short)
    max_val_samples: int = 0


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, raw: dict | None) -> "Config":
        cfg = cls()
        for section, values in (raw or {}).items():
            if not hasattr(cfg, section) or not dataclasses.is_dataclass(getattr(cfg, section)):
                raise ConfigError(f"unknown config section '{section}'")
            if not isinstance(values, dict):
                raise ConfigError(f"config section '{section}' must be a mapping")
            for key, value in values.items():
                _set_field(getattr(cfg, section), section, key, value)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        m, t, a = self.model, self.train, self.augment
        checks = [
            (m.arch in ("paper", "fast"), "model.arch must be 'paper' or 'fast'"),
            (m.canonicalizer in CANONICALIZERS,
             f"model.canonicalizer must be one of {', '.join(CANONICALIZERS)}"),
            (m.grid_points >= 24 and m.proposal_points >= 16,
             "model.grid_points must be >= 24 and model.proposal_points >= 16"),
            (1 <= m.num_keypoints <= 256, "model.num_keypoints must be in [1, 256]"),
            (m.proposal_variants in (4, 24), "model.proposal_variants must be 4 or 24"),
            (0 <= m.verifier_dropout < 1, "model.verifier_dropout must be in [0, 1)"),
            (16 <= m.num_points <= 65536, "model.num_points must be in [16, 65536]"),
            (a.rotation in ("so3", "upright", "none"),
             "augment.rotation must be 'so3', 'upright' or 'none'"),
            (a.up_axis in (0, 1, 2), "augment.up_axis must be 0, 1 or 2"),
            (m.up_axis in (0, 1, 2), "model.up_axis must be 0, 1 or 2"),
            (m.up_sign in (-1, 0, 1), "model.up_sign must be 1, -1 or 0 (no known up)"),
            # aligned clouds: the canonical up is the dataset's (augment.up_axis); an unaligned
            # run's model frame is its own, while augment.up_axis stays the data's up
            (not self.data.is_aligned() or (m.up_axis == a.up_axis and m.up_sign == 1),
             "model.up_axis and augment.up_axis name the same axis for aligned clouds: set "
             "both (and model.up_sign 1)"),
            (t.epochs >= 1, "train.epochs must be >= 1"),
            (t.batch_size >= 1, "train.batch_size must be >= 1"),
            (t.lr > 0, "train.lr must be > 0"),
            (0 <= t.low_lr_share < 1, "train.low_lr_share must be in [0, 1)"),
            (0 < t.low_lr_factor <= 1, "train.low_lr_factor must be in (0, 1]"),
            (0 <= t.crossfit_share < 0.5, "train.crossfit_share must be in [0, 0.5)"),
            (0 <= t.relabel_at < 1, "train.relabel_at must be in [0, 1)"),
            (0 <= a.axis_scale <= 1, "augment.axis_scale must be in [0, 1]"),
            (t.select in SELECTIONS,
             f"train.select must be one of {', '.join(repr(k) for k in SELECTIONS)}"),
            (_device_name_ok(t.device), "train.device must be auto, cpu, cuda or cuda:N"),
            (self.data.source in ("keypointnet", "folder", "bag"),
             "data.source must be keypointnet, folder or bag"),
            (str(self.data.aligned).strip().lower() in ("auto", "true", "false", "1", "0",
                                                        "yes", "no"),
             "data.aligned must be auto, true or false"),
            (self.data.viewpoint in ("sensor", "none"), "data.viewpoint must be sensor or none"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(message)


def _device_name_ok(name: str) -> bool:
    from sc3k_core.device import check_device_name, DeviceError
    try:
        check_device_name(name)
    except DeviceError:
        return False
    return True


def _set_field(section_obj: Any, section: str, key: str, value: Any) -> None:
    names = {f.name: f for f in dataclasses.fields(section_obj)}
    if key not in names:
        raise ConfigError(f"unknown config key '{section}.{key}'")
    current = getattr(section_obj, key)
    try:
        if isinstance(current, bool):
            if isinstance(value, str):
                if value.lower() not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError(value)
                value = value.lower() in ("true", "1", "yes")
            value = bool(value)
        elif isinstance(current, int):
            value = int(value)
        elif isinstance(current, float):
            value = float(value)
        elif isinstance(current, tuple):
            if isinstance(value, str):
                value = yaml.safe_load(value)
            value = tuple(float(v) for v in value)
        else:
            value = str(value)
    except (TypeError, ValueError):
        raise ConfigError(f"config key '{section}.{key}' expects {type(current).__name__}, "
                          f"got {value!r}") from None
    setattr(section_obj, key, value)


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Read a YAML config (optional) and apply ``section.key=value`` overrides."""
    raw: dict = {}
    if path:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file not found: {p}")
        try:
            raw = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"config file {p} is not valid YAML: {exc}") from None
        if not isinstance(raw, dict):
            raise ConfigError(f"config file {p} must contain a mapping")
    for item in overrides or []:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"override '{item}' must look like section.key=value")
        dotted, value = item.split("=", 1)
        section, key = dotted.split(".", 1)
        raw.setdefault(section, {})
        if not isinstance(raw[section], dict):
            raise ConfigError(f"config section '{section}' must be a mapping")
        raw[section][key] = yaml.safe_load(value) if value else value
    return Config.from_dict(raw)
