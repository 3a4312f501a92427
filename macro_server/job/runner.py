"""Run a job (:class:`macro_server.job.schema.Job`) on this machine: build, solve, write, resume.

Data flow of one run::

    job → mesh, boundary conditions, material (NeoHooke or the RVE material)
        → solve_path (Newton / modified Newton / dynamic relaxation, cut-back)
        → per converged step: checkpoint.h5 (atomic), fields/step_<k>.h5 + fields.xdmf, load CSV
        → result.json, figures

Output contract (``DIR/result.json``)::

    {"status": "done" | "failed", "message": str, "criteria": str,
     "steps": [{"load": λ, "iterations": n, "rve_solves": m, "wall_s": t,
                "attempts": k, "rve_fallbacks": f, "reactions": {"<node set>": [Rx, Ry]},
                "displacements": {"<node set>": [ux, uy]}}, ...],
     "gauss": {"x": [...], "y": [...], "F": [...], "P": [...], "sigma": [...],
               "dev_strain": [...], "vol_strain": [...]}}

``steps`` lists the converged steps (the unloaded state λ = 0 first); ``iterations`` are
the solver's corrections of the accepted attempt, ``rve_solves`` the RVE stress
relaxations of all attempts of the step (rejected ones included; the tangent's extra
relaxations are not counted), ``rve_fallbacks`` those of them whose stress came from the
relaxation's fallback method (``material.fallback_method``), ``wall_s`` the wall time.
``gauss`` is the last converged
step; ``displacements`` the mean displacement of each Dirichlet node set.

Resume: after every converged step the committed state (λ, u, every RVE's state, the
stepper's next Δλ and the step list) is written to ``checkpoint.h5`` through a temporary
file and a rename, so an interruption at any moment leaves the last converged step
readable; ``resume=True`` continues from it and takes the same steps as an uninterrupted
run (the RVE relaxations are deterministic and the HDF5 round trip is bitwise).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import h5py
import numpy as np

from macro_server.distributed.errors import DispatchCancelled, DispatchError
from macro_server.fe.bc import Dirichlet, Pressure
from macro_server.fe.element_types import fbar_types
from macro_server.fe.elements import deformation_gradients
from macro_server.fe.material import NeoHooke
from macro_server.fe.mesh import MeshError, read_gmsh, rectangle
from macro_server.fe.problem import Problem, evaluate
from macro_server.fe.solvers import (
    EquilibriumState,
    Tolerances,
    dynamic_relaxation,
    modified_newton,
    newton,
    reference_tangent,
    retried,
    solve_path,
)
from macro_server.job.output import (
    FieldWriter,
    hencky_strains,
    plot_deformed_mesh,
    plot_load_displacement,
    plot_rve,
    write_load_csv,
)
from macro_server.job.schema import Job
from macro_server.rve.material import RVEMaterial
from macro_server.rve.remote import RemoteRVEMaterial, StoredState
from macro_server.rve.setup import build_rve_material
from micro_worker.dem.state import StateFormatError, load_state, save_state
from micro_worker.service.store import RVEStore, StoreError

log = logging.getLogger("fe2dem.job")

CHECKPOINT_FORMAT = 1


class JobFailed(RuntimeError):
    """The job could not be set up (mesh, sets, packing); the message says why."""


@dataclass
class RemoteContext:
    """Run the RVE material on zenoh micro workers instead of in this process.

    dispatcher : a :class:`macro_server.distributed.dispatch.Dispatcher` on an open session;
    root : the workers' store root (their ``--store``); the job's output folder must lie
    inside it, and its RVE store is ``<out>/rve``;  keep_steps : committed RVE steps kept
    (None: all);  batch_points : Gauss points per batch (None: automatic).
    """

    dispatcher: object
    root: Path
    keep_steps: int | None = None
    batch_points: int | None = None


@dataclass
class Progress:
    """What a progress display receives (see :func:`run_job`'s ``on_progress``)."""

    load: float = 0.0
    step: int = 0
    iteration: int = 0
    residual: float = math.nan
    points_done: int = 0
    points_total: int = 0
    phase: str = "setup"


# ------------------------------------------------------------------ set-up
def build_mesh(job: Job, base: Path):
    m = job.mesh
    if m.type == "rectangle":
        try:
            return rectangle(
                m.width, m.height, m.nx, m.ny, kind=m.element, origin=m.origin, pattern=m.pattern
            )
        except MeshError as exc:
            raise JobFailed(f"mesh: {exc}") from None
    path = Path(m.file)
    return read_gmsh(path if path.is_absolute() else base / path)


def _constant(value):
    return lambda lam: value


def build_problem(job: Job, mesh, material) -> Problem:
    """Problem from the job's boundary conditions (KeyError-free: unknown sets → JobFailed)."""
    dirichlet = []
    for k, bc in enumerate(job.bc.displacement):
        if bc.set not in mesh.node_sets:
            raise JobFailed(
                f"bc.displacement[{k}].set = {bc.set!r}: no such node set; the mesh "
                f"has {sorted(mesh.node_sets)}"
            )
        dirichlet.append(Dirichlet(bc.set, "xy".index(bc.component), bc.value))
    pressures = []
    for k, bc in enumerate(job.bc.pressure):
        if bc.set not in mesh.edge_sets:
            raise JobFailed(
                f"bc.pressure[{k}].set = {bc.set!r}: no such edge set; the mesh has "
                f"{sorted(mesh.edge_sets)}"
            )
        pressures.append(
            Pressure(bc.set, bc.value if bc.ramp else _constant(bc.value), follower=bc.follower)
        )
    if job.mesh.fbar and not mesh.element_type.fbar:
        raise JobFailed(
            f"mesh.fbar = true applies to {' and '.join(fbar_types())} meshes; this mesh has "
            f"{mesh.kind} elements"
        )
    try:
        return Problem(mesh, material, dirichlet=dirichlet, pressures=pressures, fbar=job.mesh.fbar)
    except (KeyError, ValueError) as exc:
        raise JobFailed(f"boundary conditions: {exc}") from None


def build_material(
    job: Job, n_elements: int, points_per_element: int, workers: int, on_packing=None
):
    spec = job.material
    if spec.type == "neo_hooke":
        return NeoHooke(spec.mu, spec.lam)
    try:
        return build_rve_material(
            spec, n_elements, points_per_element, workers=workers, on_packing=on_packing
        )
    except RuntimeError as exc:  # packing generation did not reach the target
        raise JobFailed(f"material: {exc}") from None
    except ValueError as exc:
        raise JobFailed(str(exc)) from None


def with_fallback(primary, fallback):
    """A step solver that retries a step by ``fallback`` (from the same committed state) when
    ``primary`` did not converge for a reason other than a material failure — a material
    failure is the cut-back's business. Iterations and material calls of both attempts are
    counted in the result; its message says which solver converged."""

    def solver(problem, start, lam, on_iteration=None):
        first = primary(problem, start, lam, on_iteration=on_iteration)
        if first.converged or first.material_failed:
            return first
        second = fallback(problem, start, lam, on_iteration=on_iteration)
        return retried(first, second, f"{second.message} (by the fallback, after: {first.message})")

    return solver


def build_solver(job: Job, problem: Problem):
    s = job.solver
    tol = Tolerances(rtol=s.rtol, utol=s.utol)
    if s.method == "newton":
        solver = partial(newton, tol=tol, max_iter=s.max_iter)
    elif s.method == "modified_newton":
        solver = partial(
            modified_newton,
            tol=tol,
            max_iter=s.max_iter,
            reference=reference_tangent(problem),
            anderson=s.anderson,
            tangent=s.tangent,
        )
    else:
        solver = partial(dynamic_relaxation, tol=tol, max_iter=s.max_iter)
    if s.fallback == "dynamic_relaxation" and s.method != "dynamic_relaxation":
        solver = with_fallback(
            solver, partial(dynamic_relaxation, tol=tol, max_iter=s.fallback_max_iter)
        )
    return solver, tol


def job_digest(job: Job) -> str:
    """Hash of everything that determines the numbers (the output folder excluded).

    Fields at their defaults are left out, so that a field added later with a default
    that keeps the old behaviour does not invalidate existing checkpoints."""
    data = job.model_dump(mode="json", exclude_defaults=True)
    data.pop("output", None)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


# ------------------------------------------------------------------ checkpoint
def _write_checkpoint(
    path: Path, digest: str, lam: float, next_step: float, u: np.ndarray, states, steps: list
):
    tmp = path.with_suffix(".h5.tmp")
    with h5py.File(tmp, "w") as fh:
        fh.attrs["format"] = "fe2dem.checkpoint"
        fh.attrs["format_version"] = CHECKPOINT_FORMAT
        fh.attrs["job_digest"] = digest
        fh.attrs["lam"] = lam
        fh.attrs["next_step"] = next_step
        fh.attrs["steps"] = json.dumps(steps)
        fh.create_dataset("u", data=u)
        if states is not None and isinstance(states[0], StoredState):
            fh.attrs["store_step"] = states[0].step  # the states are in the job's RVE store
        elif states is not None:
            g = fh.create_group("rve")
            for k, state in enumerate(states):
                save_state(g.create_group(str(k)), state)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read_checkpoint(path: Path, digest: str, n_points: int, stateful: bool):
    try:
        with h5py.File(path, "r") as fh:
            if fh.attrs.get("format") != "fe2dem.checkpoint":
                raise JobFailed(f"{path}: not an fe2dem checkpoint")
            if int(fh.attrs.get("format_version", -1)) != CHECKPOINT_FORMAT:
                raise JobFailed(
                    f"{path}: checkpoint format_version "
                    f"{fh.attrs.get('format_version')} is not {CHECKPOINT_FORMAT}"
                )
            if fh.attrs["job_digest"] != digest:
                raise JobFailed(
                    f"{path}: the checkpoint belongs to another job (the job file "
                    f"changed); remove it or run without --resume"
                )
            lam = float(fh.attrs["lam"])
            next_step = float(fh.attrs["next_step"])
            steps = json.loads(fh.attrs["steps"])
            u = np.array(fh["u"])
            states = None
            if stateful and "store_step" in fh.attrs:
                states = int(fh.attrs["store_step"])
            elif stateful:
                g = fh["rve"]
                if len(g) != n_points:
                    raise JobFailed(f"{path}: {len(g)} RVE states for {n_points} Gauss points")
                states = [load_state(g[str(k)]) for k in range(n_points)]
    except (OSError, KeyError, StateFormatError) as exc:
        raise JobFailed(f"{path}: cannot resume from this checkpoint ({exc})") from None
    return lam, next_step, u, states, steps


# ------------------------------------------------------------------ one run
@dataclass
class _StepTally:
    attempts: int = 0
    rve_solves: int = 0
    fallbacks_before: int = 0
    t0: float = field(default_factory=time.perf_counter)


def _gauss_block(problem: Problem, u: np.ndarray, response) -> dict:
    kin = problem.kinematics
    F = deformation_gradients(kin, u)
    P = np.asarray(response.P)
    J = np.linalg.det(F)
    sigma = getattr(response, "sigma", None)
    if sigma is None:
        sigma = np.einsum("nij,nkj->nik", P, F) / J[:, None, None]
    vol, dev = hencky_strains(F)
    return {
        "x": kin.points[:, 0],
        "y": kin.points[:, 1],
        "F": F,
        "P": P,
        "sigma": np.asarray(sigma),
        "vol_strain": vol,
        "dev_strain": dev,
    }


def _set_displacements(problem: Problem, u: np.ndarray) -> dict:
    out = {}
    U = u.reshape(-1, 2)
    for bc in problem.dirichlet:
        nodes = np.asarray(problem.mesh.node_sets[bc.node_set])
        out[bc.node_set] = U[nodes].mean(axis=0).tolist()
    return out


def run_job(
    job: Job,
    out: Path | None = None,
    workers: int = 1,
    resume: bool = False,
    base: Path | None = None,
    on_progress=None,
    stop_after: int | None = None,
    remote: RemoteContext | None = None,
    cancel=None,
) -> dict:
    """Run ``job``; returns the result.json mapping (also written to ``out``).

    workers : local RVE worker processes (0/1: in this process); ignored with ``remote``.
    remote : evaluate the RVEs on zenoh micro workers (:class:`RemoteContext`).
    cancel : a ``threading.Event``; when set the run stops after the current solver
        iteration with status "cancelled" (committed steps are kept, resumable).
    resume : continue from ``out/checkpoint.h5`` (JobFailed if it is missing or foreign).
    base : folder relative paths of the job (a Gmsh file) are resolved against.
    on_progress(Progress) : called at set-up, after every solver iteration and step.
    stop_after : stop (status "interrupted") after this many new converged steps — a
        deterministic stand-in for an interruption, used by the resume test.
    """
    out = Path(out if out is not None else job.output.folder)
    out.mkdir(parents=True, exist_ok=True)
    base = Path(base) if base is not None else Path.cwd()
    progress = Progress()

    def tell(**changes):
        for k, v in changes.items():
            setattr(progress, k, v)
        if on_progress is not None:
            on_progress(progress)

    mesh = build_mesh(job, base)
    n_el = mesh.n_elements
    per_el = mesh.element_type.n_gauss  # the Problem builds the kinematics once, later
    n_points = n_el * per_el
    tell(phase="packing", points_total=n_points)
    material = build_material(
        job,
        n_el,
        per_el,
        0 if remote is not None else workers,
        on_packing=lambda k, total: tell(points_done=k),
    )
    if remote is not None and isinstance(material, RVEMaterial):
        material = _remote_material(material, out, remote, resume, cancel)
    if isinstance(material, (RVEMaterial, RemoteRVEMaterial)):
        material.progress = lambda done, total: tell(points_done=done, points_total=total)
    try:
        return _run(job, out, mesh, material, resume, tell, stop_after, cancel)
    except (DispatchError, StoreError) as exc:  # before the first step (set-up evaluations)
        status = "cancelled" if isinstance(exc, DispatchCancelled) else "failed"
        return _early_result(out, job, status, f"{status} before a step was solved: {exc}")
    finally:
        if isinstance(material, (RVEMaterial, RemoteRVEMaterial)):
            material.close()


def _early_result(out: Path, job: Job, status: str, message: str) -> dict:
    """result.json of a run that ended before solving a step (committed steps of an earlier
    run, if any, stay in the checkpoint; a resumed run rewrites this file)."""
    result = {"status": status, "message": message, "job": job.name, "steps": [], "gauss": None}
    _write_result(out, result)
    return result


def _write_result(out: Path, result: dict) -> None:
    """result.json, written through a temporary file and a rename."""
    tmp = out / "result.json.tmp"
    tmp.write_text(json.dumps(result))
    os.replace(tmp, out / "result.json")


def _remote_material(
    local: RVEMaterial, out: Path, remote: RemoteContext, resume: bool, cancel=None
):
    """The remote twin of ``local``; a fresh run (re)creates the job's RVE store."""
    try:
        job_path = out.resolve().relative_to(Path(remote.root).resolve()).as_posix()
    except ValueError:
        raise JobFailed(
            f"output folder {out} is not inside the workers' store root {remote.root}"
        ) from None
    store = RVEStore(out / "rve")
    if not resume:
        if store.folder.exists():
            shutil.rmtree(store.folder)
        frames = local.frames if local.frames is not None else None
        store.create(local.params, frames, local.tangent, local.initial)
    return RemoteRVEMaterial(
        store,
        job_path,
        remote.dispatcher,
        local.n_points,
        local.params,
        batch_points=remote.batch_points,
        keep_steps=remote.keep_steps,
        cancel=cancel,
    )


class _Recording:
    """The material, remembering its last response (the fields of a converged step are
    those of the solver's last material call, made at the accepted iterate)."""

    def __init__(self, material):
        self.inner = material
        self.name = material.name
        self.last = None
        self.fallbacks = 0  # RVE relaxations whose fallback method gave the stress

    def initial_states(self, n_points):
        return self.inner.initial_states(n_points)

    def __getattr__(self, name):  # commit (states kept elsewhere), load_state, ...
        return getattr(self.inner, name)

    def evaluate(self, F, committed_states, need_tangent=True):
        self.last = self.inner.evaluate(F, committed_states, need_tangent=need_tangent)
        used = getattr(self.last, "fallbacks", None)
        self.fallbacks += int(np.sum(used)) if used is not None else 0
        return self.last


def _run(job, out, mesh, material, resume, tell, stop_after, cancel) -> dict:
    recorder = _Recording(material)
    problem = build_problem(job, mesh, recorder)
    n_points = problem.kinematics.n_points
    stateful = isinstance(material, (RVEMaterial, RemoteRVEMaterial))
    digest = job_digest(job)
    checkpoint = out / "checkpoint.h5"
    fields = FieldWriter(out, mesh)
    steps_nominal = job.solver.steps
    targets = np.linspace(0.0, 1.0, steps_nominal + 1)[1:]
    dlam_min = job.solver.min_step / steps_nominal

    if resume:
        if not checkpoint.exists():
            raise JobFailed(f"--resume: no checkpoint in {out}")
        lam, next_step, u, states, steps = _read_checkpoint(checkpoint, digest, n_points, stateful)
        if not stateful:
            states = material.initial_states(n_points)
        elif isinstance(states, int) != isinstance(material, RemoteRVEMaterial):
            raise JobFailed(
                f"{checkpoint}: written by a run with{'' if isinstance(states, int) else 'out'}"
                f" remote workers; resume it the same way"
            )
        elif isinstance(states, int):  # the RVE states are in the store at that step
            try:
                material.store.discard_after(states)
            except StoreError as exc:
                raise JobFailed(f"cannot resume: {exc}") from None
            states = material.states_at(states)
        fields.truncate(len(steps))
        start = EquilibriumState(lam, u, states)
    else:
        states = material.initial_states(n_points)
        start = EquilibriumState(0.0, np.zeros(problem.n_dofs), states)
        next_step = math.nan
        steps = []
    tell(phase="solving")
    solver, tol = build_solver(job, problem)
    criteria = tol.describe(job.solver.method != "dynamic_relaxation")

    def write_step(lam, u, response, record_info):
        gauss = _gauss_block(problem, u, response)
        if stateful:
            gauss["contacts"] = np.asarray(response.contacts)
            gauss["iterations"] = np.asarray(response.iterations)
            gauss["coordination"] = 2.0 * np.asarray(response.contacts) / response.n_particles
        fields.write_step(len(steps), lam, u, gauss, problem.kinematics.points_per_element)
        steps.append(record_info)
        write_load_csv(out / "load_displacement.csv", steps)
        return gauss

    if not steps:  # the unloaded state: λ = 0 evaluated once (the RVEs' initial stress)
        t0 = time.perf_counter()
        ev = evaluate(problem, start.u, 0.0, start.material_states, need_tangent=False)
        if not ev.response.ok:
            raise JobFailed(
                f"the unloaded state does not evaluate: {ev.response.failure_summary()}"
            )
        info = {
            "load": 0.0,
            "iterations": 0,
            "rve_solves": n_points if stateful else 0,
            "attempts": 1,
            "rve_fallbacks": recorder.fallbacks,
            "wall_s": time.perf_counter() - t0,
            "reactions": {k: v.tolist() for k, v in problem.reactions(ev.residual).items()},
            "displacements": _set_displacements(problem, start.u),
        }
        write_step(0.0, start.u, ev.response, info)
        _write_checkpoint(
            checkpoint,
            digest,
            0.0,
            math.nan,
            start.u,
            start.material_states if stateful else None,
            steps,
        )

    tally = _StepTally()
    new_steps = 0

    class _Stop(Exception):
        pass

    class _Cancelled(Exception):
        pass

    def on_iteration(info):
        tell(iteration=info.iteration, residual=info.residual_norm)
        if cancel is not None and cancel.is_set():
            raise _Cancelled

    def on_step(record):
        nonlocal tally, new_steps
        tally.attempts += 1
        tally.rve_solves += record.result.material_evaluations * n_points if stateful else 0
        if not record.accepted:
            return
        u = record.result.u
        ev_states = record.committed_states
        response = recorder.last
        info = {
            "load": float(record.lam_to),
            "iterations": int(record.result.iterations),
            "rve_solves": int(tally.rve_solves),
            "attempts": int(tally.attempts),
            "rve_fallbacks": recorder.fallbacks - tally.fallbacks_before,
            "wall_s": time.perf_counter() - tally.t0,
            "reactions": {k: np.asarray(v).tolist() for k, v in record.reactions.items()},
            "displacements": _set_displacements(problem, u),
        }
        write_step(record.lam_to, u, response, info)
        at_target = bool(np.any(np.isclose(record.lam_to, targets, rtol=0, atol=1e-12)))
        _write_checkpoint(
            checkpoint,
            digest,
            float(record.lam_to),
            math.nan if at_target else float(record.next_step),
            u,
            ev_states if stateful else None,
            steps,
        )
        tally = _StepTally(fallbacks_before=recorder.fallbacks)
        new_steps += 1
        tell(step=len(steps) - 1, load=float(record.lam_to))
        if stop_after is not None and new_steps >= stop_after:
            raise _Stop

    remaining = [t for t in targets if t > start.lam + 1e-12]
    status, message = "done", "completed"
    try:
        result = solve_path(
            problem,
            solver,
            remaining,
            start=start,
            dlam_min=dlam_min,
            on_step=on_step,
            on_iteration=on_iteration,
            initial_step=None if math.isnan(next_step) else next_step,
        )
        if not result.completed:
            status, message = "failed", result.message
        else:
            message = result.message
    except _Stop:
        status, message = "interrupted", f"stopped after {new_steps} new step(s) (stop_after)"
    except DispatchCancelled:
        status, message = "cancelled", f"cancelled after {new_steps} new step(s); resumable"
    except (DispatchError, StoreError) as exc:  # the workers or the store failed for good
        status, message = "failed", f"RVE evaluation failed: {exc}"
    except _Cancelled:
        status, message = "cancelled", f"cancelled after {new_steps} new step(s); resumable"
    except KeyboardInterrupt:
        status, message = "interrupted", "interrupted; resume with --resume"
    except Exception as exc:  # a defect: reported in result.json (resumable), traceback logged
        log.exception("job %s: unexpected error", job.name)
        status, message = (
            "failed",
            (
                f"internal error ({type(exc).__name__}: {exc}); the "
                f"converged steps are kept, --resume continues from them"
            ),
        )

    with h5py.File(fields.step_file(len(steps) - 1), "r") as fh:
        g = fh["gauss"]
        gauss = {
            k: np.array(g[k]).tolist() for k in ("F", "P", "sigma", "dev_strain", "vol_strain")
        }
        gauss["x"] = np.array(g["x"]).tolist()
        gauss["y"] = np.array(g["y"]).tolist()
        u_last = np.array(fh["u"]).ravel()
        dev_cell = np.array(fh["cell"]["dev_strain"])
    result_json = {
        "status": status,
        "message": message,
        "criteria": criteria,
        "job": job.name,
        "gauss_points": n_points,
        "steps": steps,
        "gauss": gauss,
    }
    _write_result(out, result_json)
    if job.output.figures and status not in ("interrupted", "cancelled"):
        _figures(job, out, problem, steps, u_last, dev_cell, material)
    tell(phase=status)
    return result_json


def _figures(job, out, problem, steps, u, dev_cell, material):
    loaded = next(
        (
            bc
            for bc in problem.dirichlet
            if not callable(bc.value) and np.any(np.asarray(bc.value) != 0.0)
        ),
        None,
    )
    if loaded is not None:
        plot_load_displacement(
            out / "load_displacement.png", steps, loaded.node_set, loaded.component
        )
    extent = np.ptp(np.asarray(problem.mesh.nodes), axis=0).max()
    umax = np.abs(u).max()
    scale = 1.0 if umax == 0 or umax > 0.05 * extent else 0.05 * extent / umax
    plot_deformed_mesh(
        out / "deformed_dev_strain.png",
        problem.mesh,
        u,
        dev_cell,
        "deviatoric strain ε_d",
        scale=round(scale, 1) if scale > 1 else 1.0,
    )
    if isinstance(material, (RVEMaterial, RemoteRVEMaterial)):
        k = min(job.output.snapshot_point, problem.kinematics.n_points - 1)
        with h5py.File(out / "checkpoint.h5", "r") as fh:
            if "store_step" in fh.attrs:
                state = material.load_state(StoredState(int(fh.attrs["store_step"]), k))
            else:
                state = load_state(fh["rve"][str(k)])
        params = material.params[k]
        plot_rve(
            out / f"rve_{k}.png",
            state,
            params.contact,
            title=f"RVE of Gauss point {k} at λ = {steps[-1]['load']:.3g}",
        )
