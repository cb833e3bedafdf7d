"""A worker thread that always takes the newest job: when handling is slower than the input,
older jobs waiting are replaced (dropped, and the caller counts them), never queued."""
from __future__ import annotations

import threading
from typing import Callable


class LatestWorker:
    """handle(job) runs on one thread, one job at a time; on_error(exc) for any exception it
    raises while the worker runs (never lets a job end the thread)."""

    def __init__(self, handle: Callable, on_error: Callable, name: str = "worker"):
        self._handle, self._on_error = handle, on_error
        self._pending = None
        self._running = True
        self._wake = threading.Condition()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, job) -> bool:
        """Make job the next one; -> True when it replaced a job that had not started."""
        with self._wake:
            replaced = self._pending is not None
            self._pending = job
            self._wake.notify()
        return replaced

    def waiting(self) -> bool:
        """Whether a newer job waits (a hint for long steps that may stop early)."""
        with self._wake:
            return self._pending is not None

    def stop(self, timeout: float = 5.0) -> None:
        with self._wake:
            self._running = False
            self._wake.notify_all()
        self._thread.join(timeout)

    def _loop(self) -> None:
        while True:
            with self._wake:
                while self._pending is None and self._running:
                    self._wake.wait(0.5)
                if not self._running:
                    return
                job, self._pending = self._pending, None
            try:
                self._handle(job)
            except Exception as exc:  # never let one job kill the worker
                if not self._running:
                    return  # shutting down: nothing to report to
                self._on_error(exc)
