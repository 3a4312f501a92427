"""A worker that runs out of memory answers, frees its caches and keeps serving.

Reproduced on main 89e4b14 (issue 13, item 6): after F = 3000·I raised MemoryError in a worker,
2.9 GB stayed resident and the next request failed too. F that large is now refused by the wire
(tests/micro/test_bounded_input.py); a MemoryError from any other cause is what this tests.
"""

import uuid

import numpy as np

import micro_worker.service.worker as worker_module
from micro_worker.service import wire
from micro_worker.service.batch import TangentSettings
from micro_worker.service.store import RVEStore
from micro_worker.service.worker import Worker

from helpers import shear


def test_a_memory_error_frees_the_caches_and_the_next_request_is_served(
    tmp_path, packing64, frictional, monkeypatch
):
    RVEStore(tmp_path / "jobs" / "m1" / "rve").create(
        [frictional, frictional], None, TangentSettings(), [packing64, packing64]
    )
    worker = Worker(tmp_path, "w0")

    def request():
        return wire.encode(
            "solve", job="jobs/m1", request=uuid.uuid4().hex, step=0,
            points=np.array([0, 1], np.int64), F=np.stack([shear(0.002), shear(0.001)]),
            tangent=False, persist=False,
        )  # fmt: skip

    ok, raw = worker.handle(request())
    first = wire.decode(raw)
    assert ok and len(worker.cache.items) == 2 and worker.held.count == 2
    real = worker_module.evaluate_points

    def exhausted(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(worker_module, "evaluate_points", exhausted)
    ok, raw = worker.handle(request())
    error = wire.decode(raw)
    assert not ok and error["kind"] == "error" and error["retry"] is True
    assert "ran out of memory" in error["error"]
    # everything the worker held is dropped: states are read again, held trials are gone
    assert len(worker.cache.items) == 0 and worker.held.count == 0 and not worker.held.batches
    monkeypatch.setattr(worker_module, "evaluate_points", real)
    ok, raw = worker.handle(request())
    again = wire.decode(raw)
    assert ok and again["cache_misses"] == 2
    np.testing.assert_array_equal(again["P"], first["P"])
    # a persist of the request held before the failure reports it missing (recomputed)
    ok, raw = worker.handle(wire.encode("persist", job="jobs/m1", requests=[first["request"]]))
    assert ok and wire.decode(raw)["missing"] == [first["request"]]
