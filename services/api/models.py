"""Response models of the REST job service (the request body is
:class:`macro_server.job.schema.Job`)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

JobState = Literal["queued", "running", "done", "failed", "cancelled"]


class ProgressModel(BaseModel):
    """The latest progress of a run (:class:`macro_server.job.Progress`).

    ``residual`` is None before the first solver iteration; ``phase`` is "setup",
    "packing", "solving", a dispatcher status such as "waiting for workers (3 s)", or the
    run's final status."""

    load: float = 0.0
    step: int = 0
    iteration: int = 0
    residual: float | None = None
    points_done: int = 0
    points_total: int = 0
    phase: str = "setup"


class JobSubmitted(BaseModel):
    """Answer to ``POST /jobs``."""

    id: str = Field(description="the job id (letters, digits, '_', '-')")
    state: JobState


class JobStatus(BaseModel):
    """A job's state and latest progress."""

    id: str
    name: str
    state: JobState
    material: str | None = Field(None, description='"rve" or "neo_hooke"')
    submitted: str = Field(description="ISO 8601 UTC")
    started: str | None = Field(None, description="start of its latest run")
    finished: str | None = None
    message: str = ""
    cancel_requested: bool = False
    progress: ProgressModel


class JobList(BaseModel):
    jobs: list[JobStatus] = Field(description="every job, in submission order")


class ResultFile(BaseModel):
    """A file of the job's output, downloadable at ``url``."""

    path: str = Field(description="relative to the job folder")
    bytes: int
    url: str


class JobResult(BaseModel):
    """The run's ``result.json`` (as written by :func:`macro_server.job.run_job`) and links."""

    id: str
    state: JobState
    result: dict[str, Any]
    files: list[ResultFile]


class WorkerModel(BaseModel):
    """A micro worker seen by the dispatcher (liveliness), with its counters."""

    worker: str = Field(description="its name (from its liveliness token)")
    alive: bool = Field(description="its liveliness token is declared (False: it left)")
    in_flight: int = Field(description="batches sent to it and not yet answered or failed")
    served: int = Field(description="batches it answered (since the service started)")
    solved: int = Field(
        0,
        description="RVE solves it answered: the Gauss points of its answered batches "
        "(since the service started)",
    )
    solves_per_s: float = Field(
        0.0,
        description="its RVE solves per second over the last rate_window_s seconds: the "
        "Gauss points of the batches it answered in that window / the window",
    )
    last_seen: float | None = Field(
        None,
        description="when it was last heard of (Unix time, s): its token appeared or "
        "went, or it answered a batch",
    )
    busy_s: float = Field(description="seconds its answered batches took, summed")
    failures: int = Field(description="its failed sends (no reply, timed out, error)")
    quarantined_s: float = Field(
        0.0, description="seconds left of its quarantine (put aside after failing sends)"
    )
    last_error: str | None = Field(None, description="its last failed send: outcome: reason")


class WorkersReport(BaseModel):
    alive: int = Field(description="workers alive now")
    in_flight: int = Field(0, description="batches in flight, over all workers")
    solved: int = Field(0, description="RVE solves answered, over all workers")
    solves_per_s: float = Field(
        0.0,
        description="RVE solves per second over all workers, over the last rate_window_s "
        "seconds (0 when none was answered in it)",
    )
    rate_window_s: float = Field(10.0, description="the window of solves_per_s (s)")
    workers: list[WorkerModel]


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    runner: bool = Field(description="the runner thread is alive")
    store: str | None = Field(
        None, description="None when the job store is writable, else what cannot be written"
    )


class ErrorItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ValidationProblem(BaseModel):
    """A rejected job: one item per wrong field, and the same as text."""

    detail: list[ErrorItem]
    message: str


class Problem(BaseModel):
    detail: str
