"""The 180-degree turns about an object's own axes, and the turns a category declares.

A frame estimate of a near-symmetric object is most often wrong by one of these turns (the
front and back of a bathtub swapped is the turn about its up axis), so they are the
hypotheses tracking weighs and the alternatives a published pose announces. With the identity
they form the Klein four-group: ``TURNS[i] @ TURNS[j] == TURNS[i ^ j]`` (index 0 the identity,
1, 2, 3 the turns about x, y, z), so a set of turns closes into a group by XOR of indices.

Declared turns (NOCS reads a phone modulo its turn about up, BOP lists each object's
symmetries): a category declares a turn when most of its training shapes look the same under
it. The rule is applied to the data, never to a category's name: each training cloud, in the
canonical frame at DECLARE_POINTS points, is tested with symmetry.self_symmetry_mask (its
half-vs-half Chamfer ratio under the turn at most DECLARE_RATIO, 1.5, the evaluation's own
exact-symmetry cut), and a turn is declared when at least DECLARE_LEVEL (half) of the clouds
pass. A published pose then
promises to be within 10 degrees of the truth modulo the declared turns (and the object's own
exact symmetry), and says how likely each declared alternative is.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sc3k_core.symmetry import AXIS_TURNS, DEFAULT_RATIO


AXIS_NAMES = ("x", "y", "z")
# (4, 3, 3): the identity, then the 180-degree turns about the object frame's x, y, z.
TURNS = np.concatenate([np.eye(3)[None], AXIS_TURNS])
DECLARE_RATIO = DEFAULT_RATIO  # a cloud is symmetric under a turn at this half-vs-half ratio
DECLARE_LEVEL = 0.5  # ... and the turn is declared when this share of the clouds is
# ... each cloud tested at this many points (FPS), whatever the model's input size: the ratio
# compares a turn with the sampling floor of two halves, so sparser clouds look more
# symmetric (at 256 points every bathtub passes every turn); 2,048 is KeypointNet's density,
# where the evaluation's cut of 1.5 was chosen
DECLARE_POINTS = 2048


def parse_turns(names) -> tuple[str, ...]:
    """Turn names (any iterable of 'x', 'y', 'z', any case, repeats allowed) -> the sorted
    tuple of distinct names. ValueError naming what is not an axis."""
    out = set()
    for name in names:
        key = str(name).strip().lower()
        if key not in AXIS_NAMES:
            raise ValueError(f"'{name}' is not a turn axis (use x, y or z)")
        out.add(key)
    return tuple(sorted(out))


def group_indices(names) -> tuple[int, ...]:
    """Indices into TURNS of the group the named turns generate (the identity, 0, first):
    two turns imply the third (x then y is z)."""
    group = {0}
    for name in parse_turns(names):
        k = AXIS_NAMES.index(name) + 1
        group |= {g ^ k for g in group}
    return tuple(sorted(group))


def group_key(names) -> str:
    """The name of the generated group: '' (none), 'x', 'y', 'z' or 'xyz'."""
    return "".join(AXIS_NAMES[k - 1] for k in group_indices(names) if k)


GROUP_KEYS = ("", "x", "y", "z", "xyz")  # every subgroup of the Klein four-group


def upright_turns(names, up_axis: int) -> tuple[str, ...]:
    """Of the group the named turns generate, the turn an object standing upright can be in:
    the one about its up axis (index 0-2), also where two horizontal turns imply it (x then z
    is y). A gravity prior stands the frame's up along gravity, so a turn about a horizontal
    axis, which stands the object on its head, is no alternative under it."""
    return (AXIS_NAMES[up_axis],) if up_axis + 1 in group_indices(names) else ()


def turn_index(turn: np.ndarray) -> int:
    """The index into TURNS of a turn matrix (3, 3) (the nearest one)."""
    return int(np.argmin(np.abs(TURNS - np.asarray(turn, np.float64)[None]).sum((1, 2))))


def reindexed(probs: np.ndarray, turn: int) -> np.ndarray:
    """Probabilities (4,) of a pose's turns, re-indexed to the pose turned by TURNS[turn]:
    its turn m is the old pose's turn (turn ^ m)."""
    return np.asarray(probs, np.float64)[[turn ^ m for m in range(4)]]


class DeclaredSymmetry(NamedTuple):
    """The turns a model declares and the evidence for them (kept in the checkpoint)."""

    turns: tuple  # declared turn names, e.g. ('y',)
    shares: tuple  # (3,) share of the clouds symmetric under the turn about x, y, z
    clouds: int  # how many clouds were tested
    ratio: float = DECLARE_RATIO
    level: float = DECLARE_LEVEL
    source: str = ""  # which clouds (e.g. "344 canonical train clouds of keypointnet bathtub")

    def to_meta(self) -> dict:
        return {"declared": list(self.turns),
                "shares": {a: round(float(s), 4) for a, s in zip(AXIS_NAMES, self.shares)},
                "clouds": int(self.clouds), "ratio": float(self.ratio),
                "level": float(self.level), "source": self.source}

    @classmethod
    def from_meta(cls, meta: dict | None) -> "DeclaredSymmetry | None":
        """The checkpoint's declaration; None when it has none (a model trained before
        declarations: no turn is declared)."""
        if not meta or "declared" not in meta:
            return None
        shares = meta.get("shares", {})
        return cls(parse_turns(meta["declared"]),
                   tuple(float(shares.get(a, 0.0)) for a in AXIS_NAMES),
                   int(meta.get("clouds", 0)), float(meta.get("ratio", DECLARE_RATIO)),
                   float(meta.get("level", DECLARE_LEVEL)), str(meta.get("source", "")))

    def summary(self) -> str:
        """One line, e.g. 'y (symmetric: x 0 %, y 83 %, z 1 % of 344 clouds at ratio 1.5)'."""
        shares = ", ".join(f"{a} {100 * s:.0f} %" for a, s in zip(AXIS_NAMES, self.shares))
        return (f"{', '.join(self.turns) or 'none'} (symmetric: {shares} of {self.clouds} "
                f"clouds at ratio {self.ratio:g}; declared at {100 * self.level:.0f} %)")


def declare(masks: np.ndarray, source: str = "", level: float = DECLARE_LEVEL,
            ratio: float = DECLARE_RATIO) -> DeclaredSymmetry:
    """The declaration from per-cloud symmetry masks (R, 3) bool (symmetry.self_symmetry_mask
    of each canonical cloud at `ratio`): a turn is declared when at least `level` of the
    clouds are symmetric under it."""
    m = np.asarray(masks, bool).reshape(-1, 3)
    shares = m.mean(0) if len(m) else np.zeros(3)
    turns = tuple(a for a, s in zip(AXIS_NAMES, shares) if len(m) and s >= level)
    return DeclaredSymmetry(turns, tuple(float(s) for s in shares), len(m), float(ratio),
                            float(level), source)
