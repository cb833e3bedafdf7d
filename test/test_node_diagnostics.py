"""keypoint_node's /diagnostics levels: the decision as a pure function (every branch) and
every level over real DDS from a real node process: OK and each WARN from outside, and ERROR
for repeated non-finite results from a real checkpoint whose keypoint head overflows.

Valid input cannot cause a non-finite result with the bundled model: every input is
validated on arrival (test_fuzz, test_node) and the estimator rejects degenerate clouds
before inference. A checkpoint can: load_model refuses NaN/Inf weights, but finite huge ones
load, and logits over float32's range make the softmax NaN, as a diverged training run would.
"""
import numpy as np
import pytest
import torch

from conftest import KEYPOINTNET
from msg_tools.builders import xyz_to_cloud
from sc3k_core.config import Config
from sc3k_core.data.readers import read_cloud_file
from sc3k_core.inference.estimator import DEFAULT_MODEL
from sc3k_core.inference.model_io import load_model, save_model
from sc3k_ros.node.diagnostics import (assess, ERROR, HealthWindow, NONFINITE_ERROR_COUNT, OK,
                                       Summary, Thresholds, WARN)
from sc3k_ros.tools.harness import LiveNode, set_parameters


T = Thresholds(stale_input_sec=5.0, window_sec=10.0, reject_warn_ratio=0.5,
               drop_warn_ratio=0.5, latency_budget_ms=100.0)


def _summary(**changes) -> Summary:
    base = {"window_sec": 10.0, "received": 30, "rejected": {}, "dropped": 0,
            "latency_p95_ms": 20.0, "since_input_sec": 0.1, "ever_received": True,
            "last_error": ""}
    return Summary(**dict(base, **changes))


# --- the decision, every branch ------------------------------------------------------------
def test_ok_when_nothing_is_wrong():
    assert assess(_summary(), T) == (OK, "ok")


def test_warn_no_input_since_start_and_after_input():
    assert assess(_summary(received=0, since_input_sec=12.04, ever_received=False,
                           latency_p95_ms=None), T) == (WARN, "no input since start (12.0 s)")
    assert assess(_summary(since_input_sec=12.0), T) == (WARN, "no input for 12.0 s")
    assert assess(_summary(since_input_sec=12.0), Thresholds(stale_input_sec=0.0))[0] == OK


def test_warn_rejected_share_names_the_reasons():
    level, message = assess(_summary(received=32, rejected={"format": 20, "input": 6}), T)
    assert level == WARN
    assert message == "81% of clouds rejected over the last 10 s (format: 20, input: 6)"
    assert assess(_summary(received=32, rejected={"format": 16}), T)[0] == OK  # 50%: not above


def test_warn_dropped_share_and_latency_budget():
    assert assess(_summary(dropped=20), T) == (
        WARN, "67% of clouds dropped over the last 10 s (inference slower than the input)")
    assert assess(_summary(latency_p95_ms=312.46), T) == (
        WARN, "latency p95 312.5 ms over the last 10 s exceeds the 100 ms budget")
    off = Thresholds(latency_budget_ms=0.0, drop_warn_ratio=1.0)
    assert assess(_summary(latency_p95_ms=1e6, dropped=30), off)[0] == OK


def test_error_on_internal_errors_and_repeated_nonfinite_results():
    level, message = assess(_summary(rejected={"internal_error": 2}, last_error="KeyError: 'x'"),
                            T)
    assert (level, message) == (ERROR, "2 internal errors over the last 10 s "
                                       "(last: KeyError: 'x')")
    assert assess(_summary(nonfinite=NONFINITE_ERROR_COUNT - 1), T)[0] == OK
    assert assess(_summary(nonfinite=NONFINITE_ERROR_COUNT), T) == (
        ERROR, f"{NONFINITE_ERROR_COUNT} non-finite results over the last 10 s")


def test_health_window_counts_rejected_messages_and_skipped_instances_as_nonfinite():
    now = [0.0]
    window = HealthWindow(clock=lambda: now[0])
    window.rejected("nonfinite", "non-finite result")  # a single-object message
    window.nonfinite(2)  # two instances of a published multi-object message
    s = window.summary(10.0)
    assert s.nonfinite == 3 and s.rejected == {"nonfinite": 1}
    assert assess(s, T)[0] == ERROR
    now[0] = 20.0
    assert window.summary(10.0).nonfinite == 0


def test_warn_when_the_median_frame_confidence_is_low():
    assert assess(_summary(confidence_median=0.314), T) == (
        WARN, "median frame confidence 0.31 over the last 10 s is below 0.5 (the object's "
              "front/back is ambiguous from these views)")
    assert assess(_summary(confidence_median=0.5), T)[0] == OK  # at the threshold: not below
    assert assess(_summary(confidence_median=None), T)[0] == OK  # nothing estimated
    assert assess(_summary(confidence_median=0.0), Thresholds(confidence_warn=0.0))[0] == OK


def test_health_window_confidence_is_the_median_over_every_object():
    now = [0.0]
    window = HealthWindow(clock=lambda: now[0])
    window.processed(10.0, [0.9, 0.2])  # two objects of one message
    window.processed(10.0, [0.4])
    window.processed(10.0)  # a message without estimates (all instances skipped)
    assert window.summary(10.0).confidence_median == 0.4
    now[0] = 20.0
    assert window.summary(10.0).confidence_median is None


def test_worst_level_first_and_every_condition_listed():
    level, message = assess(_summary(received=4, rejected={"internal_error": 3},
                                     since_input_sec=6.0, last_error="E"), T)
    assert level == ERROR
    parts = message.split("; ")
    assert parts[0].startswith("3 internal errors") and parts[1] == "no input for 6.0 s"
    assert parts[2].startswith("75% of clouds rejected")


def test_health_window_forgets_old_events():
    now = [100.0]
    window = HealthWindow(clock=lambda: now[0])
    for _ in range(4):
        window.received()
    window.rejected("format", "bad")
    window.rejected("internal_error", "ValueError: boom")
    window.dropped()
    window.processed(12.0)
    s = window.summary(10.0)
    assert (s.received, s.dropped, s.rejected) == (4, 1, {"format": 1, "internal_error": 1})
    assert s.latency_p95_ms == 12.0 and s.last_error == "ValueError: boom"
    now[0] = 115.0
    s = window.summary(10.0)
    assert (s.received, s.dropped, s.rejected, s.latency_p95_ms) == (0, 0, {}, None)
    assert s.since_input_sec == 15.0 and s.ever_received


def _statuses_since(client, count: int) -> list:
    """The node's DiagnosticStatus entries of its /diagnostics messages received after the
    first `count` (a diagnostics_count taken earlier), oldest first."""
    new = client.diagnostics_count - count
    arrays = list(client.diagnostics)[-new:] if new > 0 else []
    return [s for arr in arrays for s in arr.status if s.name.startswith(client.node_name + ":")]


# --- over DDS ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cloud():
    path = sorted((KEYPOINTNET / "pcds" / "02808440").glob("*.pcd"))[0]
    return read_cloud_file(path)


def _wait_level(client, level: bytes, text: str, timeout: float = 20.0, feed=None,
                where=None):
    """Spin (calling feed() before each wait of up to 0.2 s) until the node reports `level`
    with `text` in its message (and where(values) true, if given); returns that status, or
    fails with the last one seen."""
    start = client.diagnostics_count
    found = []

    def match(s):
        return s.level == level and text in s.message and (
            where is None or where({kv.key: kv.value for kv in s.values}))

    def reported():
        if feed is not None:
            feed()
        client.wait_for(lambda: client.diagnostics_count > start + len(found), 0.2)
        found[:] = _statuses_since(client, start)
        return any(match(s) for s in found)

    if client.wait_for(reported, timeout):
        return next(s for s in found if match(s))
    last = found[-1] if found else None
    pytest.fail(f"no {level!r} '{text}' within {timeout} s; last: "
                f"{last.level if last else None!r} {last.message if last else ''!r}")


def _set(client, name: str, value: float):
    result = set_parameters(client, "/diag/diag_node", {name: value})[0]
    assert result.successful, result.reason


@pytest.fixture(scope="module")
def diag_node():
    """The real node process (python -m, as sc3k-bench starts it) with short diagnostics
    periods so each level shows within seconds. The latency budget is off (0) except in the
    step that tests it with a budget no host can meet, so no step depends on the host's
    speed."""
    params = {"input_depth": 100, "diagnostics_period": 0.2, "diag_stale_input_sec": 1.5,
              "diag_window_sec": 2.0, "warn_throttle_sec": 60.0, "diag_latency_budget_ms": 0.0}
    with LiveNode(params, name="diag_node", namespace="/diag", client_name="diag_client") as node:
        yield node
        rc, out, err = node.close()
    assert "Traceback" not in err, err


def test_each_level_over_dds(diag_node, cloud):
    client = diag_node.client
    # 1. started, nothing sent yet: WARN, not "ok"
    _wait_level(client, b"\x01", "no input since start")
    frames = iter(range(10 ** 6))

    def good():
        client.publish(xyz_to_cloud(cloud, client.header(f"g{next(frames)}")))

    # 2. good input: OK
    _wait_level(client, b"\x00", "ok", feed=good)

    # 3. mostly malformed input: WARN naming the reason and the share
    bad = xyz_to_cloud(cloud[:100], client.header("bad"))
    bad.fields = [f for f in bad.fields if f.name != "z"]

    def mostly_bad():
        good()
        for _ in range(4):
            client.publish(bad)

    status = _wait_level(client, b"\x01", "of clouds rejected", feed=mostly_bad)
    assert "over the last 2 s (format:" in status.message
    _wait_level(client, b"\x00", "ok", feed=good)  # recovers

    # 4. a latency budget nothing can meet: WARN latency
    _set(client, "diag_latency_budget_ms", 0.001)
    status = _wait_level(client, b"\x01", "exceeds the 0.001 ms budget", feed=good)
    assert status.message.startswith("latency p95 ")
    _set(client, "diag_latency_budget_ms", 0.0)

    # 5. a confidence floor this cloud does not reach (its frame confidence is 0.74)
    _set(client, "diag_confidence_warn", 0.9)
    status = _wait_level(client, b"\x01", "median frame confidence", feed=good)
    assert "is below 0.9" in status.message
    assert float({kv.key: kv.value for kv in status.values}["last_confidence"]) < 0.9
    _set(client, "diag_confidence_warn", 0.5)
    _wait_level(client, b"\x00", "ok", feed=good)

    # 6. a burst faster than inference: the newest cloud wins, the rest are dropped
    def burst():
        for _ in range(30):
            good()

    _wait_level(client, b"\x01", "of clouds dropped", feed=burst)

    # 7. input stops: WARN stale (after input, so "no input for"; the value is rounded to 0.1)
    status = _wait_level(client, b"\x01", "no input for ")
    values = {kv.key: kv.value for kv in status.values}
    assert float(values["seconds_since_input"]) >= 1.5 and int(values["processed"]) > 0
    assert diag_node.process.alive()


@pytest.fixture(scope="module")
def overflowing_model(tmp_path_factory):
    """The bundled checkpoint with its keypoint head's final layer scaled by 1e38: still
    finite (|w| <= 0.31e38 < float32's 3.4e38, so load_model accepts it), but its logits
    overflow to +-inf, so the softmax over the points, and every keypoint, is NaN. (1e30
    is not enough: the logits stay finite and the softmax just becomes one-hot.)"""
    loaded = load_model(DEFAULT_MODEL)
    head = loaded.model.network.head[-1]
    with torch.no_grad():
        head.weight.mul_(1e38)
    assert torch.isfinite(head.weight).all()
    path = tmp_path_factory.mktemp("overflow") / "overflow.safetensors"
    save_model(path, loaded.model, Config.from_dict(loaded.meta["config"]), loaded.reference,
               loaded.meta)
    return path


def test_repeated_nonfinite_results_are_an_error_over_dds(overflowing_model, cloud):
    """Single object: each message is rejected as non-finite, and 3 in the window are ERROR.
    Many objects: the non-finite instances are skipped and counted, the message is still
    answered (empty: no instance was usable), and they feed the same ERROR rule."""
    params = {"model_path": str(overflowing_model), "input_depth": 100,
              "diagnostics_period": 0.2, "diag_window_sec": 3.0, "warn_throttle_sec": 60.0}
    with LiveNode(params, name="nan_node", namespace="/nan", client_name="nan_client") as node:
        c = node.client
        frames = iter(range(10 ** 6))
        status = _wait_level(c, b"\x02", "non-finite results over the last 3 s", feed=lambda:
                             c.publish(xyz_to_cloud(cloud, c.header(f"n{next(frames)}"))))
        values = {kv.key: kv.value for kv in status.values}
        assert int(values["rejected_nonfinite"]) >= NONFINITE_ERROR_COUNT
        assert int(values["processed"]) == 0 and int(values["errors"]) == 0
        assert not c.poses and not c.keypoints  # nothing non-finite was published
        # Many objects: two copies of the cloud, labels 1 and 2.
        assert set_parameters(c, "/nan/nan_node", {"instance_field": "label"})[0].successful
        points = np.concatenate([cloud, cloud + np.float32(3.0)])
        labels = np.repeat(np.array([1, 2], np.float32), len(cloud))
        answer = c.exchange(xyz_to_cloud(points, c.header("scene"), fields={"label": labels}),
                            need=("keypoints", "poses"), timeout=20.0)
        assert answer is not None, "the multi-object message was not answered"
        assert answer.messages["keypoints"].width == 0
        assert len(answer.messages["poses"].poses) == 0
        d = c.diagnostics_when(lambda d: d.get("last_frame_id") == "scene", 10.0)
        assert int(d["instances_nonfinite"]) == 2 and int(d["instances_processed"]) == 0
        assert "rejected_nonfinite" in d and int(d["errors"]) == 0
        # ERROR from skipped instances alone: a window without a rejected message.
        _wait_level(c, b"\x02", "non-finite results", timeout=20.0, feed=lambda: c.publish(
            xyz_to_cloud(points, c.header(f"s{next(frames)}"), fields={"label": labels})),
            where=lambda v: v["window_rejected"] == "0")
        rc, out, err = node.close()
    assert "Traceback" not in err, err
