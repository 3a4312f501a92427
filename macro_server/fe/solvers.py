"""Nonlinear solvers for one load step, and load stepping with automatic cut-back.

A load step starts from a committed equilibrium (λ_n, u_n, states_n) and seeks u at
λ_{n+1} with

    R_free(u) = [f_int(u) − f_ext(u, λ_{n+1})]_free = 0,     u_fixed = ū(λ_{n+1}),

every material call being made from the committed states_n (a path-dependent
material integrates its history from there). The step's trial states are handed
back in the :class:`StepResult`; only :func:`solve_path` commits them, and only
for a converged step.

Convergence (the :class:`Tolerances`):

    force:      ‖R_free‖ <= max(atol, rtol · max(‖f_ext,free‖, ‖reactions‖, tiny)),
    increment:  ‖Δu‖ <= utol · ‖u‖        (Newton-type solvers only),

with ‖reactions‖ the norm of the residual on the fixed DOFs, so a purely
displacement-driven step (f_ext = 0) is measured against the forces it induces.

Solvers (all with the signature ``solver(problem, start, lam, on_iteration=None)``
once their settings are bound with :func:`functools.partial`):

* :func:`newton`: full Newton–Raphson, the consistent tangent (material and follower
  load stiffness) re-assembled and factorized at every iteration; quadratic
  convergence near the solution, with a line search by default (:class:`LineSearch`,
  a secant search on Δu·R(u + ηΔu); ``line_search=None`` for the plain iteration).
* :func:`modified_newton`: the tangent is fixed to the initial elastic one, i.e. the
  tangent of the undeformed reference state (u = 0, initial states, λ = 0) computed
  once by :func:`reference_tangent` and reused by every iteration of every step; linear
  convergence, no tangent from the material after the first. With ``tangent="step"`` it
  is the tangent of the step's converged start instead (:func:`step_tangent`, one
  material call with tangent per step): the classic modified Newton–Raphson, which
  follows the material's softening from step to step.
* :func:`dynamic_relaxation`: explicit pseudo-dynamics M v̇ = −R with lumped fictitious
  masses from the tangent's absolute row sums, m_i = s·(Δt²/4) Σ_j |K_ij| with Δt = 1,
  which by Gershgorin's theorem bounds the highest frequency by ω_max Δt <= 2/√s, the
  central-difference stability limit being 2 (Underwood, "Dynamic relaxation", in
  Belytschko & Hughes (eds.), Computational Methods for Transient Analysis,
  North-Holland 1983, ch. 5); safety s = 1.5 by default. Kinetic damping: when the
  kinetic energy ½ vᵀM v passes a peak the velocities are reset to zero, at the peak's
  estimated position. It needs one tangent per step for the masses (or given masses)
  and no linear solve.

In the first iteration of the Newton-type solvers the prescribed increment Δū enters
the linear solve (K_ff Δu_f = −R_f − K_fp Δū), so the interior follows the boundary
instead of the boundary elements absorbing the whole jump.

Line search (:class:`LineSearch`, Newton's default, optional for modified Newton): the
correction is scaled, u ← u + η Δu, with η from a secant search on the energy's
directional derivative s(η) = Δu·R_free(u + η Δu) or by backtracking on ‖R_free‖², every
trial one material evaluation (counted in ``StepResult.line_search_evaluations``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from macro_server.fe.problem import Evaluation, Problem, evaluate


# ----------------------------------------------------------------- data
@dataclass(frozen=True)
class Tolerances:
    """Convergence tolerances (see the module docstring for the criteria)."""

    rtol: float = 1e-8
    atol: float = 0.0
    utol: float = 1e-8
    tiny: float = 1e-30

    def force_limit(self, f_ext_norm: float, reaction_norm: float) -> float:
        return max(self.atol, self.rtol * max(f_ext_norm, reaction_norm, self.tiny))

    def describe(self, increment: bool) -> str:
        text = (
            f"‖R_free‖ <= max(atol={self.atol:g}, rtol={self.rtol:g}·max(‖f_ext,free‖, "
            f"‖reactions‖, {self.tiny:g}))"
        )
        return text + (f" and ‖Δu‖ <= utol={self.utol:g}·‖u‖" if increment else " (force only)")


@dataclass(frozen=True, eq=False)
class EquilibriumState:
    """A committed (converged) state of the path.

    Attributes
    ----------
    lam : float
        Load factor.
    u : ndarray, shape (n_dofs,)
        Displacements, DOF 2·node + component.
    material_states : sequence of length n_gp, or None
        Committed material states.
    """

    lam: float
    u: np.ndarray
    material_states: Sequence[Any] | None


def initial_state(problem: Problem) -> EquilibriumState:
    """λ = 0, u = 0 and the material's initial states."""
    return EquilibriumState(
        0.0, np.zeros(problem.n_dofs), problem.material.initial_states(problem.kinematics.n_points)
    )


@dataclass(frozen=True)
class IterationInfo:
    """What ``on_iteration`` receives after every iterate of a step.

    Attributes
    ----------
    solver : str
    iteration : int
    residual_norm, force_limit, increment_norm : float
        ‖R_free‖ at the iterate, the force criterion's limit, ‖Δu‖ of the correction
        that led to it (inf before the first).
    material_evaluations : int
        Material calls of the step so far (line-search trials included).
    step_length : float
        η of the line search's accepted trial for this iterate (1: the full correction).
    line_search_evaluations : int
        Material calls the line search spent on this iterate beyond the full correction's.
    line_search_failed : bool
        No trial met the sufficient decrease; the best one (smaller merit than at η = 0,
        but not by the Armijo amount) was taken.
    """

    solver: str
    iteration: int
    residual_norm: float
    force_limit: float
    increment_norm: float
    material_evaluations: int = 0
    step_length: float = 1.0
    line_search_evaluations: int = 0
    line_search_failed: bool = False


@dataclass(frozen=True, eq=False)
class StepResult:
    """Outcome of one load step.

    Attributes
    ----------
    converged : bool
    iterations : int
        Corrections applied (Newton-type: linear solves; dynamic relaxation: time steps).
    material_evaluations : int
        Batched material calls made by the step (line-search trials included).
    residual_history : tuple of float
        ‖R_free‖ at every iterate (Newton-type: the accepted trial of each correction;
        dynamic relaxation: after every material evaluation).
    increment_norm : float
        ‖Δu‖ of the last correction (inf if none was made).
    u : ndarray, shape (n_dofs,)
        Last iterate (the solution if converged).
    trial_states : sequence or None
        Material states at ``u``, to commit if converged.
    residual : ndarray, shape (n_dofs,)
        f_int − f_ext at ``u`` (reactions on the fixed DOFs); NaN where the material failed.
    message : str
        ``"converged"`` or the reason of the failure.
    criteria : str
        The convergence criteria that were applied.
    material_failed : bool
        The step failed because the material reported a nonzero status (a cut-back may
        help; another solver from the same state would meet the same point).
    line_search_evaluations : int
        Of ``material_evaluations``, those the line search spent beyond one per
        correction (0 when every full correction was accepted).
    line_search_failures : int
        Corrections whose line search found no trial with sufficient decrease and took
        its best trial instead (see :class:`LineSearch`).
    """

    converged: bool
    iterations: int
    material_evaluations: int
    residual_history: tuple[float, ...]
    increment_norm: float
    u: np.ndarray
    trial_states: Sequence[Any] | None
    residual: np.ndarray
    message: str
    criteria: str
    material_failed: bool = False
    line_search_evaluations: int = 0
    line_search_failures: int = 0


LINE_SEARCH_KINDS = ("backtracking", "secant")
"""The line searches of :class:`LineSearch` (the job's ``solver.line_search`` adds "none")."""


@dataclass(frozen=True)
class LineSearch:
    """A line search along the Newton-type correction: u ← u + η Δu, η ∈ (0, 1].

    Every trial η is one material evaluation from the committed states (with the tangent
    when the solver needs one, so that the accepted trial is the next iterate without
    another call); at most ``max_trials`` per correction, the first at η = 1. A trial that
    meets the force criterion is always accepted.

    ``kind="secant"`` (the default; Crisfield, Non-linear Finite Element Analysis of Solids
    and Structures, vol. 1, Wiley 1991, §9.3–9.5; Matthies & Strang, Int. J. Numer. Meth.
    Engng 14 (1979) 1613–1626): a root of the directional derivative of the energy,

        s(η) = Δu_f · R_f(u + η Δu),

    within ``|s(η)| <= slack · |s(0)|``. If s(1) has the sign of s(0) the full correction
    is taken (it stops short of the stationary point along Δu; no extrapolation); else the
    sign change is bracketed and narrowed by regula falsi with the Illinois modification
    (Dowell & Jarratt, BIT 11 (1971) 168–174: an end kept twice counts half), kept 5 % off
    the bracket's ends. A stationary point along Δu is what equilibrium asks for whether or
    not K is positive definite there, so the search also works past a limit point.

    ``kind="backtracking"``: Armijo backtracking on the merit φ(η) = ‖R_free(u + η Δu)‖²,

        φ(η) <= (1 − 2 c η) φ(0)        (c = ``armijo``),

    or the same slack condition on s(η); after a rejected trial the next η minimizes the
    quadratic through φ(0), φ'(0) = −2 φ(0) (exact for the Newton correction) and φ(η),
    η_new = φ(0) η² / (φ(η) − φ(0) + 2 φ(0) η), safeguarded to [``shrink_min`` η,
    ``shrink_max`` η] (Dennis & Schnabel, Numerical Methods for Unconstrained Optimization
    and Nonlinear Equations, SIAM 1996, §6.3; Nocedal & Wright, Numerical Optimization,
    2nd ed., Springer 2006, §3.5). ‖R‖ is dominated by the stiff modes: a good correction
    of a soft (bending, softening) mode often raises it, and the backtracking then creeps
    (docs/benchmarks.md: more evaluations than the secant search on every softening case).

    A trial at which the material fails (an inverted element, an RVE not relaxed) halves
    η: the line search steps back from an iterate that plain Newton would have had to cut
    back. The first correction of a step carries the prescribed increment Δū; it is
    always applied in full and only the free part is scaled. Its s(0) and φ(0) belong to
    the old free displacements with the new prescribed values — a material call — so their
    linearizations −Δu_f·b and ‖b‖² are used, b = −R_f − K_fp Δū the linear system's
    right-hand side (exact for a linear problem).

    When no trial meets the condition the decision is reported, never silent: the trial
    closest to it (smallest |s| or φ) is taken if it improves on η = 0
    (``IterationInfo.line_search_failed``, ``StepResult.line_search_failures``; the
    iteration goes on from there); otherwise, or if the material failed at every trial, the
    step fails with a message saying so, and the cut-back of :func:`solve_path` (or the
    solver fallback) takes over.

    Attributes
    ----------
    kind : {"secant", "backtracking"}
    max_trials : int in [1, 20]
        Material evaluations per correction at most (the full correction's included).
    armijo : float in (0, 0.5)
        c of the sufficient decrease (backtracking).
    slack : float in (0, 1)
        Accepted ratio |s(η)| / |s(0)| (both kinds).
    shrink_min, shrink_max : float in (0, 1)
        Bounds of the backtracking's η_new / η.
    """

    kind: str = "secant"
    max_trials: int = 5
    armijo: float = 1e-4
    slack: float = 0.8
    shrink_min: float = 0.1
    shrink_max: float = 0.5

    def __post_init__(self):
        if self.kind not in LINE_SEARCH_KINDS:
            raise ValueError(f"line search kind = {self.kind!r}; admissible {LINE_SEARCH_KINDS}")
        checks = (
            ("max_trials", self.max_trials, 1, 20, "[1, 20]"),
            ("armijo", self.armijo, 0.0, 0.5, "(0, 0.5)"),
            ("slack", self.slack, 0.0, 1.0, "(0, 1)"),
            ("shrink_min", self.shrink_min, 0.0, 1.0, "(0, 1)"),
            ("shrink_max", self.shrink_max, 0.0, 1.0, "(0, 1)"),
        )
        for field_name, value, low, high, shown in checks:
            inside = (low <= value if shown[0] == "[" else low < value) and (
                value <= high if shown[-1] == "]" else value < high
            )
            if not inside:
                raise ValueError(f"line search {field_name} = {value!r} is outside {shown}")
        if self.shrink_min > self.shrink_max:
            raise ValueError(
                f"line search shrink_min = {self.shrink_min} must not exceed "
                f"shrink_max = {self.shrink_max}"
            )


@dataclass(frozen=True, eq=False)
class ReferenceTangent:
    """Factorized initial tangent for :func:`modified_newton`.

    Attributes
    ----------
    lu : scipy.sparse.linalg.SuperLU
        LU factors of K_ff at u = 0, λ = 0 with the initial material states.
    K_fp : scipy.sparse.csr_matrix, shape (n_free, n_fixed)
        Coupling block, for the prescribed increment of a step's first iteration.
    """

    lu: Any
    K_fp: sp.csr_matrix


def reference_tangent(problem: Problem) -> ReferenceTangent:
    """Tangent of the undeformed state (one material call) restricted and factorized."""
    return step_tangent(problem, initial_state(problem), "reference tangent")


STEP_TANGENT_GIVE_UP_GROWTH = 10.0
"""The step-tangent attempt of :func:`modified_newton` is abandoned (for the initial
tangent) once ‖R_free‖ exceeds this multiple of its smallest value after the first
correction: a tangent softer than the secant makes the iteration diverge, and hundreds of
iterations would be spent before ``max_iter`` says so."""


def step_tangent(
    problem: Problem, start: EquilibriumState, what: str = "step tangent"
) -> ReferenceTangent:
    """Tangent of a converged state (u, λ and committed states of ``start``), restricted
    and factorized: one material call with tangent. Raises ValueError (starting with
    ``what``) if the material fails there or K_ff is singular."""
    ev = evaluate(problem, start.u, start.lam, start.material_states, need_tangent=True)
    if not ev.response.ok:
        raise ValueError(f"{what}: {ev.response.failure_summary()}")
    K_ff, K_fp = _blocks(problem, ev.tangent)
    try:
        return ReferenceTangent(spla.splu(K_ff.tocsc()), K_fp)
    except RuntimeError as exc:  # SuperLU: "Factor is exactly singular"
        raise ValueError(f"{what} singular: {exc}") from None


def _blocks(problem: Problem, K: sp.csr_matrix) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    free, fixed = problem.free_dofs, problem.fixed_dofs
    K_free_rows = K[free]
    return K_free_rows[:, free], K_free_rows[:, fixed]


def _force_measure(problem: Problem, ev: Evaluation, tol: Tolerances) -> tuple[float, float]:
    residual_norm = float(np.linalg.norm(ev.residual[problem.free_dofs]))
    limit = tol.force_limit(
        float(np.linalg.norm(ev.f_ext[problem.free_dofs])),
        float(np.linalg.norm(ev.residual[problem.fixed_dofs])),
    )
    return residual_norm, limit


# ----------------------------------------------------------------- Newton-type solvers
def newton(
    problem: Problem,
    start: EquilibriumState,
    lam: float,
    on_iteration: Callable[[IterationInfo], None] | None = None,
    *,
    tol: Tolerances = Tolerances(),
    max_iter: int = 25,
    line_search: LineSearch | None = LineSearch(),
    secant: bool = False,
) -> StepResult:
    """Full Newton–Raphson from ``start`` to load factor ``lam``.

    Each iteration: one material call with tangent, assembly of K = K_mat − K_load,
    LU solve of K_ff Δu_f = −R_f (− K_fp Δū in the first iteration), and the update
    u ← u + η Δu with η from the ``line_search`` (:class:`LineSearch`; η = 1 when the full
    correction is acceptable, which is the rule near the solution, so the quadratic rate is
    kept; ``None``: always η = 1). Converged when both the force and the increment criteria
    hold (module docstring).

    ``secant``: the material tangent of every Gauss point is corrected by the secant of its
    last two evaluations (:class:`SecantTangent`): for a material whose tangent is not the
    derivative of the stress map the residual uses (the RVE's condensed tangent against
    relaxations along a frictional path) this restores part of the rate; an exact tangent
    keeps a superlinear one.
    """
    return _newton_like(
        problem,
        start,
        lam,
        on_iteration,
        tol,
        max_iter,
        None,
        "newton",
        line_search=line_search,
        secant=secant,
    )


class SecantTangent:
    """Rank-one secant correction of the material tangent per Gauss point, within a step.

    With the 4-vectors f = vec F and p = vec P of a Gauss point at the last two iterates,
    Δf = f_k − f_{k−1}, Δp = p_k − p_{k−1}, the tangent A_k (4 × 4) of iterate k becomes

        A_k ← A_k + (Δp − A_k Δf) ⊗ Δf / (Δf · Δf),

    the least change of A_k that satisfies the secant condition A Δf = Δp (Broyden's "good"
    update, Dennis & Moré, SIAM Rev. 19 (1977) 46–89, applied per material point).  Points
    that did not move (|Δf| <= 1e-12 |f|) keep their tangent.  One object per step attempt:
    every iterate is relaxed from the same committed states, so the secants sample one map.
    """

    def __init__(self):
        self.F: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.corrected = 0

    def __call__(self, F: np.ndarray, response) -> np.ndarray:
        f = np.asarray(F, dtype=float).reshape(-1, 4)
        p = np.asarray(response.P, dtype=float).reshape(-1, 4)
        A = np.array(response.A, dtype=float).reshape(-1, 4, 4)
        if self.F is not None and self.F.shape == f.shape:
            df = f - self.F
            dp = p - self.P
            norm2 = np.einsum("gi,gi->g", df, df)
            moved = norm2 > (1e-12 * np.linalg.norm(f, axis=1)) ** 2
            miss = dp[moved] - np.einsum("gij,gj->gi", A[moved], df[moved])
            A[moved] += np.einsum("gi,gj->gij", miss, df[moved]) / norm2[moved, None, None]
            self.corrected = int(moved.sum())
        self.F, self.P = f.copy(), p.copy()
        return A.reshape(-1, 2, 2, 2, 2)


def modified_newton(
    problem: Problem,
    start: EquilibriumState,
    lam: float,
    on_iteration: Callable[[IterationInfo], None] | None = None,
    *,
    reference: ReferenceTangent | None = None,
    tol: Tolerances = Tolerances(),
    max_iter: int = 300,
    anderson: int = 0,
    tangent: str = "initial",
    line_search: LineSearch | None = None,
) -> StepResult:
    """Modified Newton: every iteration solves with one fixed tangent.

    The tangent is that of the undeformed reference state (u = 0, λ = 0, initial
    states) — from the first step, reused. Pass ``reference=reference_tangent(problem)``
    (e.g. through :func:`functools.partial`) so that it is computed and factorized once
    for the whole path; without it each call computes it again (one more material call).
    Material calls then never ask for a tangent. Convergence is linear.

    ``anderson`` = m > 0 accelerates the fixed-point iteration x ← x + K₀⁻¹(−R(x)) over the
    free displacements by Anderson mixing of depth m (Walker & Ni, SIAM J. Numer. Anal. 49
    (2011) 1715–1735, type II): with f_k = K₀⁻¹(−R(x_k)) and the differences ΔX, ΔF of the
    last m iterates and corrections, x_{k+1} = x_k + f_k − (ΔX + ΔF) γ, γ = argmin
    ‖f_k − ΔF γ‖. No extra material call; the history restarts when the residual grows
    beyond twice its smallest value in the step (softening RVEs make R rough). When the
    initial tangent is much stiffer than the current one (post-peak), plain modified
    Newton creeps; the mixing recovers the soft directions from the secant information.

    ``tangent="step"``: the fixed tangent is that of ``start`` (:func:`step_tangent`), a
    material call with tangent at the start of each step (for the RVE material 2·4 + 1
    relaxations per Gauss point, about as many as nine iterations), in exchange for a
    contraction rate that follows the softening. Should that tangent be unusable
    (singular K_ff, a material failure at the start) or its iteration fail (not converged,
    an iterate the material rejects, or a residual growing past
    :data:`STEP_TANGENT_GIVE_UP_GROWTH` × its best), the step is done again from ``start``
    with ``reference`` (the initial tangent); the message says so, and the counts add up.

    ``line_search`` (:class:`LineSearch`, default none): backtracking on ‖R_free‖² along
    the modified-Newton (or mixed) correction. That correction is not the Newton one, so
    it need not be a descent direction of the merit; where it is not, the line search
    reports its failure (a step it cannot pass is cut back). Off by default: the
    iterations with a fixed tangent and Anderson mixing are not monotone in ‖R_free‖.
    """
    if tangent not in ("initial", "step"):
        raise ValueError(f"tangent = {tangent!r}; admissible 'initial' or 'step'")
    if not 0 <= anderson <= 50:
        raise ValueError(f"anderson = {anderson} is outside the admissible range [0, 50]")
    if reference is None:
        reference = reference_tangent(problem)
    if tangent == "initial":
        return _newton_like(
            problem,
            start,
            lam,
            on_iteration,
            tol,
            max_iter,
            reference,
            "modified_newton",
            anderson=anderson,
            line_search=line_search,
        )
    try:
        own = step_tangent(problem, start)
    except ValueError as exc:
        first, reason = None, str(exc)
    else:
        first = _newton_like(
            problem,
            start,
            lam,
            on_iteration,
            tol,
            max_iter,
            own,
            "modified_newton",
            anderson=anderson,
            line_search=line_search,
            give_up_growth=STEP_TANGENT_GIVE_UP_GROWTH,
        )
        if first.converged:
            return replace(first, material_evaluations=first.material_evaluations + 1)
        reason = first.message
    # the step's own tangent is singular, or its iterates failed (a softened tangent can
    # throw an iterate far enough to invert elements): the initial tangent, stiffer, is safe
    second = _newton_like(
        problem,
        start,
        lam,
        on_iteration,
        tol,
        max_iter,
        reference,
        "modified_newton",
        anderson=anderson,
        line_search=line_search,
    )
    return retried(
        first,
        second,
        f"{second.message} (initial tangent, after the step tangent: {reason})",
        extra_evaluations=1,
    )


def retried(
    first: StepResult | None, second: StepResult, message: str, extra_evaluations: int = 0
) -> StepResult:
    """``second``, a step redone from the same start after ``first`` failed (None: an
    attempt that never iterated), with the iterations, material calls and residuals of
    both attempts, ``extra_evaluations`` material calls made outside them, and ``message``."""
    if first is None:
        first = replace(
            second,
            iterations=0,
            material_evaluations=0,
            residual_history=(),
            line_search_evaluations=0,
            line_search_failures=0,
        )
    return replace(
        second,
        iterations=first.iterations + second.iterations,
        material_evaluations=first.material_evaluations
        + second.material_evaluations
        + extra_evaluations,
        residual_history=first.residual_history + second.residual_history,
        line_search_evaluations=first.line_search_evaluations + second.line_search_evaluations,
        line_search_failures=first.line_search_failures + second.line_search_failures,
        message=message,
    )


def _newton_like(
    problem: Problem,
    start: EquilibriumState,
    lam: float,
    on_iteration,
    tol: Tolerances,
    max_iter: int,
    reference: ReferenceTangent | None,
    name: str,
    anderson: int = 0,
    give_up_growth: float | None = None,
    line_search: LineSearch | None = None,
    secant: bool = False,
) -> StepResult:
    free, fixed = problem.free_dofs, problem.fixed_dofs
    update = SecantTangent() if secant and reference is None else None
    mixing = _AndersonMixing(anderson) if anderson > 0 else None
    criteria = tol.describe(increment=True)
    u = np.array(start.u, dtype=float, copy=True)
    du_fixed = problem.fixed_values(lam) - u[fixed]
    history: list[float] = []
    increment_norm = math.inf
    counts = {"evaluations": 0, "line_search": 0, "failures": 0}
    latest: list[Evaluation] = []  # the most recent material call

    def call(at: np.ndarray) -> Evaluation:
        ev = evaluate(
            problem,
            at,
            lam,
            start.material_states,
            need_tangent=reference is None,
            tangent_update=update,
        )
        counts["evaluations"] += 1
        latest[:] = [ev]
        return ev

    def finish(converged: bool, message: str, ev: Evaluation, iterations: int) -> StepResult:
        return StepResult(
            converged,
            iterations,
            counts["evaluations"],
            tuple(history),
            increment_norm,
            u.copy(),
            ev.response.trial_states,
            ev.residual,
            message,
            criteria,
            not ev.response.ok,
            counts["line_search"],
            counts["failures"],
        )

    ev = call(u)
    trial = _Trial(ev, 1.0, 0, False)
    for iteration in range(max_iter + 1):
        ev = trial.ev
        if not ev.response.ok:
            history.append(math.nan)
            return finish(False, ev.response.failure_summary(), ev, iteration)
        residual_norm, limit = _force_measure(problem, ev, tol)
        history.append(residual_norm)
        if on_iteration is not None:
            on_iteration(
                IterationInfo(
                    name,
                    iteration,
                    residual_norm,
                    limit,
                    increment_norm,
                    counts["evaluations"],
                    trial.eta,
                    trial.extra,
                    trial.failed,
                )
            )
        if not math.isfinite(residual_norm):
            return finish(False, "residual not finite", ev, iteration)
        if (
            give_up_growth is not None
            and iteration > 1
            and residual_norm > give_up_growth * min(history[1:])
        ):
            return finish(
                False,
                f"diverging: ‖R_free‖ = {residual_norm:.3e} is more than "
                f"{give_up_growth:g} × its smallest value in the step",
                ev,
                iteration,
            )
        if (
            iteration > 0
            and residual_norm <= limit
            and increment_norm <= tol.utol * float(np.linalg.norm(u))
        ):
            if ev is not latest[0]:
                # the best trial of a failed line search, not the last call: evaluate it
                # again, so that the accepted iterate is the material's last call (the
                # remote RVE store keeps the trial states of the last call only)
                ev = call(u)
                counts["line_search"] += 1
            return finish(True, "converged", ev, iteration)
        if iteration == max_iter:
            return finish(
                False,
                f"not converged in {max_iter} iterations (‖R_free‖ = "
                f"{residual_norm:.3e}, limit {limit:.3e}, ‖Δu‖ = "
                f"{increment_norm:.3e})",
                ev,
                iteration,
            )
        if reference is None:
            K_ff, K_fp = _blocks(problem, ev.tangent)
            try:
                lu = spla.splu(K_ff.tocsc())
            except RuntimeError as exc:  # SuperLU: "Factor is exactly singular"
                return finish(False, f"tangent singular: {exc}", ev, iteration)
        else:
            lu, K_fp = reference.lu, reference.K_fp
        rhs = -ev.residual[free]
        if np.any(du_fixed):
            rhs = rhs - K_fp @ du_fixed
        du_free = lu.solve(rhs)
        if not np.all(np.isfinite(du_free)):
            return finish(False, "linear solve gave non-finite corrections", ev, iteration)
        if mixing is not None and not np.any(du_fixed):  # the prescribed part is applied first
            du_free = mixing.step(u[free], du_free, residual_norm)
        if line_search is None:
            trial = _Trial(call(_moved(u, free, fixed, du_free, du_fixed, 1.0)), 1.0, 0, False)
        else:
            # s(0) = −Δu_f·b and φ(0) = ‖b‖², b the right-hand side: exact but in the
            # first iteration, where they linearize the residual at the new prescribed
            # values (LineSearch docstring)
            if line_search.kind == "secant":
                trial = _secant(
                    problem, call, tol, line_search, u, du_free, du_fixed, -float(du_free @ rhs)
                )
            else:
                trial = _backtrack(
                    problem,
                    call,
                    tol,
                    line_search,
                    u,
                    du_free,
                    du_fixed,
                    float(rhs @ rhs),
                    -float(du_free @ rhs),
                )
            counts["line_search"] += trial.extra
            counts["failures"] += trial.failed
            if trial.message:
                # at the iterate, unless the material failed at every trial (a material
                # failure: the cut-back's business, not the solver fallback's)
                return finish(
                    False, trial.message, ev if trial.ev.response.ok else trial.ev, iteration
                )
        u = _moved(u, free, fixed, du_free, du_fixed, trial.eta)
        increment_norm = float(np.sqrt(trial.eta**2 * (du_free @ du_free) + du_fixed @ du_fixed))
        du_fixed = np.zeros_like(du_fixed)
    raise AssertionError("unreachable")


@dataclass(frozen=True, eq=False)
class _Trial:
    """The outcome of one correction: the accepted evaluation and its step length η, the
    line search's extra calls, whether it fell back on its best trial, and a failure
    message (non-empty: the step fails, at ``ev``)."""

    ev: Evaluation
    eta: float
    extra: int
    failed: bool
    message: str = ""


def _moved(
    u: np.ndarray,
    free: np.ndarray,
    fixed: np.ndarray,
    du_free: np.ndarray,
    du_fixed: np.ndarray,
    eta: float,
) -> np.ndarray:
    """u + (η Δu_f, Δū): only the free part of a correction is scaled."""
    moved = u.copy()
    moved[free] += eta * du_free
    moved[fixed] += du_fixed
    return moved


def _backtrack(
    problem: Problem,
    call: Callable[[np.ndarray], Evaluation],
    tol: Tolerances,
    search: LineSearch,
    u: np.ndarray,
    du_free: np.ndarray,
    du_fixed: np.ndarray,
    phi0: float,
    s0: float,
) -> _Trial:
    """The backtracking of :class:`LineSearch` along (Δu_f, Δū) from ``u``."""
    free, fixed = problem.free_dofs, problem.fixed_dofs
    eta = 1.0
    best: tuple[float, float, Evaluation] | None = None
    tried: list[str] = []
    ev = None
    for k in range(search.max_trials):
        ev = call(_moved(u, free, fixed, du_free, du_fixed, eta))
        phi = math.inf
        if ev.response.ok:
            residual_norm, limit = _force_measure(problem, ev, tol)
            if math.isfinite(residual_norm):
                phi = residual_norm**2
                s_eta = float(du_free @ ev.residual[free])
                if (
                    phi <= (1.0 - 2.0 * search.armijo * eta) * phi0
                    or abs(s_eta) <= search.slack * abs(s0)
                    or residual_norm <= limit
                ):
                    return _Trial(ev, eta, k, False)
                if best is None or phi < best[0]:
                    best = (phi, eta, ev)
        tried.append(f"{eta:.3g}")
        if math.isfinite(phi):
            # minimizer of the quadratic through φ(0), φ'(0) = −2φ(0) and φ(η)
            curvature = phi - phi0 + 2.0 * phi0 * eta
            proposal = phi0 * eta**2 / curvature if curvature > 0.0 else search.shrink_min * eta
            eta = min(max(proposal, search.shrink_min * eta), search.shrink_max * eta)
        else:  # the material failed there, or the residual is not finite: halve
            eta *= 0.5
    extra = search.max_trials - 1
    if best is not None and best[0] < phi0:
        return _Trial(best[2], best[1], extra, True)
    if best is None:  # the material failed at every trial: the step is the cut-back's
        return _Trial(
            ev,
            eta,
            extra,
            False,
            _all_failed(ev, tried),
        )
    return _Trial(
        best[2],
        best[1],
        extra,
        False,
        f"line search: none of {search.max_trials} trials (η = {', '.join(tried)}) "
        f"reduced ‖R_free‖ below {math.sqrt(phi0):.3e} (smallest {math.sqrt(best[0]):.3e})",
    )


def _secant(
    problem: Problem,
    call: Callable[[np.ndarray], Evaluation],
    tol: Tolerances,
    search: LineSearch,
    u: np.ndarray,
    du_free: np.ndarray,
    du_fixed: np.ndarray,
    s0: float,
) -> _Trial:
    """The Illinois search of :class:`LineSearch` (``kind="secant"``) for a root of
    s(η) = Δu_f·R_f(u + η Δu) in (0, 1], from ``u``."""
    free, fixed = problem.free_dofs, problem.fixed_dofs
    a, s_a = 0.0, s0  # s(a) has the sign of s(0); s(b), once known, the other
    b, s_b = math.nan, math.nan
    upper = 1.0  # below the smallest η at which the material failed
    eta, last_side = 1.0, ""
    best: tuple[float, float, Evaluation] | None = None
    tried: list[str] = []
    ev = None
    for k in range(search.max_trials):
        ev = call(_moved(u, free, fixed, du_free, du_fixed, eta))
        tried.append(f"{eta:.3g}")
        if not ev.response.ok or not np.all(np.isfinite(ev.residual[free])):
            upper, b, s_b = eta, math.nan, math.nan  # the material failed there
            eta = a + 0.5 * (upper - a)
            continue
        residual_norm, limit = _force_measure(problem, ev, tol)
        s = float(du_free @ ev.residual[free])
        if abs(s) <= search.slack * abs(s0) or residual_norm <= limit:
            return _Trial(ev, eta, k, False)
        if k == 0 and s * s0 >= 0.0:
            # no sign change up to the full correction: it stops short of the stationary
            # point along Δu (K indefinite: moves away from it); not extrapolated. (s(0) = 0,
            # Δu orthogonal to R: no information along Δu either way)
            return _Trial(ev, eta, k, False)
        if best is None or abs(s) < best[0]:
            best = (abs(s), eta, ev)
        if s * s0 > 0.0:
            a, s_a = eta, s
            if last_side == "a" and not math.isnan(s_b):
                s_b *= 0.5  # Illinois: an end kept twice counts half
            last_side = "a"
        else:
            b, s_b = eta, s
            if last_side == "b":
                s_a *= 0.5
            last_side = "b"
        if math.isnan(b):  # no sign change below the failed η: bisect towards it
            eta = a + 0.5 * (upper - a)
            continue
        # regula falsi in [a, b], kept off the ends
        proposal = b - s_b * (b - a) / (s_b - s_a)
        width = b - a
        eta = min(max(proposal, a + 0.05 * width), b - 0.05 * width)
    extra = search.max_trials - 1
    if best is None:  # the material failed at every trial: the step is the cut-back's
        return _Trial(ev, eta, extra, False, _all_failed(ev, tried))
    if best[0] < abs(s0):
        return _Trial(best[2], best[1], extra, True)
    return _Trial(
        best[2],
        best[1],
        extra,
        False,
        f"line search: none of {search.max_trials} trials (η = {', '.join(tried)}) "
        f"reduced |Δu·R_free| below {abs(s0):.3e} (smallest {best[0]:.3e})",
    )


def _all_failed(ev: Evaluation, tried: list[str]) -> str:
    """The message of a line search whose every trial the material rejected (it starts
    with the material's own summary, as a failure without line search does)."""
    summary = ev.response.failure_summary() or "residual not finite"
    return f"{summary}, at every line-search trial (η = {', '.join(tried)})"


class _AndersonMixing:
    """Anderson mixing of depth m for x ← x + f(x) (see :func:`modified_newton`)."""

    def __init__(self, depth: int):
        self.depth = depth
        self.x: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.best = math.inf

    def step(self, x: np.ndarray, f: np.ndarray, residual_norm: float) -> np.ndarray:
        """The mixed correction to add to x."""
        if residual_norm > 2.0 * self.best:  # diverging: forget the secant history
            self.x, self.f = [], []
        self.best = min(self.best, residual_norm)
        self.x.append(x.copy())
        self.f.append(f.copy())
        if len(self.x) > self.depth + 1:
            self.x.pop(0)
            self.f.pop(0)
        if len(self.x) < 2:
            return f
        dX = np.column_stack([b - a for a, b in zip(self.x[:-1], self.x[1:])])
        dF = np.column_stack([b - a for a, b in zip(self.f[:-1], self.f[1:])])
        gamma, *_ = np.linalg.lstsq(dF, f, rcond=1e-10)
        return f - (dX + dF) @ gamma


# ----------------------------------------------------------------- dynamic relaxation
def lumped_masses(K_ff: sp.spmatrix, safety: float = 1.0) -> np.ndarray:
    """Fictitious masses m_i = safety · ¼ Σ_j |K_ij| (Δt = 1 stable by Gershgorin)."""
    return safety * 0.25 * np.asarray(abs(K_ff).sum(axis=1)).ravel()


def dynamic_relaxation(
    problem: Problem,
    start: EquilibriumState,
    lam: float,
    on_iteration: Callable[[IterationInfo], None] | None = None,
    *,
    tol: Tolerances = Tolerances(),
    max_iter: int = 100_000,
    masses: np.ndarray | None = None,
    mass_safety: float = 1.5,
    divergence_factor: float = 1e6,
) -> StepResult:
    """Dynamic relaxation with kinetic damping from ``start`` to ``lam``.

    Leapfrog with Δt = 1 on the free DOFs, the fixed ones set to ū(λ) at once:

        v_{n+½} = v_{n−½} + M⁻¹ (f_ext − f_int)(u_n),     u_{n+1} = u_n + v_{n+½}.

    Kinetic damping: if ½ v_{n+½}ᵀ M v_{n+½} < ½ v_{n−½}ᵀ M v_{n−½}, the kinetic energy
    peaked; the usual correction of Barnes' kinetic damping, u* = u_{n+1} − 3/2 v_{n+½}
    + ½ M⁻¹R_n (e.g. Topping & Khan, Parallel Finite Element Computations, 1996), which
    with the leapfrog update is u* = u_n − ½ v_{n−½}, puts the peak there. The motion
    restarts from rest at u* with the half step v_{½} = ½ M⁻¹ (f_ext − f_int)(u*), which
    costs one more material call per reset. Without the correction (a restart at u_n) the
    motion falls into a reset every other step and needs far more steps (docs/macro.md,
    History).

    Masses m_i = mass_safety · ¼ Σ_j |K_ij| (module docstring) come from the tangent at
    the step's start point (prescribed values applied) unless ``masses`` (n_free,) are
    given. Gershgorin gives ω_max Δt <= 2/√mass_safety, and ω Δt = 2 is itself the
    leapfrog limit, attained by checkerboard modes: mass_safety = 1 sits on that limit and
    is unstable; 1.5 (default) leaves room for the tangent to stiffen during the step.

    The prescribed jump ū(λ_{n+1}) − ū(λ_n) is applied at once, so a step must be small
    enough for the boundary elements (cut-back takes care of that). The step fails if
    ‖R_free‖ grows by ``divergence_factor`` over its starting value (instability).
    Converged on the force criterion alone: the per-step motion is a pseudo-time
    increment, not a correction. ``iterations`` counts time steps; material calls
    (one per step, one per reset, one at the start) are ``material_evaluations``.
    """
    free, fixed = problem.free_dofs, problem.fixed_dofs
    criteria = tol.describe(increment=False)
    u = np.array(start.u, dtype=float, copy=True)
    u[fixed] = problem.fixed_values(lam)
    history: list[float] = []
    increment_norm = math.inf
    iteration = 0

    def finish(converged: bool, message: str, ev: Evaluation) -> StepResult:
        return StepResult(
            converged,
            iteration,
            len(history),
            tuple(history),
            increment_norm,
            u.copy(),
            ev.response.trial_states,
            ev.residual,
            message,
            criteria,
            not ev.response.ok,
        )

    def failed_material(ev: Evaluation) -> StepResult:
        history.append(math.nan)
        return finish(False, ev.response.failure_summary(), ev)

    ev = evaluate(problem, u, lam, start.material_states, need_tangent=masses is None)
    if not ev.response.ok:
        return failed_material(ev)
    if masses is None:
        masses = lumped_masses(_blocks(problem, ev.tangent)[0], mass_safety)
    masses = np.asarray(masses, dtype=float)
    if masses.shape != free.shape or not np.all(masses > 0.0):
        return finish(
            False,
            "fictitious masses must be positive for every free DOF (a free DOF without stiffness?)",
            ev,
        )
    velocity = np.zeros_like(masses)
    kinetic_energy = 0.0
    restart = True
    first_norm = None
    while True:
        residual_norm, limit = _force_measure(problem, ev, tol)
        history.append(residual_norm)
        first_norm = residual_norm if first_norm is None else first_norm
        if on_iteration is not None:
            on_iteration(
                IterationInfo("dynamic_relaxation", iteration, residual_norm, limit, increment_norm)
            )
        if not math.isfinite(residual_norm):
            return finish(False, "residual not finite", ev)
        if residual_norm <= limit:
            return finish(True, "converged", ev)
        if residual_norm > divergence_factor * max(first_norm, limit):
            return finish(
                False,
                f"diverged: ‖R_free‖ grew from {first_norm:.3e} to "
                f"{residual_norm:.3e} (masses too small for the stiffness?)",
                ev,
            )
        if iteration == max_iter:
            return finish(
                False,
                f"not converged in {max_iter} iterations (‖R_free‖ = "
                f"{residual_norm:.3e}, limit {limit:.3e})",
                ev,
            )
        acceleration = -ev.residual[free] / masses
        if restart:
            velocity = 0.5 * acceleration
            restart = False
        else:
            new_velocity = velocity + acceleration
            if 0.5 * float(masses @ new_velocity**2) < kinetic_energy:
                # kinetic-energy peak: back to its estimate u_n − ½ v_{n−½}, restart from rest
                u[free] -= 0.5 * velocity
                increment_norm = 0.5 * float(np.linalg.norm(velocity))
                kinetic_energy = 0.0
                restart = True
                ev = evaluate(problem, u, lam, start.material_states, need_tangent=False)
                if not ev.response.ok:
                    return failed_material(ev)
                continue
            velocity = new_velocity
        kinetic_energy = 0.5 * float(masses @ velocity**2)
        u[free] += velocity
        increment_norm = float(np.linalg.norm(velocity))
        iteration += 1
        ev = evaluate(problem, u, lam, start.material_states, need_tangent=False)
        if not ev.response.ok:
            return failed_material(ev)


# ----------------------------------------------------------------- load stepping
Solver = Callable[..., StepResult]


@dataclass(frozen=True, eq=False)
class StepRecord:
    """One attempted load step of a path.

    Attributes
    ----------
    attempt : int
        Running number of the attempt (accepted or not).
    lam_from, lam_to : float
    accepted : bool
    result : StepResult
    reactions : dict[str, ndarray (2,)] or None
        Per Dirichlet node set, for accepted steps.
    next_step : float
        The Δλ the stepper tries next (for resuming a path exactly where it stopped).
    committed_states : sequence or None
        For accepted steps, the material states committed (``result.trial_states``, or
        what the material's ``commit`` made of them).
    at_floor : bool
        A rejected attempt at the cut-back floor (Δλ = ``dlam_min``): the path stops after it
        (the solver's own test, so that a caller need not re-derive it).
    """

    attempt: int
    lam_from: float
    lam_to: float
    accepted: bool
    result: StepResult
    reactions: dict | None
    next_step: float = math.nan
    committed_states: Sequence | None = None
    at_floor: bool = False


@dataclass(frozen=True, eq=False)
class PathResult:
    """Outcome of :func:`solve_path`.

    Attributes
    ----------
    completed : bool
        All load targets were reached.
    message : str
    states : tuple of EquilibriumState
        The committed states, the start first.
    records : tuple of StepRecord
        Every attempt, rejected ones included.
    """

    completed: bool
    message: str
    states: tuple[EquilibriumState, ...]
    records: tuple[StepRecord, ...]

    @property
    def final(self) -> EquilibriumState:
        return self.states[-1]

    @property
    def accepted(self) -> tuple[StepRecord, ...]:
        return tuple(record for record in self.records if record.accepted)

    @property
    def rejected(self) -> tuple[StepRecord, ...]:
        return tuple(record for record in self.records if not record.accepted)


def solve_path(
    problem: Problem,
    solver: Solver,
    loads: Sequence[float],
    *,
    start: EquilibriumState | None = None,
    dlam_min: float = 1e-4,
    growth: float = 2.0,
    on_step: Callable[[StepRecord], None] | None = None,
    on_iteration: Callable[[IterationInfo], None] | None = None,
    initial_step: float | None = None,
) -> PathResult:
    """Follow the load factors ``loads`` (targets, in order) with automatic cut-back.

    Between consecutive targets the nominal step is their difference. A step whose
    solver does not converge — including any nonzero material status, which the
    solvers report as non-convergence — is halved and retried from the committed
    state; after an accepted cut step the step grows by ``growth`` up to the nominal
    one. The attempt at Δλ = ``dlam_min`` is the last: if it fails the path stops with
    ``"step from λ=… to λ=… failed at Δλ = floor = …: <reason>"``. Only accepted steps
    commit the solver's trial states (through ``problem.material.commit(trial_states)``
    when the material has one).

    ``solver(problem, start, lam, on_iteration=...)`` is :func:`newton`,
    :func:`modified_newton` or :func:`dynamic_relaxation` with settings bound by
    :func:`functools.partial`.

    ``initial_step``: the first Δλ towards the first target (default: the nominal
    step); a resumed path passes the ``next_step`` of its last record so that it
    takes the same steps as an uninterrupted one.
    """
    if dlam_min <= 0.0:
        raise ValueError(f"dlam_min must be positive, got {dlam_min}")
    state = start if start is not None else initial_state(problem)
    states = [state]
    # a material whose states live elsewhere (the job store) promotes accepted trial states
    commit = getattr(problem.material, "commit", None)
    records: list[StepRecord] = []

    def record(
        lam_from: float,
        lam_to: float,
        accepted: bool,
        result: StepResult,
        next_step: float,
        committed=None,
        at_floor: bool = False,
    ):
        entry = StepRecord(
            len(records),
            lam_from,
            lam_to,
            accepted,
            result,
            problem.reactions(result.residual) if accepted else None,
            next_step,
            committed,
            at_floor,
        )
        records.append(entry)
        if on_step is not None:
            on_step(entry)

    for index, target in enumerate(loads):
        target = float(target)
        nominal = abs(target - state.lam)
        direction = math.copysign(1.0, target - state.lam)
        step = nominal
        if index == 0 and initial_step is not None and initial_step > 0.0:
            step = min(float(initial_step), nominal)
        # the last piece of an interval may be shorter than dlam_min: compare with round-off
        while abs(target - state.lam) > 1e-12 * max(1.0, abs(target)):
            remaining = abs(target - state.lam)
            size = min(step, remaining)
            lam_to = target if size == remaining else state.lam + direction * size
            result = solver(problem, state, lam_to, on_iteration=on_iteration)
            if result.converged:
                if step < nominal:
                    step = min(growth * step, nominal)
                committed = result.trial_states
                if committed is not None and commit is not None:
                    committed = commit(committed)
                record(state.lam, lam_to, True, result, step, committed)
                state = EquilibriumState(lam_to, result.u, committed)
                states.append(state)
                continue
            floor_reached = size <= dlam_min * (1.0 + 1e-12)
            step = max(0.5 * size, dlam_min)
            record(state.lam, lam_to, False, result, step, at_floor=floor_reached)
            if floor_reached:
                message = (
                    f"step from λ={state.lam:.6g} to λ={lam_to:.6g} failed at Δλ = floor "
                    f"= {size:.3g}: {result.message}"
                )
                return PathResult(False, message, tuple(states), tuple(records))
    message = (
        f"completed: {len(states) - 1} accepted step(s), "
        f"{sum(not r.accepted for r in records)} rejected"
    )
    return PathResult(True, message, tuple(states), tuple(records))
