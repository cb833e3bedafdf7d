"""Evaluation of a checkpoint (DESIGN.md s.6): canonical inputs, the `upright` and `so3`
rotation protocols, and robustness sweeps (noise, decimation, single-view partial clouds).

All metrics are in the normalised frame of each object (cloud centred, unit sphere). Rotated
inputs are rotated back before labelling. Everything runs through the estimator's model.
"""
from __future__ import annotations

import itertools
from typing import Callable

import numpy as np
from tqdm import tqdm

from .augment import add_noise, dense_resample, single_view_partial
from .data import CloudRecord
from .estimator import KeypointEstimator
from .geometry import random_rotations
from . import metrics
from .preprocess import DECIMATION_METHODS, decimate, normalization_of

NOISE_LEVELS = (0.0, 0.02, 0.04, 0.06)
DECIMATION_LEVELS = (2048, 1024, 512, 256, 128, 64)
# The dense sweep: each test cloud resampled to this many points (jitter in unit-sphere units)
# and brought back to the model's size by each decimation method -- the quality check behind
# the choice of the node's default sampler.
DENSE_POINTS, DENSE_JITTER = 50_000, 0.003
SWEEPS = ("noise", "decimation", "partial", "dense")


def prepare_eval_set(records: list[CloudRecord], num_points: int, seed: int = 0):
    """-> clouds (R, n, 3), annotations [(A_i, 3)], semantic ids [(A_i,)], all normalised."""
    rng = np.random.default_rng(seed)
    clouds, anns, ids = [], [], []
    for rec in records:
        pts = decimate(rec.points, num_points, "fps", rng)
        norm = normalization_of(pts)
        clouds.append(norm.apply(pts))
        anns.append(norm.apply(rec.keypoints) if rec.keypoints is not None and len(rec.keypoints)
                    else np.zeros((0, 3), np.float32))
        ids.append(rec.semantic_ids if rec.semantic_ids is not None else np.zeros(0, np.int64))
    return np.stack(clouds), anns, ids


def run_condition(est: KeypointEstimator, clouds: np.ndarray, anns, ids, protocol: str,
                  n_rot: int, view_fn: Callable, seed: int, up_axis: int = 1) -> dict:
    """Metrics of one condition. view_fn(cloud (n,3), rng) -> perturbed cloud before rotation
    (any size; resampled to the model's num_points by FPS / padding)."""
    rng = np.random.default_rng(seed)
    n_obj = len(clouds)
    R = random_rotations(n_obj * n_rot, protocol, rng, up_axis).reshape(n_obj, n_rot, 3, 3)
    views = np.empty((n_obj, n_rot, est.num_points, 3), np.float32)
    for i, j in itertools.product(range(n_obj), range(n_rot)):
        v = view_fn(clouds[i], rng)
        v = decimate(v, est.num_points, "fps", rng) if len(v) != est.num_points else v
        views[i, j] = (v.astype(np.float64) @ R[i, j].T).astype(np.float32)
    flat = views.reshape(-1, est.num_points, 3)
    kp = np.concatenate([est.keypoints_batch(flat[k:k + 32]) for k in range(0, len(flat), 32)])
    kp = kp.reshape(n_obj, n_rot, -1, 3)
    back = np.einsum("ijkc,ijcd->ijkd", kp, R)  # rotate back: k @ R
    inc05 = [metrics.inclusivity(back[i, j], clouds[i], 0.05) for i in range(n_obj)
             for j in range(n_rot)]
    inc10 = [metrics.inclusivity(back[i, j], clouds[i], 0.1) for i in range(n_obj)
             for j in range(n_rot)]
    cov = [metrics.coverage(back[i, j], clouds[i]) for i in range(n_obj) for j in range(n_rot)]
    out = {"inclusivity_0.05": float(np.mean(inc05)), "inclusivity_0.1": float(np.mean(inc10)),
           "coverage": float(np.mean(cov)), "objects": n_obj, "rotations_per_object": n_rot}
    if any(len(a) for a in anns):
        # DAS per rotation index, averaged: each index gives one labelling of every instance.
        scores = [metrics.das(list(back[:, j]), anns, ids) for j in range(n_rot)]
        out.update({f"das_{k}": float(np.mean([s[k] for s in scores]))
                    for k in ("forward", "backward", "das")})
    if n_rot > 1:
        pairs = list(itertools.combinations(range(n_rot), 2))
        a_idx, b_idx = zip(*pairs)
        me = metrics.matching_errors(kp[:, a_idx].reshape(-1, kp.shape[2], 3),
                                     kp[:, b_idx].reshape(-1, kp.shape[2], 3),
                                     R[:, a_idx].reshape(-1, 3, 3), R[:, b_idx].reshape(-1, 3, 3))
        pe = metrics.pose_errors_deg(kp[:, a_idx].reshape(-1, kp.shape[2], 3),
                                     kp[:, b_idx].reshape(-1, kp.shape[2], 3),
                                     R[:, a_idx].reshape(-1, 3, 3), R[:, b_idx].reshape(-1, 3, 3))
        out.update({"me_mean": float(me.mean()), "me_std": float(me.std()),
                    "pose_err_mean_deg": float(pe.mean()),
                    "pose_err_median_deg": float(np.median(pe))})
    return out


def evaluate(est: KeypointEstimator, records: list[CloudRecord], rotations: int = 4,
             sweeps: tuple = (), seed: int = 0, up_axis: int = 1, progress: bool = True) -> dict:
    clouds, anns, ids = prepare_eval_set(records, est.num_points, seed)
    identity = lambda c, rng: c  # noqa: E731
    jobs = [("canonical", "none", 1, identity), ("upright", "upright", rotations, identity),
            ("so3", "so3", rotations, identity)]
    if "noise" in sweeps:
        jobs += [(f"so3_noise_{s:g}", "so3", rotations,
                  (lambda s: lambda c, rng: add_noise(c, s, rng))(s)) for s in NOISE_LEVELS]
    if "decimation" in sweeps:
        jobs += [(f"so3_points_{n}", "so3", rotations,
                  (lambda n: lambda c, rng: decimate(c, n, "fps", rng))(n))
                 for n in DECIMATION_LEVELS]
    if "partial" in sweeps:
        jobs += [("so3_partial", "so3", rotations, lambda c, rng: single_view_partial(c, rng))]
    if "dense" in sweeps:
        # Every rotation gets its own resampling, so ME here also measures stability across
        # sensor-like resamplings of the same object, not only across rotations.
        jobs += [(f"so3_dense_{m}", "so3", rotations,
                  (lambda m: lambda c, rng: decimate(dense_resample(c, DENSE_POINTS, DENSE_JITTER,
                                                                    rng), est.num_points, m, rng)
                   )(m)) for m in DECIMATION_METHODS]
    results = {}
    for k, (name, protocol, n_rot, fn) in enumerate(tqdm(jobs, desc="evaluating",
                                                          disable=not progress)):
        results[name] = run_condition(est, clouds, anns, ids, protocol, n_rot, fn,
                                      seed + 7919 * k, up_axis)
    return results


COLUMNS = [("inclusivity_0.05", "Inc@0.05"), ("inclusivity_0.1", "Inc@0.1"), ("coverage", "Cov"),
           ("das_das", "DAS"), ("das_forward", "DAS fwd"), ("das_backward", "DAS bwd"),
           ("me_mean", "ME"), ("me_std", "ME std"), ("pose_err_mean_deg", "pose mean (deg)"),
           ("pose_err_median_deg", "pose median (deg)")]


def markdown_table(results: dict) -> str:
    lines = ["| condition | " + " | ".join(c for _, c in COLUMNS) + " |",
             "|---|" + "---|" * len(COLUMNS)]
    for name, r in results.items():
        cells = []
        for key, _ in COLUMNS:
            v = r.get(key)
            cells.append("-" if v is None else (f"{v:.3f}" if key.startswith("me") else f"{v:.2f}"))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
