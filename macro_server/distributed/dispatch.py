"""Scheduling batches of Gauss points over the micro workers found through zenoh liveliness.

zenoh does not balance load over several queryables on one key, so the server schedules:

* **discovery** — a liveliness subscriber (with history) on ``<ns>/alive/worker/*`` keeps
  the set of live workers; a worker started mid-job joins at its next free slot;
* **dispatch** — each batch goes to one worker's key ``<ns>/worker/<id>/solve`` with at
  most ``max_in_flight`` batches per worker; a worker gets its next batch when one comes
  back, so faster workers get more;
* **faults** — a query that ends with no reply (the worker was killed: zenoh then answers
  with zero replies and no error), times out (a hung worker), or gets an error reply
  marked ``retry`` (a worker leaving, a store not visible there yet) is re-sent under a
  new request id, never to a worker that already failed that batch while a usable one
  has not.  The worker is passed over for ``quarantine_s`` when it timed out or failed
  ``quarantine_after`` sends in a row (then given a chance again: one more failure puts
  it aside again; ``stats.quarantined`` and the log name it), for 2 s after no reply, and
  for good once its liveliness token is withdrawn.  An error reply without ``retry`` (a
  request the worker rejects, a corrupt store file) fails the call: re-sending would fail
  the same way. After ``max_attempts`` sends of one batch the call fails;
* **stuck sends** — at the tail of a call (no batch waiting for a slot), a send
  outstanding ``stuck_factor`` times longer than the median time of the call's answered
  sends (at least ``stuck_floor_s``; a worker alive but not answering) has its batch sent
  again to a free worker: the first answer is taken and a later one dropped
  (``stats.stuck``, ``stats.late``), so a batch is answered once;
* **no workers** — the call waits for one usable (``status`` reports it, and the workers
  quarantined) up to ``wait_for_workers_s``;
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
from collections import OrderedDict, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import zenoh

from macro_server.distributed.errors import DispatchCancelled, DispatchError
from micro_worker.service import wire
from micro_worker.service.keys import Keys

log = logging.getLogger("fe2dem.dispatch")

_POLL_S = 0.1  # how often a call looks at its cancel event, stuck sends and new workers
_STUCK_SAMPLES = 3  # answered sends needed before a send can be called stuck

__all__ = [
    "DispatchCancelled",
    "DispatchError",
    "DispatchSettings",
    "DispatchStats",
    "Dispatcher",
    "Task",
    "WorkerInfo",
]


RATE_WINDOW_S = 10.0  # the window of WorkerInfo.solves_per_s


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
    streak: int = 0  # failures in a row (an answer resets it)
    last_error: str | None = None  # the last failure: "<outcome>: <reason>"
    solved: int = 0  # Gauss points (RVE solves) in its answered batches
    last_seen: float = field(default_factory=time.time)  # wall clock: joined, left, answered
    recent: deque = field(default_factory=deque, repr=False)  # (monotonic, points) answers

    def answered(self, points: int, now: float | None = None) -> None:
        """Count an answered batch of ``points`` Gauss points (the caller holds the lock)."""
        now = time.monotonic() if now is None else now
        self.served += 1
        self.solved += points
        self.last_seen = time.time()
        self.recent.append((now, points))
        self._trim(now)

    def _trim(self, now: float) -> None:
        while self.recent and self.recent[0][0] < now - RATE_WINDOW_S:
            self.recent.popleft()

    def solves_per_s(self, now: float | None = None) -> float:
        """RVE solves per second over the last ``RATE_WINDOW_S`` seconds (answered points in
        the window / the window)."""
        now = time.monotonic() if now is None else now
        self._trim(now)
        return sum(n for _, n in self.recent) / RATE_WINDOW_S

    @property
    def usable(self) -> bool:
        return self.alive and time.monotonic() >= self.quarantined_until

    @property
    def quarantined_s(self) -> float:
        """Seconds of quarantine left (0: none)."""
        return max(0.0, self.quarantined_until - time.monotonic())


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
    failed_on: set = field(default_factory=set)  # workers whose send failed or got stuck
    key: object = None  # affinity key (hashable) or None
    preferred: str | None = None  # the worker that last served ``key``


@dataclass
class DispatchStats:
    """Sends of batches by why they went where they went (cumulative, or of one call).

    preferred : to the worker that last served the batch's affinity key;  gone : away
    from it because it is not usable (left, quarantined, unknown) or the batch's last send
    failed;  busy : away from it because it had ``max_in_flight`` batches out while this
    worker had none;  unplaced : no preference (no key, affinity off, or a key never served).

    And what became of them: failed : sends that failed (no reply, timed out, an error
    reply);  stuck : sends still unanswered when their batch was sent again (outstanding
    ``stuck_factor`` times the median batch time);  late : answers dropped because another
    send of their batch had answered first;  quarantined : worker → why it was put aside
    (its last failure), for every worker quarantined.
    """

    preferred: int = 0
    gone: int = 0
    busy: int = 0
    unplaced: int = 0
    failed: int = 0
    stuck: int = 0
    late: int = 0
    quarantined: dict = field(default_factory=dict)

    def add(self, reason: str) -> None:
        setattr(self, reason, getattr(self, reason) + 1)

    @property
    def sends(self) -> int:
        return self.preferred + self.gone + self.busy + self.unplaced


@dataclass(frozen=True)
class DispatchSettings:
    """timeout_s : a batch's reply deadline (a call may set its own);  max_in_flight :
    batches per worker at a time;  max_attempts : sends of one batch before the call fails;
    wait_for_workers_s : how long a call waits while no worker is usable;  quarantine_s :
    the pause of a worker that timed out or failed ``quarantine_after`` sends in a row;
    stuck_factor, stuck_floor_s : a send unanswered for max(stuck_floor_s, stuck_factor ×
    the median time of the call's answered batches) is *stuck*: at the call's tail its
    batch is sent again to another worker, the first answer wins (stuck_factor = 0:
    never);  affinity : send a keyed batch to the worker that last served it (False: to
    any free worker, as before; the results are the same either way);  affinity_keys :
    keys remembered (least recently used dropped first)."""

    timeout_s: float = 600.0
    max_in_flight: int = 2
    max_attempts: int = 5
    wait_for_workers_s: float = 600.0
    quarantine_s: float = 30.0
    quarantine_after: int = 3
    stuck_factor: float = 8.0
    stuck_floor_s: float = 10.0
    affinity: bool = True
    affinity_keys: int = 65_536

    def __post_init__(self):
        for name, low, high in (
            ("timeout_s", 0.1, 86_400.0),
            ("max_in_flight", 1, 64),
            ("max_attempts", 1, 100),
            ("wait_for_workers_s", 0.0, 86_400.0 * 7),
            ("quarantine_s", 0.0, 86_400.0),
            ("quarantine_after", 1, 1000),
            ("stuck_factor", 0.0, 1e6),
            ("stuck_floor_s", 0.0, 86_400.0),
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
        self._last_times: list = []  # wall times of the last call's answered sends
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
            info.last_seen = time.time()
            if info.alive:  # (back, or a new process under the same name)
                info.quarantined_until = 0.0
                info.streak = 0
            self._changed.notify_all()
        log.info("worker %s %s", worker, "joined" if info.alive else "left")

    def alive(self) -> list[str]:
        with self._lock:
            return sorted(w for w, info in self.workers.items() if info.alive)

    def report(self) -> dict:
        """``workers``: each worker's record and its ``solves_per_s``, taken under the lock
        (a consistent copy for a status page), sorted by name;  ``rate_window_s``: the
        window of ``solves_per_s``."""
        now = time.monotonic()
        with self._lock:
            workers = [
                {
                    "worker": i.worker,
                    "alive": i.alive,
                    "in_flight": i.in_flight,
                    "served": i.served,
                    "solved": i.solved,
                    "solves_per_s": i.solves_per_s(now),
                    "busy_s": i.busy_s,
                    "failures": i.failures,
                    "quarantined_s": i.quarantined_s,
                    "last_error": i.last_error,
                    "last_seen": i.last_seen,
                }
                for i in sorted(self.workers.values(), key=lambda i: i.worker)
            ]
        return {"rate_window_s": RATE_WINDOW_S, "workers": workers}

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
    def _query(self, worker: str, payload: bytes, timeout_s: float | None = None):
        """("ok", message) | ("error", message) | ("timeout", text) | ("lost", reason) for
        one query (``timeout_s``: its deadline, default the settings')."""
        timeout = self.settings.timeout_s if timeout_s is None else timeout_s
        try:
            replies = self.session.get(
                self.keys.worker_solve(worker), payload=payload, timeout=timeout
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

    def ask(
        self, requests: list[tuple[str, bytes]], timeout_s: float | None = None
    ) -> list[tuple[str, object]]:
        """One query to each named worker, concurrently, outside a call (``persist``):
        ``[(worker, payload), …] -> [(outcome, message), …]`` with outcome "ok", "error",
        "timeout" or "lost" as for a batch; never raises."""
        futures = [
            self._pool.submit(self._query, worker, payload, timeout_s)
            for worker, payload in requests
        ]
        out = []
        for future in futures:
            try:
                out.append(future.result())
            except Exception as exc:  # (the pool was shut down)
                out.append(("lost", f"{type(exc).__name__}: {exc}"))
        return out

    def quarantined(self) -> dict[str, float]:
        """Live workers put aside now: worker → seconds of quarantine left."""
        with self._lock:
            return {
                w: info.quarantined_s
                for w, info in sorted(self.workers.items())
                if info.alive and info.quarantined_s > 0
            }

    def stuck_after_s(self) -> float | None:
        """How long a send of the last call could stay unanswered before its batch was
        sent again (None: fewer than three answers in that call, or detection off)."""
        with self._lock:
            return self._stuck_after(self._last_times)

    def _stuck_after(self, times: list) -> float | None:
        if self.settings.stuck_factor <= 0 or len(times) < _STUCK_SAMPLES:
            return None
        median = float(np.median(times))
        return max(self.settings.stuck_floor_s, self.settings.stuck_factor * median)

    # -- a call
    def run(
        self,
        builders: list,
        on_done=None,
        cancel=None,
        expect: list | None = None,
        affinity: list | None = None,
        timeout_s: float | None = None,
    ) -> list[dict]:
        """Send every batch (``builders[i](request_id) -> payload bytes``); return the
        ``solve_reply`` messages in the order of ``builders``.  ``expect[i]`` = (points,
        tangent) of batch i: a reply with other points, or without A when a tangent was
        asked for, is re-sent like a lost one.  ``on_done(i, reply)`` after each (once per
        batch: of a batch sent twice, the first answer counts and the other is dropped).
        ``cancel`` (a threading.Event) ends the call with :class:`DispatchCancelled` within
        a fifth of a second, also while it waits for workers (answers still in flight are
        dropped).  ``affinity[i]``: batch i's affinity key (hashable; None: no preference),
        see the module's *affinity*.  ``timeout_s``: this call's reply deadline per send
        (None: the settings')."""
        tasks = [Task(i, b, None if expect is None else expect[i]) for i, b in enumerate(builders)]
        if affinity is not None and self.settings.affinity:
            with self._lock:
                for task, key in zip(tasks, affinity):
                    task.key = key
                    task.preferred = self._preferred.get(key) if key is not None else None
        stats = self.last_stats = DispatchStats()
        times = self._last_times = []  # wall times of this call's answered sends
        pending = list(tasks)  # in order: the first is sent first
        results: list = [None] * len(tasks)
        left = len(tasks)  # batches not answered yet
        done: queue.Queue = queue.Queue()
        out: dict = {}  # request -> (task, worker, sent at) of every send not ended
        overdue: set = set()  # requests of stuck sends (their batch was sent again)
        waiting_since = status = None
        while left:
            if cancel is not None and cancel.is_set():
                raise DispatchCancelled(
                    f"cancelled with {len(pending)} batches unsent and {len(out)} in flight"
                )
            with self._changed:
                self._find_stuck(out, overdue, pending, stats, times)
                for info, task, reason in self._place(pending):
                    task.attempts += 1
                    task.tried.append(info.worker)
                    request = uuid.uuid4().hex
                    info.in_flight += 1
                    out[request] = (task, info, time.monotonic())
                    self.stats.add(reason)
                    stats.add(reason)
                    self._pool.submit(self._send, info, task, request, done, timeout_s, stats)
                none_usable = not any(i.usable for i in self.workers.values())
                aside = sorted(w for w, i in self.workers.items() if i.alive and not i.usable)
            if pending and none_usable and len(out) == len(overdue):
                waiting_since = waiting_since or time.monotonic()
                waited = time.monotonic() - waiting_since
                also = f"; quarantined: {', '.join(aside)}" if aside else ""
                if waited > self.settings.wait_for_workers_s:
                    raise DispatchError(
                        f"no micro worker alive for {waited:.0f} s "
                        f"(wait_for_workers_s = {self.settings.wait_for_workers_s}{also})"
                    )
                text = f"waiting for workers ({waited:.0f} s{also})"
                if self.status is not None and text != status:
                    self.status(text)
                status = text
            else:
                waiting_since = status = None
            try:
                request, outcome, message, elapsed = done.get(timeout=_POLL_S)
            except queue.Empty:
                continue
            if outcome == "ok":
                with self._lock:
                    times.append(elapsed)
            task, info, _ = out.pop(request)
            was_overdue = request in overdue
            overdue.discard(request)
            if results[task.index] is not None:  # another send of this batch came first
                if outcome == "ok":
                    stats.late += 1
                    self.stats.late += 1
                    log.info("batch %d: late answer of worker %s dropped", task.index, info.worker)
                continue
            if outcome == "ok":
                results[task.index] = message
                left -= 1
                # its other sends (a stuck one, or the one sent instead) no longer matter
                overdue.update(r for r, (t, _, _) in out.items() if t is task)
                if was_overdue:
                    log.info("batch %d: worker %s answered after all", task.index, info.worker)
                if task.key is not None:
                    self._remember(task.key, info.worker)
                if on_done is not None:
                    on_done(task.index, message)
                continue
            task.failed_on.add(info.worker)
            retry = outcome in ("lost", "timeout") or bool(message.get("retry"))
            reason = message if isinstance(message, str) else message.get("error")
            log.warning("batch %d on worker %s: %s (%s)", task.index, info.worker, outcome, reason)
            if not retry:
                raise DispatchError(f"worker {info.worker} rejected batch {task.index}: {reason}")
            if any(t is task and r not in overdue for r, (t, _, _) in out.items()):
                continue  # another send of it is out and not stuck: wait for that one
            if task in pending:
                continue  # (already queued again)
            if task.attempts >= self.settings.max_attempts:
                raise DispatchError(
                    f"batch {task.index} failed {task.attempts} times "
                    f"(workers {task.tried}); last: {outcome} — {reason}"
                )
            task.preferred = None  # (where it failed, or went instead: no longer preferred)
            pending.insert(0, task)  # re-sent first
        return results

    def _find_stuck(
        self, out: dict, overdue: set, pending: list, stats: DispatchStats, times: list
    ) -> None:
        """Queue again (first) the batches of sends outstanding longer than
        max(stuck_floor_s, stuck_factor × the median of ``times``, the call's answered
        sends), when no batch waits for a slot, another usable worker that has not failed
        the batch has a free one, and the batch has sends left; the stuck send stays out
        (the first answer wins).  Only at the tail of a call, so a slow worker never
        costs the others' capacity.  The caller holds the lock."""
        limit = self._stuck_after(times)
        if limit is None or pending:
            return
        slots = self.settings.max_in_flight
        budget = sum(max(0, slots - i.in_flight) for i in self.workers.values() if i.usable)
        now = time.monotonic()
        for request, (task, info, sent) in out.items():
            if budget <= 0:
                break
            if request in overdue or now - sent <= limit or task in pending:
                continue
            if task.attempts >= self.settings.max_attempts:
                continue
            others = [
                i
                for w, i in self.workers.items()
                if i.usable and i.in_flight < slots and w not in task.failed_on | {info.worker}
            ]
            if not others:
                continue
            budget -= 1
            overdue.add(request)
            task.failed_on.add(info.worker)
            task.preferred = None
            pending.insert(0, task)
            stats.stuck += 1
            self.stats.stuck += 1
            median = float(np.median(times))
            log.warning(
                "batch %d on worker %s: no answer after %.1f s (%.3g s is the median batch "
                "time): sent again",
                task.index,
                info.worker,
                now - sent,
                median,
            )
            self._failed(info, "stuck", f"no answer after {now - sent:.1f} s", stats)

    def _failed(self, info: WorkerInfo, outcome: str, reason, stats: DispatchStats) -> None:
        """Count a failure of ``info``'s (the caller holds the lock): a worker that timed
        out, or failed ``quarantine_after`` sends in a row, is put aside for
        ``quarantine_s`` (then given a chance again: one more failure puts it aside again);
        a vanished one (killed: its token goes too) for 2 s."""
        info.failures += 1
        info.streak += 1
        info.last_error = f"{outcome}: {reason}"
        now = time.monotonic()
        until = 0.0
        if outcome == "timeout":
            until = now + self.settings.quarantine_s
        elif outcome == "lost":
            until = now + min(2.0, self.settings.quarantine_s)
        streak = info.streak >= self.settings.quarantine_after
        if streak:
            until = max(until, now + self.settings.quarantine_s)
        if until > info.quarantined_until:
            newly = info.quarantined_until <= now
            info.quarantined_until = until
            if streak or outcome == "timeout":
                for where in (stats, self.stats):
                    where.quarantined[info.worker] = info.last_error
            if newly and (streak or outcome == "timeout"):
                log.warning(
                    "worker %s quarantined for %.0f s after %d failure(s) in a row (last: %s)",
                    info.worker,
                    until - now,
                    info.streak,
                    info.last_error,
                )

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

        def avoid(task, worker):  # it failed here, and another usable worker has not failed it
            return worker in task.failed_on and not usable <= task.failed_on

        free = sorted(
            (info for info in self.workers.values() if info.usable and info.in_flight < limit),
            key=lambda info: (info.streak > 0, info.in_flight, -info.served),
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

    def _send(
        self,
        info: WorkerInfo,
        task: Task,
        request: str,
        done: queue.Queue,
        timeout_s: float | None = None,
        stats: DispatchStats | None = None,
    ):
        t0 = time.perf_counter()
        try:
            payload = task.build(request)
            outcome, message = self._query(info.worker, payload, timeout_s)
            if outcome == "ok":
                problem = _reply_problem(task.expect, request, message)
                if problem:
                    outcome, message = "error", {"error": f"bad reply: {problem}", "retry": True}
        except Exception as exc:  # never lose a task: report it as lost
            outcome, message = "lost", f"{type(exc).__name__}: {exc}"
        finally:
            # the slot and the worker's record are settled here, not in run(): a call that
            # ended early (cancel, error, a stuck send overtaken) must not leave the worker
            # looking busy for the next call
            elapsed = time.perf_counter() - t0
            with self._changed:
                info.in_flight -= 1
                if outcome == "ok":
                    info.answered(_points_of(message))
                    info.busy_s += elapsed
                    info.streak = 0
                else:
                    reason = message if isinstance(message, str) else message.get("error")
                    stats = stats if stats is not None else DispatchStats()
                    stats.failed += 1
                    self.stats.failed += 1
                    if (
                        outcome == "timeout"
                        and timeout_s is not None
                        and (timeout_s < self.settings.timeout_s)
                    ):
                        # a call's own deadline, shorter than the deployment's, is the job
                        # giving up, not evidence against the worker: re-sent, but the worker
                        # is not put aside (a job must not quarantine a shared service's workers)
                        info.last_error = f"timeout: {reason} (the call's own deadline)"
                    else:
                        self._failed(info, outcome, reason, stats)
                self._changed.notify_all()
        done.put((request, outcome, message, elapsed))


def _points_of(reply) -> int:
    """The Gauss points a solve_reply answers (0 if it does not say)."""
    try:
        return len(reply.get("points", ()))
    except TypeError:
        return 0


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
