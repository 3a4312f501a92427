"""Run a job (:class:`macro_server.job.schema.Job`) on this machine: build, solve, write, resume.

Data flow of one run::

    job → mesh, boundary conditions, material (NeoHooke or the RVE material)
        → solve_path (Newton / modified Newton / dynamic relaxation, cut-back)
        → per converged step: checkpoint.h5 (atomic), fields/step_<k>.h5 + fields.xdmf, load CSV
        → result.json, figures

Output contract (``DIR/result.json``)::

    {"status": "done" | "failed", "message": str, "criteria": str,
     "steps": [{"load": λ, "iterations": n, "rve_solves": m, "wall_s": t,
                "unbalanced_prestress": ‖R_free‖ / ‖f_int,free‖ (the unloaded step only),
                "material_evaluations": e, "line_search_evaluations": l,
                "attempts": k, "rve_fallbacks": f, "rve_solves_avoided": a,
                "rve_iterations": i, "rve_path_springs": s,
                "reactions": {"<node set>": [Rx, Ry]},
                "displacements": {"<node set>": [ux, uy]},
                "rejected": [{"lam_from": a, "lam_to": b, "iterations": n,
                              "message": str}, ...] (only when some were)}, ...],
     "gauss": {"x": [...], "y": [...], "F": [...], "P": [...], "sigma": [...],
               "dev_strain": [...], "vol_strain": [...]}}

``steps`` lists the converged steps (the unloaded state λ = 0 first); ``iterations`` are
the solver's corrections of the accepted attempt, ``rve_solves`` the RVE stress
relaxations of all attempts of the step (rejected ones included; the tangent's extra
relaxations are not counted), ``rve_fallbacks`` those of them whose stress came from the
relaxation's fallback method (``material.fallback_method``), ``rve_solves_avoided`` those
whose linearized predictor was accepted without a relaxation iteration
(``material.predictor``), ``rve_path_springs`` those that, with the springs updated per
increment (``material.spring_update``), cycled and went on with per-iteration springs (a
hand-over, like a fallback), ``rve_iterations`` the stress relaxations' iterations of all
attempts (the iterations the predictor saved are measured against the affine start in
bench/bench_predictor.py: a run does not relax twice to know them), ``wall_s`` the wall time;
``material_evaluations`` the batched material calls of all attempts, of which
``line_search_evaluations`` were the line search's trials beyond one per correction (both
absent from the unloaded step and from steps written before the line search).
The totals of the job over all steps are ``rve_solves_avoided``, ``rve_iterations`` and
``rve_path_springs`` of result.json.
``rejected`` lists the attempts rejected (and cut back) since the previous accepted step:
the load factors of the attempt, its iterations and the solver's reason.
``gauss`` is the last converged step; ``displacements`` the mean displacement of each
Dirichlet node set.

:class:`JobRun` holds one run (set-up, the path's callbacks, the outputs); :func:`run_job`
drives it.

Resume: after every converged step the committed state (λ, u, every RVE's state, the
stepper's next Δλ and the step list) is written to ``checkpoint.h5``
(:class:`macro_server.job.checkpoint.Checkpoint`) through a temporary file and a rename,
so an interruption at any moment leaves the last converged step readable; ``resume=True``
continues from it and takes the same steps as an uninterrupted run (the RVE relaxations are
deterministic and the HDF5 round trip is bitwise). Every file a resume reads back is
verified: checkpoint.h5 and the field files carry the SHA-256 of their content
(:func:`micro_worker.files.atomic_h5`), a remote run's ``rve/setup.h5`` too (checked, and
compared with the job's relaxation and tangent settings, frames and initial states, before
any worker relaxes: :meth:`~micro_worker.service.store.RVEStore.check_setup` refuses the
store of another job, naming what differs); an altered or corrupt one stops
the run with :class:`JobFailed` naming it. A file of the output folder that cannot be
written (or read back) ends the run the same way (:func:`file_error`), and a step whose
files were not all written is not counted as committed: its field file, XDMF entry and CSV
row are dropped at once. A fresh run removes an earlier run's checkpoint.h5 and result.json
before its fields (:meth:`JobRun.forget_earlier_run`), so a folder never holds a checkpoint
whose fields are gone.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from macro_server.distributed.errors import DispatchCancelled, DispatchError
from macro_server.fe.bc import Dirichlet, Pressure, free_rigid_modes
from macro_server.fe.element_types import fbar_types
from macro_server.fe.elements import deformation_gradients
from macro_server.fe.material import NeoHooke
from macro_server.fe.mesh import MeshError, read_gmsh, rectangle
from macro_server.fe.problem import Problem, evaluate
from macro_server.fe.solvers import (
    EquilibriumState,
    LineSearch,
    Tolerances,
    dynamic_relaxation,
    modified_newton,
    newton,
    reference_tangent,
    retried,
    solve_path,
)
from macro_server.job.checkpoint import (
    CHECKPOINT_FORMAT,
    Checkpoint,
    CheckpointError,
    read_point_state,
)
from macro_server.job.output import (
    FieldWriter,
    accepted_message,
    hencky_strains,
    plot_deformed_mesh,
    plot_load_displacement,
    plot_rve,
    rejected_message,
    rve_status_category,
    write_load_csv,
)
from macro_server.job.schema import Job
from macro_server.rve.material import RVEMaterial
from macro_server.rve.remote import RemoteRVEMaterial
from macro_server.rve.setup import build_rve_material
from micro_worker.files import ChecksumError, fsync_folder, seal_of, was_read, write_json
from micro_worker.service.store import RVEStore, StoreError

log = logging.getLogger("fe2dem.job")

__all__ = [
    "CHECKPOINT_FORMAT",
    "JobFailed",
    "JobRun",
    "Progress",
    "RemoteContext",
    "build_material",
    "build_mesh",
    "build_problem",
    "build_line_search",
    "build_solver",
    "job_digest",
    "run_job",
    "with_fallback",
]


class JobFailed(RuntimeError):
    """The job could not be set up (mesh, sets, packing); the message says why."""


@dataclass
class RemoteContext:
    """Run the RVE material on zenoh micro workers instead of in this process.

    dispatcher : a :class:`macro_server.distributed.dispatch.Dispatcher` on an open session;
    root : the workers' store root (their ``--store``); the job's output folder must lie
    inside it, and its RVE store is ``<out>/rve``;  keep_steps : committed RVE steps kept
    (None: all);  batch_points : Gauss points per batch (None: automatic);
    batch_timeout_s : a worker's deadline for one batch (None: the job's
    ``dispatch.batch_timeout``, else the dispatcher's).
    """

    dispatcher: object
    root: Path
    keep_steps: int | None = None
    batch_points: int | None = None
    batch_timeout_s: float | None = None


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
    message: str = ""  # the solver's latest word: a step accepted, rejected and cut back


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


def check_supports(job: Job, mesh) -> None:
    """JobFailed naming the condition when a boundary condition's set is not in the mesh or
    the displacement conditions leave a rigid-body motion free (the schema checked a
    rectangle's; a Gmsh mesh's sets are known only once it is read). Called as soon as the
    mesh is built, before the RVE packings."""
    for k, bc in enumerate(job.bc.displacement):
        if bc.set not in mesh.node_sets:
            raise JobFailed(
                f"bc.displacement[{k}].set = {bc.set!r}: no such node set; the mesh "
                f"has {sorted(mesh.node_sets)}"
            )
    for k, bc in enumerate(job.bc.pressure):
        if bc.set not in mesh.edge_sets:
            raise JobFailed(
                f"bc.pressure[{k}].set = {bc.set!r}: no such edge set; the mesh has "
                f"{sorted(mesh.edge_sets)}"
            )
    fixed = {
        c: [mesh.nodes[mesh.node_sets[d.set]] for d in job.bc.displacement if d.component == c]
        for c in "xy"
    }
    free = free_rigid_modes(*(np.vstack(fixed[c]) if fixed[c] else () for c in "xy"))
    if free:
        raise JobFailed(
            "bc.displacement: the [[bc.displacement]] conditions leave the rigid-body "
            f"{' and '.join(free)} free on this mesh: the stiffness is singular and the job "
            "cannot run; prescribe u_x and u_y on node sets that stop every translation "
            "and the rotation"
        )


def build_problem(job: Job, mesh, material) -> Problem:
    """Problem from the job's boundary conditions (KeyError-free: unknown sets → JobFailed)."""
    check_supports(job, mesh)
    dirichlet = [
        Dirichlet(bc.set, "xy".index(bc.component), bc.value) for bc in job.bc.displacement
    ]
    pressures = [
        Pressure(bc.set, bc.value if bc.ramp else _constant(bc.value), follower=bc.follower)
        for bc in job.bc.pressure
    ]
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


def build_line_search(spec) -> LineSearch | None:
    """The :class:`LineSearch` of a ``SolverSpec`` (None: no line search)."""
    kind = spec.resolved_line_search
    if kind == "none":
        return None
    return LineSearch(
        kind=kind,
        max_trials=spec.line_search_max_trials,
        slack=spec.line_search_slack,
        armijo=spec.line_search_armijo,
    )


def build_solver(job: Job, problem: Problem):
    s = job.solver
    tol = Tolerances(rtol=s.rtol, utol=s.utol)
    line_search = build_line_search(s)
    if s.method == "newton":
        secant = s.secant == "broyden" or (
            s.secant == "auto" and getattr(problem.material, "holds_rve_states", False)
        )
        solver = partial(
            newton, tol=tol, max_iter=s.max_iter, line_search=line_search, secant=secant
        )
    elif s.method == "modified_newton":
        solver = partial(
            modified_newton,
            tol=tol,
            max_iter=s.max_iter,
            reference=reference_tangent(problem),
            anderson=s.anderson,
            tangent=s.tangent,
            line_search=line_search,
        )
    else:
        solver = partial(dynamic_relaxation, tol=tol, max_iter=s.max_iter)
    relaxation = partial(dynamic_relaxation, tol=tol, max_iter=s.fallback_max_iter)
    if s.fallback == "modified_newton" and s.method == "newton":
        # Newton's failures (rough RVE maps after the peak) go to modified Newton with the
        # step tangent and Anderson mixing, and only then to dynamic relaxation
        second = partial(
            modified_newton,
            tol=tol,
            max_iter=s.fallback_max_iter,
            reference=reference_tangent(problem),
            anderson=s.anderson,
            tangent="step",
        )
        solver = with_fallback(solver, with_fallback(second, relaxation))
    elif s.fallback != "none" and s.method != "dynamic_relaxation":
        solver = with_fallback(solver, relaxation)
    return solver, tol


def job_digest(job: Job) -> str:
    """Hash of everything that determines the numbers (the output folder and the
    dispatch settings excluded).

    Fields at their defaults are left out, so that a field added later with a default
    that keeps the old behaviour does not invalidate existing checkpoints."""
    data = job.model_dump(mode="json", exclude_defaults=True)
    data.pop("output", None)
    data.pop("dispatch", None)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


# ------------------------------------------------------------------ one run
@dataclass
class _StepTally:
    """What the attempts of the step in progress cost (rejected attempts included)."""

    attempts: int = 0
    rve_solves: int = 0
    material_evaluations: int = 0
    line_search_evaluations: int = 0
    fallbacks_before: int = 0
    predicted_before: int = 0
    path_springs_before: int = 0
    iterations_before: int = 0
    rejected: list = field(default_factory=list)  # the step's rejected attempts (records)
    t0: float = field(default_factory=time.perf_counter)


class _Stop(Exception):
    """``stop_after`` new steps are done (raised out of the path from the step callback)."""


class _Cancelled(Exception):
    """The ``cancel`` event is set (raised out of the path from the iteration callback)."""


def _gauss_block(problem: Problem, u: np.ndarray, response) -> dict:
    kin = problem.kinematics
    F = deformation_gradients(kin, u)
    P = np.asarray(response.P)
    J = np.linalg.det(F)
    sigma = getattr(response, "sigma", None)
    if sigma is None:
        sigma = np.einsum("nij,nkj->nik", P, F) / J[:, None, None]
    strains = hencky_strains(F)
    return {
        "x": kin.points[:, 0],
        "y": kin.points[:, 1],
        "F": F,
        "P": P,
        "sigma": np.asarray(sigma),
        "vol_strain": strains.volumetric,
        "dev_strain": strains.deviatoric,
    }


def _set_displacements(problem: Problem, u: np.ndarray) -> dict:
    out = {}
    U = u.reshape(-1, 2)
    for bc in problem.dirichlet:
        nodes = np.asarray(problem.mesh.node_sets[bc.node_set])
        out[bc.node_set] = U[nodes].mean(axis=0).tolist()
    return out


class _Recording:
    """The material, remembering its last response (the fields of a converged step are
    those of the solver's last material call, made at the accepted iterate)."""

    def __init__(self, material):
        self.inner = material
        self.name = material.name
        self.last = None
        self.fallbacks = 0  # RVE relaxations whose fallback method gave the stress
        self.predicted = 0  # RVE solves avoided: the predictor accepted without iterations
        self.path_springs = 0  # per-increment relaxations that went on per iteration
        self.relax_iterations = 0  # the stress relaxations' iterations (predictor included)

    def initial_states(self, n_points):
        return self.inner.initial_states(n_points)

    def __getattr__(self, name):  # commit (states kept elsewhere), load_state, ...
        return getattr(self.inner, name)

    def evaluate(self, F, committed_states, need_tangent=True):
        self.last = self.inner.evaluate(F, committed_states, need_tangent=need_tangent)
        used = getattr(self.last, "fallbacks", None)
        self.fallbacks += int(np.sum(used)) if used is not None else 0
        predicted = getattr(self.last, "predicted", None)
        self.predicted += int(np.sum(predicted)) if predicted is not None else 0
        switched = getattr(self.last, "path_springs", None)
        self.path_springs += int(np.sum(switched)) if switched is not None else 0
        iterations = getattr(self.last, "iterations", None)
        self.relax_iterations += int(np.sum(iterations)) if iterations is not None else 0
        return self.last


class JobRun:
    """One run of a job in folder ``out``: set-up, the load path with its per-step outputs
    and checkpoints, and result.json (see :func:`run_job`, which drives it).

    The material's ``holds_rve_states`` decides what is RVE-specific: RVE statistics in the
    fields, RVE states in the checkpoint, the RVE snapshot figure, the progress of the
    point evaluations and the closing of the material's workers.
    """

    def __init__(self, job: Job, out: Path, on_progress=None, stop_after=None, cancel=None):
        self.job = job
        self.out = out
        self.on_progress = on_progress
        self.stop_after = stop_after
        self.cancel = cancel
        self.progress = Progress()
        self.mesh = None
        self.material = None
        self.steps: list[dict] = []
        self.new_steps = 0
        self.tally = _StepTally()

    # -- set-up
    def tell(self, **changes) -> None:
        """Update the progress and hand it to ``on_progress``."""
        for k, v in changes.items():
            setattr(self.progress, k, v)
        if self.on_progress is not None:
            self.on_progress(self.progress)

    def build(self, base: Path, workers: int, remote: RemoteContext | None, resume: bool):
        """The mesh and the material (the RVE packings: the slow part of the set-up)."""
        job = self.job
        self.mesh = build_mesh(job, base)
        check_supports(job, self.mesh)
        n_el = self.mesh.n_elements
        per_el = self.mesh.element_type.n_gauss  # the Problem builds the kinematics later
        self.tell(phase="packing", points_total=n_el * per_el)
        material = build_material(
            job,
            n_el,
            per_el,
            0 if remote is not None else workers,
            on_packing=lambda k, total: self.tell(points_done=k),
        )
        if not resume:  # before anything of the earlier run is dropped (its store, fields)
            self.forget_earlier_run()
        if remote is not None and material.holds_rve_states:
            timeout = remote.batch_timeout_s
            if timeout is None:
                timeout = job.dispatch.batch_timeout
            material = _remote_material(
                material, self.out, remote, resume, self.cancel, timeout_s=timeout
            )
        if material.holds_rve_states:
            material.progress = lambda done, total: self.tell(points_done=done, points_total=total)
        self.material = material

    def forget_earlier_run(self) -> None:
        """A fresh run: remove an earlier run's ``checkpoint.h5`` and ``result.json`` first,
        durably, so that an interruption before this run's first commit never leaves a
        checkpoint whose field files (or RVE store) are gone; the fields go next
        (:class:`FieldWriter` ``fresh``)."""
        removed = False
        for name in ("checkpoint.h5", "result.json"):
            path = self.out / name
            if path.exists():  # unlinking a missing file of a read-only folder fails
                path.unlink()
                removed = True
        if removed:
            fsync_folder(self.out)

    @property
    def stateful(self) -> bool:
        """The material holds RVE states (checkpointed, plotted, closed at the end)."""
        return self.material.holds_rve_states

    def close(self) -> None:
        """Release the material's worker processes (RVE materials)."""
        if self.material is not None and self.stateful:
            self.material.close()

    # -- the run
    def solve(self, resume: bool) -> dict:
        """Solve the path from the start (or the checkpoint) and write result.json."""
        job = self.job
        self.recorder = _Recording(self.material)
        self.problem = build_problem(job, self.mesh, self.recorder)
        self.n_points = self.problem.kinematics.n_points
        self.digest = job_digest(job)
        self.checkpoint_path = self.out / "checkpoint.h5"
        self.fields = FieldWriter(self.out, self.mesh, fresh=not resume)
        steps_nominal = job.solver.steps
        self.targets = np.linspace(0.0, 1.0, steps_nominal + 1)[1:]
        dlam_min = job.solver.min_step / steps_nominal

        start, next_step = self._resume() if resume else self._fresh_start()
        self.tell(phase="solving")
        solver, tol = build_solver(job, self.problem)
        criteria = tol.describe(job.solver.method != "dynamic_relaxation")
        if not self.steps:
            self._unloaded_step(start)

        self.tally = self._new_tally()
        self.new_steps = 0
        remaining = [t for t in self.targets if t > start.lam + 1e-12]
        status, message = "done", "completed"
        try:
            result = solve_path(
                self.problem,
                solver,
                remaining,
                start=start,
                dlam_min=dlam_min,
                on_step=self.on_step,
                on_iteration=self.on_iteration,
                initial_step=None if math.isnan(next_step) else next_step,
            )
            if not result.completed:
                status, message = "failed", result.message
            else:
                message = result.message
        except _Stop:
            status = "interrupted"
            message = f"stopped after {self.new_steps} new step(s) (stop_after)"
        except DispatchCancelled:
            status = "cancelled"
            message = f"cancelled after {self.new_steps} new step(s); resumable"
        except (DispatchError, StoreError) as exc:  # the workers or the store failed for good
            status, message = "failed", f"RVE evaluation failed: {exc}"
        except _Cancelled:
            status = "cancelled"
            message = f"cancelled after {self.new_steps} new step(s); resumable"
        except KeyboardInterrupt:
            status, message = "interrupted", "interrupted; resume with --resume"
        except Exception as exc:  # a defect: reported in result.json (resumable), traceback logged
            if isinstance(exc, OSError) and exc.filename is not None:  # a file of the folder
                status = "failed"
                message = f"{file_error(exc)}; the converged steps are kept, --resume continues"
            else:
                log.exception("job %s: unexpected error", job.name)
                status, message = (
                    "failed",
                    (
                        f"internal error ({type(exc).__name__}: {exc}); the "
                        f"converged steps are kept, --resume continues from them"
                    ),
                )
        return self.write_result(status, message, criteria)

    def _fresh_start(self) -> tuple[EquilibriumState, float]:
        states = self.material.initial_states(self.n_points)
        self.steps = []
        return EquilibriumState(0.0, np.zeros(self.problem.n_dofs), states), math.nan

    def _resume(self) -> tuple[EquilibriumState, float]:
        """The committed state of ``checkpoint.h5``; the fields of later steps are dropped."""
        path = self.checkpoint_path
        if not path.exists():
            raise JobFailed(f"--resume: no checkpoint in {self.out}")
        try:
            cp = Checkpoint.read(path, self.digest, self.n_points, self.stateful)
        except CheckpointError as exc:
            raise JobFailed(str(exc)) from None
        if not self.stateful:
            states = self.material.initial_states(self.n_points)
        elif (cp.store_step is not None) != self.material.states_in_store:
            raise JobFailed(
                f"{path}: written by a run with{'' if cp.store_step is not None else 'out'}"
                f" remote workers; resume it the same way"
            )
        elif cp.store_step is not None:  # the RVE states are in the store at that step
            try:
                states = self.material.rewind(cp.store_step)
            except StoreError as exc:
                raise JobFailed(f"cannot resume: {exc}") from None
        else:
            states = cp.rve_states
        self.fields.truncate(len(cp.steps))
        self.steps = cp.steps
        return EquilibriumState(cp.lam, cp.u, states), cp.next_step

    def _unbalanced_start(self, ev) -> float:
        """‖R_free‖ / ‖f_int,free‖ at λ = 0: the share of the RVEs' initial internal force on
        the free DOFs that no load balances; warned about beyond 1/2 for RVE jobs.

        The RVEs start pre-stressed (their packing's stress: mean pressure p, and for small
        RVEs a deviatoric part — 64 disks of seed 0: σ = [[−110.6, −8.0], [−8.0, −90.0]] at
        p = 100). A held confining pressure p balances most of it (the biaxial examples:
        about 0.1 remains for the first step to take up); free edges without one balance
        nothing (1): an unconfined granular specimen has no equilibrium to find, and Newton
        stalls far above the tolerance.
        """
        free = self.problem.free_dofs
        residual = float(np.linalg.norm(ev.residual[free]))
        internal = float(np.linalg.norm((ev.residual + ev.f_ext)[free]))
        ratio = residual / internal if internal > 0.0 else 0.0
        if self.stateful and ratio > 0.5:
            log.warning(
                "the unloaded state (λ = 0) is not in equilibrium: %.0f %% of the RVEs' initial "
                "internal force on the free nodes is unbalanced (‖R_free‖ = %.3g). Hold it with "
                "a [[bc.pressure]] of the packing pressure (ramp = false) on the free edges, or "
                "prescribe them: an unconfined granular specimen has no equilibrium to find.",
                100.0 * ratio, residual,
            )  # fmt: skip
        return ratio

    def _unloaded_step(self, start: EquilibriumState) -> None:
        """λ = 0 evaluated once (the RVEs' initial stress): step 0 and the first checkpoint."""
        problem = self.problem
        t0 = time.perf_counter()
        ev = evaluate(problem, start.u, 0.0, start.material_states, need_tangent=False)
        if not ev.response.ok:
            raise JobFailed(
                f"the unloaded state does not evaluate: {ev.response.failure_summary()}"
            )
        unbalanced = self._unbalanced_start(ev)
        info = {
            "load": 0.0,
            "unbalanced_prestress": unbalanced,
            "iterations": 0,
            "rve_solves": self.n_points if self.stateful else 0,
            "attempts": 1,
            "rve_fallbacks": self.recorder.fallbacks,
            "rve_solves_avoided": self.recorder.predicted,
            "rve_path_springs": self.recorder.path_springs,
            "rve_iterations": self.recorder.relax_iterations,
            "wall_s": time.perf_counter() - t0,
            "reactions": {k: v.tolist() for k, v in problem.reactions(ev.residual).items()},
            "displacements": _set_displacements(problem, start.u),
        }
        self.commit(0.0, math.nan, start.u, ev.response, info, start.material_states)

    def _new_tally(self) -> _StepTally:
        rec = self.recorder
        return _StepTally(
            fallbacks_before=rec.fallbacks,
            predicted_before=rec.predicted,
            path_springs_before=rec.path_springs,
            iterations_before=rec.relax_iterations,
        )

    # -- callbacks of the path
    def on_iteration(self, info) -> None:
        """After every solver iteration: progress, and the cancel request."""
        self.tell(iteration=info.iteration, residual=info.residual_norm)
        if self.cancel is not None and self.cancel.is_set():
            raise _Cancelled

    def on_step(self, record) -> None:
        """After every step attempt: count it; an accepted one is written and checkpointed."""
        tally = self.tally
        tally.attempts += 1
        tally.material_evaluations += record.result.material_evaluations
        tally.line_search_evaluations += record.result.line_search_evaluations
        if self.stateful:  # every material call relaxes every RVE
            tally.rve_solves += record.result.material_evaluations * self.n_points
        step = len(self.steps)  # the number the step gets once accepted
        if not record.accepted:
            rejection = {
                "lam_from": float(record.lam_from),
                "lam_to": float(record.lam_to),
                "iterations": int(record.result.iterations),
                "message": record.result.message,
            }
            tally.rejected.append(rejection)
            then = (
                "at the smallest step (solver.min_step): the run stops"
                if record.at_floor  # the solver's own floor test
                else f"cut back to Δλ {record.next_step:.3g}"
            )
            self.tell(message=rejected_message(step, rejection, then))
            return
        u = record.result.u
        info = {
            "load": float(record.lam_to),
            "iterations": int(record.result.iterations),
            "rve_solves": int(tally.rve_solves),
            "material_evaluations": int(tally.material_evaluations),
            "line_search_evaluations": int(tally.line_search_evaluations),
            "attempts": int(tally.attempts),
            "rve_fallbacks": self.recorder.fallbacks - tally.fallbacks_before,
            "rve_solves_avoided": self.recorder.predicted - tally.predicted_before,
            "rve_path_springs": self.recorder.path_springs - tally.path_springs_before,
            "rve_iterations": self.recorder.relax_iterations - tally.iterations_before,
            "wall_s": time.perf_counter() - tally.t0,
            "reactions": {k: np.asarray(v).tolist() for k, v in record.reactions.items()},
            "displacements": _set_displacements(self.problem, u),
        }
        if tally.rejected:  # only then: older records and the example results stay equal
            info["rejected"] = tally.rejected
        at_target = bool(np.any(np.isclose(record.lam_to, self.targets, rtol=0, atol=1e-12)))
        self.commit(
            float(record.lam_to),
            math.nan if at_target else float(record.next_step),
            u,
            self.recorder.last,
            info,
            record.committed_states,
        )
        self.tally = self._new_tally()
        self.new_steps += 1
        self.tell(
            step=len(self.steps) - 1,
            load=float(record.lam_to),
            message=accepted_message(step, info),
        )
        if self.stop_after is not None and self.new_steps >= self.stop_after:
            raise _Stop

    # -- outputs
    def commit(self, lam: float, next_step: float, u: np.ndarray, response, info: dict, states):
        """Write a converged step (fields, XDMF, CSV) and commit it to the checkpoint; if any
        of it fails the step is not committed, and the step list, the field files, the XDMF
        index and the CSV are the checkpoint's again before the error goes on — unless the
        new checkpoint is in place (an error after its rename, such as the folder's fsync):
        then the step is committed and everything of it is kept."""
        committed = len(self.steps)
        before = self._checkpoint_seal()
        try:
            self.write_step(lam, u, response, info)
            self.checkpoint(lam, next_step, u, states)
        except BaseException:
            after = self._checkpoint_seal()
            if after is None or after != before:  # unknown, or the step is committed
                if after is None:
                    del self.steps[committed:]  # (the files: a resume drops what is extra)
                raise
            self._roll_back(committed)
            raise

    def _checkpoint_seal(self) -> str | None:
        """The seal (SHA-256) of ``checkpoint.h5``: "" when there is none, None when it
        cannot be read."""
        try:
            return seal_of(self.checkpoint_path) or ""
        except FileNotFoundError:
            return ""
        except OSError:
            return None

    def _roll_back(self, committed: int) -> None:
        """Drop the steps numbered >= ``committed`` (not in the checkpoint) from the step
        list, the fields (files and XDMF) and the CSV. A folder that cannot be written keeps
        them (a warning; the error that failed the commit is the one reported): a resume
        drops them too."""
        del self.steps[committed:]
        try:
            self.fields.truncate(committed)
            write_load_csv(self.out / "load_displacement.csv", self.steps)
        except OSError as exc:
            log.warning("job %s: the step not committed stays in the fields or the CSV "
                        "until a resume: %s", self.job.name, file_error(exc))  # fmt: skip

    def write_step(self, lam: float, u: np.ndarray, response, info: dict) -> dict:
        """The fields of a converged step, its row of the step list and of the load CSV."""
        gauss = _gauss_block(self.problem, u, response)
        if self.stateful:
            gauss["contacts"] = np.asarray(response.contacts)
            gauss["iterations"] = np.asarray(response.iterations)
            gauss["coordination"] = 2.0 * np.asarray(response.contacts) / response.n_particles
            gauss["status"] = rve_status_category(response)
        self.fields.write_step(
            len(self.steps), lam, u, gauss, self.problem.kinematics.points_per_element
        )
        self.steps.append(info)
        write_load_csv(self.out / "load_displacement.csv", self.steps)
        return gauss

    def checkpoint(self, lam: float, next_step: float, u: np.ndarray, states) -> None:
        """Commit the converged state to ``checkpoint.h5`` (atomically)."""
        Checkpoint(
            job_digest=self.digest,
            lam=lam,
            next_step=next_step,
            u=u,
            steps=self.steps,
            rve_states=states if self.stateful else None,
        ).write(self.checkpoint_path)

    def write_result(self, status: str, message: str, criteria: str) -> dict:
        """result.json from the last converged step's field file; the figures."""
        job, steps = self.job, self.steps
        with self.fields.read_step(len(steps) - 1) as fh:  # verified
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
            "gauss_points": self.n_points,
            "rve_solves_avoided": sum(int(s.get("rve_solves_avoided", 0)) for s in steps),
            "rve_iterations": sum(int(s.get("rve_iterations", 0)) for s in steps),
            "rve_path_springs": sum(int(s.get("rve_path_springs", 0)) for s in steps),
            "steps": steps,
            "gauss": gauss,
        }
        write_json(self.out / "result.json", result_json)
        if job.output.figures and status not in ("interrupted", "cancelled"):
            self.figures(u_last, dev_cell)
        self.tell(phase=status)
        return result_json

    def figures(self, u: np.ndarray, dev_cell: np.ndarray) -> None:
        """Load–displacement curve, deformed mesh, and (RVE materials) one RVE snapshot."""
        job, out, problem, steps = self.job, self.out, self.problem, self.steps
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
        if self.stateful:
            k = min(job.output.snapshot_point, problem.kinematics.n_points - 1)
            state = self.material.load_state(read_point_state(self.checkpoint_path, k))
            params = self.material.params[k]
            plot_rve(
                out / f"rve_{k}.png",
                state,
                params.contact,
                title=f"RVE of Gauss point {k} at λ = {steps[-1]['load']:.3g}",
            )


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
    base = Path(base) if base is not None else Path.cwd()
    run = JobRun(job, out, on_progress=on_progress, stop_after=stop_after, cancel=cancel)
    try:
        try:
            out.mkdir(parents=True, exist_ok=True)
            run.build(base, workers, remote, resume)
            return run.solve(resume)
        except (DispatchError, StoreError) as exc:  # before the first step (set-up evaluations)
            status = "cancelled" if isinstance(exc, DispatchCancelled) else "failed"
            return early_result(out, job, status, f"{status} before a step was solved: {exc}")
    except ChecksumError as exc:  # a file read back was altered (checkpoint, fields)
        raise JobFailed(f"{exc}; refusing to use it") from None
    except OSError as exc:  # the output folder cannot be written (or read): say which file
        raise JobFailed(
            f"{file_error(exc)}; no step was committed"
            if run.steps == []
            else f"{file_error(exc)}; the committed steps are kept"
        ) from None
    finally:
        run.close()


def file_error(exc: OSError) -> str:
    """The message of an ``OSError`` of the output folder (a read-only or full disk, a file
    or folder without permission): "cannot write the job's files: <path>: <reason>", or
    "cannot read …" when it was raised reading a file back (a field file or checkpoint
    that is missing or unreadable: :func:`micro_worker.files.was_read`)."""
    if exc.filename is None:
        return f"file system error ({type(exc).__name__}: {exc})"
    verb = "read" if was_read(exc) else "write"
    return f"cannot {verb} the job's files: {exc.filename}: {exc.strerror or exc}"


def early_result(out: Path, job: Job, status: str, message: str) -> dict:
    """result.json of a run that ended before solving a step (committed steps of an earlier
    run, if any, stay in the checkpoint of a resumed run, which rewrites this file; a fresh
    run has removed them)."""
    result = {"status": status, "message": message, "job": job.name, "steps": [], "gauss": None}
    write_json(out / "result.json", result)
    return result


def _remote_material(
    local: RVEMaterial,
    out: Path,
    remote: RemoteContext,
    resume: bool,
    cancel=None,
    timeout_s: float | None = None,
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
    else:  # the workers relax with the store's set-up and states: they must be the job's
        try:  # its checksum verified; then all of it that the job determines compared
            store.check_setup(list(local.params), local.frames, local.tangent, local.initial)
        except StoreError as exc:
            raise JobFailed(f"cannot resume: {exc}") from None
    return RemoteRVEMaterial(
        store,
        job_path,
        remote.dispatcher,
        local.n_points,
        local.params,
        batch_points=remote.batch_points,
        keep_steps=remote.keep_steps,
        cancel=cancel,
        timeout_s=timeout_s,
    )
