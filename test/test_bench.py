"""sc3k-bench's output structure on tiny runs: the core tables in-process in seconds, the
node's tables over real DDS with the smallest stream settings (timings are not asserted:
speed is the benchmark's business, `make bench` runs the full benchmark)."""
import json
import subprocess
import sys

import pytest

from conftest import ROOT
from sc3k_ros.tools import bench


pytestmark = pytest.mark.timeout(600)


def _args(*extra):
    return bench.parse_args(["--quick", "--skip-train-step", *extra])


def test_core_tables_name_the_machine_and_every_row_is_measured_or_says_why():
    """The core part of a quick run: every table present and well-formed; a setting this CPU
    cannot run natively is a 'not supported here: <reason>' row, never an error."""
    from sc3k_core.device import use_torch_threads
    from sc3k_core.inference.estimator import KeypointEstimator
    args = _args("--no-node")
    use_torch_threads(1)
    est = KeypointEstimator.from_checkpoint(device="cpu")
    res = {"machine": bench.machine(est), "quick": True}
    res.update(bench.run_core(args, est, {"2048": bench.surface_cloud(2048),
                                          "50000": bench.surface_cloud(50_000)}))
    m = res["machine"]
    assert m["cpu_model"] and m["cpu_isa"] and isinstance(m["bfloat16_native"], bool)
    for arch in ("paper", "fast"):
        fwd = res["network"][arch]["forward_batch1"]["2048"]
        assert fwd["p50_ms"] <= fwd["p95_ms"] <= fwd["p99_ms"] and fwd["n"] == 3
    assert res["network"]["paper"]["macs_per_cloud_2048"] > \
        10 * res["network"]["fast"]["macs_per_cloud_2048"]
    assert set(res["decimation_to_2048"]["10000"]) == {"fps", "random_fps", "voxel_fps",
                                                       "random"}
    assert set(res["model_stages_2048_p50_ms"]) >= {"whole_forward", "keypoint_network"}
    for name, per in res["batch_settings"].items():
        if name.startswith("bfloat16") and not m["bfloat16_native"]:
            assert per == {"not_supported": "not supported here: " + m["bfloat16_reason"]}
        else:
            assert set(per) == {"1", "4"} and per["4"]["repeats"]["p50_ms"], name
    for case, share in (("held", 0.0), ("turned_back", 1.0)):
        per = res["tracking"][case]
        assert set(per) == {"1", "4"} and 0 < per["1"]["p50_ms"] <= per["1"]["p99_ms"], case
        assert per["1"]["turned_share"] == per["4"]["turned_share"] == share, case
    md = bench.markdown(res)
    assert md.startswith(f"Machine: {m['cpu_model']}")
    for title in ("| network forward, batch 1 |", "| decimation to 2048 |",
                  "| estimator end to end |", "| estimate_many, ~3,000-point objects |",
                  "| tracking (node defaults, 15 Hz), ~3,000-point objects |"):
        assert title in md, title
    if not m["bfloat16_native"]:
        assert "| bfloat16 | not supported here: " in md


def test_node_tables_from_a_tiny_run_over_dds(tmp_path):
    """The node part as the command runs it (its own process): round trips with their repeat
    blocks, the 30 Hz stream, multi-object messages (the bfloat16 settings reported as not
    supported where they are not), the turntable rows; bench.json and bench.md written."""
    code = "import sys; from sc3k_ros.tools.bench import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.run([sys.executable, "-c", code, "--quick", "--no-core", "--stream",
                           "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads((tmp_path / "bench.json").read_text())
    md = (tmp_path / "bench.md").read_text()
    from sc3k_core.evaluation.cli import sha256
    from sc3k_core.inference.estimator import DEFAULT_MODEL
    assert res["model_sha256"] == sha256(DEFAULT_MODEL)  # the figures name the model bytes
    node = res["node"]
    assert node["protocol"]["repeats"] == 2 and node["rss_mb_peak"] > 0
    for rt in node["round_trip"].values():
        rep = rt["repeats"]
        assert len(rep["p50_ms"]) == 2
        assert rep["spread_ms"] == pytest.approx(max(rep["p50_ms"]) - min(rep["p50_ms"]))
    assert node["stream_30hz"]["sent"] == 30 and node["stream_30hz"]["answered"] > 0
    mo = res["multi_object"]
    assert set(mo["objects"]) == {"1", "4", "10"} and mo["single_object"]["p50_ms"] > 0
    assert all(r["lost"] == 0 and r["wrong_pose_count"] == 0 for r in mo["objects"].values())
    # the 10-object target of this CPU kind (docs/PERFORMANCE.md, Targets)
    target = 60.0 if "AVX-512" in res["machine"]["cpu_isa"] else 100.0
    assert mo["target_10_objects"]["p50_ms_max"] == target
    tt = res["turntable"]
    for key in ("whole_tracking", "whole_raw", "partial_tracking", "partial_raw"):
        assert tt[key]["sent"] == 20 and tt[key]["streams"] == 1
    for title in ("node over DDS", "p50 of each repeat", "10 objects in one message",
                  "turntable stream", "partial, tracking off"):
        assert title in md, title
    assert res["machine"]["cpu_model"] in md
