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
    message: str = Field(
        "",
        description="the solver's latest message: a step accepted, or rejected and cut "
        'back (e.g. "step 7 rejected at λ 0.31 → 0.35: <reason>; cut back to Δλ 0.02")',
    )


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


# ------------------------------------------------------------------ the dashboard's views
Number = int | float | None  # NaN and ±inf are sent as null (json_safe); integers stay integers


class MeshModel(BaseModel):
    """The reference mesh of a job (``fields/mesh.h5``)."""

    kind: str = Field(description='the element kind ("quad4", "tri3")')
    nodes: list[list[float]] = Field(description="reference node positions (n_nodes, 2)")
    elements: list[list[int]] = Field(description="the nodes of every element")
    outline: list[list[int]] = Field(
        description="every element's corner nodes in boundary order (the polygon to draw)"
    )
    gauss_per_element: int = Field(
        description="Gauss points per element: point g lies in element g // gauss_per_element"
    )
    gauss: list[list[float]] = Field(description="reference Gauss-point positions (n_gp, 2)")


class StepEntry(BaseModel):
    step: int = Field(description="k: fields/step_<k>.h5, the k-th converged step (0-based)")
    load: float = Field(description="its load factor λ")
    attempts: int = Field(description="the attempts it took (rejected ones included)")
    rejected: int = Field(description="its rejected attempts")


class FieldEntry(BaseModel):
    name: str
    label: str
    kind: Literal["real", "category"]
    categories: dict[str, str] | None = Field(
        None, description='kind "category": the label of every code'
    )


class FieldsIndex(BaseModel):
    """The converged steps of a job and the fields of ``/fields/{step}``."""

    steps: list[StepEntry]
    fields: list[FieldEntry]


class StepFields(BaseModel):
    """Every field of one converged step, per Gauss point and per element."""

    step: int
    load: float
    u: list[list[Number]] = Field(description="nodal displacements (n_nodes, 2)")
    gauss: dict[str, list[Number]] = Field(description="every field per Gauss point (n_gp,)")
    element: dict[str, list[Number]] = Field(
        description="every field per element: the mean of its Gauss points (status and "
        "rve_iterations: the largest)"
    )


class GaussPath(BaseModel):
    """One Gauss point over all converged steps."""

    point: int
    element: int
    x: float
    y: float
    steps: list[int]
    load: list[float]
    sigma_xx: list[Number]
    sigma_yy: list[Number]
    sigma_xy: list[Number]
    pressure: list[Number] = Field(description="p = −tr σ / 2")
    q: list[Number] = Field(description="deviatoric stress q = √(3/2) |dev σ| (2D deviator)")
    dev_strain: list[Number]
    vol_strain: list[Number]
    rve_iterations: list[int] | None = Field(None, description="RVE materials only")


class RVEParticles(BaseModel):
    x: list[float]
    y: list[float]
    a: list[float] = Field(description="semi-major axes (disks: radii)")
    b: list[float] = Field(description="semi-minor axes (disks: radii)")
    theta: list[float] = Field(description="rotations (rad)")


class RVEContacts(BaseModel):
    """One entry per touching pair: centre i → centre j (minimum image), its normal force."""

    x0: list[float]
    y0: list[float]
    x1: list[float]
    y1: list[float]
    fn: list[float] = Field(description="normal force of the contact law at the overlap (≥ 0)")
    ft: list[float] = Field(
        description="committed tangential force (the pair's spring, along ẑ × n)"
    )


class RVEFrame(BaseModel):
    constraint: Literal["D", "P", "S"]
    particles: list[int] = Field(description="indices of the frame particles")


class RVESnapshot(BaseModel):
    """The RVE of one Gauss point after one converged step."""

    point: int
    step: int
    load: float
    source: Literal["store", "checkpoint"]
    shape: Literal["disk", "ellipse"]
    cell: list[list[float]] = Field(description="current cell h = F H (columns: cell vectors)")
    F: list[list[float]]
    particles: RVEParticles
    contacts: RVEContacts
    frame: RVEFrame | None
    sigma: list[list[Number]] = Field(description="the Gauss point's Cauchy stress")


class SolverMessage(BaseModel):
    step: int = Field(description="the converged step it belongs to")
    load: float
    kind: Literal["accepted", "rejected", "fallback"]
    text: str


class SolverMessages(BaseModel):
    messages: list[SolverMessage] = Field(description="from the step list, newest last")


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
