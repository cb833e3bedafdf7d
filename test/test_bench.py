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
    proc = subprocess.run([sys.executable, "-c", code, "--quick", "--out", str(tmp_path)],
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
    assert set(stages) == {"whole_forward", "candidate_frames", "frame_scorer", "icp_refine",
                           "keypoint_network"} and min(stages.values()) > 0
    node = res["node"]
    assert node["round_trip"]["2048"]["lost"] < 3 and node["rss_mb_peak"] > 0
    assert node["stream_30hz"]["sent"] == 60 and node["stream_30hz"]["answered"] > 0
    md = (tmp_path / "bench.md").read_text()
    assert "| fast | 2048 |" in md and "node over DDS" in md
