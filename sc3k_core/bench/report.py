"""Markdown tables and the scaling plot of the core benchmark's results (sc3k_core.bench.core):
network, kernels, training step, decimation, estimator, model stages. The node's tables are
sc3k_ros.tools.bench's; both read the one bench.json dictionary.
"""
from __future__ import annotations

from pathlib import Path


def machine_line(res: dict) -> str:
    m = res["machine"]
    cpu = m.get("cpu_model") or m.get("processor") or "unknown CPU"
    isa = m.get("cpu_isa")
    line = (f"Machine: {cpu}" + (f" ({isa})" if isa else "") + f", {m['cpus']} CPUs, "
            f"{m['platform']}, torch {m['torch']} ({m['torch_threads']} threads), device "
            f"{m['device']}")
    if "bfloat16_native" in m:
        line += ("; bfloat16 native" if m["bfloat16_native"] else
                 f"; bfloat16 not native ({m['bfloat16_reason']})")
    if "matmul_peak_gflops" in res:
        line += f"; matmul peak {res['matmul_peak_gflops']:.1f} GFLOP/s"
    return line + "."


def _network_lines(res: dict) -> list[str]:
    L = ["| network forward, batch 1 | N | p50 ms | p95 ms | p99 ms |", "|---|---|---|---|---|"]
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
    return L


def _train_and_kernel_lines(res: dict) -> list[str]:
    L = []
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
    return L


def _pipeline_lines(res: dict) -> list[str]:
    L = ["", "| decimation to 2048 | method | p50 ms | p95 ms | p99 ms |", "|---|---|---|---|---|"]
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
    if "batch_settings" in res:
        L += _batch_lines(res["batch_settings"])
    if "tracking" in res:
        L += _tracking_lines(res["tracking"])
    return L


def _tracking_lines(tr: dict) -> list[str]:
    """The node's tracking step per message, the estimates computed beforehand."""
    sizes = list(next(iter(tr.values())))
    labels = {"held": "raw estimates agree with their tracks",
              "turned_back": "raw estimates turned back (motion check runs)"}
    L = ["", "| tracking (node defaults, 15 Hz), ~3,000-point objects | " +
         " | ".join(f"{n} object(s) p50 ms (per object)" for n in sizes) +
         " | block p50s (ms) | decisions that turned |", "|---|" + "---|" * (len(sizes) + 2)]
    for case, per in tr.items():
        cells, blocks = _per_size_cells(per, sizes, 2)
        share = "; ".join(f"{100 * per[n]['turned_share']:.0f} %" for n in sizes)
        L.append(f"| {labels.get(case, case)} | " + " | ".join(cells) + f" | {blocks} | "
                 f"{share} |")
    return L


def _batch_lines(bs: dict) -> list[str]:
    """estimate_many of one and of many ~3,000-point objects per estimator setting."""
    sizes = next((list(per) for per in bs.values() if "not_supported" not in per), [])
    L = ["", "| estimate_many, ~3,000-point objects | " +
         " | ".join(f"{n} object(s) p50 ms (per object)" for n in sizes) +
         " | block p50s (ms) |", "|---|" + "---|" * (len(sizes) + 1)]
    for name, per in bs.items():
        if "not_supported" in per:
            L.append(f"| {name} | " + " | ".join([per["not_supported"]] + ["-"] * len(sizes))
                     + " |")
            continue
        cells, blocks = _per_size_cells(per, sizes, 1)
        L.append(f"| {name} | " + " | ".join(cells) + f" | {blocks} |")
    return L


def _per_size_cells(per: dict, sizes: list, digits: int) -> tuple[list[str], str]:
    """One row's cells of a per-message-size measurement (summarize_repeats per size): each
    size's "p50 (p50 per object)", and every block's p50, sizes separated by ";"."""
    cells = [f"{per[n]['p50_ms']:.{digits}f} ({per[n]['p50_ms'] / int(n):.{digits}f})"
             for n in sizes]
    blocks = "; ".join(", ".join(f"{v:.{digits}f}" for v in per[n]["repeats"]["p50_ms"])
                       for n in sizes)
    return cells, blocks


def core_markdown(res: dict) -> list[str]:
    """The core measurements' tables as markdown lines (machine line first)."""
    return ([machine_line(res), ""] + _network_lines(res) + _train_and_kernel_lines(res) +
            _pipeline_lines(res))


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
