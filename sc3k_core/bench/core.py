"""Benchmarks of the core (no ROS graph): network forward / throughput, training step,
decimation, estimator end to end, FLOPs and the machine's matmul peak. All measured in one
run so ratios compare like with like. Their tables and plot: sc3k_core.bench.report. The node's
end-to-end numbers are in sc3k_ros.tools.bench.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from sc3k_core.config import Config
from sc3k_core.geometry import random_rotations
from sc3k_core.inference.model import KeypointModel
from sc3k_core.inference.network import build_network, macs_per_cloud
from sc3k_core.preprocess import decimate, DECIMATION_METHODS


def summarize(samples_s: list[float]) -> dict:
    """Seconds -> {p50, p95, p99, mean} in milliseconds, plus the sample count."""
    ms = 1e3 * np.asarray(samples_s)
    return {"p50_ms": float(np.percentile(ms, 50)), "p95_ms": float(np.percentile(ms, 95)),
            "p99_ms": float(np.percentile(ms, 99)), "mean_ms": float(ms.mean()), "n": len(ms)}


def summarize_repeats(blocks: list[list[float]], lost: int = 0) -> dict:
    """Repeated blocks of one condition (seconds) -> the pooled summary (as summarize) plus
    `lost` and `repeats`: each block's p50 and their spread (max - min of the p50s), which
    shows how much of a difference between conditions is run-to-run noise."""
    pooled = [s for block in blocks for s in block]
    out = dict(summarize(pooled) if pooled else {}, lost=lost)
    p50s = [float(np.percentile(1e3 * np.asarray(b), 50)) for b in blocks if b]
    if p50s:
        out["repeats"] = {"p50_ms": p50s, "min_p50_ms": min(p50s), "max_p50_ms": max(p50s),
                          "spread_ms": max(p50s) - min(p50s)}
    return out


CPU = torch.device("cpu")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":  # kernels are asynchronous: wait for them inside the timing
        torch.cuda.synchronize(device)


def timed(fn, repeats: int, warmup: int = 2, device: torch.device = CPU) -> dict:
    for _ in range(warmup):
        fn()
    _sync(device)
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        samples.append(time.perf_counter() - t0)
    return summarize(samples)


def matmul_peak_flops(size: int = 1024, repeats: int = 10, device: torch.device = CPU) -> float:
    """Best float32 matmul rate of this machine (FLOP/s), torch's threads as configured."""
    a, b = torch.randn(size, size, device=device), torch.randn(size, size, device=device)
    best = timed(lambda: a @ b, repeats, device=device)["p50_ms"] / 1e3
    return 2.0 * size ** 3 / best


def bench_network(arch: str, sizes=(512, 1024, 2048, 4096), repeats: int = 20,
                  batch: int = 32, K: int = 10, device: torch.device = CPU) -> dict:
    net = build_network(arch, K).eval().to(device)
    out = {"forward_batch1": {}, "throughput_batch": batch}
    with torch.inference_mode():
        for n in sizes:
            x = torch.randn(1, n, 3, device=device)
            out["forward_batch1"][str(n)] = timed(lambda: net(x), repeats, device=device)
        xb = torch.randn(batch, 2048, 3, device=device)
        t = timed(lambda: net(xb), max(3, repeats // 5), warmup=1, device=device)
    out["throughput_clouds_per_s"] = batch / (t["p50_ms"] / 1e3)
    out["macs_per_cloud_2048"] = macs_per_cloud(arch, K, 2048)
    p50 = out["forward_batch1"]["2048"]["p50_ms"] / 1e3 if "2048" in out["forward_batch1"] \
        else None
    out["achieved_gflops_batch1_2048"] = \
        2 * out["macs_per_cloud_2048"] / p50 / 1e9 if p50 else None
    out["achieved_gflops_batch32_2048"] = (2 * out["macs_per_cloud_2048"] * batch /
                                           (t["p50_ms"] / 1e3) / 1e9)
    return out


def bench_keypoint_count(arch: str = "fast", counts=(5, 10, 20, 40), n: int = 2048,
                         repeats: int = 20, device: torch.device = CPU) -> dict:
    """Forward latency at batch 1 as the number of keypoints K grows."""
    out = {}
    with torch.inference_mode():
        for K in counts:
            net = build_network(arch, K).eval().to(device)
            x = torch.randn(1, n, 3, device=device)
            out[str(K)] = timed(lambda: net(x), repeats, device=device)
    return out


def bench_train_step(arch: str, batch: int = 32, repeats: int = 3, canonicalizer: str =
                     "pca_learned", device: torch.device = CPU) -> dict:
    """One optimiser step on `batch` rotation pairs with all losses (random clouds)."""
    from sc3k_core.training.losses import pair_loss
    cfg = Config()
    cfg.model.arch, cfg.model.canonicalizer = arch, canonicalizer
    model = KeypointModel(cfg.model).to(device)
    model.canonicalizer.template.normal_(0, 0.3)
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    rng = np.random.default_rng(0)
    va = torch.randn(batch, 2048, 3, device=device) * 0.4
    vb = torch.randn(batch, 2048, 3, device=device) * 0.4
    Ra = torch.from_numpy(random_rotations(batch, "so3", rng)).float().to(device)
    Rb = torch.from_numpy(random_rotations(batch, "so3", rng)).float().to(device)

    def step():
        oa, ob = model(va, None, Ra, True), model(vb, None, Rb, True)
        loss = pair_loss(oa, ob, Ra, Rb, cfg)
        opt.zero_grad()
        loss.total.backward()
        opt.step()
    return timed(step, repeats, warmup=1, device=device)


def bench_kernels(n: int = 2048, repeats: int = 30, device: torch.device = CPU) -> dict:
    """The two kernel choices behind the networks' layout, side by side at batch 1: a per-point
    layer as oneDNN's kernel-1 Conv1d on (1, C, N) vs a GEMM (F.linear) on channel-last
    (1, N, C), for FastNet's layer sizes; and the max over points with indices vs amax."""
    out = {"pointwise_layer": {}, "max_over_points": {}}
    with torch.inference_mode():
        for c_in, c_out in ((64, 128), (128, 256), (448, 128)):
            conv = torch.nn.Conv1d(c_in, c_out, 1).eval().to(device)
            x_cn = torch.randn(1, c_in, n, device=device)
            x_nc = torch.randn(1, n, c_in, device=device)
            w = conv.weight[:, :, 0]
            conv_t = timed(lambda: conv(x_cn), repeats, device=device)
            gemm_t = timed(lambda: torch.nn.functional.linear(x_nc, w, conv.bias), repeats,
                           device=device)
            out["pointwise_layer"][f"{c_in}->{c_out}"] = {
                "conv1d_p50_ms": conv_t["p50_ms"], "gemm_p50_ms": gemm_t["p50_ms"],
                "conv1d_over_gemm": conv_t["p50_ms"] / gemm_t["p50_ms"]}
        for shape in ((1, n, 256), (24, 256, 256)):  # network, frame scorer (24 candidates)
            x = torch.randn(*shape, device=device)
            mx = timed(lambda: x.max(1).values, repeats, device=device)
            am = timed(lambda: x.amax(1), repeats, device=device)
            out["max_over_points"]["x".join(map(str, shape))] = {
                "max_p50_ms": mx["p50_ms"], "amax_p50_ms": am["p50_ms"],
                "max_over_amax": mx["p50_ms"] / am["p50_ms"]}
    return out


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


def bench_model_stages(model, n: int = 2048, repeats: int = 20) -> dict:
    """Where the model's forward time goes at batch 1 (eval, inference mode), p50 ms per stage:
    the whole forward with the estimator's default settings (for reference), then the frame
    family's stages: grid_learned the frame proposal (one PointNet pass over the 1,200 cells)
    and the verifier over the 4 turns of its frame; pca_learned the principal frames' 24
    candidates and the frame scorer over them; for both the re-rating of frame_rescore 4
    (its cost when turned on), the ICP refinement (when the checkpoint runs it) and the
    keypoint network."""
    from sc3k_core.inference.canonical import (candidate_clouds, candidate_frames, icp_refine,
                                               LearnedCanonicalizer, rescored_logits)
    from sc3k_core.inference.frame_grid import GridCanonicalizer, turned_frames
    from sc3k_core.inference.model import InferenceOptions
    from sc3k_core.inference.settings import EstimatorSettings
    canon = model.canonicalizer
    dev = canon.template.device
    x = torch.randn(1, n, 3, device=dev)
    x = x / x.norm(dim=2).amax()
    cfg = model.cfg
    m = 2 * cfg.score_points
    out = {}
    with torch.inference_mode():
        default = InferenceOptions(None, EstimatorSettings.frame_rescore)
        out["whole_forward"] = timed(lambda: model(x, options=default), repeats, device=dev)
        cands = None
        if isinstance(canon, GridCanonicalizer):
            out["frame_proposal"] = timed(lambda: canon.propose(x), repeats, device=dev)
            cands = turned_frames(canon.proposed_frame(canon.propose(x)))
        elif isinstance(canon, LearnedCanonicalizer):
            cands = candidate_frames(x)
            out["candidate_frames"] = timed(lambda: candidate_frames(x), repeats, device=dev)
        if cands is not None:
            moved = candidate_clouds(x, cands, m)
            out["frame_verifier"] = timed(lambda: canon.frame_head(moved), repeats, device=dev)
            logits = canon.frame_head(moved)
            out["frame_rescore_4"] = timed(lambda: rescored_logits(
                canon.frame_head, x, cands, logits, 4, m), repeats, device=dev)
        if model.canonicalizes and cfg.icp_iters:
            start = cands[:, 0] if cands is not None else torch.eye(3, device=dev)[None]
            out["icp_refine"] = timed(lambda: icp_refine(x, start, canon.template, m,
                                                         cfg.icp_iters), repeats, device=dev)
        out["keypoint_network"] = timed(lambda: model.network(x), repeats, device=dev)
    return {k: v["p50_ms"] for k, v in out.items()}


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


# The README's many-objects settings (the node parameters of the same names).
MANY_OBJECTS_SETTINGS = {"precision": "bfloat16", "num_points": 1024, "frame_rescore": 0}
# Estimator settings the batch benchmark compares (the node's precision / num_points; the
# last two are the many-objects settings, frame_rescore 0 included, and the same in float32:
# what they run as where bfloat16 is not native).
BATCH_SETTINGS = {"float32": {}, "bfloat16": {"precision": "bfloat16"},
                  "bfloat16_1024": MANY_OBJECTS_SETTINGS,
                  "float32_1024": {**MANY_OBJECTS_SETTINGS, "precision": "float32"}}


def not_supported(changes: dict, device) -> str | None:
    """'not supported here: <reason>' when estimator setting changes ask for hardware this
    machine lacks (bfloat16 without native support); None when they run as asked."""
    from sc3k_core.inference.precision import resolve_precision
    choice = resolve_precision(changes.get("precision", "float32"), device)
    return f"not supported here: {choice.reason}" if choice.fell_back else None


def bench_batch_settings(estimator, clouds: list, repeats: int = 20, blocks: int = 3) -> dict:
    """estimate_many of 1 and of all `clouds` (each (N_i, 3), e.g. ten ~3,000-point objects)
    under each BATCH_SETTINGS entry, all conditions interleaved block by block
    (measure_blocks) -> {setting: {"1": summary, "<len>": summary}}; a setting this machine
    cannot run natively (not_supported) -> {setting: {"not_supported": reason}}."""
    saved = estimator.settings
    prepared = [estimator.prepare(c) for c in clouds]
    batches = {"1": prepared[:1], str(len(prepared)): prepared}
    skipped = {name: {"not_supported": why} for name, changes in BATCH_SETTINGS.items()
               if (why := not_supported(changes, estimator.device))}
    settings = {name: saved.replace(**changes)
                for name, changes in BATCH_SETTINGS.items() if name not in skipped}

    def timed_call(name, batch):
        def fn():
            estimator.set_settings(settings[name])  # outside the timing
            t0 = time.perf_counter()
            estimator.estimate_many(batch)
            return time.perf_counter() - t0
        return fn
    conditions = {(name, b): timed_call(name, batch) for name in settings
                  for b, batch in batches.items()}
    try:
        res = measure_blocks(conditions, repeats, blocks, warmup=1)
    finally:
        estimator.set_settings(saved)
    measured = {name: {b: res[(name, b)] for b in batches} for name in settings}
    return {name: measured.get(name) or skipped[name] for name in BATCH_SETTINGS}


def bench_tracking(estimator, clouds: list, repeats: int = 20, blocks: int = 3,
                   rate_hz: float = 15.0) -> dict:
    """The node's tracking step (tracking.track_estimates with the node's default settings:
    motion check and smoothing on) for one message of 1 and of all `clouds` (each (N_i, 3)),
    one camera stream at rate_hz, the estimates computed once beforehand:
    - held: every raw estimate agrees with its track (the filter, the smoothing and its
      refit);
    - turned_back: every raw estimate is a 180-degree turn of its track's pose, which the
      tracker turns back, so the motion check runs for every object too.
    Both cases of one message size share a tracker (the tracks hold the unturned poses) and
    are interleaved block by block (measure_blocks) -> {case: {"1": summary, "<len>": ...}}
    (seconds per message; p50_ms / n is the cost per object; turned_share: the share of the
    decisions that turned a raw estimate, expected 0 and 1 and printed beside the times, so a
    row shows that it measured what it says)."""
    from sc3k_core.evaluation.stream_eval import NODE_TRACKING
    from sc3k_core.tracking.filter import PoseTracker, track_estimates, TURNS
    prepared = [estimator.prepare(c) for c in clouds]
    estimates = estimator.estimate_many(prepared)
    turned = estimator.poses.turned_many(estimates, [TURNS[2]] * len(estimates))
    conditions, turns = {}, {}
    for n in sorted({1, len(prepared)}):
        tracker, clock = PoseTracker(NODE_TRACKING), [0.0]

        def step(key, batch, n=n, tracker=tracker, clock=clock):
            clock[0] += 1.0 / rate_hz
            t0 = time.perf_counter()
            _, decisions = track_estimates(tracker, estimator.poses, "cam", clock[0],
                                           batch[:n], prepared[:n])
            elapsed = time.perf_counter() - t0
            turns.setdefault(key, []).extend(d.turn != 0 for d in decisions)
            return elapsed
        step(None, estimates)  # the tracks start on the unturned poses
        for case, batch in (("held", estimates), ("turned_back", turned)):
            key = (case, str(n))
            conditions[key] = lambda step=step, key=key, batch=batch: step(key, batch)
    res = measure_blocks(conditions, repeats, blocks, warmup=1)
    out: dict = {}
    for (case, n), summary in res.items():
        out.setdefault(case, {})[n] = dict(summary,
                                           turned_share=float(np.mean(turns[(case, n)])))
    return out


def measure_blocks(conditions: dict, count: int, repeats: int, warmup: int) -> dict:
    """conditions: name -> fn() returning seconds or None (no answer). Every condition is
    warmed up first, then measured as `repeats` interleaved blocks of `count` (A B C A B C...),
    so slow drift of the machine shows up as each condition's spread, not as a difference
    between conditions. -> name -> summarize_repeats(...)."""
    for fn in conditions.values():
        for _ in range(warmup):
            fn()
    blocks = {name: [] for name in conditions}
    lost = dict.fromkeys(conditions, 0)
    for _ in range(repeats):
        for name, fn in conditions.items():
            block = [t for _ in range(count) if (t := fn()) is not None]
            lost[name] += count - len(block)
            blocks[name].append(block)
    return {name: summarize_repeats(blocks[name], lost[name]) for name in conditions}
