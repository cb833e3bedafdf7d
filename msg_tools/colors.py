"""Stable per-id keypoint colours (matplotlib's tab10 / tab20 values, so the node's RViz
markers and the evaluation pictures agree) without importing matplotlib."""
from __future__ import annotations


_TAB10 = ["1f77b4", "ff7f0e", "2ca02c", "d62728", "9467bd", "8c564b", "e377c2", "7f7f7f",
          "bcbd22", "17becf"]
_TAB20 = ["1f77b4", "aec7e8", "ff7f0e", "ffbb78", "2ca02c", "98df8a", "d62728", "ff9896",
          "9467bd", "c5b0d5", "8c564b", "c49c94", "e377c2", "f7b6d2", "7f7f7f", "c7c7c7",
          "bcbd22", "dbdb8d", "17becf", "9edae5"]


def keypoint_rgba(k: int, num_keypoints: int) -> tuple:
    """Colour of keypoint id k as (r, g, b, a) floats in [0, 1]."""
    table = _TAB10 if num_keypoints <= 10 else _TAB20
    h = table[k % len(table)]
    return (int(h[0:2], 16) / 255.0, int(h[2:4], 16) / 255.0, int(h[4:6], 16) / 255.0, 1.0)
