"""The job manager of the REST service: records, FIFO queue, runner thread, progress fan-out.

``fe2dem api`` hosts the macro server in its own process: one runner thread takes the
queued jobs one at a time, first in first out, and runs each with
:func:`macro_server.job.run_job` in its folder ``<store>/jobs/<id>/`` — an RVE job through
the micro workers (``remote=RemoteContext(dispatcher, store)``), a neo-Hookean job (or an
RVE job when the manager has no dispatcher) in this process.

States::

    queued ──► running ──► done | failed | cancelled
       └──────────────────────────────► cancelled      (DELETE before it started)

Records survive a restart: ``<store>/jobs/<id>/record.json`` (written atomically and
durably by :func:`micro_worker.files.write_json`) holds the state, the
submitted/started/finished times, the message and the validated job.
:meth:`JobManager.start` reloads every record: a job found ``queued`` is queued again; a
job found ``running`` (the service died mid-run) is queued again too, and resumes from its
checkpoint when it has one (``run_job(resume=True)`` takes exactly the steps of an
uninterrupted run). A graceful stop interrupts the running job after its current solver
iteration and records it ``queued``: it resumes at the next start.

Progress: the latest :class:`macro_server.job.Progress` of each job is kept in memory (for
``GET /jobs/{id}`` and the event streams), handed to the SSE subscribers (asyncio queues,
fed through ``loop.call_soon_threadsafe``) and published on zenoh at
``keys.job_progress(id)`` as a wire ``progress`` message — both at most every
``publish_interval_s`` (a phase change is always sent).
"""

from __future__ import annotations

import asyncio
import collections
import copy
import dataclasses
import errno
import json
import logging
import math
import queue
import re
import shutil
import threading
import time
import uuid
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, NamedTuple

from macro_server.fe.element_types import element_type
from macro_server.job.schema import NAME_MAX, Job, JobError, parse_job, printable
from micro_worker import files

log = logging.getLogger("fe2dem.api")

RECORD_FORMAT = "fe2dem.api.record"
RECORD_VERSION = 1
STATES = ("queued", "running", "done", "failed", "cancelled")
TERMINAL = frozenset({"done", "failed", "cancelled"})
JOB_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_RUN_STATUS = {"done": "done", "failed": "failed", "cancelled": "cancelled"}


class UnknownJob(KeyError):
    """No job with this id (or the id is not a valid job id)."""

    def __str__(self):
        return self.args[0] if self.args else "unknown job"


class JobConflict(RuntimeError):
    """The request does not fit the job's state (e.g. cancelling a finished job)."""


_NO_SPACE = frozenset({errno.ENOSPC, errno.EDQUOT})


class StoreError(RuntimeError):
    """A write to the job store failed; nothing was changed (the state in memory is the
    state on disk). ``path`` is what could not be written, ``errno`` the OS error code
    (ENOSPC/EDQUOT: the store is full)."""

    def __init__(self, path, exc: OSError):
        self.path = str(path)
        self.errno = exc.errno
        self.reason = exc.strerror or str(exc)
        super().__init__(f"the job store cannot be written: {self.path}: {self.reason}")

    @property
    def full(self) -> bool:
        return self.errno in _NO_SPACE


def valid_job_id(job_id: str) -> bool:
    """Whether ``job_id`` has the form of a job id (1–64 of ``A-Z a-z 0-9 _ -``)."""
    return isinstance(job_id, str) and JOB_ID.fullmatch(job_id) is not None


def new_job_id() -> str:
    """A fresh id: UTC timestamp and 8 hex digits, e.g. ``20250101T120000-1a2b3c4d``."""
    return f"{datetime.now(UTC):%Y%m%dT%H%M%S}-{uuid.uuid4().hex[:8]}"


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def utf8_safe(text: str) -> str:
    """``text`` with its lone surrogates (which have no UTF-8) escaped as ``\\udXXX``."""
    if text.isascii():
        return text
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def json_safe(value):
    """JSON-safe copy: non-finite floats become None (JSON has no NaN), lone surrogates in
    strings are escaped (they have no UTF-8: a record or result written by an old version
    may hold one)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, str):
        return utf8_safe(value)
    if isinstance(value, dict):
        return {utf8_safe(str(k)): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


BYTES_PER_ELEMENT = 5_100
BYTES_PER_POINT = 3_400
"""Peak memory of a job per element and per Gauss point (neo-Hookean): measured 4.6 kB per
point on quad4 meshes (4 points per element) and 8.4 kB on tri3 (1 point per element), which
these two constants reproduce (``python bench/bench_job_memory.py``,
docs/bench_job_memory.json)."""

BYTES_PER_PARTICLE = 1_500
"""Peak memory of an RVE job per Gauss point and particle, beyond the above (the committed and
trial states, tangents and condensations in process): measured 1.5 kB with 64-disk RVEs
(``python bench/bench_job_memory.py``)."""


class JobSize(NamedTuple):
    """The size of a job: ``total`` = elements × points_per_element × particles."""

    elements: int
    points_per_element: int
    particles: int
    rve: bool = False

    @property
    def total(self) -> int:
        return self.elements * self.points_per_element * self.particles

    @property
    def estimated_bytes(self) -> int:
        """The job's peak memory as measured per Gauss point and per RVE particle."""
        points = self.elements * self.points_per_element
        rve = self.total * BYTES_PER_PARTICLE if self.rve else 0
        return self.elements * BYTES_PER_ELEMENT + points * BYTES_PER_POINT + rve


def job_size(job: Job) -> JobSize:
    """Elements, Gauss points per element and particles per RVE (1 for neo-Hooke) of a job,
    without building its mesh: a rectangle's cells times the elements its element type
    splits a cell into, and that type's Gauss rule (the registry,
    :mod:`macro_server.fe.element_types`: quad4 one element per cell with 4 points; tri3
    two ("diagonal") or four ("crossed") per cell with 1 point).

    Only a rectangle mesh can be sized (the REST service refuses Gmsh meshes)."""
    mesh = job.mesh
    if mesh.type != "rectangle":
        raise ValueError("only a rectangle mesh can be sized before it is read")
    etype = element_type(mesh.element)
    elements = mesh.nx * mesh.ny * etype.elements_per_cell(mesh.pattern)
    points = etype.n_gauss
    rve = job.material.type == "rve"
    particles = job.material.particles if rve else 1
    return JobSize(elements, points, particles, rve)


@dataclass
class JobRecord:
    """What the service knows of one job (persisted as ``record.json``, less the progress)."""

    id: str
    job: dict
    state: str = "queued"
    submitted: str = field(default_factory=_now)
    started: str | None = None
    finished: str | None = None
    message: str = ""
    runs: int = 0  # runs started (a resumed run counts again)
    progress: dict = field(default_factory=lambda: dataclasses.asdict(_progress_type()()))
    cancel_requested: bool = False

    def to_json(self) -> dict:
        return {
            "format": RECORD_FORMAT,
            "format_version": RECORD_VERSION,
            "id": self.id,
            "state": self.state,
            "submitted": self.submitted,
            "started": self.started,
            "finished": self.finished,
            "message": self.message,
            "runs": self.runs,
            "progress": json_safe(self.progress),
            "job": self.job,
        }

    @classmethod
    def from_json(cls, data: dict, folder_name: str) -> JobRecord:
        if not isinstance(data, dict) or data.get("format") != RECORD_FORMAT:
            raise ValueError("not an fe2dem job record")
        if data.get("format_version") != RECORD_VERSION:
            raise ValueError(
                f"record format_version {data.get('format_version')!r} is not {RECORD_VERSION}"
            )
        if data.get("id") != folder_name or not valid_job_id(folder_name):
            raise ValueError(
                f"record id {data.get('id')!r} does not match its folder {folder_name!r}"
            )
        if data.get("state") not in STATES:
            raise ValueError(f"state {data.get('state')!r} is not one of {list(STATES)}")
        if not isinstance(data.get("job"), dict):
            raise ValueError("the record has no job")
        progress = dataclasses.asdict(_progress_type()())
        saved = data.get("progress")
        for key, value in (saved if isinstance(saved, dict) else {}).items():
            if key in progress and _same_kind(value, progress[key]):
                progress[key] = value
        if progress["residual"] is None:
            progress["residual"] = math.nan
        return cls(
            id=data["id"],
            job=data["job"],
            state=data["state"],
            submitted=str(data.get("submitted") or _now()),
            started=_optional_str(data.get("started")),
            finished=_optional_str(data.get("finished")),
            message=str(data.get("message") or ""),
            runs=int(data.get("runs") or 0),
            progress=progress,
        )

    def view(self) -> dict:
        """A JSON-safe snapshot (the API's job status). The name is shown printable and at
        most :data:`~macro_server.job.schema.NAME_MAX` characters long (a record written
        by an old version may hold any name: its unprintable characters are escaped);
        the strings are valid UTF-8."""
        material = self.job.get("material")
        material = material.get("type") if isinstance(material, dict) else None
        return json_safe(
            {
                "id": self.id,
                "name": printable(self.job.get("name", "job"), NAME_MAX),
                "state": self.state,
                "submitted": self.submitted,
                "started": self.started,
                "finished": self.finished,
                "message": self.message,
                "cancel_requested": self.cancel_requested,
                "material": material if isinstance(material, str) else None,
                "progress": dict(self.progress),
            }
        )


def _same_kind(value, default) -> bool:
    """Whether a saved progress value may replace ``default`` (a record written by another
    version may hold anything)."""
    if isinstance(value, bool) or isinstance(default, bool):
        return False
    if isinstance(default, float):
        return value is None or isinstance(value, (int, float))
    return isinstance(value, type(default))


def _optional_str(value) -> str | None:
    return None if value is None else str(value)


def _progress_type():
    from macro_server.job import Progress

    return Progress


@dataclass
class _Subscriber:
    loop: asyncio.AbstractEventLoop
    queue: asyncio.Queue


@dataclass
class Subscription:
    """An event stream of one job: ``snapshot`` (its status when subscribed) and ``queue``
    of later events ``(kind, data)``; ``kind`` is "progress", "state" or "shutdown"."""

    job_id: str
    snapshot: dict
    queue: asyncio.Queue
    _sub: _Subscriber


def _offer(q: asyncio.Queue, item) -> None:
    """Put ``item`` on a bounded queue, dropping the oldest event when it is full (a slow
    client loses intermediate progress, never the newest event)."""
    while True:
        try:
            q.put_nowait(item)
            return
        except asyncio.QueueFull:
            q.get_nowait()


class JobManager:
    """Job records, the FIFO queue and the runner thread of ``fe2dem api``.

    Parameters
    ----------
    store : Path
        The store root; jobs live in ``<store>/jobs/<id>/``.
    dispatcher : macro_server.distributed.dispatch.Dispatcher or None
        Runs the RVEs of RVE jobs on the micro workers serving ``store``; None: RVE jobs
        run in this process (``workers=0``).
    session : zenoh.Session or None
        Where progress is published (None: not published).
    keys : micro_worker.service.keys.Keys or None
        The key namespace for the progress messages.
    publish_interval_s : float
        Smallest interval between two progress events of a job (SSE and zenoh).
    stop_timeout_s : float
        How long :meth:`stop` waits for the running job to reach the end of its iteration.
    """

    def __init__(
        self,
        store,
        dispatcher=None,
        session=None,
        keys=None,
        publish_interval_s: float = 0.2,
        stop_timeout_s: float = 60.0,
        queue_size: int = 256,
    ):
        self.store = Path(store)
        self.jobs_dir = self.store / "jobs"
        self.dispatcher = dispatcher
        self.session = session
        self.keys = keys
        self.publish_interval_s = publish_interval_s
        self._solve_start: dict[str, tuple[float, float]] = {}  # job id → (time, λ)
        self.stop_timeout_s = stop_timeout_s
        self.queue_size = queue_size
        self._lock = threading.Lock()
        self._records: dict[str, JobRecord] = {}
        self._queue: queue.Queue = queue.Queue()
        self._cancel: dict[str, threading.Event] = {}
        self._subscribers: dict[str, list[_Subscriber]] = collections.defaultdict(list)
        self._last_emit: dict[str, float] = {}
        self._runner: threading.Thread | None = None
        self._stopping = threading.Event()
        self._started = False
        self.store_error: str | None = None  # the last failed store write (None: fine)

    # ------------------------------------------------------------ life cycle
    def start(self) -> None:
        """Reload the records of ``<store>/jobs``, queue the unfinished jobs again (in the
        order they were submitted) and start the runner thread."""
        if self._runner is not None:
            raise RuntimeError("a JobManager starts once; make a new one on the same store")
        self.jobs_dir.mkdir(parents=True, exist_ok=True)
        loaded = []
        for folder in sorted(p for p in self.jobs_dir.iterdir() if p.is_dir()):
            path = folder / "record.json"
            if not path.is_file():
                log.warning("%s: no record.json, not a job of this service; ignored", folder)
                continue
            try:
                record = JobRecord.from_json(json.loads(path.read_text()), folder.name)
            except (OSError, ValueError) as exc:  # json.JSONDecodeError is a ValueError
                log.error("%s: unreadable job record, ignored: %s", path, exc)
                continue
            loaded.append(record)
        loaded.sort(key=lambda r: (r.submitted, r.id))
        with self._lock:
            for record in loaded:
                self._records[record.id] = record
                if record.state in ("queued", "running"):
                    if record.state == "running":
                        resumable = (self.jobs_dir / record.id / "checkpoint.h5").is_file()
                        message = "the service stopped during the run; queued again" + (
                            " (resumes from its checkpoint)"
                            if resumable
                            else " (no step had converged: starts afresh)"
                        )
                        try:
                            self._transition(record, state="queued", message=message)
                        except StoreError as exc:  # it stays "running" here and on disk
                            log.error("job %s: not queued again: %s", record.id, exc)
                            continue
                    self._queue.put(record.id)
        log.info("loaded %d job record(s), %d queued", len(loaded), self._queue.qsize())
        self._stopping.clear()
        self._runner = threading.Thread(
            target=self._run_loop, name="fe2dem-api-runner", daemon=True
        )
        self._runner.start()
        self._started = True
        if self.dispatcher is not None and getattr(self.dispatcher, "status", None) is None:
            self.dispatcher.status = self._on_dispatch_status

    def stop(self, timeout: float | None = None) -> bool:
        """Stop the runner: the running job stops after its current solver iteration and is
        recorded ``queued`` (it resumes at the next start); the event streams end.

        Returns whether the runner thread ended within ``timeout`` (default
        ``stop_timeout_s``); if not, its job stays ``running`` on disk and resumes at the
        next start.
        """
        if not self._started:
            return True
        self._stopping.set()
        with self._lock:
            for event in self._cancel.values():
                event.set()
        self._queue.put(None)
        self._runner.join(self.stop_timeout_s if timeout is None else timeout)
        ended = not self._runner.is_alive()
        if not ended:
            log.warning(
                "the running job did not stop within %.0f s; it resumes at the next start",
                self.stop_timeout_s if timeout is None else timeout,
            )
        self.end_streams()
        self._started = False
        return ended

    @property
    def runner_alive(self) -> bool:
        return self._runner is not None and self._runner.is_alive()

    # ------------------------------------------------------------ requests
    def submit(self, job: Job) -> dict:
        """Queue ``job`` (validated); returns its status. Its ``output.folder`` is not used:
        the output is the job folder."""
        job_id = new_job_id()
        folder = self.jobs_dir / job_id
        record = JobRecord(id=job_id, job=job.model_dump(mode="json"))
        try:
            folder.mkdir(parents=True, exist_ok=False)
        except OSError as exc:
            raise self._store_failed(exc.filename or folder, exc) from None
        with self._lock:
            try:
                self._save(record)  # on disk first: a job in memory is a job on disk
            except StoreError:
                shutil.rmtree(folder, ignore_errors=True)
                raise
            self._records[job_id] = record
            self._queue.put(job_id)
            view = record.view()
        log.info("job %s queued (%s)", job_id, job.name)
        return view

    def get(self, job_id: str) -> dict:
        with self._lock:
            return self._record(job_id).view()

    def list(self) -> list[dict]:
        """Every job, in submission order."""
        with self._lock:
            records = sorted(self._records.values(), key=lambda r: (r.submitted, r.id))
            return [r.view() for r in records]

    def cancel(self, job_id: str) -> dict:
        """Cancel a queued job (it never runs) or a running one (it stops after its current
        solver iteration; its committed steps are kept). JobConflict for a finished job."""
        with self._lock:
            record = self._record(job_id)
            if record.state in TERMINAL:
                raise JobConflict(f"job {job_id} is already {record.state}")
            if record.state == "queued":
                self._transition(
                    record,
                    state="cancelled",
                    finished=_now(),
                    message="cancelled before it started",
                    cancel_requested=True,
                )
                self._fan_out(record, "state", record.view())
            else:
                record.cancel_requested = True
                if job_id in self._cancel:  # else the run is ending right now
                    self._cancel[job_id].set()
            return record.view()

    def folder(self, job_id: str) -> Path:
        """The job's folder (UnknownJob if there is no such job)."""
        with self._lock:
            self._record(job_id)
        return self.jobs_dir / job_id

    def job(self, job_id: str) -> dict:
        """The job of ``job_id`` as submitted (UnknownJob if there is no such job)."""
        with self._lock:
            return copy.deepcopy(self._record(job_id).job)

    def workers(self) -> dict:
        """The dispatcher's :meth:`~macro_server.distributed.dispatch.Dispatcher.report`
        (no workers without one)."""
        if self.dispatcher is None:
            return {"workers": []}
        return self.dispatcher.report()

    def workers_alive(self) -> int:
        return len(self.dispatcher.alive()) if self.dispatcher is not None else 0

    # ------------------------------------------------------------ event streams
    def subscribe(self, job_id: str, loop: asyncio.AbstractEventLoop) -> Subscription:
        """A stream of the job's events from now on, with its status as ``snapshot``
        (taken atomically with the registration: no event falls between them)."""
        q: asyncio.Queue = asyncio.Queue(maxsize=self.queue_size)
        sub = _Subscriber(loop, q)
        with self._lock:
            record = self._record(job_id)
            self._subscribers[job_id].append(sub)
            return Subscription(job_id, record.view(), q, sub)

    def unsubscribe(self, subscription: Subscription) -> None:
        with self._lock:
            subs = self._subscribers.get(subscription.job_id, [])
            if subscription._sub in subs:
                subs.remove(subscription._sub)
            if not subs:
                self._subscribers.pop(subscription.job_id, None)

    def end_streams(self) -> None:
        """End every open event stream (the service is stopping)."""
        with self._lock:
            for subs in self._subscribers.values():
                for sub in subs:
                    self._deliver(sub, ("shutdown", {}))

    def _deliver(self, sub: _Subscriber, item) -> None:
        try:
            sub.loop.call_soon_threadsafe(_offer, sub.queue, item)
        except RuntimeError:  # that event loop is closed: the client is gone
            log.debug("event loop of a subscriber is closed")

    def _fan_out(self, record: JobRecord, kind: str, data: dict) -> None:
        """Hand an event to the job's subscribers (caller holds the lock)."""
        for sub in self._subscribers.get(record.id, ()):
            self._deliver(sub, (kind, data))

    # ------------------------------------------------------------ the runner
    def _record(self, job_id: str) -> JobRecord:
        if not valid_job_id(job_id) or job_id not in self._records:
            raise UnknownJob(f"no job {job_id!r}")
        return self._records[job_id]

    def _save(self, record: JobRecord) -> None:
        """Write ``record.json`` (atomic, durable); StoreError if it cannot be written."""
        path = self.jobs_dir / record.id / "record.json"
        try:
            files.write_json(path, record.to_json())
        except OSError as exc:
            raise self._store_failed(path, exc) from None
        self.store_error = None

    def _store_failed(self, path, exc: OSError) -> StoreError:
        error = StoreError(path, exc)
        self.store_error = str(error)
        log.error("%s", error)
        return error

    def _transition(self, record: JobRecord, **changes) -> None:
        """Change ``record`` on disk, then in memory (the caller holds the lock): a failed
        write (StoreError) changes nothing."""
        self._save(dataclasses.replace(record, **changes))
        for name, value in changes.items():
            setattr(record, name, value)

    def _transition_waiting(self, record: JobRecord, when=None, then=None, **changes) -> bool:
        """:meth:`_transition` for the runner: while the store cannot be written it waits
        (0.25 s doubling to 10 s between attempts; the state stays the one on disk, and
        ``/health`` reports the store) and tries again. ``when(record)``, checked under the
        lock before each attempt, may call it off; ``then(record)`` runs under the lock
        after the change. False if called off or the service stopped (nothing changed)."""
        pause = 0.25
        while True:
            with self._lock:
                if when is not None and not when(record):
                    return False
                try:
                    self._transition(record, **changes)
                except StoreError as exc:
                    log.warning("job %s: waiting for the store: %s", record.id, exc)
                else:
                    self._fan_out(record, "state", record.view())
                    if then is not None:
                        then(record)
                    return True
            if self._stopping.wait(pause):
                return False
            pause = min(2 * pause, 10.0)

    def store_status(self) -> str | None:
        """None when the store is writable, else the last write error (path and reason).
        After an error the store is probed again (a small file written and removed)."""
        if self.store_error is not None:
            probe = self.jobs_dir / ".probe"
            try:
                files.write_bytes(probe, b"probe")
                probe.unlink()
            except OSError as exc:
                self._store_failed(exc.filename or probe, exc)
            else:
                self.store_error = None
        return self.store_error

    def _run_loop(self) -> None:
        while True:
            job_id = self._queue.get()
            if job_id is None or self._stopping.is_set():
                return
            with self._lock:
                record = self._records.get(job_id)
                if record is None or record.state != "queued":
                    continue  # cancelled while it waited
            try:
                self._run_one(record)
            except Exception:  # a failure of the manager itself (disk full, ...): keep serving
                log.exception("job %s: the manager failed around the run", job_id)
                try:
                    self._finish(record, "failed", "internal error of the job service; see its log")
                except Exception:  # even the record cannot be written: keep the thread alive
                    log.exception("job %s: could not record the failure", job_id)

    def _run_one(self, record: JobRecord) -> None:
        from macro_server.fe.mesh import MeshError
        from macro_server.job import JobFailed, RemoteContext, run_job

        folder = self.jobs_dir / record.id
        try:
            job = parse_job(record.job, f"jobs/{record.id}/record.json")
        except JobError as exc:
            self._finish(record, "failed", str(exc))
            return
        resume = (folder / "checkpoint.h5").is_file()
        cancel = threading.Event()
        started = self._transition_waiting(
            record,
            # stop() (it stays queued, on disk too) or DELETE may come meanwhile
            when=lambda r: not self._stopping.is_set() and r.state == "queued",
            then=lambda r: self._cancel.__setitem__(r.id, cancel),
            state="running",
            started=_now(),
            finished=None,
            runs=record.runs + 1,
            message="resuming from the checkpoint" if resume else "running",
        )
        if not started:
            return
        log.info("job %s started%s", record.id, " (resume)" if resume else "")
        self._publish(record, force=True)
        remote = None
        if job.material.type == "rve" and self.dispatcher is not None:
            remote = RemoteContext(self.dispatcher, self.store)
        try:
            result = run_job(
                job,
                folder,
                workers=0,
                resume=resume,
                base=folder,
                on_progress=lambda p: self._on_progress(record, p),
                remote=remote,
                cancel=cancel,
            )
        except (JobFailed, MeshError) as exc:
            state, message = "failed", str(exc)
        except Exception as exc:  # a bug or an unexpected failure: the job fails, we go on
            log.exception("job %s raised", record.id)
            state, message = "failed", f"{type(exc).__name__}: {exc}"
        else:
            state = _RUN_STATUS.get(result["status"], "failed")
            message = result["message"]
        finally:
            with self._lock:
                self._cancel.pop(record.id, None)
        if state == "cancelled" and self._stopping.is_set() and not record.cancel_requested:
            state = "queued"
            message = (
                f"interrupted by the service's shutdown ({message}); resumes at the next start"
            )
        self._finish(record, state, message)

    def _finish(self, record: JobRecord, state: str, message: str) -> None:
        """Record the end of a run (waiting for the store while it cannot be written; a
        stop meanwhile leaves the job ``running`` on disk and here: it resumes at the next
        start)."""
        finished = _now() if state in TERMINAL else None
        if not self._transition_waiting(record, state=state, message=message, finished=finished):
            return
        log.info("job %s %s: %s", record.id, state, message)
        self._publish(record, force=True)

    def _on_progress(self, record: JobRecord, progress) -> None:
        from macro_server.distributed.progress import eta_seconds

        data = dataclasses.asdict(progress)
        now = time.monotonic()
        with self._lock:
            if data["phase"] == "solving":  # ETA from λ's rate since solving (re)started
                t0, lam0 = self._solve_start.setdefault(record.id, (now, data["load"]))
                data["eta_s"] = eta_seconds(data["load"], now - t0, lam0)
            phase_changed = data["phase"] != record.progress.get("phase")
            record.progress = data
        self._publish(record, force=phase_changed)

    def _on_dispatch_status(self, text: str) -> None:
        """The dispatcher is waiting for workers: shown as the running job's phase."""
        with self._lock:
            running = [r for r in self._records.values() if r.state == "running"]
            for record in running:
                record.progress = {**record.progress, "phase": text}
        for record in running:
            self._publish(record)

    def _publish(self, record: JobRecord, force: bool = False) -> None:
        """A progress event to the SSE subscribers and on zenoh (rate-limited)."""
        now = time.monotonic()
        with self._lock:
            last = self._last_emit.get(record.id, -math.inf)
            if not force and now - last < self.publish_interval_s:
                return
            self._last_emit[record.id] = now
            view = record.view()
            progress = json_safe(dict(record.progress))  # no NaN on the wire either
            state = record.state
        alive = self.workers_alive()
        with self._lock:
            self._fan_out(record, "progress", {**view, "workers_alive": alive})
        if self.session is None or self.keys is None:
            return
        from micro_worker.service import wire

        try:
            self.session.put(
                self.keys.job_progress(record.id),
                wire.encode(
                    "progress", job=record.id, state=state, **progress, workers_alive=alive
                ),
            )
        except Exception as exc:  # a closed session must not fail the job
            log.warning("job %s: progress not published on zenoh: %s", record.id, exc)

    # ------------------------------------------------------------ misc
    def snapshot(self) -> dict[str, Any]:
        """Counts of jobs by state (for logs and /health)."""
        with self._lock:
            counts = collections.Counter(r.state for r in self._records.values())
        return {s: counts.get(s, 0) for s in STATES}
