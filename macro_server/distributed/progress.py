"""Progress of a running job, published on zenoh (``<ns>/job/<job>/progress``, wire "progress").

Fields: phase, load λ, step, iteration, residual, points_done, points_total, workers_alive,
workers_quarantined (the live workers the dispatcher has put aside), elapsed_s and eta_s
(from the rate of λ since the first step: (1 − λ) · elapsed / λ; None before the first
step).  At most ``max_rate`` messages per second, except that a change of
phase or step is always sent.
"""

from __future__ import annotations

import dataclasses
import math
import time

from micro_worker.service import wire
from micro_worker.service.keys import Keys


def eta_seconds(load: float, elapsed: float, load_start: float = 0.0) -> float | None:
    """Remaining wall time if λ keeps its average rate since ``load_start``."""
    done = load - load_start
    if done <= 0.0 or not math.isfinite(done):
        return None
    return max(0.0, (1.0 - load) * elapsed / done)


class ProgressPublisher:
    """``publisher(progress)`` publishes a :class:`macro_server.job.Progress` snapshot."""

    def __init__(
        self, session, keys: Keys, job: str, dispatcher=None, max_rate: float = 5.0, extra=None
    ):
        self.publisher = session.declare_publisher(keys.job_progress(wire.job_name(job)))
        self.job = job
        self.dispatcher = dispatcher
        self.min_interval = 1.0 / max_rate
        self.extra = extra or {}
        self.t0 = time.monotonic()
        self.load_start = None
        self._last = (None, None, -math.inf)  # phase, step, time

    def snapshot(self, progress) -> dict:
        data = dataclasses.asdict(progress)
        elapsed = time.monotonic() - self.t0
        if self.load_start is None and data.get("phase") == "solving":
            self.load_start, self.t_solve = data["load"], time.monotonic()
        eta = None
        if self.load_start is not None:
            eta = eta_seconds(data["load"], time.monotonic() - self.t_solve, self.load_start)
        residual = data.get("residual")
        data.update(
            elapsed_s=elapsed,
            eta_s=eta,
            residual=None if residual is None or not math.isfinite(residual) else residual,
            workers_alive=len(self.dispatcher.alive()) if self.dispatcher else None,
            workers_quarantined=sorted(self.dispatcher.quarantined()) if self.dispatcher else [],
            **self.extra,
        )
        return data

    def __call__(self, progress) -> None:
        now = time.monotonic()
        phase, step, last = self._last
        if progress.phase == phase and progress.step == step and now - last < self.min_interval:
            return
        self._last = (progress.phase, progress.step, now)
        self.publisher.put(wire.encode("progress", job=self.job, **self.snapshot(progress)))

    def close(self):
        self.publisher.undeclare()
