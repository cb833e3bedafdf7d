"""sc3k-bench: every speed figure of the product, measured side by side in one run.

Core (no ROS graph): network forward latency and throughput per architecture, training step,
decimation, estimator end to end, FLOPs vs the machine's matmul peak. Node (real DDS): publish ->
keypoints received for several cloud sizes, the sustained rate at 30 Hz input, peak RSS.
`--soak-minutes M` runs the live node at 30 Hz for M minutes and reports RSS growth and
latency drift. Writes bench.json and bench.md to --out.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from sc3k_core import bench as core
from sc3k_core.checkpoint import CheckpointError


class NodeHarness:
    """keypoint_node in its own process plus a publishing / receiving client."""

    def __init__(self, model: str | None, params: dict | None = None):
        import rclpy
        from rclpy.node import Node
        from rclpy.qos import QoSProfile, QoSReliabilityPolicy
        from sensor_msgs.msg import PointCloud2
        # Reliable input: with Fast DDS's default 512 KB shared-memory segment, best-effort
        # samples of 50k+ point clouds travel as UDP fragments and many are lost, which would
        # measure the transport's losses instead of the node.
        args = [sys.executable, "-m", "sc3k_ros.keypoint_node", "--ros-args",
                "-p", "publish_markers:=false", "-p", "diagnostics_period:=0.5",
                "-p", "input_reliability:=reliable"]
        if model:
            args += ["-p", f"model_path:={model}"]
        for k, v in (params or {}).items():  # e.g. threads; the node's defaults otherwise
            args += ["-p", f"{k}:={v}"]
        self.proc = subprocess.Popen(args, stderr=subprocess.PIPE, text=True)
        if not rclpy.ok():
            rclpy.init()
        self.rclpy = rclpy
        self.node = Node("sc3k_bench_client")
        self.received: dict = {}
        self.diag: dict = {}
        self.node.create_subscription(PointCloud2, "keypoints", self._on_kp, 100)
        from diagnostic_msgs.msg import DiagnosticArray
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.pub = self.node.create_publisher(
            PointCloud2, "cloud_in", QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE))
        end = time.monotonic() + 60
        while self.pub.get_subscription_count() == 0:
            if self.proc.poll() is not None:
                raise RuntimeError("keypoint_node exited: " + self.proc.stderr.read().strip())
            if time.monotonic() > end:
                raise RuntimeError("keypoint_node did not subscribe within 60 s")
            rclpy.spin_once(self.node, timeout_sec=0.1)
        import psutil
        self.ps = psutil.Process(self.proc.pid)

    def _on_kp(self, msg):
        self.received[msg.header.frame_id] = time.perf_counter()

    def _on_diag(self, msg):
        for s in msg.status:
            if s.name.startswith("keypoint_node"):
                self.diag = {kv.key: kv.value for kv in s.values}

    def rss_mb(self) -> float:
        return self.ps.memory_info().rss / 2 ** 20

    def message(self, pts: np.ndarray, frame: str):
        from std_msgs.msg import Header

        from msg_tools.builders import xyz_to_cloud
        h = Header(frame_id=frame)
        h.stamp = self.node.get_clock().now().to_msg()
        return xyz_to_cloud(pts, h)

    def round_trip(self, msg, timeout: float = 3.0) -> float | None:
        frame = msg.header.frame_id
        t0 = time.perf_counter()
        self.pub.publish(msg)
        while time.perf_counter() - t0 < timeout:
            self.rclpy.spin_once(self.node, timeout_sec=0.001)
            if frame in self.received:
                return self.received.pop(frame) - t0
        return None

    def round_trips(self, pts: np.ndarray, count: int, tag: str) -> dict:
        """count clouds one at a time -> latency summary of the answered ones, plus `lost`."""
        lat = [t for i in range(count)
               if (t := self.round_trip(self.message(pts, f"{tag}_{i}"))) is not None]
        return dict(core.summarize(lat) if lat else {}, lost=count - len(lat))

    def stream(self, pts: np.ndarray, rate_hz: float, seconds: float, tag: str) -> dict:
        """Publish at rate_hz for seconds; -> latencies of answered clouds, counts, RSS."""
        period = 1.0 / rate_hz
        sent_at, latencies, rss = {}, [], []
        msgs = [self.message(pts, f"{tag}_{i}") for i in range(int(seconds * rate_hz))]
        start = time.perf_counter()
        for i, msg in enumerate(msgs):
            target = start + i * period
            while time.perf_counter() < target:
                self.rclpy.spin_once(self.node, timeout_sec=max(0.0, min(0.002,
                                     target - time.perf_counter())))
            sent_at[msg.header.frame_id] = time.perf_counter()
            self.pub.publish(msg)
            if i % int(rate_hz) == 0:
                rss.append(self.rss_mb())
        drain = time.perf_counter() + 1.0
        while time.perf_counter() < drain:
            self.rclpy.spin_once(self.node, timeout_sec=0.01)
        elapsed = time.perf_counter() - start
        for frame, t in list(self.received.items()):
            if frame in sent_at:
                latencies.append(t - sent_at[frame])
                del self.received[frame]
        return {"sent": len(msgs), "answered": len(latencies),
                "processed_per_s": len(latencies) / (elapsed - 1.0),
                "latency": core.summarize(latencies) if latencies else None,
                "rss_mb": rss}

    def close(self):
        self.node.destroy_node()
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def surface_cloud(n: int, seed: int = 0) -> np.ndarray:
    """A real KeypointNet bathtub resampled to n points on its surface (jittered copies)."""
    from sc3k_ros.demo import SAMPLES
    from sc3k_core.augment import dense_resample
    from sc3k_core.data import read_cloud_file
    base = read_cloud_file(sorted(SAMPLES.glob("*.pcd"))[0])
    return dense_resample(base, n, 0.003, np.random.default_rng(seed))


def run(args) -> dict:
    import torch
    from sc3k_core.estimator import KeypointEstimator
    from sc3k_core.device import set_torch_threads
    set_torch_threads(args.threads)
    quick = args.quick
    est = KeypointEstimator(args.model or None, device=args.device)  # fails early on a bad model
    reps = 3 if quick else args.repeats
    res = {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                       "cpus": os.cpu_count(), "torch": torch.__version__,
                       "torch_threads": torch.get_num_threads(), "device": str(est.device)},
           "quick": quick}
    dev = est.device  # --device: every core measurement runs there (cuda when asked)
    res["matmul_peak_gflops"] = core.matmul_peak_flops(256 if quick else 1024, device=dev) / 1e9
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
        b = 2 if quick else 32
        res["train_step"] = {"batch_pairs": b,
                             "fast": core.bench_train_step("fast", b, 2 if quick else 3,
                                                           device=dev),
                             "paper": core.bench_train_step("paper", b, 1 if quick else 2,
                                                            device=dev)}
        res["ratios"]["train_step_paper_over_fast"] = (res["train_step"]["paper"]["p50_ms"] /
                                                      res["train_step"]["fast"]["p50_ms"])
        # Without the canonicaliser and frame scorer (shared by both architectures).
        res["train_step_plain"] = {
            "fast": core.bench_train_step("fast", b, 2 if quick else 3, "none", dev),
            "paper": core.bench_train_step("paper", b, 1 if quick else 2, "none", dev)}
        res["ratios"]["train_step_plain_paper_over_fast"] = (
            res["train_step_plain"]["paper"]["p50_ms"] / res["train_step_plain"]["fast"]["p50_ms"])
    dec_sizes = (10_000,) if quick else (10_000, 50_000, 200_000)
    res["decimation_to_2048"] = core.bench_decimation(dec_sizes, 2048, reps)
    clouds = {"2048": surface_cloud(2048), "50000": surface_cloud(50_000)}
    if not quick:
        clouds["200000"] = surface_cloud(200_000)
    res["model_stages_2048_p50_ms"] = core.bench_model_stages(est.model, 2048, reps)
    res["estimator"] = {}
    default_settings = est.settings
    for method in ("fps", "random_fps"):
        est.configure(decimation=method)
        res["estimator"][method] = core.bench_estimator(est, clouds, reps)
    est.settings = default_settings
    if not args.no_node:
        res["node"] = bench_node(args, clouds, quick)
    return res


def bench_node(args, clouds: dict, quick: bool) -> dict:
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(1, 200)))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    params = {"device": args.device, **({"threads": args.threads} if args.threads else {})}
    h = NodeHarness(args.model, params)
    out = {"round_trip": {}, "rss_mb_start": h.rss_mb()}
    try:
        for name, pts in clouds.items():
            out["round_trip"][name] = h.round_trips(pts, 3 if quick else args.repeats,
                                                    f"rt_{name}")
        seconds = 2.0 if quick else args.stream_seconds
        size = "2048" if quick else "50000"
        out["stream_30hz"] = dict(h.stream(clouds[size], 30.0, seconds, "s30"), cloud=size)
        time.sleep(0.6)
        for _ in range(50):
            h.rclpy.spin_once(h.node, timeout_sec=0.02)
        out["diagnostics"] = h.diag
        out["rss_mb_peak"] = max(out["stream_30hz"]["rss_mb"] + [h.rss_mb()])
        if args.soak_minutes:
            out["soak"] = soak(h, clouds["2048"], args.soak_minutes)
    finally:
        h.close()
    if not quick:  # the node's thread default, justified side by side
        out["threads_compare"] = {str(t): node_latency_and_rate(args, clouds["50000"], t)
                                  for t in (1, 2)}
    return out


def node_latency_and_rate(args, pts: np.ndarray, threads: int) -> dict:
    """A fresh node with `threads` torch threads: 50k-point round trip and 30 Hz stream."""
    h = NodeHarness(args.model, {"threads": threads, "device": args.device})
    try:
        rt = h.round_trips(pts, args.repeats, f"thr{threads}")
        s = h.stream(pts, 30.0, args.stream_seconds, f"thr{threads}_s")
    finally:
        h.close()
    return {"round_trip": rt,
            "stream_processed_per_s": s["processed_per_s"],
            "stream_p99_ms": (s["latency"] or {}).get("p99_ms")}


def soak(h: NodeHarness, pts: np.ndarray, minutes: float) -> dict:
    """30 Hz for `minutes`, stats per minute: RSS growth and p99 latency drift."""
    per_minute = []
    for m in range(int(np.ceil(minutes))):
        r = h.stream(pts, 30.0, 60.0 if minutes >= 1 else 60.0 * minutes, f"soak{m}")
        per_minute.append({"minute": m + 1, "answered": r["answered"], "sent": r["sent"],
                           "p50_ms": r["latency"]["p50_ms"], "p99_ms": r["latency"]["p99_ms"],
                           "rss_mb": r["rss_mb"][-1]})
        print(f"soak minute {m + 1}: {per_minute[-1]}", flush=True)
    first, last = per_minute[0], per_minute[-1]
    return {"per_minute": per_minute, "node_alive": h.proc.poll() is None,
            "rss_growth_pct": 100.0 * (last["rss_mb"] - first["rss_mb"]) / first["rss_mb"],
            "p99_last_over_first": last["p99_ms"] / first["p99_ms"]}


def markdown(res: dict) -> str:
    L = [f"Machine: {res['machine']['platform']}, {res['machine']['cpus']} CPUs, torch "
         f"{res['machine']['torch']} ({res['machine']['torch_threads']} threads), device "
         f"{res['machine']['device']}; matmul peak {res['matmul_peak_gflops']:.1f} GFLOP/s.", ""]
    L += ["| network forward, batch 1 | N | p50 ms | p95 ms | p99 ms |", "|---|---|---|---|---|"]
    for arch, r in res["network"].items():
        for n, t in r["forward_batch1"].items():
            L.append(f"| {arch} | {n} | {t['p50_ms']:.2f} | {t['p95_ms']:.2f} | "
                     f"{t['p99_ms']:.2f} |")
    L += ["", "| architecture | GMAC / cloud (2048) | GFLOP/s batch 1 | GFLOP/s batch "
          f"{res['network']['fast']['throughput_batch']} | clouds/s batched |",
          "|---|---|---|---|---|"]
    for arch, r in res["network"].items():
        L.append(f"| {arch} | {r['macs_per_cloud_2048'] / 1e9:.3f} | "
                 f"{r['achieved_gflops_batch1_2048'] or 0:.1f} | "
                 f"{r['achieved_gflops_batch32_2048']:.1f} | {r['throughput_clouds_per_s']:.1f} |")
    if "train_step" in res:
        ts = res["train_step"]
        L += ["", f"| training step ({ts['batch_pairs']} rotation pairs, all losses) | p50 ms |",
              "|---|---|", f"| fast | {ts['fast']['p50_ms']:.0f} |",
              f"| paper | {ts['paper']['p50_ms']:.0f} |"]
        if "train_step_plain" in res:
            tp = res["train_step_plain"]
            L += [f"| fast, no canonicaliser | {tp['fast']['p50_ms']:.0f} |",
                  f"| paper, no canonicaliser | {tp['paper']['p50_ms']:.0f} |"]
    kn = res["kernels"]
    L += ["", "| kernel (batch 1, same run) | p50 ms | p50 ms | ratio |", "|---|---|---|---|"]
    for size, r in kn["pointwise_layer"].items():
        L.append(f"| per-point layer {size}, N=2048: Conv1d vs GEMM | {r['conv1d_p50_ms']:.3f} "
                 f"| {r['gemm_p50_ms']:.3f} | {r['conv1d_over_gemm']:.1f}x |")
    for shape, r in kn["max_over_points"].items():
        L.append(f"| max over points {shape}: max vs amax | {r['max_p50_ms']:.3f} | "
                 f"{r['amax_p50_ms']:.3f} | {r['max_over_amax']:.1f}x |")
    L += ["", "| ratio (same run) | value |", "|---|---|"]
    L += [f"| {k} | {v:.1f}x |" for k, v in res["ratios"].items()]
    L += ["", "| decimation to 2048 | method | p50 ms | p95 ms | p99 ms |", "|---|---|---|---|---|"]
    for n, r in res["decimation_to_2048"].items():
        for m, t in r.items():
            L.append(f"| {n} points | {m} | {t['p50_ms']:.2f} | {t['p95_ms']:.2f} | "
                     f"{t['p99_ms']:.2f} |")
    L += ["", "| estimator end to end | decimation | p50 ms | p95 ms | p99 ms | stages p50 (ms) |",
          "|---|---|---|---|---|---|"]
    for method, r in res["estimator"].items():
        for n, t in r.items():
            stages = ", ".join(f"{k} {v:.1f}" for k, v in t["stage_p50_ms"].items()
                               if k != "total")
            L.append(f"| {n} points | {method} | {t['p50_ms']:.1f} | {t['p95_ms']:.1f} | "
                     f"{t['p99_ms']:.1f} | {stages} |")
    st = res["model_stages_2048_p50_ms"]
    L += ["", "Bundled model forward, 2048 points, batch 1 (p50 ms): " +
          ", ".join(f"{k.replace('_', ' ')} {v:.2f}" for k, v in st.items()) + "."]
    L += ["", "Quality of each sampler on dense clouds: `sc3k-eval --sweeps dense` "
          "(docs/PERFORMANCE.md)."]
    if "node" in res:
        nd = res["node"]
        L += ["", "| node over DDS: publish -> keypoints | p50 ms | p95 ms | p99 ms | lost |",
              "|---|---|---|---|---|"]
        for n, t in nd["round_trip"].items():
            if "p50_ms" in t:
                L.append(f"| {n} points | {t['p50_ms']:.1f} | {t['p95_ms']:.1f} | "
                         f"{t['p99_ms']:.1f} | {t['lost']} |")
        s = nd["stream_30hz"]
        d = nd.get("diagnostics", {})
        L += ["", f"30 Hz input of {s['cloud']}-point clouds: sent {s['sent']}, answered "
              f"{s['answered']} ({s['processed_per_s']:.1f} clouds/s), node dropped "
              f"{d.get('dropped', '?')} stale clouds; latency p50 "
              f"{(s['latency'] or {}).get('p50_ms', float('nan')):.1f} ms, p99 "
              f"{(s['latency'] or {}).get('p99_ms', float('nan')):.1f} ms. "
              f"Node RSS: start {nd['rss_mb_start']:.0f} MB, peak {nd['rss_mb_peak']:.0f} MB."]
        if "threads_compare" in nd:
            L += ["", "| node torch threads (50k points) | round trip p50 ms | p99 ms | "
                  "30 Hz: processed/s | 30 Hz: p99 ms |", "|---|---|---|---|---|"]
            for t, r in nd["threads_compare"].items():
                rt = r["round_trip"]
                L.append(f"| {t} | {rt.get('p50_ms', float('nan')):.1f} | "
                         f"{rt.get('p99_ms', float('nan')):.1f} | "
                         f"{r['stream_processed_per_s']:.1f} | "
                         f"{r['stream_p99_ms'] or float('nan'):.1f} |")
        if "soak" in nd:
            so = nd["soak"]
            L += ["", f"Soak: {len(so['per_minute'])} min at 30 Hz, RSS growth "
                  f"{so['rss_growth_pct']:.2f} %, p99 last/first minute "
                  f"{so['p99_last_over_first']:.2f}x, node alive: {so['node_alive']}."]
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="sc3k-bench", description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="", help="checkpoint (default: bundled model)")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or auto")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--stream-seconds", type=float, default=10.0)
    ap.add_argument("--soak-minutes", type=float, default=0.0)
    ap.add_argument("--skip-train-step", action="store_true")
    ap.add_argument("--no-node", action="store_true", help="core only (no ROS graph)")
    ap.add_argument("--quick", action="store_true", help="tiny configuration (tests)")
    ap.add_argument("--out", default="out/bench")
    args = ap.parse_args(argv)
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
    scaling_plot(res, out / "scaling.png")
    print(table)
    return 0


def scaling_plot(res: dict, path: Path) -> None:
    """How cost grows with N (per architecture), K and the input cloud size."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))
    for arch, r in res["network"].items():
        ns = [int(n) for n in r["forward_batch1"]]
        axes[0].plot(ns, [t["p50_ms"] for t in r["forward_batch1"].values()], "o-", label=arch)
    axes[0].set(xscale="log", yscale="log", xlabel="points N", ylabel="forward p50 (ms)",
                title="network, batch 1")
    axes[0].set_xticks(ns, [str(n) for n in ns])  # plain labels: log ticks overlap here
    axes[0].minorticks_off()
    axes[0].legend()
    ks = res["keypoint_count_fast_2048"]
    axes[1].plot([int(k) for k in ks], [t["p50_ms"] for t in ks.values()], "o-")
    axes[1].set(xlabel="keypoints K", ylabel="forward p50 (ms)", title="fast network, N=2048",
                ylim=(0, 1.3 * max(t["p50_ms"] for t in ks.values())))  # from 0: noise looks small
    est = res["estimator"]["random_fps"]
    axes[2].plot([int(n) for n in est], [t["p50_ms"] for t in est.values()], "o-", label="total")
    axes[2].plot([int(n) for n in est], [t["stage_p50_ms"]["decimate"] for t in est.values()],
                 "s--", label="decimation")
    axes[2].set(xscale="log", xlabel="input points", ylabel="p50 (ms)",
                title="estimator (random_fps)", ylim=(0, None))
    axes[2].legend()
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
