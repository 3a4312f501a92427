"""Stress (and tangent) of a batch of RVEs: the unit of work of a micro worker.

For each RVE of the batch, its committed state c is relaxed to the requested deformation
gradient F (:func:`micro_worker.dem.relax.relax`), giving the homogenized stresses

    σ = 1/|v| Σ_c sym(f_c ⊗ l_c)  (periodic cell)  or  1/(2|v|) Σ_q (f_q⊗x_q + x_q⊗f_q)  (frame),
    P = J σ F⁻ᵀ,

and, when asked, the tangent A = ∂P/∂F: by sparse static condensation of the relaxed state
(:func:`micro_worker.dem.tangent.condense`, the default) or by central differences of
relaxations (:func:`micro_worker.dem.relax.fd_tangent`), see :class:`TangentSettings`.  The
same function serves the in-process RVE material (``macro_server.rve.material``) and the
zenoh worker (:mod:`micro_worker.service.worker`), so that both give the same numbers.

Reference: Miehe & Dettmar, CMAME 193 (2004) 225–256.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from micro_worker.dem.relax import fd_tangent, relax
from micro_worker.dem.relax.predictor import CONDENSATIONS
from micro_worker.dem.tangent import condense
from micro_worker.status import Status

TANGENT_FAILED = int(Status.TANGENT_FAILED)
"""Status bit (as a plain int for the status arrays): the stress converged but a tangent
relaxation did not. The one alias of :attr:`micro_worker.status.Status.TANGENT_FAILED`
(:mod:`macro_server.rve.material` re-exports it)."""


TANGENT_KINDS = ("condensed", "fd")
"""The RVE tangents a batch can compute (:class:`TangentSettings` ``method``)."""


@dataclass(frozen=True)
class TangentSettings:
    """The RVE tangent: its method, and for the FD tangent its step h on F, the tolerance of
    its relaxations and their origin.

    method : "condensed" — static condensation of the relaxed trial state with each contact
        law's consistent stiffness (:func:`micro_worker.dem.tangent.condense`: sticking
        contacts elastic, contacts at the Coulomb limit on the slip branch), costing about
        one factorization; "fd" — central differences of four pairs of extra relaxations.
    origin : (FD only) "committed" — A = [P(c, F + h e) − P(c, F − h e)] / 2h with P(c, ·) the
        relaxation from the *committed* state c, i.e. the derivative of exactly the map
        the macro residual is built from (consistent: Newton converges fast also when
        contacts slide); "trial" — differences of relaxations from the relaxed trial
        state (the incremental stiffness there: cheaper, but with friction it averages
        continued loading and unloading, and Newton then converges only linearly).
    predictor : start each relaxation from the committed state's linearized response
        (:mod:`micro_worker.dem.relax.predictor`): accepted without iterations when one force
        evaluation meets the relaxation's tolerance with no contact change or slip onset,
        otherwise relaxed from there.  The committed state's condensation comes from the
        process's :data:`~micro_worker.dem.relax.predictor.CONDENSATIONS` cache (the
        condensed tangent of the trial state that became it, or one condensation per
        point and step); the results do not depend on its hits.
    """

    step: float = 1e-5
    tol: float = 1e-8
    max_iter: int = 200_000
    origin: str = "committed"
    method: str = "condensed"
    predictor: bool = False
    max_step: ClassVar[float] = 1e-2  # the largest admissible step (the job schema's too)

    def __post_init__(self):
        if self.method not in TANGENT_KINDS:
            raise ValueError(f"tangent method: {self.method!r} is not one of {list(TANGENT_KINDS)}")
        if self.origin not in ("committed", "trial"):
            raise ValueError(
                f"tangent origin: {self.origin!r} is not one of ['committed', 'trial']"
            )
        if not (0.0 < self.step <= self.max_step):
            raise ValueError(
                f"tangent step = {self.step!r} is outside the admissible range "
                f"(0, {self.max_step!r}]"
            )
        if not (0.0 < self.tol < 1.0):
            raise ValueError(f"tangent tol = {self.tol!r} is outside the admissible range (0, 1)")
        if not isinstance(self.predictor, (bool, np.bool_)):
            raise ValueError(f"predictor = {self.predictor!r} is not one of [True, False]")


@dataclass(frozen=True, eq=False)
class BatchResult:
    """Results of k RVEs.

    P, sigma : (k, 2, 2) first Piola–Kirchhoff and Cauchy stress (NaN where status != 0).
    A : (k, 2, 2, 2, 2) tangent ∂P_iJ/∂F_kL, or None when not requested.
    trial_states : k relaxed states (the committed one where status != 0).
    status : (k,) relaxation flags (micro_worker.dem.relax) | TANGENT_FAILED.
    iterations : (k,) iterations of the stress relaxation (fallback attempts included).
    contacts : (k,) touching pairs at the end.
    fallbacks : (k,) bool, the fallback method gave the result.
    n_particles : (k,) particles of each RVE.
    predicted : (k,) bool, the predictor was accepted without a relaxation iteration
    path_springs : (k,) bool, a per-increment relaxation went on with per-iteration springs
        (its iteration cycled; ``RelaxResult.path_from``)
        (:attr:`TangentSettings.predictor`; all False without it).
    """

    P: np.ndarray
    sigma: np.ndarray
    A: np.ndarray | None
    trial_states: list
    status: np.ndarray
    iterations: np.ndarray
    contacts: np.ndarray
    fallbacks: np.ndarray
    n_particles: np.ndarray
    predicted: np.ndarray = None
    path_springs: np.ndarray = None

    def __post_init__(self):
        for name in ("predicted", "path_springs"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros(len(self.status), bool))


def evaluate_points(
    states, F, params, frames, need_tangent: bool, settings: TangentSettings
) -> BatchResult:
    """Relax the committed ``states`` (k of them) to ``F`` (k, 2, 2).

    params : k RelaxParams; frames : k frames (None entries: periodic cell) or None.
    """
    k = len(states)
    F = np.asarray(F, dtype=np.float64).reshape(k, 2, 2)
    P = np.full((k, 2, 2), np.nan)
    sigma = np.full((k, 2, 2), np.nan)
    A = np.full((k, 2, 2, 2, 2), np.nan) if need_tangent else None
    status = np.zeros(k, np.int64)
    iterations = np.zeros(k, np.int64)
    contacts = np.zeros(k, np.int64)
    fallbacks = np.zeros(k, bool)
    predicted = np.zeros(k, bool)
    path_springs = np.zeros(k, bool)
    trial = []
    for m, (state, point_params) in enumerate(zip(states, params)):
        frame = frames[m] if frames is not None else None
        cond = _committed_condensation(state, point_params, frame) if settings.predictor else None
        res = relax(state, F[m], point_params, frame=frame, predictor=cond)
        status[m] = res.status
        iterations[m] = res.iterations
        contacts[m] = res.n_contacts
        fallbacks[m] = res.method != point_params.method
        predicted[m] = res.predicted
        path_springs[m] = res.path_from >= 0
        trial.append(res.state)
        if not res.converged:
            continue
        P[m] = res.P
        sigma[m] = res.sigma
        if need_tangent:
            A[m] = _tangent(state, res, F[m], point_params, frame, settings, fallbacks[m])
            if not np.all(np.isfinite(A[m])):
                status[m] |= TANGENT_FAILED
                P[m] = np.nan
    return BatchResult(
        P=P,
        sigma=sigma,
        A=A,
        trial_states=trial,
        status=status,
        iterations=iterations,
        contacts=contacts,
        fallbacks=fallbacks,
        n_particles=np.array([s.n_particles for s in trial], np.int64),
        predicted=predicted,
        path_springs=path_springs,
    )


def _committed_condensation(state, params, frame):
    """The condensation the predictor starts from, or None (the affine start) when it
    cannot be had: a state that is not an equilibrium the condensation can solve."""
    try:
        return CONDENSATIONS.get(state, params, frame)
    except (ValueError, RuntimeError, np.linalg.LinAlgError):
        return None


def _tangent(state, res, F, params, frame, settings: TangentSettings, fallback: bool):
    """The tangent of one relaxed point (NaN where it failed: the caller flags it)."""
    if fallback:  # differentiate the branch that gave the stress
        params = params.with_(method=res.method, fallback=None)
    if settings.method == "condensed":
        # through the cache: once this trial state is committed, its condensation is the
        # next step's predictor (the key is the state's content, so nothing else is shared)
        if settings.predictor:
            return CONDENSATIONS.get(res.state, params, frame).A
        return condense(res.state, params, frame).A
    try:
        tangent_params = params.with_(
            tol=settings.tol, stress_tol=settings.tol, max_iter=settings.max_iter
        )
        origin = state if settings.origin == "committed" else res.state
        return fd_tangent(
            origin,
            tangent_params,
            frame=frame,
            step=settings.step,
            F=F if settings.origin == "committed" else None,
        )
    except RuntimeError:
        return np.full((2, 2, 2, 2), np.nan)
