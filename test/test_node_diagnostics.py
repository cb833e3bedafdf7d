"""keypoint_node's /diagnostics levels: the decision as a pure function (every branch, ERROR
included) and each reachable level over real DDS from a real node process.

ERROR is driven by internal errors and repeated non-finite results. Neither can be caused
from outside without a fault injected into the node: every input is validated on arrival
(test_fuzz, test_node), and the estimator rejects degenerate clouds before inference
(a 3e38-coordinate cloud, denormals, coincident and collinear clouds were tried). So the
ERROR branches are tested on assess() directly, and the wiring assess() -> /diagnostics is
proven over DDS by the OK and WARN levels, which take the same path.
"""
import subprocess
import sys
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters

from conftest import KEYPOINTNET, ROOT
from msg_tools.builders import xyz_to_cloud
from ros_helpers import Client
from sc3k_core.data import read_cloud_file
from sc3k_ros.node_diagnostics import (ERROR, NONFINITE_ERROR_COUNT, OK, WARN, HealthWindow,
                                       Summary, Thresholds, assess)

T = Thresholds(stale_input_sec=5.0, window_sec=10.0, reject_warn_ratio=0.5,
               drop_warn_ratio=0.5, latency_budget_ms=100.0)


def _summary(**changes) -> Summary:
    base = dict(window_sec=10.0, received=30, rejected={}, dropped=0, latency_p95_ms=20.0,
                since_input_sec=0.1, ever_received=True, last_error="")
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
    assert assess(_summary(rejected={"nonfinite": NONFINITE_ERROR_COUNT - 1}), T)[0] == OK
    assert assess(_summary(rejected={"nonfinite": NONFINITE_ERROR_COUNT}), T) == (
        ERROR, f"{NONFINITE_ERROR_COUNT} non-finite results over the last 10 s")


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


# --- over DDS ------------------------------------------------------------------------------
class Statuses:
    """The node's own DiagnosticStatus entries (level + message), newest last."""

    def __init__(self, client, node_name: str):
        self.items: list = []
        self.node_name = node_name
        client.node.create_subscription(DiagnosticArray, "/diagnostics", self._on, 50)

    def _on(self, msg):
        self.items += [s for s in msg.status if s.name.startswith(self.node_name + ":")]

    def latest(self):
        return self.items[-1] if self.items else None


@pytest.fixture(scope="module")
def cloud():
    path = sorted((KEYPOINTNET / "pcds" / "02808440").glob("*.pcd"))[0]
    return read_cloud_file(path)


@pytest.fixture(scope="module")
def diag_node():
    """The real node process (python -m, as sc3k-bench starts it) with short diagnostics
    periods so each level shows within seconds."""
    params = {"input_reliability": "reliable", "input_depth": 100, "diagnostics_period": 0.2,
              "diag_stale_input_sec": 1.5, "diag_window_sec": 2.0, "warn_throttle_sec": 60.0}
    args = [sys.executable, "-m", "sc3k_ros.keypoint_node", "--ros-args",
            "-r", "__node:=diag_node", "-r", "__ns:=/diag"]
    for k, v in params.items():
        args += ["-p", f"{k}:={v}"]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    client = Client("diag_client", reliable_input=True, node_name="diag_node",
                    namespace="/diag")
    statuses = Statuses(client, "diag_node")
    yield proc, client, statuses
    client.close()
    proc.terminate()
    _, err = proc.communicate(timeout=15)
    assert "Traceback" not in err


def _wait_level(client, statuses, level: bytes, text: str, timeout: float = 20.0, feed=None):
    """Spin (calling feed() every 0.2 s) until the node reports `level` with `text` in its
    message; returns that status, or fails with the last one seen."""
    end = time.monotonic() + timeout
    start = len(statuses.items)
    while time.monotonic() < end:
        if feed is not None:
            feed()
        client.spin(0.2)
        for status in statuses.items[start:]:
            if status.level == level and text in status.message:
                return status
    last = statuses.latest()
    pytest.fail(f"no {level!r} '{text}' within {timeout} s; last: "
                f"{last.level if last else None!r} {last.message if last else ''!r}")


def _set(client, name: str, value: float):
    srv = client.node.create_client(SetParameters, "/diag/diag_node/set_parameters")
    assert srv.wait_for_service(timeout_sec=10)
    future = srv.call_async(SetParameters.Request(parameters=[Parameter(
        name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                        double_value=value))]))
    end = time.monotonic() + 10
    while not future.done() and time.monotonic() < end:
        client.spin(0.05)
    assert future.result().results[0].successful


def test_each_level_over_dds(diag_node, cloud):
    proc, client, statuses = diag_node
    client.wait_for_subscriber()
    # 1. started, nothing sent yet: WARN, not "ok"
    _wait_level(client, statuses, b"\x01", "no input since start")
    frames = iter(range(10 ** 6))

    def good():
        client.pub.publish(xyz_to_cloud(cloud, client.header(f"g{next(frames)}")))

    # 2. good input: OK
    _wait_level(client, statuses, b"\x00", "ok", feed=good)

    # 3. mostly malformed input: WARN naming the reason and the share
    bad = xyz_to_cloud(cloud[:100], client.header("bad"))
    bad.fields = [f for f in bad.fields if f.name != "z"]

    def mostly_bad():
        good()
        for _ in range(4):
            client.pub.publish(bad)

    status = _wait_level(client, statuses, b"\x01", "of clouds rejected", feed=mostly_bad)
    assert "over the last 2 s (format:" in status.message
    _wait_level(client, statuses, b"\x00", "ok", feed=good)  # recovers

    # 4. a latency budget nothing can meet: WARN latency
    _set(client, "diag_latency_budget_ms", 0.001)
    status = _wait_level(client, statuses, b"\x01", "exceeds the 0.001 ms budget", feed=good)
    assert status.message.startswith("latency p95 ")
    _set(client, "diag_latency_budget_ms", 250.0)

    # 5. a confidence floor this cloud does not reach (its frame confidence is 0.74)
    _set(client, "diag_confidence_warn", 0.9)
    status = _wait_level(client, statuses, b"\x01", "median frame confidence", feed=good)
    assert "is below 0.9" in status.message
    assert float({kv.key: kv.value for kv in status.values}["last_confidence"]) < 0.9
    _set(client, "diag_confidence_warn", 0.5)
    _wait_level(client, statuses, b"\x00", "ok", feed=good)

    # 6. a burst faster than inference: the newest cloud wins, the rest are dropped
    def burst():
        for _ in range(30):
            good()

    _wait_level(client, statuses, b"\x01", "of clouds dropped", feed=burst)

    # 7. input stops: WARN stale (after input, so "no input for"; the value is rounded to 0.1)
    status = _wait_level(client, statuses, b"\x01", "no input for ")
    values = {kv.key: kv.value for kv in status.values}
    assert float(values["seconds_since_input"]) >= 1.5 and int(values["processed"]) > 0
    assert proc.poll() is None
