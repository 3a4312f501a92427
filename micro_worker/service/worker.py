"""A stateless micro worker: restore RVE states from the store, relax them, reply with stress.

Protocol (:mod:`micro_worker.service.wire`, keys :mod:`micro_worker.service.keys`): the worker
declares a liveliness token ``<ns>/alive/worker/<id>`` and a queryable ``<ns>/worker/<id>/solve``.
A ``solve`` query names a job folder under the worker's store root, a committed step, Gauss
points and their F; the worker

1. restores each point's committed state of that step from ``<root>/<job>/rve``
   (:class:`micro_worker.service.store.RVEStore`; checksums verified; an in-memory cache keyed by
   file checksum and point, valid only while the file is the one the state came from, so a
   hit and a miss give the same state),
2. relaxes it (:func:`micro_worker.service.batch.evaluate_points`, the same function the in-process
   material calls: same numbers),
3. holds the trial states of the batch in memory under the request id (or, if the
   request says ``persist``, writes them to ``trial/<request>-<worker>.h5`` at once), and
4. replies ``solve_reply`` (P, σ, A, status flags, iterations, timings, the trial file or
   none).

A ``persist`` query (the server accepted a load step) writes the held trial states of
the named requests to trial files and names them, and the ones it no longer holds; the
worker then forgets the job's held states. Held states are a cache, not the record: the
server recomputes what a worker lost (evicted, killed) from the committed state — the
relaxation is deterministic — so the worker stays stateless in what matters. Most
iterations' trial states are never committed, and writing each would cost more than
the transport (docs/benchmarks.md).

A malformed or unknown-version message, a job folder outside the root or a corrupt store
file gets an ``error`` reply naming the field or file; the worker goes on serving.
Queries are taken from a queue by the main thread (the relaxation holds the GIL; zenoh's
callback thread only enqueues), one at a time.  ``stop`` (SIGTERM) lets the batch in hand
finish and answers the queued ones with an error ("worker leaving") so that the server
re-sends them at once, then withdraws the token and closes the session.
"""

from __future__ import annotations

import errno
import gc
import logging
import os
import queue
import socket
import threading
import time
from collections import OrderedDict
from pathlib import Path

from micro_worker.dem.relax.predictor import CONDENSATIONS
from micro_worker.service import wire
from micro_worker.service.batch import evaluate_points
from micro_worker.service.keys import Keys
from micro_worker.service.store import RVEStore, StoreError
from micro_worker.service.transport import ZenohSettings, open_session

log = logging.getLogger("fe2dem.worker")


def _alive(parent: int) -> bool:
    """The worker's parent is still ``parent`` (an orphan is re-parented to init or a
    subreaper, so its parent id changes even if the old id is reused)."""
    return os.getppid() == parent


def default_worker_id() -> str:
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:40]
    return f"{host}-{os.getpid()}"


def file_identity(path: Path):
    """(device, inode, size, mtime in ns) of ``path``; None if it is not there.

    A store file is never rewritten in place (atomic replace gives a new inode) and a commit
    hard-links the trial file a worker wrote (same inode, size and mtime), so an unchanged
    identity means unchanged bytes."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


class _StateCache:
    """LRU of restored states keyed by (file checksum, Gauss point), each with the identity
    (:func:`file_identity`) of the file it was read from or written to.

    A hit needs both: the store's entry names the same checksum, and its file is still the
    one the state came from.  So a cache hit is the state a read would return (same
    checksum, same file), and a file altered or replaced under an unchanged manifest is
    read again — whose checksum check then reports it — never served from memory.
    A file changed in place that keeps its identity (same size, mtime put back) is not
    read again: the copy served is the one verified on reading (or written here), so the
    numbers stay right, and every process that reads the file — a resume, another
    worker — reports it (re-hashing on every hit would cost a read of the file per batch
    and protect nothing the numbers depend on)."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.items: OrderedDict = OrderedDict()
        self.hits = self.misses = 0

    def get(self, key, identity):
        entry = self.items.get(key)
        if entry is not None and identity is not None and entry[1] == identity:
            self.items.move_to_end(key)
            self.hits += 1
            return entry[0]
        if entry is not None:  # the file changed: this copy can never be served again
            del self.items[key]
        self.misses += 1
        return None

    def put(self, key, value, identity):
        if self.capacity <= 0 or identity is None:
            return
        self.items[key] = (value, identity)
        self.items.move_to_end(key)
        while len(self.items) > self.capacity:
            self.items.popitem(last=False)


class _HeldTrials:
    """Trial states of answered requests, oldest dropped first beyond ``capacity`` states."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.batches: OrderedDict = OrderedDict()  # (job, request) -> (store, points, states)
        self.count = 0

    def put(self, job: str, request: str, store: RVEStore, points, states) -> bool:
        if len(states) > self.capacity:
            return False
        self.batches[(job, request)] = (store, points, states)
        self.count += len(states)
        while self.count > self.capacity:
            _, (_, _, dropped) = self.batches.popitem(last=False)
            self.count -= len(dropped)
        return True

    def pop(self, job: str, request: str):
        entry = self.batches.pop((job, request), None)
        if entry is not None:
            self.count -= len(entry[2])
        return entry

    def forget(self, job: str) -> None:
        for key in [k for k in self.batches if k[0] == job]:
            self.pop(*key)


class Worker:
    """The work of a worker without the transport (tested directly).

    root : the store root every job folder lies under; worker_id : this worker's name;
    cache_states : committed RVE states kept in memory (0: none);  hold_states : trial
    states held in memory until a ``persist`` (0: every batch is written at once).
    """

    def __init__(self, root, worker_id: str, cache_states: int = 4096, hold_states: int = 4096):
        self.root = Path(root).resolve()
        self.worker_id = worker_id
        self.cache = _StateCache(cache_states)
        self.held = _HeldTrials(hold_states)
        self._setups: dict = {}
        self.served = 0

    def _store(self, job: str) -> RVEStore:
        folder = (self.root / job / "rve").resolve()
        if self.root not in folder.parents:
            raise wire.WireError("job", f"{job!r} lies outside the store root")
        if not folder.is_dir():
            raise StoreError(
                f"{folder}: missing: no RVE store for job {job!r} under this worker's store "
                f"root {self.root} (is --store the folder the server's jobs are in?)"
            )
        return RVEStore(folder)

    def _setup(self, store: RVEStore):
        """The job's set-up, read (its checksum verified) when its content is new to this
        worker: the key is the checksum its seal records, not the file's identity — a job
        re-created in the same folder may get the old file's inode back, and its mtime
        on a coarse clock. (An unsealed set-up of the previous version: its identity.)"""
        key = (str(store.folder), store.setup_version())
        if key not in self._setups:
            self._setups = {key: store.read_setup()}  # one job at a time is the normal case
        return self._setups[key]

    def _restore(self, store: RVEStore, step: int, points) -> list:
        manifest = store.committed_manifest(step)
        folder = store.step_folder(step)
        identities: dict = {}  # file name -> identity, one stat per file of the batch
        states, missing = [None] * len(points), []
        for m, gp in enumerate(points):
            entry = manifest.get(int(gp))
            if entry is None:
                raise StoreError(f"{folder}: no state of Gauss point {gp}")
            if entry[0] not in identities:
                identities[entry[0]] = file_identity(folder / entry[0])
            states[m] = self.cache.get((entry[1], int(gp)), identities[entry[0]])
            if states[m] is None:
                missing.append(m)
        if missing:
            read = store.read_committed(step, [points[m] for m in missing], manifest=manifest)
            for m, state in zip(missing, read):
                states[m] = state
                name, sha = manifest[int(points[m])]
                # the identity taken before the read: a file replaced during it is not
                # cached under the new identity with the old bytes
                self.cache.put((sha, int(points[m])), state, identities[name])
        return states

    def handle(self, payload) -> tuple[bool, bytes]:
        """(ok, reply bytes) for one query payload; never raises for bad input."""
        request = None
        try:
            t0 = time.perf_counter()
            msg = wire.decode(payload)
            if msg["kind"] == "persist":
                return True, self._persist(msg)
            if msg["kind"] != "solve":
                raise wire.WireError(
                    "kind", f"a worker serves 'solve' and 'persist', not {msg['kind']!r}"
                )
            request = msg["request"]
            return True, self._solve(msg, t0)
        except (wire.WireError, StoreError, ValueError, OSError) as exc:
            log.warning("worker %s: request %s rejected: %s", self.worker_id, request, exc)
            return False, self.error(request, exc)
        except MemoryError:
            # what the failed request held is garbage now, but the caches may be what filled
            # the memory: drop them, so that the next request starts from an empty worker
            log.exception("worker %s: request %s ran out of memory", self.worker_id, request)
            self.release_memory()
            return False, self.error(
                request,
                RuntimeError("MemoryError: the worker ran out of memory; its caches were freed"),
                retry=True,
            )
        except Exception as exc:  # a bug: answer, and keep serving
            log.exception("worker %s: request %s failed", self.worker_id, request)
            return False, self.error(
                request, RuntimeError(f"{type(exc).__name__}: {exc}"), retry=False
            )

    def _solve(self, msg: dict, t0: float) -> bytes:
        request = msg["request"]
        store = self._store(msg["job"])
        params, frames, tangent = self._setup(store)
        points = msg["points"]
        if points.max() >= len(params):
            raise wire.WireError(
                "points", f"index {int(points.max())} outside the job's {len(params)} Gauss points"
            )
        hits, misses = self.cache.hits, self.cache.misses
        states = self._restore(store, msg["step"], points)
        t1 = time.perf_counter()
        batch = evaluate_points(
            states,
            msg["F"],
            [params[gp] for gp in points],
            [frames[gp] for gp in points] if frames is not None else None,
            msg["tangent"],
            tangent,
        )
        t2 = time.perf_counter()
        trial = sha = None
        if msg["persist"] or not self.held.put(
            msg["job"], request, store, points, batch.trial_states
        ):
            trial, sha = store.write_trial(request, self.worker_id, points, batch.trial_states)
        t3 = time.perf_counter()
        self.served += 1
        return wire.encode(
            "solve_reply",
            request=request,
            worker=self.worker_id,
            points=points,
            P=batch.P,
            sigma=batch.sigma,
            A=batch.A,
            status=batch.status,
            iterations=batch.iterations,
            contacts=batch.contacts,
            n_particles=batch.n_particles,
            fallbacks=batch.fallbacks,
            predicted=batch.predicted,
            path_springs=batch.path_springs,
            trial=trial,
            trial_sha256=sha,
            timing={
                "restore_s": t1 - t0,
                "relax_s": t2 - t1,
                "write_s": t3 - t2,
                "wall_s": t3 - t0,
            },
            cache_hits=self.cache.hits - hits,
            cache_misses=self.cache.misses - misses,
        )

    def _persist(self, msg: dict) -> bytes:
        """Write the held trial states of the named requests; forget the job's others.

        The states of all the named requests go into one file (named after the first
        request) when their points are distinct — the normal case, one batch per point of
        the accepted iteration: HDF5's fixed costs (file, datasets, rename) and the
        commit's checksum and fsync are then paid once per worker and commit, not once per
        batch.  Overlapping points (not sent by the server) get a file per request."""
        job = msg["job"]
        files, missing, entries = {}, [], []
        try:
            for request in msg["requests"]:
                entry = self.held.pop(job, request)
                if entry is None:
                    missing.append(request)
                else:
                    entries.append((request, *entry))
            points = [int(gp) for _, _, pts, _ in entries for gp in pts]
            if len(set(points)) == len(points) and len({e[1].folder for e in entries}) <= 1:
                groups = [entries] if entries else []
            else:
                groups = [[e] for e in entries]
            for group in groups:
                request, store = group[0][0], group[0][1]
                pts = [int(gp) for _, _, p, _ in group for gp in p]
                states = [s for _, _, _, st in group for s in st]
                name, sha = store.write_trial(request, self.worker_id, pts, states)
                # the commit hard-links this very file (same checksum, same identity): the
                # next step's first iteration, on this worker (the dispatcher's affinity),
                # then restores these states without a read
                identity = file_identity(store.folder / name)
                for gp, state in zip(pts, states):
                    self.cache.put((sha, gp), state, identity)
                for r, *_ in group:
                    files[r] = [name, sha]
        finally:
            self.held.forget(job)
        return wire.encode("persist_reply", worker=self.worker_id, files=files, missing=missing)

    def release_memory(self) -> None:
        """Drop every cache (restored states, held trial states, set-ups, condensations);
        held trial states are then reported ``missing`` by the next ``persist`` and recomputed."""
        self.cache.items.clear()
        self.held.batches.clear()
        self.held.count = 0
        self._setups = {}
        CONDENSATIONS.clear()
        gc.collect()

    def error(self, request, exc, retry: bool | None = None) -> bytes:
        """An ``error`` message; ``retry``: another worker may succeed.  Default: a store
        file not there (yet: a shared filesystem may show it later to another worker) or a
        transient operating-system error is retried; a bad request, a checksum or format
        error, a missing set-up file, a full disk or a permission error fails anywhere."""
        kind = "store" if isinstance(exc, (StoreError, OSError)) else "request"
        if retry is None:
            if isinstance(exc, StoreError):
                retry = exc.retry
            elif isinstance(exc, OSError):
                retry = exc.errno not in (
                    errno.ENOSPC,
                    errno.EACCES,
                    errno.EPERM,
                    errno.ENOENT,
                    errno.EROFS,
                    errno.EDQUOT,
                )
            else:
                retry = False
        return wire.encode(
            "error",
            request=request,
            worker=self.worker_id,
            error=f"{kind}: {exc}",
            field=getattr(exc, "field", None),
            retry=bool(retry),
        )


def serve(
    settings: ZenohSettings,
    root,
    keys: Keys | None = None,
    worker_id: str | None = None,
    stop: threading.Event | None = None,
    cache_states: int = 4096,
    on_ready=None,
    heartbeat=None,
    parent_pid: int | None = None,
    hold_states: int = 4096,
) -> int:
    """Serve ``solve`` and ``persist`` queries until ``stop`` is set; returns the number of
    batches served.

    heartbeat : a file touched by the loop between batches (a health check's evidence that
    the loop is not hung);  parent_pid : leave when that process is gone (a worker started
    by ``fe2dem run`` must not outlive it);  hold_states : trial states held in memory."""
    keys = keys if keys is not None else Keys()
    worker = Worker(root, worker_id or default_worker_id(), cache_states, hold_states)
    stop = stop or threading.Event()
    inbox: queue.Queue = queue.Queue()
    with open_session(settings) as session:
        queryable = session.declare_queryable(keys.worker_solve(worker.worker_id), inbox.put)
        token = session.liveliness().declare_token(keys.worker_alive(worker.worker_id))
        log.info("worker %s serving %s under %s", worker.worker_id, keys.ns, worker.root)
        if on_ready is not None:
            on_ready(worker.worker_id)
        try:
            while not stop.is_set():
                if heartbeat is not None:
                    Path(heartbeat).touch()
                if parent_pid is not None and not _alive(parent_pid):
                    log.warning(
                        "worker %s: parent %d is gone; leaving", worker.worker_id, parent_pid
                    )
                    break
                try:
                    query = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                with query:
                    ok, reply = worker.handle(query.payload)
                    try:
                        if ok:
                            query.reply(query.key_expr, reply)
                        else:
                            query.reply_err(reply)
                    except Exception:  # the querier is gone (timed out): it re-sends
                        log.exception("worker %s: could not reply", worker.worker_id)
        finally:
            token.undeclare()
            queryable.undeclare()
            while True:  # queued but not started: tell the server at once
                try:
                    query = inbox.get_nowait()
                except queue.Empty:
                    break
                with query:
                    query.reply_err(
                        worker.error(None, wire.WireError("worker", "worker leaving"), retry=True)
                    )
    return worker.served
