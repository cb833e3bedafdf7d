"""sc3k-bench runs and writes well-formed output (tiny configuration; timings are not
asserted: speed is the benchmark's business, not the test suite's)."""
import json
import subprocess
import sys

import pytest

from conftest import ROOT

pytestmark = pytest.mark.timeout(600)


def test_bench_quick_writes_json_and_markdown(tmp_path):
    code = "import sys; from sc3k_ros.bench import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.run([sys.executable, "-c", code, "--quick", "--stream", "--out",
                           str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads((tmp_path / "bench.json").read_text())
    for arch in ("paper", "fast"):
        fwd = res["network"][arch]["forward_batch1"]["2048"]
        assert 0 < fwd["p50_ms"] <= fwd["p95_ms"] <= fwd["p99_ms"]
        assert res["network"][arch]["macs_per_cloud_2048"] > 0
    assert res["network"]["paper"]["macs_per_cloud_2048"] > \
        10 * res["network"]["fast"]["macs_per_cloud_2048"]
    assert res["ratios"]["forward_2048_paper_over_fast"] > 0
    assert res["train_step"]["fast"]["p50_ms"] > 0
    for r in res["kernels"]["pointwise_layer"].values():
        assert r["conv1d_p50_ms"] > 0 and r["gemm_p50_ms"] > 0 and r["conv1d_over_gemm"] > 0
    assert set(res["decimation_to_2048"]["10000"]) == {"fps", "random_fps", "voxel_fps", "random"}
    assert res["estimator"]["random_fps"]["50000"]["stage_p50_ms"]["network"] > 0
    stages = res["model_stages_2048_p50_ms"]
    assert set(stages) == {"whole_forward", "candidate_frames", "frame_scorer", "frame_rescore",
                           "icp_refine", "keypoint_network"} and min(stages.values()) > 0
    node = res["node"]
    assert node["round_trip"]["2048"]["lost"] < 3 and node["rss_mb_peak"] > 0
    assert node["stream_30hz"]["sent"] == 60 and node["stream_30hz"]["answered"] > 0
    # every node condition: warmed up, then 3 interleaved repeats, each repeat's p50 reported
    assert node["protocol"]["repeats"] == 3 and node["protocol"]["warmup_per_condition"] > 0
    for rt in node["round_trip"].values():
        rep = rt["repeats"]
        assert len(rep["p50_ms"]) == 3 and min(rep["p50_ms"]) > 0
        assert rep["spread_ms"] == pytest.approx(max(rep["p50_ms"]) - min(rep["p50_ms"]))
        assert rep["min_p50_ms"] <= rt["p50_ms"] <= rep["max_p50_ms"] or rt["lost"] > 0
    # every figure names its machine; rows that need hardware this CPU lacks say so
    machine = res["machine"]
    assert machine["cpu_model"] and machine["cpu_isa"]
    for name, per in res["batch_settings"].items():
        needs_bf16 = name.startswith("bfloat16")
        if needs_bf16 and not machine["bfloat16_native"]:
            assert per == {"not_supported": "not supported here: " + machine["bfloat16_reason"]}
        else:
            assert per["1"]["p50_ms"] > 0, name
    md = (tmp_path / "bench.md").read_text()
    assert machine["cpu_model"] in md
    assert "| fast | 2048 |" in md and "node over DDS" in md and "p50 of each repeat" in md
    _check_multi_object(res["multi_object"], md)
    _check_turntable(res["turntable"], md)


def _check_multi_object(mo, md):
    assert "skipped" not in mo, mo.get("skipped")  # the node takes many objects per message
    assert set(mo["objects"]) == {"1", "4", "10"}
    for n, r in mo["objects"].items():
        assert r["lost"] == 0 and r["wrong_pose_count"] == 0, (n, r)
        assert len(r["repeats"]["p50_ms"]) == 3
    assert mo["single_object"]["p50_ms"] > 0 and mo["ten_single_objects"]["n"] == 9
    assert mo["per_object_p50_ms"]["10"] == pytest.approx(mo["objects"]["10"]["p50_ms"] / 10)
    assert mo["target_10_objects"]["p50_ms_max"] == 60.0
    assert "10 objects in one message" in md


def _check_turntable(tt, md):
    assert tt["objects"] == 1 and tt["lock_in_frame"] == 16
    for key in ("whole_tracking", "whole_raw", "partial_tracking", "partial_raw"):
        r = tt[key]
        assert r["sent"] == 30 and r["answered"] > 0 and r["streams"] == 1
        # frames 16..29 answered: 16 is the reference, 13 are evaluated against it
        assert r["frames_evaluated"] == 13 if r["answered"] == 30 else r["frames_evaluated"] > 0
        assert 0 <= r["median_error_deg"] <= 180 and 0 <= r["flips"] <= r["frames_evaluated"]
        assert r["latency"]["p50_ms"] > 0
    assert "turntable stream" in md and "partial, tracking off" in md
