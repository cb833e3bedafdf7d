"""The estimator's run-time settings and the one table of their limits.

The limits live here once: `EstimatorSettings` checks against them when it is made, and the
node's parameter descriptors (sc3k_ros.node.params) take their integer ranges from them, so a
range the node advertises is the range the estimator accepts.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from sc3k_core.inference.precision import PRECISIONS
from sc3k_core.preprocess import DECIMATION_METHODS
from sc3k_core.turns import parse_turns


class SettingsError(ValueError):
    """An estimator setting out of range; the message names it."""


class Limit(NamedTuple):
    """An integer setting's range [lo, hi]; `zero`: what 0 means when 0 is also allowed."""

    lo: int
    hi: int
    zero: str = ""

    @property
    def descriptor_range(self) -> tuple[int, int]:
        """The range a ROS IntegerRange can express (0 included when 0 is allowed)."""
        return (0 if self.zero else self.lo), self.hi

    def check(self, name: str, value: int) -> None:
        if self.zero and value == 0:
            return
        if not self.lo <= value <= self.hi:
            zero = f"0 ({self.zero}) or " if self.zero else ""
            raise SettingsError(f"{name} must be {zero}in [{self.lo}, {self.hi}]")


POSE_ROTATIONS = ("frame", "keypoints")
LIMITS = {
    "num_points": Limit(16, 65536, "model default"),
    "frame_rescore": Limit(0, 24),
    "min_points": Limit(3, 1_000_000),
}


@dataclass(frozen=True)
class EstimatorSettings:
    """What a caller may change at run time. Immutable and checked when made (SettingsError):
    a change makes a new object and swaps it whole, so a call that started with one settings
    object finishes with it (no lock needed), and no invalid settings object exists."""

    num_points: int = 0  # points fed to the network; 0 = the model's own
    decimation: str = "random_fps"  # one of preprocess.DECIMATION_METHODS
    min_points: int = 32  # fewer finite points: InputError
    seed: int = 0  # decimation rng seed: the same cloud always gives the same answer
    # Gravity prior: the up direction (3 numbers, any length) in the clouds' frame, or None
    # (unknown: the full SO(3) frame search). With it only the yaw is searched.
    up: tuple | None = None
    # "float32", or "bfloat16": the MLPs' matmuls in bfloat16 (float32 accumulation), several
    # times faster on CPUs with AMX / AVX-512 BF16; geometry stays float32 / float64. Where
    # bfloat16 is not native (AVX2-only CPUs) float32 runs instead (precision.py).
    precision: str = "float32"
    # Candidate frames re-rated by their mean score over interleaved 256-point subsets of all
    # the points the network gets, not one strided subset (canonical.rescored_logits; needs
    # >= 512 points): grid_learned re-rates its 4 turns for any value >= 4 (fewer do the best
    # this many), pca_learned the best this many of its 24 candidates. 0 = off.
    frame_rescore: int = 0
    # Where the pose's rotation comes from (pose.py): "frame", the model's canonical frame
    # (scale and translation from the keypoints), or "keypoints", SC3K's Procrustes of the
    # reference keypoints; a model without a canonicaliser always uses "keypoints".
    pose_rotation: str = "frame"
    # The 180-degree turns the published pose's promise is modulo (turns.py): None = the
    # model's declaration (from its training clouds), () = none (the strict promise: front
    # and back must be right), or names such as ('y',).
    symmetric_turns: tuple | None = None

    def __post_init__(self):
        for f in fields(self):
            if f.name in LIMITS:
                LIMITS[f.name].check(f.name, getattr(self, f.name))
        if self.up is not None:
            up = np.asarray(self.up, np.float64)
            if up.shape != (3,) or not np.isfinite(up).all() or np.linalg.norm(up) < 1e-9:
                raise SettingsError("up must be 3 finite numbers, not all zero (or unset)")
            object.__setattr__(self, "up", tuple(float(v) for v in up))
        if self.precision not in PRECISIONS:
            raise SettingsError(f"precision must be one of {', '.join(PRECISIONS)}")
        if self.decimation not in DECIMATION_METHODS:
            raise SettingsError(f"decimation must be one of {', '.join(DECIMATION_METHODS)}")
        if self.pose_rotation not in POSE_ROTATIONS:
            raise SettingsError(f"pose_rotation must be one of {', '.join(POSE_ROTATIONS)}")
        if self.symmetric_turns is not None:
            try:
                object.__setattr__(self, "symmetric_turns", parse_turns(self.symmetric_turns))
            except (TypeError, ValueError) as exc:
                raise SettingsError(f"symmetric_turns: {exc}") from None

    def replace(self, **changes) -> "EstimatorSettings":
        """A new, checked settings object with these fields changed (SettingsError for an
        unknown name or a bad value)."""
        names = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - names)
        if unknown:
            raise SettingsError(f"unknown estimator setting(s): {', '.join(unknown)}")
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        return EstimatorSettings(**{**values, **changes})
