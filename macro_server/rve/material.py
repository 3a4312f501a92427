"""The RVE material: every Gauss point owns a granular RVE relaxed by
:func:`micro_worker.dem.relax`.

First Piola–Kirchhoff stress and tangent of a Gauss point with deformation gradient F,

    P(F) = J σ F⁻ᵀ,   σ = homogenized stress of the RVE relaxed from its committed state
                          to F (Miehe & Dettmar, CMAME 193 (2004) 225–256),
    A = ∂P/∂F        by central differences of four pairs of relaxations from the committed
                      state to F ± h e_k ⊗ e_L (the derivative of the very map the macro
                      residual uses; :class:`TangentSettings`), with a tighter tolerance
                      than the stress so that the difference quotient is not dominated by
                      the relaxation error,

evaluated for all Gauss points in one call, in parallel over local worker processes.
Every evaluation starts from the *committed* RVE state of the point (the state of the
last converged macro step): the trial states it returns are committed by the solver only
when the macro step converges, so a rejected step leaves the committed states untouched
and an RVE's history never sees a rejected iterate.

Worker processes receive the (immutable) frames once at start-up and, per call, only the
committed states and the deformation gradients of their share of the Gauss points.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from macro_server.fe.material import MaterialResponse, unevaluable_status
from micro_worker.dem.relax import RelaxParams
from micro_worker.limits import MAX_STRETCH
from micro_worker.service.batch import TANGENT_FAILED, TangentSettings, evaluate_points

__all__ = ["RVEMaterial", "RVEResponse", "TangentSettings", "TANGENT_FAILED"]


@dataclass(frozen=True, eq=False)
class RVEResponse(MaterialResponse):
    """:class:`MaterialResponse` of the RVE material for n_gp Gauss points, plus statistics.

    P : (n_gp, 2, 2) first Piola–Kirchhoff stress (NaN where status != 0).
    A : (n_gp, 2, 2, 2, 2) tangent ∂P_iJ/∂F_kL (None when not requested).
    trial_states : list of n_gp relaxed RVE states (the committed one where status != 0).
    status : (n_gp,) int, the relaxation's flags (micro_worker.dem.relax), | TANGENT_FAILED.
    sigma : (n_gp, 2, 2) Cauchy stress.
    iterations : (n_gp,) relaxation iterations of the stress (tangent relaxations excluded).
    contacts : (n_gp,) touching pairs at the end.
    fallbacks : (n_gp,) bool, the relaxation's fallback method gave the stress.
    n_particles : (n_gp,) particles of each RVE.
    predicted : (n_gp,) bool, the relaxation's predictor was accepted without iterations
        (an RVE solve avoided; ``TangentSettings.predictor``).
    path_springs : (n_gp,) bool, a per-increment relaxation went on with per-iteration springs
        (``RelaxResult.path_from``).
    wall_s : wall time of the call.
    """

    sigma: np.ndarray = None
    iterations: np.ndarray = None
    contacts: np.ndarray = None
    fallbacks: np.ndarray = None
    n_particles: np.ndarray = None
    predicted: np.ndarray = None
    path_springs: np.ndarray = None
    wall_s: float = 0.0


_PER_POINT = (
    "P", "sigma", "status", "iterations", "contacts", "fallbacks", "n_particles", "predicted",
    "path_springs",
)  # fmt: skip


def check_deformation_gradients(F, n_states: int) -> np.ndarray:
    """F as a float (n, 2, 2) array; ValueError unless it matches ``n_states`` points and
    every F is finite with det F > 0 and principal stretches within
    [1/MAX_STRETCH, MAX_STRETCH] (:mod:`micro_worker.limits`)."""
    F = np.asarray(F, dtype=np.float64)
    n = F.shape[0]
    if F.shape != (n, 2, 2) or n_states != n:
        raise ValueError(f"evaluate: F of shape {F.shape} for {n_states} committed states")
    bad = np.flatnonzero(unevaluable_status(F, rve=True))
    if bad.size:
        raise ValueError(
            f"evaluate: F must be finite with det F > 0 and principal stretches in "
            f"[1/{MAX_STRETCH:g}, {MAX_STRETCH:g}]; Gauss points {bad[:10].tolist()}"
        )
    return F


def gather_response(n: int, need_tangent: bool, parts, t0: float) -> RVEResponse:
    """The RVEResponse of n points from ``parts``: (point indices, fields, trial states), the
    fields a mapping with the per-point arrays P, sigma, A, status, iterations, contacts,
    fallbacks, n_particles, predicted and path_springs of those points (a BatchResult's or a
    worker reply's)."""
    shapes = {
        "P": ((2, 2), float),
        "sigma": ((2, 2), float),
        "status": ((), np.int64),
        "iterations": ((), np.int64),
        "contacts": ((), np.int64),
        "fallbacks": ((), bool),
        "n_particles": ((), np.int64),
        "predicted": ((), bool),
        "path_springs": ((), bool),
    }
    out = {name: np.empty((n, *shape), dtype) for name, (shape, dtype) in shapes.items()}
    A = np.empty((n, 2, 2, 2, 2)) if need_tangent else None
    trial = [None] * n
    for idx, fields, states in parts:
        for name in _PER_POINT:
            out[name][idx] = fields[name]
        if need_tangent:
            A[idx] = fields["A"]
        for i, s in zip(idx, states):
            trial[i] = s
    return RVEResponse(A=A, trial_states=trial, wall_s=time.perf_counter() - t0, **out)


# ------------------------------------------------------------------ worker side
_WORKER_FRAMES: list | None = None


def _init_worker(frames):
    global _WORKER_FRAMES
    _WORKER_FRAMES = frames


def _evaluate_points(indices, states, F, params, frames, tangent, settings):
    """Relax the RVEs ``indices`` (their committed ``states``) to ``F``; one chunk of work."""
    if frames is None:
        frames = _WORKER_FRAMES
    chunk_frames = [frames[gp] for gp in indices] if frames is not None else None
    return indices, evaluate_points(states, F, params, chunk_frames, tangent, settings)


# ------------------------------------------------------------------ material
@dataclass(eq=False)
class RVEMaterial:
    """Granular RVE material (one RVE per Gauss point).

    initial : list of n_gp initial RVE states (framed aggregates when the constraint is
        D, P or S); the same object may appear several times (one shared packing).
    params : relaxation settings (contact law, tolerance, boundary constraint), one for all
        points or a list of n_gp (e.g. weaker points of an imperfection).
    frames : list of n_gp frames (None entries / None: periodic cell).
    workers : local worker processes (0 or 1: evaluate in this process).
    tangent : settings of the FD tangent.
    """

    initial: list
    params: RelaxParams | list
    frames: list | None = None
    workers: int = 1
    tangent: TangentSettings = field(default_factory=TangentSettings)
    name: str = "rve"
    holds_rve_states: ClassVar[bool] = True  # see macro_server.fe.material
    states_in_store: ClassVar[bool] = False  # the states are RVEState objects in memory
    progress: object = None  # progress(done, total) after each finished chunk of points
    _pool: cf.Executor | None = field(default=None, init=False, repr=False)

    def __post_init__(self):
        if self.workers < 0:
            raise ValueError(f"workers = {self.workers}: must be >= 0")
        if self.frames is not None and len(self.frames) != len(self.initial):
            raise ValueError(
                f"frames: {len(self.frames)} given for {len(self.initial)} Gauss points"
            )
        if all(f is None for f in (self.frames or [None])):
            self.frames = None
        if isinstance(self.params, RelaxParams):
            self.params = [self.params] * len(self.initial)
        if len(self.params) != len(self.initial):
            raise ValueError(
                f"params: {len(self.params)} given for {len(self.initial)} Gauss points"
            )

    @property
    def n_points(self) -> int:
        return len(self.initial)

    def load_state(self, state):
        """The RVE state a committed state stands for: itself (the states are in memory)."""
        return state

    def initial_states(self, n_gp: int) -> list:
        if n_gp != self.n_points:
            raise ValueError(
                f"the RVE material has {self.n_points} RVEs, the mesh {n_gp} Gauss points"
            )
        return list(self.initial)

    # -- pool lifetime: created on first parallel use, closed by close() / with-block
    def _executor(self):
        if self._pool is None:
            # one BLAS thread per worker: the workers already fill the cores, and
            # oversubscribed BLAS threads made the dense tangent algebra 10× slower here
            for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ.setdefault(var, "1")
            ctx = mp.get_context("spawn")  # no fork: safe with threads (numba, zenoh) in the parent
            self._pool = cf.ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=ctx,
                initializer=_init_worker,
                initargs=(self.frames,),
            )
        return self._pool

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def evaluate(
        self, F: np.ndarray, committed_states: list, need_tangent: bool = True
    ) -> RVEResponse:
        """P, A and the trial states of all Gauss points at deformation gradients F (n_gp, 2, 2)."""
        committed = committed_states
        tangent = need_tangent
        t0 = time.perf_counter()
        F = check_deformation_gradients(F, len(committed))
        n = F.shape[0]
        if self.workers <= 1 or n == 1:
            parts = []
            for i in range(n):  # point by point, so that progress can be reported
                parts.append(
                    _evaluate_points(
                        [i],
                        [committed[i]],
                        F[i : i + 1],
                        [self.params[i]],
                        self.frames,
                        tangent,
                        self.tangent,
                    )
                )
                if self.progress is not None:
                    self.progress(i + 1, n)
        else:
            chunks = [c for c in np.array_split(np.arange(n), min(self.workers, n)) if len(c)]
            pool = self._executor()
            futures = [
                pool.submit(
                    _evaluate_points,
                    c.tolist(),
                    [committed[i] for i in c],
                    F[c],
                    [self.params[i] for i in c],
                    None,
                    tangent,
                    self.tangent,
                )
                for c in chunks
            ]
            parts = []
            for future in cf.as_completed(futures):
                parts.append(future.result())
                if self.progress is not None:
                    self.progress(sum(len(p[0]) for p in parts), n)
        return gather_response(
            n, tangent, [(idx, vars(batch), batch.trial_states) for idx, batch in parts], t0
        )
