"""Benchmarks of the core (no ROS graph): network forward / throughput, training step,
decimation, estimator end to end, FLOPs and the machine's matmul peak. All measured in one
run so ratios compare like with like. The node's end-to-end numbers are in sc3k_ros.bench.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from .config import Config
from .geometry import random_rotations
from .model import KeypointModel
from .network import build_network, macs_per_cloud
from .preprocess import DECIMATION_METHODS, decimate


def summarize(samples_s: list[float]) -> dict:
    """Seconds -> {p50, p95, p99, mean} in milliseconds, plus the sample count."""
    ms = 1e3 * np.asarray(samples_s)
    return {"p50_ms": float(np.percentile(ms, 50)), "p95_ms": float(np.percentile(ms, 95)),
            "p99_ms": float(np.percentile(ms, 99)), "mean_ms": float(ms.mean()), "n": len(ms)}


def timed(fn, repeats: int, warmup: int = 2) -> dict:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return summarize(samples)


def matmul_peak_flops(size: int = 1024, repeats: int = 10) -> float:
    """Best float32 matmul rate of this machine (FLOP/s), torch's threads as configured."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    best = timed(lambda: a @ b, repeats)["p50_ms"] / 1e3
    return 2.0 * size ** 3 / best


def bench_network(arch: str, sizes=(512, 1024, 2048, 4096), repeats: int = 20,
                  batch: int = 32, K: int = 10) -> dict:
    net = build_network(arch, K).eval()
    out = {"forward_batch1": {}, "throughput_batch": batch}
    with torch.inference_mode():
        for n in sizes:
            x = torch.randn(1, n, 3)
            out["forward_batch1"][str(n)] = timed(lambda: net(x), repeats)
        xb = torch.randn(batch, 2048, 3)
        t = timed(lambda: net(xb), max(3, repeats // 5), warmup=1)
    out["throughput_clouds_per_s"] = batch / (t["p50_ms"] / 1e3)
    out["macs_per_cloud_2048"] = macs_per_cloud(arch, K, 2048)
    p50 = out["forward_batch1"]["2048"]["p50_ms"] / 1e3 if "2048" in out["forward_batch1"] \
        else None
    out["achieved_gflops_batch1_2048"] = 2 * out["macs_per_cloud_2048"] / p50 / 1e9 if p50 else None
    out["achieved_gflops_batch32_2048"] = (2 * out["macs_per_cloud_2048"] * batch /
                                           (t["p50_ms"] / 1e3) / 1e9)
    return out


def bench_keypoint_count(arch: str = "fast", counts=(5, 10, 20, 40), n: int = 2048,
                         repeats: int = 20) -> dict:
    """Forward latency at batch 1 as the number of keypoints K grows."""
    out = {}
    with torch.inference_mode():
        for K in counts:
            net = build_network(arch, K).eval()
            x = torch.randn(1, n, 3)
            out[str(K)] = timed(lambda: net(x), repeats)
    return out


def bench_train_step(arch: str, batch: int = 32, repeats: int = 3, canonicalizer: str =
                     "pca_learned") -> dict:
    """One optimiser step on `batch` rotation pairs with all losses (random clouds)."""
    from .trainer import pair_loss
    cfg = Config()
    cfg.model.arch, cfg.model.canonicalizer = arch, canonicalizer
    model = KeypointModel(cfg.model)
    model.template.normal_(0, 0.3)
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    rng = np.random.default_rng(0)
    va, vb = torch.randn(batch, 2048, 3) * 0.4, torch.randn(batch, 2048, 3) * 0.4
    Ra = torch.from_numpy(random_rotations(batch, "so3", rng)).float()
    Rb = torch.from_numpy(random_rotations(batch, "so3", rng)).float()

    def step():
        oa, ob = model(va, None, Ra, True), model(vb, None, Rb, True)
        loss = pair_loss(oa, ob, Ra, Rb, cfg)
        opt.zero_grad()
        loss.total.backward()
        opt.step()
    return timed(step, repeats, warmup=1)


def bench_decimation(sizes=(10_000, 50_000, 200_000), target: int = 2048, repeats: int = 10
                     ) -> dict:
    """Realistic clouds: a noisy closed surface (sphere shell) of n points."""
    rng = np.random.default_rng(0)
    out = {}
    for n in sizes:
        pts = rng.normal(size=(n, 3))
        pts = (pts / np.linalg.norm(pts, axis=1, keepdims=True) * 0.3
               + rng.normal(0, 0.002, (n, 3))).astype(np.float32)
        out[str(n)] = {m: timed(lambda: decimate(pts, target, m, np.random.default_rng(1)),
                                repeats) for m in DECIMATION_METHODS}
    return out


def bench_estimator(estimator, clouds: dict, repeats: int = 20) -> dict:
    """clouds: name -> (N, 3). End to end: array in, keypoints + pose out; per-stage p50."""
    out = {}
    for name, pts in clouds.items():
        stages: dict = {}

        def run():
            r = estimator(pts)
            for k, v in r.timings_ms.items():
                stages.setdefault(k, []).append(v)
        t = timed(run, repeats)
        t["stage_p50_ms"] = {k: float(np.median(v)) for k, v in stages.items()}
        out[name] = t
    return out
