"""Scheduling batches of Gauss points over the micro workers found through zenoh liveliness.

zenoh does not balance load over several queryables on one key, so the server schedules:

* **discovery** — a liveliness subscriber (with history) on ``<ns>/alive/worker/*`` keeps
  the set of live workers; a worker started mid-job joins at its next free slot;
* **dispatch** — each batch goes to one worker's key ``<ns>/worker/<id>/solve`` with at
  most ``max_in_flight`` batches per worker; a worker gets its next batch when one comes
  back, so faster workers get more;
* **faults** — a query that ends with no reply (the worker was killed: zenoh then answers
  with zero replies and no error), times out (a hung worker), or gets an error reply
  marked ``retry`` (a worker leaving) is re-sent to another worker under a new request
  id; the worker is passed over for ``quarantine_s`` (timed out) or 2 s (no reply), and
  for good once its liveliness token is withdrawn.  An error reply without ``retry`` (a
  request the worker rejects, a corrupt store file) fails the call: re-sending would fail
  the same way. After ``max_attempts`` sends of one batch the call fails;
* **no workers** — the call waits for one (``status`` reports it) up to ``wait_for_workers_s``;
* **affinity** — a batch given an affinity key (the remote material's: job and points) goes
  to the worker that last served that key, which holds its states in memory (the trial
  states it computed, the committed ones it wrote at the last commit), so a step's first
  iteration reads nothing from the store.  A batch falls back to another worker when its
  preferred one is *gone* (token withdrawn, quarantined, or not known) or *busy*: the
  preferred worker has ``max_in_flight`` batches out while another worker has none
  (an idle worker takes, one at a time, the last-queued batch of the preferred worker with
  the longest queue).  A batch whose send failed loses its preference.  ``stats`` counts
  each send's reason.

Results do not depend on which worker answers nor in which order: every RVE is relaxed
from its committed state by the same deterministic function, and a worker's in-memory copy
of a state is used only while the store's entry for it is unchanged
(:mod:`micro_worker.service.worker`); affinity changes only where the state is read from.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import zenoh

from macro_server.distributed.errors import DispatchCancelled, DispatchError
from micro_worker.service import wire
from micro_worker.service.keys import Keys

log = logging.getLogger("fe2dem.dispatch")

__all__ = [
    "DispatchCancelled",
    "DispatchError",
    "DispatchSettings",
    "DispatchStats",
    "Dispatcher",
    "Task",
    "WorkerInfo",
]


@dataclass
class WorkerInfo:
    """What the server knows of one worker."""

    worker: str
    alive: bool = True
    in_flight: int = 0
    served: int = 0
    busy_s: float = 0.0
    failures: int = 0
    quarantined_until: float = 0.0

    @property
    def usable(self) -> bool:
        return self.alive and time.monotonic() >= self.quarantined_until


@dataclass
class Task:
    """One batch: ``build(request_id)`` makes the query; ``expect`` (points, tangent) what
    a reply must answer (None: any ``solve_reply`` to the request); ``attempts`` counts its
    sends."""

    index: int
    build: object
    expect: tuple | None = None
    attempts: int = 0
    tried: list = field(default_factory=list)
    key: object = None  # affinity key (hashable) or None
    preferred: str | None = None  # the worker that last served ``key``


@dataclass
class DispatchStats:
    """Sends of batches by why they went where they went (cumulative, or of one call).

    preferred : to the worker that last served the batch's affinity key;  gone : away
    from it because it is not usable (left, quarantined, unknown) or the batch's last send
    failed;  busy : away from it because it had ``max_in_flight`` batches out while this
    worker had none;  unplaced : no preference (no key, affinity off, or a key never served).
    """

    preferred: int = 0
    gone: int = 0
    busy: int = 0
    unplaced: int = 0

    def add(self, reason: str) -> None:
        setattr(self, reason, getattr(self, reason) + 1)

    @property
    def sends(self) -> int:
        return self.preferred + self.gone + self.busy + self.unplaced


@dataclass(frozen=True)
class DispatchSettings:
    """timeout_s : a batch's reply deadline;  max_in_flight : batches per worker at a time;
    max_attempts : sends of one batch before the call fails;  wait_for_workers_s : how long
    a call waits while no worker is alive;  quarantine_s : a timed-out worker's pause;
    affinity : send a keyed batch to the worker that last served it (False: to any free
    worker, as before; the results are the same either way);  affinity_keys : keys
    remembered (least recently used dropped first)."""

    timeout_s: float = 600.0
    max_in_flight: int = 2
    max_attempts: int = 5
    wait_for_workers_s: float = 600.0
    quarantine_s: float = 30.0
    affinity: bool = True
    affinity_keys: int = 65_536

    def __post_init__(self):
        for name, low, high in (
            ("timeout_s", 0.1, 86_400.0),
            ("max_in_flight", 1, 64),
            ("max_attempts", 1, 100),
            ("wait_for_workers_s", 0.0, 86_400.0 * 7),
            ("quarantine_s", 0.0, 86_400.0),
            ("affinity_keys", 0, 10_000_000),
        ):
            value = getattr(self, name)
            if not (low <= value <= high):
                raise ValueError(
                    f"dispatch.{name} = {value!r} is outside the admissible range [{low}, {high}]"
                )


class Dispatcher:
    """Batches → replies over the live workers of namespace ``keys`` on ``session``."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys | None = None,
        settings: DispatchSettings = DispatchSettings(),
        status=None,
    ):
        keys = keys if keys is not None else Keys()
        self.session = session
        self.keys = keys
        self.settings = settings
        self.status = status  # status(str) while waiting for workers, or None
        self.workers: dict[str, WorkerInfo] = {}
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._pool = ThreadPoolExecutor(max_workers=64, thread_name_prefix="fe2dem-get")
        # affinity key -> the worker that last served it (LRU-bounded: a long-lived API
        # server sees many jobs, each with its own keys)
        self._preferred: OrderedDict = OrderedDict()
        self.stats = DispatchStats()  # every call's sends
        self.last_stats = DispatchStats()  # the last call's
        self._liveliness = session.liveliness().declare_subscriber(
            keys.workers_alive, self._on_liveliness, history=True
        )

    # -- discovery
    def _on_liveliness(self, sample):
        try:
            worker = self.keys.worker_of(str(sample.key_expr))
        except ValueError:
            return
        with self._changed:
            info = self.workers.setdefault(worker, WorkerInfo(worker))
            info.alive = sample.kind == zenoh.SampleKind.PUT
            if info.alive:
                info.quarantined_until = 0.0
            self._changed.notify_all()
        log.info("worker %s %s", worker, "joined" if info.alive else "left")

    def alive(self) -> list[str]:
        with self._lock:
            return sorted(w for w, info in self.workers.items() if info.alive)

    def wait_for_workers(self, count: int, timeout: float) -> list[str]:
        deadline = time.monotonic() + timeout
        with self._changed:
            while sum(info.alive for info in self.workers.values()) < count:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._changed.wait(left)
        return self.alive()

    def close(self):
        """Stop discovery; queries still out (a hung worker) end with the session."""
        self._liveliness.undeclare()
        self._pool.shutdown(wait=False, cancel_futures=True)

    # -- one query
    def _query(self, worker: str, payload: bytes):
        """("ok", message) | ("error", message) | ("lost", reason) for one query."""
        try:
            replies = self.session.get(
                self.keys.worker_solve(worker), payload=payload, timeout=self.settings.timeout_s
            )
            got = list(replies)
        except Exception as exc:  # the session closed under us, or zenoh failed
            return "lost", f"query failed ({type(exc).__name__}: {exc})"
        if not got:
            return "lost", "no reply (the worker vanished)"
        reply = got[0]
        if reply.ok is not None:
            try:
                return "ok", wire.decode(reply.ok.payload)
            except wire.WireError as exc:
                return "error", {"error": f"malformed reply: {exc}", "retry": True}
        raw = reply.err.payload
        try:
            return "error", wire.decode(raw)
        except wire.WireError:
            text = raw.to_bytes().decode("utf-8", "replace")
            if "Timeout" in text or "timeout" in text:
                return "timeout", text
            return "error", {"error": text, "retry": True}

    def ask(self, requests: list[tuple[str, bytes]]) -> list[tuple[str, object]]:
        """One query to each named worker, concurrently, outside a call (``persist``):
        ``[(worker, payload), …] -> [(outcome, message), …]`` with outcome "ok", "error",
        "timeout" or "lost" as for a batch; never raises."""
        futures = [self._pool.submit(self._query, worker, payload) for worker, payload in requests]
        out = []
        for future in futures:
            try:
                out.append(future.result())
            except Exception as exc:  # (the pool was shut down)
                out.append(("lost", f"{type(exc).__name__}: {exc}"))
        return out

    # -- a call
    def run(
        self,
        builders: list,
        on_done=None,
        cancel=None,
        expect: list | None = None,
        affinity: list | None = None,
    ) -> list[dict]:
        """Send every batch (``builders[i](request_id) -> payload bytes``); return the
        ``solve_reply`` messages in the order of ``builders``.  ``expect[i]`` = (points,
        tangent) of batch i: a reply with other points, or without A when a tangent was
        asked for, is re-sent like a lost one.  ``on_done(i, reply)`` after each.
        ``cancel`` (a threading.Event) ends the call with :class:`DispatchCancelled` within
        half a second, also while it waits for workers (answers still in flight are dropped).
        ``affinity[i]``: batch i's affinity key (hashable; None: no preference), see the
        module's *affinity*."""
        tasks = [Task(i, b, None if expect is None else expect[i]) for i, b in enumerate(builders)]
        if affinity is not None and self.settings.affinity:
            with self._lock:
                for task, key in zip(tasks, affinity):
                    task.key = key
                    task.preferred = self._preferred.get(key) if key is not None else None
        self.last_stats = DispatchStats()
        pending = list(tasks)  # in order: the first is sent first
        results: list = [None] * len(tasks)
        done: queue.Queue = queue.Queue()
        in_flight = 0
        waiting_since = None
        while pending or in_flight:
            if cancel is not None and cancel.is_set():
                raise DispatchCancelled(
                    f"cancelled with {len(pending)} batches unsent and {in_flight} in flight"
                )
            with self._changed:
                for info, task, reason in self._place(pending):
                    task.attempts += 1
                    task.tried.append(info.worker)
                    request = uuid.uuid4().hex
                    info.in_flight += 1
                    in_flight += 1
                    self.stats.add(reason)
                    self.last_stats.add(reason)
                    self._pool.submit(self._send, info, task, request, done)
            with self._lock:
                none_usable = not any(i.usable for i in self.workers.values())
            if pending and not in_flight and none_usable:
                waiting_since = waiting_since or time.monotonic()
                waited = time.monotonic() - waiting_since
                if waited > self.settings.wait_for_workers_s:
                    raise DispatchError(
                        f"no micro worker alive for {waited:.0f} s "
                        f"(wait_for_workers_s = {self.settings.wait_for_workers_s})"
                    )
                if self.status is not None:
                    self.status(f"waiting for workers ({waited:.0f} s)")
                with self._changed:
                    self._changed.wait(0.5)
                continue
            waiting_since = None
            try:
                task, outcome, message, info, elapsed = done.get(timeout=0.5)
            except queue.Empty:
                continue
            in_flight -= 1
            with self._changed:  # (info.in_flight was given back by _send)
                if outcome == "ok":
                    info.served += 1
                    info.busy_s += elapsed
                else:
                    info.failures += 1
                    if outcome == "timeout":
                        info.quarantined_until = time.monotonic() + self.settings.quarantine_s
                    elif outcome == "lost":  # killed: its token goes too; else retry it soon
                        info.quarantined_until = time.monotonic() + min(
                            2.0, self.settings.quarantine_s
                        )
                self._changed.notify_all()
            if outcome == "ok":
                results[task.index] = message
                if task.key is not None:
                    self._remember(task.key, info.worker)
                if on_done is not None:
                    on_done(task.index, message)
                continue
            retry = outcome in ("lost", "timeout") or bool(message.get("retry"))
            reason = message if isinstance(message, str) else message.get("error")
            log.warning("batch %d on worker %s: %s (%s)", task.index, info.worker, outcome, reason)
            if not retry:
                raise DispatchError(f"worker {info.worker} rejected batch {task.index}: {reason}")
            if task.attempts >= self.settings.max_attempts:
                raise DispatchError(
                    f"batch {task.index} failed {task.attempts} times "
                    f"(workers {task.tried}); last: {outcome} — {reason}"
                )
            task.preferred = None  # (where it failed, or went instead: no longer preferred)
            pending.insert(0, task)  # re-sent first
        return results

    # -- placement
    def _place(self, pending: list) -> list:
        """Take batches off ``pending`` for the free slots: [(worker, task, reason), …]
        (the caller holds the lock).

        Pass 1 fills each free worker (fewest in flight first, then the one that served
        most) with its preferred batches, then with batches whose preferred worker is not
        usable or that have none.  Pass 2 lets each worker with nothing in flight take the
        last-queued batch of the busy worker with the longest queue: a batch waits for its
        preferred worker only while no other is idle.  A re-sent batch does not go back to
        the worker its last send failed on while another is usable.  Without affinity keys
        only the "unplaced" rule applies: the pull scheduling of before.
        """
        limit = self.settings.max_in_flight
        usable = {w for w, info in self.workers.items() if info.usable}

        def avoid(task, worker):
            return len(usable) > 1 and task.attempts > 0 and task.tried[-1] == worker

        free = sorted(
            (info for info in self.workers.values() if info.usable and info.in_flight < limit),
            key=lambda info: (info.in_flight, -info.served),
        )
        placed = []
        slots = {info.worker: limit - info.in_flight for info in free}
        for info in free:
            for want in ("preferred", "other"):
                k = 0
                while slots[info.worker] and k < len(pending):
                    task = pending[k]
                    if avoid(task, info.worker):
                        take = False
                    elif want == "preferred":
                        take, reason = task.preferred == info.worker, "preferred"
                    else:
                        take = task.preferred is None or task.preferred not in usable
                        first = task.preferred is None and task.attempts == 0
                        reason = "unplaced" if first else "gone"
                    if take:
                        pending.pop(k)
                        placed.append((info, task, reason))
                        slots[info.worker] -= 1
                    else:
                        k += 1
        for info in free:  # pass 2: idle workers take queued work of busy ones
            if info.in_flight or slots[info.worker] < limit:
                continue
            queues: dict = {}
            for k, task in enumerate(pending):
                if not avoid(task, info.worker):
                    queues.setdefault(task.preferred, []).append(k)
            if not queues:
                continue
            victim = max(queues, key=lambda w: len(queues[w]))
            task = pending.pop(queues[victim][-1])
            placed.append((info, task, "busy" if task.preferred is not None else "gone"))
            slots[info.worker] -= 1
        return placed

    def _remember(self, key, worker: str) -> None:
        with self._lock:
            self._preferred[key] = worker
            self._preferred.move_to_end(key)
            while len(self._preferred) > self.settings.affinity_keys:
                self._preferred.popitem(last=False)

    def preferred_worker(self, key) -> str | None:
        """The worker that last served affinity key ``key`` (None: none yet)."""
        with self._lock:
            return self._preferred.get(key)

    def _send(self, info: WorkerInfo, task: Task, request: str, done: queue.Queue):
        t0 = time.perf_counter()
        try:
            payload = task.build(request)
            outcome, message = self._query(info.worker, payload)
            if outcome == "ok":
                problem = _reply_problem(task.expect, request, message)
                if problem:
                    outcome, message = "error", {"error": f"bad reply: {problem}", "retry": True}
        except Exception as exc:  # never lose a task: report it as lost
            outcome, message = "lost", f"{type(exc).__name__}: {exc}"
        finally:
            # the slot is given back here, not in run(): a call that ended early (cancel,
            # error) must not leave the worker looking busy for the next call
            with self._changed:
                info.in_flight -= 1
                self._changed.notify_all()
        done.put((task, outcome, message, info, time.perf_counter() - t0))


def _reply_problem(expect: tuple | None, request: str, reply: dict) -> str:
    """What is wrong with a solve_reply for this request ("" if nothing); ``expect``:
    the batch's (points, tangent), as sent."""
    if reply.get("kind") != "solve_reply":
        return f"a {reply.get('kind')!r} message"
    if reply.get("request") != request:
        return "reply to another request"
    if expect is None:
        return ""
    points, tangent = expect
    if not np.array_equal(reply["points"], points):
        return "points differ from the request's"
    if tangent and reply.get("A") is None:
        return "no tangent although one was asked for"
    return ""
