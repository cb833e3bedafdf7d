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
    """series: label -> list of y values (one per x); one panel per label."""
    fig, axes = plt.subplots(1, len(series), figsize=(3.2 * len(series), 3))
    axes = np.atleast_1d(axes)
    for ax, (label, ys) in zip(axes, series.items()):
        ax.plot(x, ys, "o-")
        ax.set_xlabel(xlabel)
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
        if logx:
            ax.set_xscale("log", base=2)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)
