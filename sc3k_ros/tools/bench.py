"""sc3k-bench: every speed figure of the product, measured side by side in one run.

Core (no ROS graph, sc3k_core.bench.core): network forward latency and throughput per architecture,
training step, decimation, estimator end to end, FLOPs vs the machine's matmul peak. Node (real
DDS, sc3k_ros.tools.harness): publish -> keypoints received for several cloud sizes (each condition
warmed up, then measured in interleaved repeats), the sustained rate at 30 Hz input, peak RSS,
torch threads 1 vs 2, batched multi-object input (publish -> poses). `--stream`: a turntable
stream of partial views. `--soak-minutes M` runs the live node at 30 Hz for M minutes and
reports RSS growth and latency drift. Writes bench.json, bench.md and scaling.png to --out.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import platform
import sys

import numpy as np

from sc3k_core.bench import core
from sc3k_core.bench import report as bench_report
from sc3k_core.checkpoint import CheckpointError
from sc3k_core.device import cpu_description, use_torch_threads
from sc3k_core.evaluation.streams import pool_streams, stream_pose_errors, turntable_views
from sc3k_ros.tools.demo import SAMPLES
from sc3k_ros.tools.harness import (LiveNode, pose_matrix, shutdown_ros, StampedInbox,
                                    stream_stamped)


MULTI_COUNTS = (1, 4, 10, 20)
# 10 objects in one message: the latency target, reported; it depends on the CPU kind
# (docs/PERFORMANCE.md, Targets): 60 ms with AVX-512, 100 ms on an AVX2-only CPU.
MULTI_TARGET_P50_MS = {"AVX-512": 60.0, "AVX2": 100.0}


def multi_target_ms() -> float:
    """This machine's 10-object target (ms): the AVX-512 figure where the CPU has AVX-512."""
    isa = cpu_description()["cpu_isa"]
    return MULTI_TARGET_P50_MS["AVX-512" if "AVX-512" in isa else "AVX2"]


# The many-objects settings the multi-object bench also runs (README, "Many objects per
# message"; their accuracy: docs/RESULTS.md, Precision and points per object): bfloat16
# matmuls, 1024 points per object and no re-rating of the best candidate frames, then also a
# uniform random decimation. Last, the defaults and the many-objects settings with one torch
# thread for a message of several objects (batch_threads 1): what batch_threads' default (one
# per core) is measured against.
MULTI_FAST_SETTINGS = (core.MANY_OBJECTS_SETTINGS,
                       {**core.MANY_OBJECTS_SETTINGS, "decimation": "random"},
                       {**core.MANY_OBJECTS_SETTINGS, "precision": "float32"},
                       {"batch_threads": 1},
                       {**core.MANY_OBJECTS_SETTINGS, "batch_threads": 1})


def sample_clouds() -> list[np.ndarray]:
    """The bundled real KeypointNet test-split bathtubs."""
    from sc3k_core.data.readers import read_cloud_file
    return [read_cloud_file(p) for p in sorted(SAMPLES.glob("*.pcd"))]


def surface_cloud(n: int, seed: int = 0) -> np.ndarray:
    """A real KeypointNet bathtub resampled to n points on its surface (jittered copies)."""
    from sc3k_core.data.views import dense_resample
    return dense_resample(sample_clouds()[0], n, 0.003, np.random.default_rng(seed))


# --- one measurement protocol for every node condition --------------------------------------
def latency(answer) -> float | None:
    return None if answer is None else answer.latency_s


def node_params(args, **extra) -> dict:
    """The benchmark's node parameters: the defaults, except markers off and every pose
    published (min_pose_confidence 0: the benchmark times the path to `pose`, whose gate
    costs the same either way; the gate's effect is docs/RESULTS.md's)."""
    params = {"device": args.device, "publish_markers": False, "diagnostics_period": 0.5,
              "min_pose_confidence": 0.0}
    if args.threads:
        params["threads"] = args.threads
    if args.model:
        params["model_path"] = args.model
    return {**params, **extra}


def protocol(args, count: int) -> dict:
    return {"warmup_per_condition": args.warmup, "repeats": args.node_repeats,
            "per_repeat": count, "order": "interleaved blocks"}


# --- the live node: round trips, 30 Hz, RSS, soak ---------------------------------------------
def bench_node(args, clouds: dict, quick: bool) -> dict:
    count = 2 if quick else args.repeats
    # depth 1: a reliable keep-last-1 writer, as the node's own input queue (newest wins)
    with LiveNode(node_params(args), client_name="sc3k_bench_client", depth=1) as live:
        c = live.client
        out = {"rss_mb_start": live.process.rss_mb(), "protocol": protocol(args, count)}
        msgs = {name: cloud_message(pts) for name, pts in clouds.items()}
        out["round_trip"] = core.measure_blocks(
            {name: (lambda m=m, tag=f"rt_{name}": latency(c.round_trip(m, tag)))
             for name, m in msgs.items()}, count, args.node_repeats, args.warmup)
        size = "2048" if quick else "50000"
        seconds = 1.0 if quick else args.stream_seconds
        out["stream_30hz"] = dict(stream_at(live, clouds[size], 30.0, seconds, "s30"), cloud=size)
        out["diagnostics"] = c.diagnostics_after_all_received()
        out["rss_mb_peak"] = max(out["stream_30hz"]["rss_mb"] + [live.process.rss_mb()])
        if args.soak_minutes:
            out["soak"] = soak(live, clouds["2048"], args.soak_minutes)
    if not quick:  # the node's thread default, justified side by side
        out["threads_compare"] = bench_threads(args, clouds["50000"])
    return out


def cloud_message(pts: np.ndarray, fields: dict | None = None):
    from std_msgs.msg import Header

    from msg_tools.builders import xyz_to_cloud
    return xyz_to_cloud(pts, Header(), fields=fields) if fields else xyz_to_cloud(pts, Header())


def stream_at(live: LiveNode, pts: np.ndarray, rate_hz: float, seconds: float, tag: str) -> dict:
    """Publish one cloud (fresh frame_ids) at rate_hz for seconds: latencies, rate, RSS."""
    c = live.client
    msgs = [c.restamp(cloud_message(pts), tag) for _ in range(int(seconds * rate_hz))]
    rss = []
    res = c.stream(msgs, rate_hz, on_tick=lambda i: rss.append(live.process.rss_mb())
                   if i % int(rate_hz) == 0 else None)
    lat = res.latencies_s()
    return {"sent": res.sent, "answered": res.answered, "processed_per_s": res.rate_hz(),
            "latency": core.summarize(lat) if lat else None, "rss_mb": rss}


def bench_threads(args, pts: np.ndarray) -> dict:
    """Nodes with 1 and 2 torch threads alive side by side (own namespaces), their 50k-point
    round trips measured in interleaved blocks, then a 30 Hz stream each."""
    lives = {}
    try:
        for t in (1, 2):
            lives[str(t)] = LiveNode(node_params(args, threads=t), namespace=f"/thr{t}",
                                     client_name=f"sc3k_bench_thr{t}", depth=1)
        msgs = {t: cloud_message(pts) for t in lives}
        sends = {t: (lambda lv=lv, m=msgs[t], tag=f"thr{t}":
                     latency(lv.client.round_trip(m, tag))) for t, lv in lives.items()}
        rts = core.measure_blocks(sends, args.repeats, args.node_repeats, args.warmup)
        out = {}
        for t, lv in lives.items():
            s = stream_at(lv, pts, 30.0, args.stream_seconds, f"thr{t}_s")
            out[t] = {"round_trip": rts[t], "stream_processed_per_s": s["processed_per_s"],
                      "stream_p99_ms": (s["latency"] or {}).get("p99_ms")}
        return out
    finally:
        for lv in lives.values():
            lv.close()


def soak(live: LiveNode, pts: np.ndarray, minutes: float) -> dict:
    """30 Hz for `minutes`, stats per minute: RSS growth and p99 latency drift."""
    per_minute = []
    for m in range(int(np.ceil(minutes))):
        r = stream_at(live, pts, 30.0, 60.0 if minutes >= 1 else 60.0 * minutes, f"soak{m}")
        per_minute.append({"minute": m + 1, "answered": r["answered"], "sent": r["sent"],
                           "p50_ms": r["latency"]["p50_ms"], "p99_ms": r["latency"]["p99_ms"],
                           "rss_mb": r["rss_mb"][-1]})
        print(f"soak minute {m + 1}: {per_minute[-1]}", flush=True)
    first, last = per_minute[0], per_minute[-1]
    return {"per_minute": per_minute, "node_alive": live.process.alive(),
            "rss_growth_pct": 100.0 * (last["rss_mb"] - first["rss_mb"]) / first["rss_mb"],
            "p99_last_over_first": last["p99_ms"] / first["p99_ms"]}


# --- batched multi-object input: one message, many objects, publish -> poses ------------------
def object_scene(n_objects: int, points_each: int, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """n real bathtubs (the bundled samples in turn), each resampled to points_each points on
    its surface, randomly rotated and placed at its own grid offset 1.5 object sizes apart,
    points shuffled so instances interleave as in a segmented scan.
    -> (points (n*m, 3) float32, labels (n*m,) uint32 with ids 1..n, the n objects' clouds)."""
    from sc3k_core.data.views import dense_resample
    from sc3k_core.geometry import random_rotations
    bases = sample_clouds()
    side = int(np.ceil(np.sqrt(n_objects)))
    objects = []
    for i in range(n_objects):
        pts = dense_resample(bases[i % len(bases)], points_each, 0.003, rng)
        offset = np.array([1.5 * (i % side), 1.5 * (i // side), 3.0])  # 3 m in front
        objects.append((pts @ random_rotations(1, "so3", rng)[0].T + offset).astype(np.float32))
    labels = np.repeat(np.arange(1, n_objects + 1, dtype=np.uint32), points_each)
    order = rng.permutation(len(labels))
    return np.concatenate(objects)[order], labels[order], objects


def multi_conditions(multi: LiveNode, single: LiveNode, scenes: dict, wrong: dict) -> dict:
    """name -> timed fn: each n-object message (publish -> PoseArray with n poses; other
    counts are tallied in `wrong`), one single-object round trip (publish -> pose), and 10
    single-object round trips one after the other (first publish -> 10th pose)."""
    def multi_rt(n, msg):
        def fn():
            answer = multi.client.round_trip(msg, f"multi{n}", need=("poses",))
            if answer is not None and len(answer.messages["poses"].poses) != n:
                wrong[str(n)] += 1
            return latency(answer)
        return fn

    singles = [cloud_message(obj) for obj in scenes[max(scenes)][2][:10]]

    def ten_single():
        times = [latency(single.client.round_trip(m, "single10", need=("pose",)))
                 for m in singles]
        return None if None in times else sum(times)

    conds = {str(n): multi_rt(n, cloud_message(pts, {"label": labels}))
             for n, (pts, labels, _) in scenes.items()}
    conds["single"] = lambda: latency(single.client.round_trip(singles[0], "single",
                                                               need=("pose",)))
    if len(singles) == 10:
        conds["ten_single"] = ten_single
    return conds


def bench_multi(args, quick: bool, params: dict | None = None) -> dict:
    """Batched multi-object inference over DDS (node parameter instance_field), next to the
    single-object path in the same run, both nodes with the extra node `params`. Skipped, with
    a note, when the node does not publish `poses` (a keypoint_node without multi-object
    support)."""
    params = dict(params or {})
    why = core.not_supported(params, args.device)
    if why:
        return {"skipped": why, "node_params": params}
    counts = (1, 4, 10) if quick else MULTI_COUNTS
    rng = np.random.default_rng(0)
    scenes = {n: object_scene(n, 3000, rng) for n in counts}
    count = 2 if quick else args.repeats
    wrong = {str(n): 0 for n in counts}
    with LiveNode(node_params(args, **params), namespace="/single",
                  client_name="sc3k_bench_single", depth=1) as single, \
            LiveNode(node_params(args, instance_field="label", **params), namespace="/multi",
                     client_name="sc3k_bench_multi", depth=1) as multi:
        conds = multi_conditions(multi, single, scenes, wrong)
        probe = multi.client.exchange(multi.client.restamp(cloud_message(
            scenes[counts[0]][0], {"label": scenes[counts[0]][1]}), "probe"), ("poses",),
            timeout=args.multi_probe_timeout, resend_every=1.0)
        if probe is None:
            return {"skipped": f"keypoint_node published no `poses` (PoseArray) within "
                               f"{args.multi_probe_timeout:.0f} s with instance_field=label: "
                               "this node has no multi-object input yet"}
        res = core.measure_blocks(conds, count, args.node_repeats, args.warmup)
    return multi_summary(res, counts, wrong, protocol(args, count), params)


def multi_summary(res: dict, counts, wrong: dict, proto: dict, params: dict) -> dict:
    out = {"points_per_object": 3000, "protocol": proto, "node_params": params,
           "objects": {str(n): dict(res[str(n)], wrong_pose_count=wrong[str(n)])
                       for n in counts},
           "single_object": res["single"]}
    out["per_object_p50_ms"] = {str(n): res[str(n)]["p50_ms"] / n for n in counts
                                if "p50_ms" in res[str(n)]}
    if "ten_single" in res and "p50_ms" in res.get("10", {}):
        ten = res["ten_single"]
        out["ten_single_objects"] = ten
        out["ten_single_per_object_p50_ms"] = ten["p50_ms"] / 10
        out["ten_in_one_message_speedup"] = ten["p50_ms"] / res["10"]["p50_ms"]
        target = multi_target_ms()
        out["target_10_objects"] = {"p50_ms_max": target,
                                    "p50_ms": res["10"]["p50_ms"],
                                    "met": res["10"]["p50_ms"] <= target}
    return out


# --- turntable stream: a real object turning in front of a fixed camera ----------------------
def turntable_run(args, views: list, tag: str, rate_hz: float, params: dict) -> dict:
    """A fresh node (its state: only this stream) with `params` fed the views at rate_hz as
    one camera stream (one frame_id, stamped at publish: what tracking keys on);
    -> counts, latencies (publish -> pose, ms), pose errors."""
    with LiveNode(node_params(args, **{**args.stream_params, **params}), namespace=f"/{tag}",
                  client_name=f"sc3k_bench_{tag}", depth=1) as live:
        c = live.client
        for _ in range(max(1, args.warmup)):  # first inference pays torch's lazy set-up
            c.round_trip(cloud_message(views[0][0]), f"{tag}_warm", need=("pose",), timeout=30)
        # (the warm-up's frame_id differs from the stream's: the stream starts its own track)
        inbox = StampedInbox(c, ("pose",))
        headers = stream_stamped(c, [v for v, _ in views], f"{tag}_camera", rate_hz, inbox,
                                 need=("pose",))
        diag = c.diagnostics_after_all_received()
    order = [k for k, h in enumerate(headers) if inbox.get("pose", h) is not None]
    rotations = [pose_matrix(inbox.get("pose", headers[k]))[0] for k in order]
    latencies = [inbox.latency_s("pose", headers[k]) for k in order]
    return {"sent": len(headers), "answered": len(order), "dropped": len(headers) - len(order),
            "node_dropped": int(diag.get("dropped", -1)),
            "latencies_ms": [1e3 * x for x in latencies if x is not None],
            **stream_pose_errors(rotations, [views[k][1] for k in order], order,
                                 args.lock_in)}


def bench_turntable(args, quick: bool) -> dict:
    """Each bundled (test-split) bathtub on a turntable at 15 Hz, whole and partial
    views, the node's tracking on and off, over DDS; rows pool the objects' streams."""
    frames = 20 if quick else args.stream_frames
    clouds = sample_clouds()[:1 if quick else args.stream_objects]
    out = {"frames": frames, "rate_hz": 15.0, "deg_per_frame": 1.0, "elevation_deg": 40.0,
           "points": 1500, "noise_sigma": 0.005, "lock_in_frame": args.lock_in,
           "objects": len(clouds), "node_params": args.stream_params}
    for variant in ("whole", "partial"):
        for tracking in (True, False):
            runs = []
            for i, cloud in enumerate(clouds):
                views = turntable_views(cloud, frames, variant == "partial",
                                        np.random.default_rng(1 + i))
                tag = f"tt_{variant}_{'trk' if tracking else 'raw'}_{i}"
                runs.append(turntable_run(args, views, tag, 15.0, {"tracking": tracking}))
            lat = [x for r in runs for x in r.pop("latencies_ms")]
            row = pool_streams(runs)
            row["latency"] = core.summarize([x / 1e3 for x in lat]) if lat else None
            row["per_stream"] = runs
            out[f"{variant}_{'tracking' if tracking else 'raw'}"] = row
    return out


# --- the run, the report, the command ---------------------------------------------------------
def machine(est) -> dict:
    import torch

    from sc3k_core.inference.precision import bfloat16_support
    native, reason = bfloat16_support(est.device)
    return {"platform": platform.platform(), "processor": platform.processor(),
            **cpu_description(), "cpus": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "device": str(est.device),
            "bfloat16_native": native, "bfloat16_reason": reason}


def run_core(args, est, clouds: dict) -> dict:
    """The core measurements (sc3k_core.bench.core) on --device."""
    quick = args.quick
    reps = 3 if quick else args.repeats
    dev = est.device  # --device: every core measurement runs there (cuda when asked)
    res = {"matmul_peak_gflops": core.matmul_peak_flops(256 if quick else 1024,
                                                        device=dev) / 1e9}
    sizes = (512, 2048) if quick else (512, 1024, 2048, 4096)
    res["network"] = {a: core.bench_network(a, sizes, reps, batch=4 if quick else 32, device=dev)
                      for a in ("paper", "fast")}
    res["kernels"] = core.bench_kernels(2048, reps, device=dev)
    res["keypoint_count_fast_2048"] = core.bench_keypoint_count(
        "fast", (5, 10) if quick else (5, 10, 20, 40), 2048, reps, device=dev)
    f, p = res["network"]["fast"], res["network"]["paper"]
    res["ratios"] = {"forward_2048_paper_over_fast": p["forward_batch1"]["2048"]["p50_ms"] /
                     f["forward_batch1"]["2048"]["p50_ms"],
                     "throughput_fast_over_paper": f["throughput_clouds_per_s"] /
                     p["throughput_clouds_per_s"]}
    if not args.skip_train_step:
        res.update(train_steps(quick, dev, res["ratios"]))
    dec_sizes = (10_000,) if quick else (10_000, 50_000, 200_000)
    res["decimation_to_2048"] = core.bench_decimation(dec_sizes, 2048, reps)
    res["model_stages_2048_p50_ms"] = core.bench_model_stages(est.model, 2048, reps)
    res["estimator"] = {}
    default_settings = est.settings
    try:
        for method in ("fps", "random_fps"):
            est.configure(decimation=method)
            res["estimator"][method] = core.bench_estimator(est, clouds, reps)
    finally:
        est.set_settings(default_settings)
    objects = object_scene(4 if quick else 10, 3000, np.random.default_rng(0))[2]
    res["batch_settings"] = core.bench_batch_settings(est, objects, 3 if quick else 10,
                                                      1 if quick else 3)
    res["tracking"] = core.bench_tracking(est, objects, 3 if quick else 20, 1 if quick else 3)
    return res


def train_steps(quick: bool, dev, ratios: dict) -> dict:
    """One training step per architecture, with and without the canonicaliser (shared by
    both architectures); adds the paper/fast ratios to `ratios`."""
    b = 2 if quick else 32
    out = {"train_step": {"batch_pairs": b,
                          "fast": core.bench_train_step("fast", b, 2 if quick else 3, device=dev),
                          "paper": core.bench_train_step("paper", b, 1 if quick else 2,
                                                         device=dev)},
           "train_step_plain": {
               "fast": core.bench_train_step("fast", b, 2 if quick else 3, "none", dev),
               "paper": core.bench_train_step("paper", b, 1 if quick else 2, "none", dev)}}
    ratios["train_step_paper_over_fast"] = (out["train_step"]["paper"]["p50_ms"] /
                                            out["train_step"]["fast"]["p50_ms"])
    ratios["train_step_plain_paper_over_fast"] = (out["train_step_plain"]["paper"]["p50_ms"] /
                                                  out["train_step_plain"]["fast"]["p50_ms"])
    return out


def run(args) -> dict:
    from sc3k_core.inference.estimator import KeypointEstimator
    use_torch_threads(args.threads)
    # fails early on a bad model
    est = KeypointEstimator.from_checkpoint(args.model or None, device=args.device)
    from sc3k_core.evaluation.cli import sha256
    res = {"machine": machine(est), "quick": args.quick, "model": str(est.model_path),
           "model_sha256": sha256(est.model_path)}
    clouds = {"2048": surface_cloud(2048), "50000": surface_cloud(50_000)}
    if not args.quick:
        clouds["200000"] = surface_cloud(200_000)
    if not args.no_core and not args.only_multi:
        res.update(run_core(args, est, clouds))
    try:
        if not args.no_node:
            if not args.only_multi:
                res["node"] = bench_node(args, clouds, args.quick)
            res["multi_object"] = bench_multi(args, args.quick)
            if not args.quick:  # the same comparison with the many-objects settings
                res["multi_object_fast"] = [bench_multi(args, args.quick, params)
                                            for params in MULTI_FAST_SETTINGS]
        if args.stream:
            res["turntable"] = bench_turntable(args, args.quick)
    finally:
        shutdown_ros()
    return res


def _ms(d: dict | None, key: str) -> float:
    return (d or {}).get(key, float("nan"))


def _repeats_cells(t: dict) -> str:
    r = t.get("repeats")
    if not r:
        return "| - | - |"
    return f"| {', '.join(f'{v:.1f}' for v in r['p50_ms'])} | {r['spread_ms']:.1f} |"


def node_markdown(nd: dict) -> list[str]:
    """Tables of the live node: round trips with their repeats, 30 Hz, threads, soak."""
    pr = nd.get("protocol", {})
    L = ["", "| node over DDS: publish -> keypoints | p50 ms | p95 ms | p99 ms | lost | "
         "p50 of each repeat (ms) | spread of p50 (ms) |", "|---|---|---|---|---|---|---|"]
    for n, t in nd["round_trip"].items():
        if "p50_ms" in t:
            L.append(f"| {n} points | {t['p50_ms']:.1f} | {t['p95_ms']:.1f} | "
                     f"{t['p99_ms']:.1f} | {t['lost']} {_repeats_cells(t)}")
    if pr:
        L += ["", f"Each node condition: {pr['warmup_per_condition']} warm-up round trips, "
              f"then {pr['repeats']} interleaved blocks of {pr['per_repeat']}; the spread "
              "(max - min of the blocks' p50) is the run-to-run noise."]
    s, d = nd["stream_30hz"], nd.get("diagnostics", {})
    L += ["", f"30 Hz input of {s['cloud']}-point clouds: sent {s['sent']}, answered "
          f"{s['answered']} ({s['processed_per_s']:.1f} clouds/s), node dropped "
          f"{d.get('dropped', '?')} stale clouds; latency p50 {_ms(s['latency'], 'p50_ms'):.1f}"
          f" ms, p99 {_ms(s['latency'], 'p99_ms'):.1f} ms. "
          f"Node RSS: start {nd['rss_mb_start']:.0f} MB, peak {nd['rss_mb_peak']:.0f} MB."]
    if "threads_compare" in nd:
        L += ["", "| node torch threads (50k points) | round trip p50 ms | p99 ms | "
              "30 Hz: processed/s | 30 Hz: p99 ms | p50 of each repeat (ms) | spread (ms) |",
              "|---|---|---|---|---|---|---|"]
        for t, r in nd["threads_compare"].items():
            rt = r["round_trip"]
            L.append(f"| {t} | {_ms(rt, 'p50_ms'):.1f} | {_ms(rt, 'p99_ms'):.1f} | "
                     f"{r['stream_processed_per_s']:.1f} | "
                     f"{r['stream_p99_ms'] or float('nan'):.1f} {_repeats_cells(rt)}")
    if "soak" in nd:
        so = nd["soak"]
        L += ["", f"Soak: {len(so['per_minute'])} min at 30 Hz, RSS growth "
              f"{so['rss_growth_pct']:.2f} %, p99 last/first minute "
              f"{so['p99_last_over_first']:.2f}x, node alive: {so['node_alive']}."]
    return L


def multi_markdown(mo: dict) -> list[str]:
    if "skipped" in mo:
        params = ", ".join(f"{k}={v}" for k, v in (mo.get("node_params") or {}).items())
        return ["", f"Multi-object benchmark ({params or 'default parameters'}): "
                f"{mo['skipped']}."]
    params = mo.get("node_params") or {}
    shown = ", ".join(f"{k}={v}" for k, v in params.items()) or "default parameters"
    L = ["", f"| multi-object over DDS ({mo['points_per_object']} points each; {shown}): "
         "publish -> "
         "poses | p50 ms | p95 ms | p50 per object ms | p50 of each repeat (ms) | spread (ms) |",
         "|---|---|---|---|---|---|"]
    rows = [(f"{n} objects in one message", t, int(n)) for n, t in mo["objects"].items()]
    rows.append(("1 object, single-object path (-> pose)", mo["single_object"], 1))
    if "ten_single_objects" in mo:
        rows.append(("10 single-object round trips in a row", mo["ten_single_objects"], 10))
    for name, t, n in rows:
        L.append(f"| {name} | {_ms(t, 'p50_ms'):.1f} | {_ms(t, 'p95_ms'):.1f} | "
                 f"{_ms(t, 'p50_ms') / n:.1f} {_repeats_cells(t)}")
    if "target_10_objects" in mo:
        tg = mo["target_10_objects"]
        L += ["", f"10 objects in one message: p50 {tg['p50_ms']:.1f} ms (target <= "
              f"{tg['p50_ms_max']:.0f} ms: {'met' if tg['met'] else 'not met'}); 10 "
              "single-object round trips in a row take "
              f"{mo['ten_in_one_message_speedup']:.2f}x as long (> 1: one message is faster)."]
    return L


def turntable_markdown(tt: dict) -> list[str]:
    L = ["", f"| turntable stream ({tt['objects']} objects x {tt['frames']} frames at "
         f"{tt['rate_hz']:.0f} Hz, {tt['deg_per_frame']:.0f} deg/frame, camera at "
         f"{tt['elevation_deg']:.0f} deg, {tt['points']} points, noise {tt['noise_sigma']}) | "
         "answered | median error deg | within 10 deg % | flips (> 90 deg) | streams with "
         "flips | jump p95 deg | jumps > 30 deg % | latency p50 ms | p95 ms |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    labels = {"whole_tracking": "whole, tracking on", "whole_raw": "whole, tracking off",
              "partial_tracking": "partial, tracking on", "partial_raw": "partial, tracking off"}
    nan = float("nan")
    for key, label in labels.items():
        r = tt.get(key)
        if r is None:
            continue
        L.append(f"| {label} | {r['answered']}/{r['sent']} | {r.get('median_error_deg', nan):.1f}"
                 f" | {r.get('within_10_pct', nan):.1f} | {r['flips']}/{r['frames_evaluated']} | "
                 f"{r['streams_with_flips']}/{r['streams']} | {r.get('jump_p95_deg', nan):.1f} | "
                 f"{r.get('jumps_over_30_pct', nan):.1f} | {_ms(r['latency'], 'p50_ms'):.1f} | "
                 f"{_ms(r['latency'], 'p95_ms'):.1f} |")
    L += ["", f"Pose error: relative rotation of each answered frame against the first answered "
          f"frame at or after frame {tt['lock_in_frame']} (the first frame judged); other node "
          f"parameters {tt['node_params'] or '{}'}."]
    return L


def markdown(res: dict) -> str:
    L = bench_report.core_markdown(res) if "network" in res else \
        [bench_report.machine_line(res)]
    if "node" in res:
        L += node_markdown(res["node"])
    runs = [res["multi_object"]] if "multi_object" in res else []
    for mo in runs + res.get("multi_object_fast", []):
        L += multi_markdown(mo)
    if "turntable" in res:
        L += turntable_markdown(res["turntable"])
    return "\n".join(L)


def _node_param(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    return key, value


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="sc3k-bench", description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="", help="checkpoint (default: bundled model)")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or auto")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    ap.add_argument("--repeats", type=int, default=30, help="samples per condition (node: "
                    "per repeat block)")
    ap.add_argument("--node-repeats", type=int, default=3,
                    help="interleaved repeat blocks of every node condition")
    ap.add_argument("--warmup", type=int, default=3, help="untimed round trips per condition")
    ap.add_argument("--stream-seconds", type=float, default=10.0)
    ap.add_argument("--soak-minutes", type=float, default=0.0)
    ap.add_argument("--multi-probe-timeout", type=float, default=15.0,
                    help="seconds to wait for `poses` before skipping the multi-object bench")
    ap.add_argument("--stream", action="store_true", help="add the turntable stream bench")
    ap.add_argument("--stream-frames", type=int, default=200)
    ap.add_argument("--lock-in", type=int, default=16, help="turntable: first frame evaluated")
    ap.add_argument("--stream-objects", type=int, default=4,
                    help="turntable: how many bundled sample objects (each its own stream)")
    ap.add_argument("--stream-param", dest="stream_params", action="append", default=[],
                    type=_node_param, metavar="NAME=VALUE",
                    help="keypoint_node parameter for the turntable stream (e.g. tracking=true)")
    ap.add_argument("--skip-train-step", action="store_true")
    ap.add_argument("--no-node", action="store_true", help="core only (no ROS graph)")
    ap.add_argument("--no-core", action="store_true", help="node benchmarks only")
    ap.add_argument("--only-multi", action="store_true",
                    help="the multi-object benchmark only (default and many-objects settings)")
    ap.add_argument("--quick", action="store_true", help="tiny configuration (tests)")
    ap.add_argument("--out", default="out/bench")
    args = ap.parse_args(argv)
    args.stream_params = dict(args.stream_params)
    if args.quick:  # the smallest run that still fills every table (the tests' run)
        args.node_repeats, args.warmup = 2, 1
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        res = run(args)
    except (CheckpointError, RuntimeError, ValueError) as exc:
        print(f"sc3k-bench: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.json").write_text(json.dumps(res, indent=2))
    table = markdown(res)
    (out / "bench.md").write_text(table + "\n")
    if "network" in res:
        bench_report.scaling_plot(res, out / "scaling.png")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
