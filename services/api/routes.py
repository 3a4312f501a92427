"""Path operations of the REST job service.

=========================================  =================================================
``POST /jobs``                             queue a job (the job file's schema as JSON)
``POST /jobs/toml``                        queue a job given as the TOML job file itself
``GET /jobs``                              every job with its state
``GET /jobs/{id}``                         state and latest progress
``GET /jobs/{id}/events``                  server-sent events: progress, state; ends with the job
``GET /jobs/{id}/result``                  the run's ``result.json`` and links to its files
``GET /jobs/{id}/files/{path}``            one file of the job folder
``GET /jobs/{id}/mesh``                    the reference mesh and Gauss points
``GET /jobs/{id}/fields``                  the converged steps and the field names
``GET /jobs/{id}/fields/{step}``           every field of one converged step
``GET /jobs/{id}/gauss/{point}``           one Gauss point over the converged steps
``GET /jobs/{id}/rve/{point}?step=k``      one RVE after a converged step
``GET /jobs/{id}/messages``                the solver's messages (accepted, rejected steps)
``DELETE /jobs/{id}``                      cancel (committed steps are kept)
``GET /workers``                           the micro workers seen by the dispatcher
``GET /health``                            liveness (no token needed)
=========================================  =================================================

Jobs submitted over REST must use a rectangle mesh: a Gmsh mesh names a file on the
server's disk, which a client has no business choosing, so it is refused (422).  The job's
``output.folder`` is ignored: the output is the job folder ``<store>/jobs/<id>/``.
"""

from __future__ import annotations

import asyncio
import json
import os
import tomllib
from collections.abc import AsyncIterable
from pathlib import Path, PurePosixPath
from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent
from pydantic import ValidationError

from macro_server.job.schema import Job
from services.api.deps import JobId, ManagerDep, SettingsDep, require_token
from services.api.fields import JobFileError, JobFiles
from services.api.manager import TERMINAL, JobConflict, Subscription, job_size, json_safe
from services.api.models import (
    FieldsIndex,
    GaussPath,
    Health,
    JobList,
    JobResult,
    JobStatus,
    JobSubmitted,
    MeshModel,
    Problem,
    RVESnapshot,
    SolverMessages,
    StepFields,
    ValidationProblem,
    WorkerModel,
    WorkersReport,
)

# routes needing the token (when one is set); /health and the docs are open
router = APIRouter(
    dependencies=[Depends(require_token)],
    responses={401: {"model": Problem, "description": "missing or wrong token"}},
)
open_router = APIRouter()


def rejection(loc: list, msg: str, kind: str) -> JSONResponse:
    """A 422 answer in the shape of the validation errors."""
    where = ".".join(str(p) for p in loc) or "(top level)"
    return JSONResponse(
        status_code=422,
        content={"detail": [{"loc": loc, "msg": msg, "type": kind}], "message": f"{where}: {msg}"},
    )


SUBMIT_RESPONSES = {
    422: {
        "model": ValidationProblem,
        "description": "a wrong field, a Gmsh mesh, or a job above --max-job-size or "
        "--max-job-memory-mb",
    },
    413: {"model": Problem, "description": "body above --max-body-bytes"},
    503: {"model": Problem, "description": "the job store cannot be written"},
    507: {"model": Problem, "description": "the job store is full"},
}
TOML_TYPES = ("application/toml", "text/toml")


@router.post(
    "/jobs",
    status_code=status.HTTP_201_CREATED,
    response_model=JobSubmitted,
    responses=SUBMIT_RESPONSES,
)
def submit_job(job: Job, manager: ManagerDep, settings: SettingsDep, response: Response):
    """Queue a job. The body is the TOML job file's content as JSON (``tomllib`` output).

    The job runs in the folder ``<store>/jobs/<id>/`` (its ``output.folder`` is ignored);
    jobs run one at a time, in submission order."""
    return _queue(job, manager, settings, response)


@router.post(
    "/jobs/toml",
    status_code=status.HTTP_201_CREATED,
    response_model=JobSubmitted,
    responses={
        **SUBMIT_RESPONSES,
        415: {"model": Problem, "description": "Content-Type is not application/toml"},
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/toml": {"schema": {"type": "string"}}},
        }
    },
)
async def submit_job_toml(
    request: Request, manager: ManagerDep, settings: SettingsDep, response: Response
):
    """Queue a job given as the TOML job file itself (``Content-Type: application/toml``,
    UTF-8), as the dashboard sends it: the same schema, limits and 422 answers as
    ``POST /jobs`` (a TOML syntax error is a 422 at the top level naming its line and
    column)."""
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if kind not in TOML_TYPES:
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            f"Content-Type {kind or '(none)'!r}: this route takes the TOML job file as "
            "application/toml (POST /jobs takes it as JSON)",
        )
    raw = await request.body()
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        return rejection(
            [], f"the TOML file is not UTF-8 ({exc.reason} at byte {exc.start})", "toml"
        )
    except tomllib.TOMLDecodeError as exc:
        return rejection([], f"not a TOML file: {exc}", "toml")
    try:
        job = Job.model_validate(data)
    except ValidationError as exc:
        # the 422 of POST /jobs (app._validation_problem), locations below "body"
        errors = [{**e, "loc": ("body", *e["loc"])} for e in exc.errors()]
        raise RequestValidationError(errors) from None
    return await asyncio.to_thread(_queue, job, manager, settings, response)


def _queue(job: Job, manager, settings, response: Response):
    """The checks of a valid job (rectangle mesh, size, memory) and its submission."""
    if job.mesh.type != "rectangle":
        return rejection(
            ["mesh", "type"],
            "a Gmsh mesh is not accepted over REST (the file "
            "would be on the server); use a rectangle mesh or `fe2dem run`",
            "gmsh_refused",
        )
    size = job_size(job)
    if size.total > settings.max_job_size:
        return rejection(
            ["mesh"],
            f"job size {size.total} (elements {size.elements} × Gauss "
            f"points per element {size.points_per_element} × particles per RVE "
            f"{size.particles}) exceeds the limit {settings.max_job_size} "
            f"(--max-job-size)",
            "job_too_large",
        )
    limit = settings.max_job_memory_mb << 20
    if size.estimated_bytes > limit:
        return rejection(
            ["mesh"],
            f"job memory estimated at {size.estimated_bytes / 2**20:.0f} MiB ({size.elements} "
            f"elements, {size.elements * size.points_per_element} Gauss points × "
            f"{size.particles} particles) exceeds the limit {settings.max_job_memory_mb} MiB "
            f"(--max-job-memory-mb)",
            "job_too_large",
        )
    view = manager.submit(job)
    response.headers["Location"] = f"/jobs/{view['id']}"
    return {"id": view["id"], "state": view["state"]}


@router.get("/jobs", response_model=JobList)
def list_jobs(manager: ManagerDep):
    """Every job (queued, running and finished), in submission order."""
    return {"jobs": manager.list()}


@router.get("/jobs/{job_id}", response_model=JobStatus, responses={404: {"model": Problem}})
def get_job(job_id: JobId, manager: ManagerDep):
    """A job's state and its latest progress."""
    return manager.get(job_id)


@router.delete(
    "/jobs/{job_id}",
    response_model=JobStatus,
    responses={
        404: {"model": Problem},
        409: {"model": Problem, "description": "the job has finished"},
        503: {"model": Problem, "description": "the job store cannot be written"},
        507: {"model": Problem, "description": "the job store is full"},
    },
)
def cancel_job(job_id: JobId, manager: ManagerDep):
    """Cancel a job: a queued one never runs; a running one stops after its current solver
    iteration with state "cancelled" (its converged steps, checkpoint and fields are kept).
    The answer is the state right after the request (a running job shows
    ``cancel_requested``)."""
    try:
        return manager.cancel(job_id)
    except JobConflict as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None


async def job_subscription(job_id: JobId, manager: ManagerDep) -> AsyncIterable[Subscription]:
    """The job's event stream, released when the response ends (or the client leaves)."""
    subscription = manager.subscribe(job_id, asyncio.get_running_loop())
    try:
        yield subscription
    finally:
        manager.unsubscribe(subscription)


@router.get(
    "/jobs/{job_id}/events", response_class=EventSourceResponse, responses={404: {"model": Problem}}
)
async def job_events(
    subscription: Annotated[Subscription, Depends(job_subscription)],
) -> AsyncIterable[ServerSentEvent]:
    """Server-sent events of a job: first ``state`` (its status now), then ``progress``
    events (at most 5 per second) and a ``state`` event at every change of state; the
    stream ends after the ``state`` event of a finished job (done, failed, cancelled).
    ``data`` is the job status as in ``GET /jobs/{id}`` (progress events add
    ``workers_alive``)."""
    snapshot = subscription.snapshot
    yield ServerSentEvent(event="state", data=snapshot)
    if snapshot["state"] in TERMINAL:
        return
    while True:
        kind, data = await subscription.queue.get()
        if kind == "shutdown":
            yield ServerSentEvent(
                event="shutdown",
                data={"id": subscription.job_id, "message": "the service is stopping"},
            )
            return
        yield ServerSentEvent(event=kind, data=data)
        if kind == "state" and data["state"] in TERMINAL:
            return


def _result_files(folder: Path, job_id: str) -> list[dict]:
    """The job's output files (the RVE store ``rve/`` and temporary files left out)."""
    files = []
    for root, dirs, names in os.walk(folder):
        rel_root = Path(root).relative_to(folder)
        if rel_root == Path("."):
            dirs[:] = [d for d in dirs if d != "rve"]
        dirs.sort()
        for name in sorted(names):
            if name.endswith(".tmp"):
                continue
            rel = (rel_root / name).as_posix()
            files.append(
                {
                    "path": rel,
                    "bytes": (Path(root) / name).stat().st_size,
                    "url": f"/jobs/{job_id}/files/{rel}",
                }
            )
    return files


@router.get(
    "/jobs/{job_id}/result",
    response_model=JobResult,
    responses={
        404: {"model": Problem, "description": "no such job, or it ended without a result"},
        409: {"model": Problem, "description": "the job has not finished"},
    },
)
def job_result(job_id: JobId, manager: ManagerDep):
    """The run's ``result.json`` (status, message, steps with reactions and displacements,
    the Gauss-point fields of the last converged step) and links to the files of the job
    folder (fields, XDMF, load–displacement CSV, checkpoint, figures)."""
    view = manager.get(job_id)
    if view["state"] not in TERMINAL:
        raise HTTPException(
            status.HTTP_409_CONFLICT, f"job {job_id} is {view['state']}: no result yet"
        )
    folder = manager.folder(job_id)
    path = folder / "result.json"
    if not path.is_file():
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"job {job_id} is {view['state']} without a result: {view['message']}",
        )
    result = json_safe(json.loads(path.read_text()))
    return {
        "id": job_id,
        "state": view["state"],
        "result": result,
        "files": _result_files(folder, job_id),
    }


@router.get(
    "/jobs/{job_id}/files/{path:path}",
    response_class=FileResponse,
    responses={404: {"model": Problem}},
)
def job_file(job_id: JobId, path: str, manager: ManagerDep):
    """One file of the job folder (as linked by ``/result``). The path is relative to the
    job folder and can never leave it (no ``..``, no absolute path, symbolic links
    resolved)."""
    folder = manager.folder(job_id).resolve()
    missing = HTTPException(status.HTTP_404_NOT_FOUND, f"no file {path!r} in job {job_id}")
    parts = PurePosixPath(path).parts
    if not path or "\x00" in path or "\\" in path or path.startswith("/") or ".." in parts:
        raise missing
    target = (folder / path).resolve()
    if (
        not target.is_relative_to(folder)
        or target == folder
        or not target.is_file()
        or target.name.endswith(".tmp")
    ):
        raise missing
    return FileResponse(target, filename=target.name)


# ------------------------------------------------------------------ the dashboard's views
VIEW_RESPONSES = {
    404: {"model": Problem, "description": "no such job, or not there (yet)"},
    409: {"model": Problem, "description": "a file of the job is altered or unreadable"},
}
RANGE_RESPONSES = {
    **VIEW_RESPONSES,
    422: {"model": Problem, "description": "a step or point outside the job's range"},
}


def _view(job_id: str, manager, read):
    """``read(JobFiles)`` of the job's folder, JSON-safe; its errors as answers naming the
    parameter or the file (the service goes on)."""
    files = JobFiles(manager.folder(job_id), job_id, manager.job(job_id))
    try:
        return json_safe(read(files))
    except JobFileError as exc:
        raise HTTPException(exc.status, exc.detail) from None


@router.get("/jobs/{job_id}/mesh", response_model=MeshModel, responses=VIEW_RESPONSES)
def job_mesh(job_id: JobId, manager: ManagerDep):
    """The job's reference mesh (nodes, elements, their outlines) and its Gauss points
    (from ``fields/mesh.h5``, written at the run's start)."""
    return _view(job_id, manager, JobFiles.mesh)


@router.get(
    "/jobs/{job_id}/fields",
    response_model=FieldsIndex,
    response_model_exclude_none=True,
    responses=VIEW_RESPONSES,
)
def job_fields(job_id: JobId, manager: ManagerDep):
    """The converged steps so far (load, attempts, rejected attempts) and the fields of
    ``/fields/{step}`` (the RVE ones for RVE materials; ``status`` is a category)."""
    return _view(job_id, manager, JobFiles.fields)


@router.get("/jobs/{job_id}/fields/{step}", response_model=StepFields, responses=RANGE_RESPONSES)
def job_step_fields(job_id: JobId, step: int, manager: ManagerDep):
    """Every field of converged step ``step`` (0: the unloaded state) per Gauss point and
    per element, and the nodal displacements."""
    return _view(job_id, manager, lambda files: files.step_fields(step))


@router.get(
    "/jobs/{job_id}/gauss/{point}",
    response_model=GaussPath,
    response_model_exclude_none=True,
    responses=RANGE_RESPONSES,
)
def job_gauss_path(job_id: JobId, point: int, manager: ManagerDep):
    """Gauss point ``point`` over all converged steps: stresses, p, q, strains (and the RVE
    relaxation iterations)."""
    return _view(job_id, manager, lambda files: files.gauss_path(point))


@router.get("/jobs/{job_id}/rve/{point}", response_model=RVESnapshot, responses=RANGE_RESPONSES)
def job_rve(
    job_id: JobId,
    point: int,
    manager: ManagerDep,
    step: Annotated[int | None, Query(description="a converged step (default: the latest)")] = None,
):
    """The RVE of Gauss point ``point`` after converged step ``step``: particles, contacts
    with their normal forces, cell, frame and the point's stress (RVE jobs; from the job's
    RVE store, or for an in-process run from its checkpoint: the latest step only)."""
    return _view(job_id, manager, lambda files: files.rve(point, step))


@router.get("/jobs/{job_id}/messages", response_model=SolverMessages, responses=VIEW_RESPONSES)
def job_messages(job_id: JobId, manager: ManagerDep):
    """The solver's messages of the converged steps (each accepted step, its rejected
    attempts, its RVE fallbacks), from the step list, newest last."""
    return _view(job_id, manager, JobFiles.messages)


@router.get("/workers", response_model=WorkersReport)
def workers(manager: ManagerDep):
    """The micro workers the dispatcher knows (found by their liveliness tokens)."""
    report = manager.workers()
    infos = [WorkerModel(**w) for w in report["workers"]]
    return {
        "alive": sum(w.alive for w in infos),
        "in_flight": sum(w.in_flight for w in infos),
        "solved": sum(w.solved for w in infos),
        "solves_per_s": sum(w.solves_per_s for w in infos),
        **({"rate_window_s": report["rate_window_s"]} if "rate_window_s" in report else {}),
        "workers": infos,
    }


@open_router.get("/health", response_model=Health)
def health(manager: ManagerDep):
    """Liveness: the service answers, its runner thread is alive and the job store is
    writable (no token needed)."""
    alive = manager.runner_alive
    store = manager.store_status()
    return {
        "status": "ok" if alive and store is None else "degraded",
        "runner": alive,
        "store": store,
    }
