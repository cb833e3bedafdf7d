"""keypoint_node's health: a sliding window of what happened to each cloud, and the pure
decision of the diagnostics level and message from it (no ROS here; the node publishes).

Levels (the worst one wins; the message lists every condition found, worst first):
  ERROR  internal errors in the window, or NONFINITE_ERROR_COUNT or more non-finite results
         (single-object messages rejected as non-finite plus instances skipped as such);
  WARN   no input for diag_stale_input_sec (also when no cloud ever arrived), the rejected or
         dropped share of the window's clouds above its ratio, p95 latency above the budget,
         the median frame confidence of the window's estimates below diag_confidence_warn;
  OK     "ok".
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import threading
import time
from typing import NamedTuple

import numpy as np


OK, WARN, ERROR = 0, 1, 2
# "Repeated" non-finite results: one can be a freak cloud, three in a window are a fault.
NONFINITE_ERROR_COUNT = 3
_MAX_EVENTS = 200_000  # bounds memory whatever the input rate and window


@dataclass(frozen=True)
class Thresholds:
    stale_input_sec: float = 5.0  # 0 = off
    window_sec: float = 10.0
    reject_warn_ratio: float = 0.5  # 1 = off
    drop_warn_ratio: float = 0.5  # 1 = off
    latency_budget_ms: float = 250.0  # 0 = off
    confidence_warn: float = 0.5  # 0 = off

    @classmethod
    def from_parameters(cls, p: dict) -> "Thresholds":
        return cls(p["diag_stale_input_sec"], p["diag_window_sec"], p["diag_reject_warn_ratio"],
                   p["diag_drop_warn_ratio"], p["diag_latency_budget_ms"],
                   p["diag_confidence_warn"])


class Summary(NamedTuple):
    """What happened in the last window_sec seconds."""

    window_sec: float
    received: int
    rejected: dict  # reason -> count (format, input, label, nonfinite, internal_error, ...)
    dropped: int
    latency_p95_ms: float | None  # None: nothing processed in the window
    since_input_sec: float  # seconds since the last cloud (since start if none arrived)
    ever_received: bool
    last_error: str  # the newest internal error's text, "" if none in the window
    # Median frame confidence of the objects estimated in the window (None: none estimated).
    # The median, not the minimum: one ambiguous view is normal, a run of them is a condition.
    confidence_median: float | None = None
    # Non-finite results: single-object messages rejected for it plus instances of
    # multi-object messages skipped for it (their message is still published).
    nonfinite: int = 0
    # Internal errors after a message's poses were out (it stays processed, not rejected)
    late_errors: int = 0


def _pct(part: int, whole: int) -> str:
    return f"{100.0 * part / whole:.0f}%"


def assess(s: Summary, t: Thresholds) -> tuple[int, str]:
    """(level, message) for a window summary; pure, so every branch is unit-tested."""
    found = []  # (level, text)
    errors = s.rejected.get("internal_error", 0) + s.late_errors
    if errors:
        found.append((ERROR, f"{errors} internal error{'s' * (errors > 1)} over the last "
                             f"{s.window_sec:g} s (last: {s.last_error})"))
    if s.nonfinite >= NONFINITE_ERROR_COUNT:
        found.append((ERROR, f"{s.nonfinite} non-finite results over the last "
                             f"{s.window_sec:g} s"))
    if t.stale_input_sec > 0 and s.since_input_sec > t.stale_input_sec:
        found.append((WARN, f"no input for {s.since_input_sec:.1f} s" if s.ever_received
                      else f"no input since start ({s.since_input_sec:.1f} s)"))
    n_rejected = sum(s.rejected.values())
    if s.received and n_rejected / s.received > t.reject_warn_ratio:
        reasons = ", ".join(f"{k}: {v}" for k, v in sorted(s.rejected.items(),
                                                           key=lambda kv: -kv[1]))
        found.append((WARN, f"{_pct(n_rejected, s.received)} of clouds rejected over the last "
                            f"{s.window_sec:g} s ({reasons})"))
    if s.received and s.dropped / s.received > t.drop_warn_ratio:
        found.append((WARN, f"{_pct(s.dropped, s.received)} of clouds dropped over the last "
                            f"{s.window_sec:g} s (inference slower than the input)"))
    if (t.latency_budget_ms > 0 and s.latency_p95_ms is not None
            and s.latency_p95_ms > t.latency_budget_ms):
        found.append((WARN, f"latency p95 {s.latency_p95_ms:.1f} ms over the last "
                            f"{s.window_sec:g} s exceeds the {t.latency_budget_ms:g} ms budget"))
    if (t.confidence_warn > 0 and s.confidence_median is not None
            and s.confidence_median < t.confidence_warn):
        found.append((WARN, f"median frame confidence {s.confidence_median:.2f} over the last "
                            f"{s.window_sec:g} s is below {t.confidence_warn:g} (the object's "
                            "front/back is ambiguous from these views)"))
    if not found:
        return OK, "ok"
    found.sort(key=lambda lt: -lt[0])  # stable: same-level conditions keep the order above
    return found[0][0], "; ".join(text for _, text in found)


class HealthWindow:
    """Thread-safe record of per-cloud outcomes with their times (monotonic seconds)."""

    def __init__(self, clock=time.monotonic):
        self._clock = clock
        self._lock = threading.Lock()
        self._events: deque = deque(maxlen=_MAX_EVENTS)  # (time, kind, detail)
        self._started = clock()
        self._last_input: float | None = None

    def received(self) -> None:
        now = self._clock()
        with self._lock:
            self._last_input = now
            self._events.append((now, "received", None))

    def rejected(self, reason: str, detail: str = "") -> None:
        with self._lock:
            self._events.append((self._clock(), "rejected", (reason, detail)))

    def dropped(self) -> None:
        with self._lock:
            self._events.append((self._clock(), "dropped", None))

    def nonfinite(self, count: int = 1) -> None:
        """Objects of a published multi-object message skipped for a non-finite result (a
        rejected single-object message is recorded by rejected("nonfinite") instead)."""
        with self._lock:
            self._events.append((self._clock(), "nonfinite", int(count)))

    def error(self, detail: str) -> None:
        """An internal error after a message's poses were published (the message is not
        rejected: it counts as processed)."""
        with self._lock:
            self._events.append((self._clock(), "error", detail))

    def processed(self, latency_ms: float, confidences=()) -> None:
        """One message published; confidences: the frame confidence of each of its objects."""
        with self._lock:
            self._events.append((self._clock(), "processed",
                                 (float(latency_ms), tuple(float(c) for c in confidences))))

    def summary(self, window_sec: float) -> Summary:
        """The last window_sec seconds; older events are forgotten."""
        now = self._clock()
        with self._lock:
            while self._events and self._events[0][0] < now - window_sec:
                self._events.popleft()
            events = list(self._events)
            last_input = self._last_input
        received, dropped, rejected, latencies, last_error = 0, 0, {}, [], ""
        confidences: list = []
        nonfinite = late_errors = 0
        for _, kind, detail in events:
            if kind == "received":
                received += 1
            elif kind == "error":
                late_errors += 1
                last_error = detail
            elif kind == "dropped":
                dropped += 1
            elif kind == "nonfinite":
                nonfinite += detail
            elif kind == "processed":
                latencies.append(detail[0])
                confidences.extend(detail[1])
            else:
                reason, text = detail
                rejected[reason] = rejected.get(reason, 0) + 1
                if reason == "internal_error":
                    last_error = text
        p95 = float(np.percentile(latencies, 95)) if latencies else None
        since = now - (last_input if last_input is not None else self._started)
        median = float(np.median(confidences)) if confidences else None
        nonfinite += rejected.get("nonfinite", 0)
        return Summary(window_sec, received, rejected, dropped, p95, since,
                       last_input is not None, last_error, median, nonfinite, late_errors)
