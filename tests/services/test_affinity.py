"""Dispatcher affinity (a batch goes back to the worker that served it last) and the worker's
state cache it pays off through: the cache serves a state only while its store entry is
unchanged, so the results never depend on which worker answers."""

import json
import os
import shutil
import uuid

import numpy as np
from test_services import _FakeSession, solve_builders

from macro_server.distributed.dispatch import Dispatcher, DispatchSettings
from micro_worker.dem.relax import relax
from micro_worker.service import wire
from micro_worker.service.batch import TangentSettings, evaluate_points
from micro_worker.service.keys import Keys
from micro_worker.service.store import RVEStore
from micro_worker.service.worker import Worker

from helpers import shear


# ------------------------------------------------------------------ placement, no transport
def _served_by(replies):
    return [r["worker"] for r in replies]


def test_a_batch_goes_back_to_the_worker_that_served_it():
    """Two equal workers, 8 keyed batches, one at a time per worker: the first call places
    them by the pull rule, every later call sends each batch to the same worker."""
    keys = Keys("fake")
    disp = Dispatcher(
        _FakeSession(keys, {"a": 0.02, "b": 0.02}), keys, DispatchSettings(max_in_flight=1)
    )
    affinity = [("j", g) for g in range(8)]
    try:
        first = _served_by(disp.run(solve_builders(8), affinity=affinity))
        assert disp.last_stats.unplaced == 8 and set(first) == {"a", "b"}
        for _ in range(3):
            again = _served_by(disp.run(solve_builders(8), affinity=affinity))
            assert again == first
            assert disp.last_stats.preferred == 8 and disp.last_stats.sends == 8
        assert disp.preferred_worker(("j", 0)) == first[0]
        # without keys (or with affinity off) nothing is preferred
        disp.run(solve_builders(8))
        assert disp.last_stats.unplaced == 8
    finally:
        disp.close()
    off = Dispatcher(
        _FakeSession(keys, {"a": 0.001}), keys, DispatchSettings(max_in_flight=1, affinity=False)
    )
    try:
        off.run(solve_builders(2), affinity=[1, 2])
        off.run(solve_builders(2), affinity=[1, 2])
        assert off.last_stats.unplaced == 2 and off.preferred_worker(1) is None
    finally:
        off.close()


def test_a_batch_falls_back_when_its_worker_is_gone_or_busy_while_another_idles():
    """Gone: b's token withdrawn, its batches go to a (counted 'gone'). Busy: b now takes
    0.3 s a batch, a 0.01 s; a, idle, takes b's queued batches (counted 'busy') instead of
    waiting, and those batches then prefer a.  Every batch comes back once, in order."""
    keys = Keys("fake")
    session = _FakeSession(keys, {"a": 0.02, "b": 0.02})
    disp = Dispatcher(session, keys, DispatchSettings(max_in_flight=1))
    affinity = [("j", g) for g in range(8)]
    try:
        first = _served_by(disp.run(solve_builders(8), affinity=affinity))
        on_b = [g for g, w in enumerate(first) if w == "b"]
        assert on_b
        disp.workers["b"].alive = False  # (what its liveliness DELETE sets)
        replies = disp.run(solve_builders(8), affinity=affinity)
        assert [int(r["points"][0]) for r in replies] == list(range(8))
        assert set(_served_by(replies)) == {"a"}
        assert disp.last_stats.gone == len(on_b)
        assert disp.last_stats.preferred == 8 - len(on_b)
        # b back, and all 8 batches now preferred by a; make them b's again
        disp.workers["b"].alive = True
        for g in range(8):
            disp._remember(("j", g), "b")
        session.delays.update(a=0.01, b=0.3)
        replies = disp.run(solve_builders(8), affinity=affinity)
        assert [int(r["points"][0]) for r in replies] == list(range(8))
        served = _served_by(replies)
        assert disp.last_stats.busy >= 3 and served.count("a") == disp.last_stats.busy
        # a took them from the end of b's queue, and they are a's now
        assert served[-1] == "a" and served[0] == "b"
        assert all(disp.preferred_worker(("j", g)) == w for g, w in enumerate(served))
    finally:
        disp.close()


def test_a_failed_send_drops_the_preference():
    """A batch whose send failed on its preferred worker is re-sent to the other one even
    though the failed worker stays usable (quarantine 0)."""
    keys = Keys("fake")
    disp = Dispatcher(
        _FakeSession(keys, {"liar": 0.001, "honest": 0.001}, liars={"liar"}),
        keys,
        DispatchSettings(max_in_flight=1, quarantine_s=0.0, max_attempts=3),
    )
    try:
        for g in range(4):
            disp._remember(("j", g), "liar")
        replies = disp.run(
            solve_builders(4),
            expect=[(np.array([g], np.int64), False) for g in range(4)],
            affinity=[("j", g) for g in range(4)],
        )
        assert set(_served_by(replies)) == {"honest"}
        assert disp.workers["liar"].failures <= 4  # each batch failed there at most once
        assert disp.last_stats.gone >= 1
    finally:
        disp.close()


# ------------------------------------------------------------------ the worker's cache
def _request(step=0, points=(0, 1), F=None):
    points = np.array(points, np.int64)
    F = np.stack([shear(0.002)] * len(points)) if F is None else F
    return wire.encode(
        "solve",
        job="j",
        request=uuid.uuid4().hex,
        step=step,
        points=points,
        F=F,
        tangent=False,
        persist=False,
    )


def test_the_cache_never_serves_a_state_whose_store_entry_changed(tmp_path, packing64, frictional):
    """A cached state is served only while the manifest names the same checksum and the
    file is the one it came from: a file altered in place is read again (and its checksum
    mismatch reported), a file replaced by the same bytes is read again (same answer), a
    new version in the manifest is read (its answer), and a committed copy that is not the
    worker's own file (no hard link) is read too."""
    store = RVEStore(tmp_path / "j" / "rve")
    store.create([frictional] * 2, None, TangentSettings(), [packing64] * 2)
    worker = Worker(tmp_path, "w0")
    first = wire.decode(worker.handle(_request())[1])
    assert first["cache_misses"] == 2
    hot = wire.decode(worker.handle(_request())[1])
    assert hot["cache_hits"] == 2
    np.testing.assert_array_equal(hot["P"], first["P"])

    name, sha = store.manifest(0)[0]
    path = store.step_folder(0) / name
    original = path.read_bytes()
    # altered in place (the same inode, the manifest unchanged): never served from memory
    with open(path, "r+b") as f:
        f.seek(len(original) // 2)
        f.write(bytes(b ^ 0xFF for b in original[len(original) // 2 : len(original) // 2 + 64]))
    ok, raw = worker.handle(_request())
    assert not ok and "checksum mismatch" in wire.decode(raw)["error"]
    # the same bytes again under a new inode (an atomic replace): read again, same answer
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(original)
    os.replace(tmp, path)
    ok, raw = worker.handle(_request())
    again = wire.decode(raw)
    assert ok and again["cache_misses"] == 2
    np.testing.assert_array_equal(again["P"], first["P"])
    assert wire.decode(worker.handle(_request())[1])["cache_hits"] == 2

    # a new version: another state in another file, the manifest pointing at it
    other = relax(packing64, shear(0.01), frictional).state
    new_sha = store._write_states(store.step_folder(0) / "v2.h5", [0, 1], [other, other])
    manifest = {"step": 0, "points": {"0": ["v2.h5", new_sha], "1": ["v2.h5", new_sha]}}
    (store.step_folder(0) / "manifest.json").write_text(json.dumps(manifest))
    ok, raw = worker.handle(_request())
    newer = wire.decode(raw)
    assert ok and newer["cache_misses"] == 2
    params, _, tangent = store.read_setup()
    direct = evaluate_points(
        [other] * 2, np.stack([shear(0.002)] * 2), params, None, False, tangent
    )
    np.testing.assert_array_equal(newer["P"], direct.P)
    assert not np.array_equal(newer["P"], first["P"])

    # persist + commit: the hard-linked file is the worker's own (a hit); a copy is not
    reply = wire.decode(worker.handle(_request())[1])
    persisted = wire.decode(
        worker.handle(wire.encode("persist", job="j", requests=[reply["request"]]))[1]
    )
    trial = tuple(persisted["files"][reply["request"]])
    store.commit(1, {0: trial, 1: trial})
    linked = wire.decode(worker.handle(_request(step=1))[1])
    assert linked["cache_misses"] == 0
    committed = store.step_folder(1) / store.manifest(1)[0][0]
    copy = committed.with_suffix(".copy")
    shutil.copy2(committed, copy)
    os.replace(copy, committed)  # (a filesystem without hard links copies)
    copied = wire.decode(worker.handle(_request(step=1))[1])
    assert copied["cache_misses"] == 2
    np.testing.assert_array_equal(copied["P"], linked["P"])


def test_a_persist_of_several_batches_writes_one_file(tmp_path, packing64, frictional):
    """The held states of two batches (points 1 and 0) persisted together land in one trial
    file holding both, bitwise the direct evaluation's; once committed, the next step's
    solve on this worker reads nothing."""
    store = RVEStore(tmp_path / "j" / "rve")
    store.create([frictional] * 2, None, TangentSettings(), [packing64] * 2)
    worker = Worker(tmp_path, "w0")
    F = np.stack([shear(0.002), shear(0.003)])
    replies = [wire.decode(worker.handle(_request(points=(g,), F=F[g : g + 1]))[1]) for g in (1, 0)]
    requests = [r["request"] for r in replies]
    ok, raw = worker.handle(wire.encode("persist", job="j", requests=requests))
    files = wire.decode(raw)["files"]
    assert ok and files[requests[0]] == files[requests[1]]
    assert len(list(store.trial_folder.glob("*.h5"))) == 1
    name, sha = files[requests[0]]
    params, _, tangent = store.read_setup()
    direct = evaluate_points([packing64] * 2, F, params, None, False, tangent)
    for g, got in enumerate(store.read_trial(name, sha, [0, 1])):
        assert got.equals(direct.trial_states[g])
    store.commit(1, {0: (name, sha), 1: (name, sha)})
    hot = wire.decode(worker.handle(_request(step=1))[1])
    assert hot["cache_misses"] == 0 and hot["cache_hits"] == 2
