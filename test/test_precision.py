"""Reduced precision by capability: bfloat16 runs only where it is native (AMX / AVX-512 BF16,
or a CUDA device with bfloat16); elsewhere float32 runs and every caller says so. Both
branches are tested on every machine: the native one where the hardware has it (skipped with
the reason where it does not), the fallback always, with the check forced off."""
import numpy as np
import pytest
import torch

from sc3k_core.inference import network, precision
from sc3k_core.inference.estimator import KeypointEstimator
from sc3k_core.inference.precision import bfloat16_support, DISABLE_ENV, resolve_precision


NATIVE, WHY_NOT = bfloat16_support("cpu")


@pytest.fixture
def no_native_bf16(monkeypatch):
    """The capability check forced off, as on a CPU without native bfloat16."""
    monkeypatch.setenv(DISABLE_ENV, "0")


def test_float32_always_runs_as_asked():
    choice = resolve_precision("float32", "cpu")
    assert choice == ("float32", "float32", "") and not choice.fell_back
    assert choice.dtype is None and choice.message() == ""


def test_the_check_follows_the_hardware():
    """Native exactly when cpuinfo reports AMX or AVX-512 BF16 and oneDNN builds the
    primitive; otherwise the reason names what is missing."""
    hardware = torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported()
    if not hardware:
        assert not NATIVE and "no native bfloat16" in WHY_NOT
    choice = resolve_precision("bfloat16", "cpu")
    assert choice.effective == ("bfloat16" if NATIVE else "float32")
    assert choice.fell_back == (not NATIVE)


def test_fallback_with_the_check_off(no_native_bf16):
    native, reason = bfloat16_support("cpu")
    assert not native and DISABLE_ENV in reason
    choice = resolve_precision("bfloat16", "cpu")
    assert choice.effective == "float32" and choice.dtype is None
    assert choice.message().startswith("precision bfloat16 requested, running float32: ")
    assert not precision.fused_bfloat16_available()
    # the network's fused oneDNN path is never taken: the op that has no primitive on an
    # AVX2-only CPU is not called, whatever autocast says
    x = torch.randn(2, 5, 8)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        assert network._fused_dtype(x) is None


def test_estimator_falls_back_to_exactly_float32(no_native_bf16, bathtub_records):
    """precision=bfloat16 on a machine without it: the estimator runs float32 (the same
    keypoints to the bit) and reports what runs and why."""
    est = KeypointEstimator.from_checkpoint(device="cpu")
    clouds = [r.points for r in bathtub_records[:3]]
    ref = est.estimate_many([est.prepare(c) for c in clouds])
    est.configure(precision="bfloat16")
    assert est.settings.precision == "bfloat16"  # the request is kept
    assert est.precision.effective == "float32" and est.precision.fell_back
    for a, b in zip(ref, est.estimate_many([est.prepare(c) for c in clouds])):
        np.testing.assert_array_equal(a.keypoints, b.keypoints)


@pytest.mark.skipif(not NATIVE, reason=f"bfloat16 is not native here: {WHY_NOT}")
def test_native_bfloat16_stays_near_float32_on_real_clouds(bathtub_records):
    """precision=bfloat16 where it is native: it really runs (not the fallback), and the
    keypoints stay within 1 % of the object size of the float32 ones wherever both pick the
    same frame, on most real clouds."""
    est = KeypointEstimator.from_checkpoint(device="cpu")
    clouds = [r.points for r in bathtub_records[:8]]
    ref = est.estimate_many([est.prepare(c) for c in clouds])
    est.configure(precision="bfloat16")
    assert est.precision.effective == "bfloat16"
    low = est.estimate_many([est.prepare(c) for c in clouds])
    same_frame = 0
    for a, b, cloud in zip(ref, low, clouds):
        if np.trace(a.frame.T @ b.frame) > 2.9:  # same frame to within ~18 deg
            same_frame += 1
            size = np.linalg.norm(cloud.max(0) - cloud.min(0))
            assert np.abs(a.keypoints - b.keypoints).max() < 0.01 * size
    assert same_frame >= 6
    assert any(not np.array_equal(a.keypoints, b.keypoints) for a, b in zip(ref, low))


def test_node_with_bfloat16_on_a_cpu_without_it_publishes_and_says_so(bathtub_records):
    """keypoint_node over DDS with precision:=bfloat16 where it is not native (the check
    forced off in the node's environment): every cloud is answered, one WARN line at start-up
    and one at each change to bfloat16, /diagnostics shows what runs."""
    import os

    from msg_tools.builders import xyz_to_cloud
    from sc3k_ros.tools.harness import LiveNode, set_parameters
    env = dict(os.environ, **{DISABLE_ENV: "0"})
    cloud = bathtub_records[0].points
    warning = "precision bfloat16 requested, running float32"
    with LiveNode({"precision": "bfloat16", "diagnostics_period": 0.2,
                   "min_pose_confidence": 0.0}, namespace="/bf16",
                  env=env, client_name="bf16_client") as live:
        c = live.client
        answer = c.exchange(xyz_to_cloud(cloud, c.header("a")), ("keypoints", "pose"), 30.0,
                            resend_every=1.0)
        assert answer is not None, "no keypoints and pose with precision bfloat16"
        d = c.diagnostics_when(lambda d: d.get("last_frame_id") == "a")
        assert (d["precision_requested"], d["precision_effective"]) == ("bfloat16", "float32")
        assert int(d["errors"]) == 0 and int(d["processed"]) >= 1
        for value in ("float32", "bfloat16"):  # a change at run time is accepted and answered
            assert set_parameters(c, "/bf16/keypoint_node", {"precision": value})[0].successful
            answer = c.exchange(xyz_to_cloud(cloud, c.header(f"b_{value}")),
                                ("keypoints", "pose"), 30.0, resend_every=1.0)
            assert answer is not None, f"no answer after precision:={value}"
        d = c.diagnostics_when(lambda d: d.get("last_frame_id") == "b_bfloat16")
        assert d["precision_effective"] == "float32" and int(d["errors"]) == 0
        rc, out, err = live.close()
    log = out + err
    assert log.count(warning) == 2, log[-3000:]  # start-up, and the change back to bfloat16
    assert "[WARN]" in next(line for line in log.splitlines() if warning in line)
    assert "Traceback" not in err
