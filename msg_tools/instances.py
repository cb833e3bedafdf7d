"""Instance labels of a cloud -> per-instance point index groups (numpy only).

A segmentation pipeline marks each point with the object it belongs to (an integer label of
any PointField datatype, possibly stored as float). Rules, in order:

1. A point whose label is not an integer in [0, 2**32 - 1] is dropped and counted by reason:
   NaN/inf (`nonfinite`), a fractional float such as 2.5 (`fractional`, never rounded: a
   fractional value means the field is not a label), negative or above uint32
   (`out_of_range`; -1 is the common "no object" mark). Instance ids are published as uint32.
2. Instances with fewer than min_points points are skipped and counted.
3. At most max_instances remain: the largest (most points: the best-observed objects, whose
   estimates are the most reliable) are kept, ties broken by the lower id; the rest are
   counted. Groups come out in ascending instance id whatever was kept.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


UINT32_MAX = 2 ** 32 - 1


class LabelCheck(NamedTuple):
    ids: np.ndarray  # (M,) int64 instance ids of the kept points
    keep: np.ndarray  # (N,) bool: the points whose label is usable
    dropped: dict  # reason -> number of points dropped (nonfinite, fractional, out_of_range)


class InstanceSplit(NamedTuple):
    groups: list  # [(instance id, (n_i,) int64 indices into the ids array)], ascending id
    skipped_small: int  # instances with fewer than min_points points
    skipped_cap: int  # instances beyond max_instances


def check_labels(values: np.ndarray) -> LabelCheck:
    """Usable integer instance ids of (N,) label values of any integer or float dtype."""
    values = np.asarray(values).reshape(-1)
    if values.dtype.kind in "iu":
        wide = values.astype(np.int64)  # every PointField integer type fits
        in_range = (wide >= 0) & (wide <= UINT32_MAX)
        return LabelCheck(wide[in_range], in_range,
                          {"nonfinite": 0, "fractional": 0,
                           "out_of_range": int(len(wide) - in_range.sum())})
    if values.dtype.kind != "f":
        raise TypeError(f"labels must be integers or floats, not {values.dtype}")
    with np.errstate(invalid="ignore"):  # NaN payloads of any bit pattern widen to NaN
        wide = values.astype(np.float64)
        finite = np.isfinite(wide)
        integral = finite & (np.floor(wide) == wide)
        in_range = integral & (wide >= 0) & (wide <= UINT32_MAX)
    dropped = {"nonfinite": int(len(wide) - finite.sum()),
               "fractional": int(finite.sum() - integral.sum()),
               "out_of_range": int(integral.sum() - in_range.sum())}
    return LabelCheck(wide[in_range].astype(np.int64), in_range, dropped)


def split_instances(ids: np.ndarray, min_points: int, max_instances: int) -> InstanceSplit:
    """(M,) integer instance ids -> index groups per instance (rules 2 and 3 above).

    O(M log M) whatever the number of distinct ids (100,000 one-point instances included)."""
    ids = np.asarray(ids, np.int64).reshape(-1)
    if len(ids) == 0:
        return InstanceSplit([], 0, 0)
    uniq, inverse, counts = np.unique(ids, return_inverse=True, return_counts=True)
    large = np.flatnonzero(counts >= min_points)
    skipped_small = len(uniq) - len(large)
    skipped_cap = max(0, len(large) - max_instances)
    if skipped_cap:
        # lexsort: last key first -> most points first, then the lower id.
        best = np.lexsort((uniq[large], -counts[large]))[:max_instances]
        large = np.sort(large[best])
    order = np.argsort(inverse.reshape(-1), kind="stable")  # points grouped by instance
    ends = np.cumsum(counts)
    groups = [(int(uniq[i]), order[ends[i] - counts[i]:ends[i]]) for i in large]
    return InstanceSplit(groups, int(skipped_small), int(skipped_cap))
