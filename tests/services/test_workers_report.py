"""The counters behind ``GET /workers``: a worker's answered batches, RVE solves (their
Gauss points) and solves per second over the last ``RATE_WINDOW_S`` seconds."""

import numpy as np

from macro_server.distributed.dispatch import RATE_WINDOW_S, WorkerInfo, _points_of


def test_answered_batches_count_their_points_and_the_rate_forgets_old_ones():
    w = WorkerInfo("w0")
    seen = w.last_seen
    w.answered(8, now=100.0)
    w.answered(4, now=103.0)
    assert (w.served, w.solved) == (2, 12) and w.last_seen >= seen
    assert w.solves_per_s(now=104.0) == 12 / RATE_WINDOW_S
    assert w.solves_per_s(now=100.0 + RATE_WINDOW_S + 1) == 4 / RATE_WINDOW_S
    assert w.solves_per_s(now=200.0) == 0.0 and w.solved == 12  # the total stays
    assert len(w.recent) == 0  # the window is trimmed, not grown without bound


def test_the_points_of_a_reply():
    assert _points_of({"points": np.arange(5)}) == 5
    assert _points_of({"points": [1, 2]}) == 2
    assert _points_of({}) == 0 and _points_of({"points": None}) == 0
