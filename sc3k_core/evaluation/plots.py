"""PNG pictures for people: keypoints over clouds, robustness curves (matplotlib, Agg)."""
from __future__ import annotations

from pathlib import Path

import matplotlib


matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


VIEWS = ((20, -60), (20, 120))  # (elevation, azimuth) degrees: front-ish and back-ish


def _save(fig, path: str | Path) -> Path:
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def keypoint_colors(k: int) -> np.ndarray:
    """One stable colour per keypoint id, (k, 4) RGBA (the same map the node's markers use)."""
    return plt.get_cmap("tab10" if k <= 10 else "tab20")(np.arange(k) % (10 if k <= 10 else 20))


def plot_keypoints(clouds: list[np.ndarray], keypoints: list[np.ndarray], titles: list[str],
                   path: str | Path, up_axis: int = 1) -> Path:
    """Grid: one row per object, two views each; grey cloud, keypoints coloured by id."""
    n = len(clouds)
    fig = plt.figure(figsize=(7, 3.3 * n))
    order = [0, 2, 1] if up_axis == 1 else [0, 1, 2]  # draw the up axis vertically
    for i, (pc, kp, title) in enumerate(zip(clouds, keypoints, titles)):
        colors = keypoint_colors(len(kp))
        for j, (elev, azim) in enumerate(VIEWS):
            ax = fig.add_subplot(n, 2, 2 * i + j + 1, projection="3d")
            ax.scatter(*pc[:, order].T, s=1, c="0.6", alpha=0.35, depthshade=False)
            ax.scatter(*kp[:, order].T, s=60, c=colors, edgecolors="k", depthshade=False)
            for k, p in enumerate(kp[:, order]):
                ax.text(*p, str(k), fontsize=7)
            ax.view_init(elev, azim)
            ax.set_box_aspect((1, 1, 1))
            lim = np.abs(pc).max()
            ax.set_xlim(-lim, lim), ax.set_ylim(-lim, lim), ax.set_zlim(-lim, lim)
            ax.set_axis_off()
            ax.set_title(f"{title} (view {j + 1})", fontsize=8)
    return _save(fig, path)


def plot_curves(x: list, series: dict, xlabel: str, path: str | Path, title: str = "",
                logx: bool = False) -> Path:
    """series: label -> list of y values (one per x); one panel per label, four per row."""
    cols = min(4, len(series))  # wrap: eight panels in one row are unreadable
    rows = -(-len(series) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3 * rows), squeeze=False)
    for ax in axes.flat[len(series):]:
        ax.set_visible(False)
    for ax, (label, ys) in zip(axes.flat, series.items()):
        ax.plot(x, ys, "o-")
        ax.set_xlabel(xlabel)
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
        if logx:
            ax.set_xscale("log", base=2)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def plot_condition_bars(results: dict, keys: list[tuple[str, str]], path: str | Path,
                        title: str = "") -> Path:
    """Grouped horizontal bars: one group per condition (results: name -> metrics), one bar
    per (key, label) in keys; values in % (0-100). Missing values are drawn as 0."""
    names = list(results)
    fig, ax = plt.subplots(figsize=(7.5, 0.9 + 0.25 * len(names) * len(keys)))
    height = 0.8 / max(len(keys), 1)
    y = np.arange(len(names))
    for k, (key, label) in enumerate(keys):
        vals = [results[n].get(key) or 0.0 for n in names]
        ax.barh(y + (k - (len(keys) - 1) / 2) * height, vals, height, label=label)
    ax.set_yticks(y, names, fontsize=8)
    ax.invert_yaxis()  # first condition on top, as in the table
    ax.set_xlim(0, 100)
    ax.set_xlabel("% of view pairs")
    ax.grid(axis="x", alpha=0.3)
    # below the axes, so a bar at 100 % is never hidden behind it
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=len(keys))
    if title:
        ax.set_title(title, fontsize=10)
    return _save(fig, path)
