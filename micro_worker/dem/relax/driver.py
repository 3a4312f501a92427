"""Quasi-static relaxation of a periodic RVE under a prescribed deformation gradient.

``relax(state, F_new, params)`` applies the increment ΔF = F_new F⁻¹ affinely
(centres x ← ΔF x, rotations θ ← θ + φ(ΔF) with φ the polar rotation angle)
and relaxes translations and rotations to static equilibrium by

* ``"fire"``: FIRE 2.0 (Guénolé et al., Comput. Mater. Sci. 175 (2020)
  109584, Algorithm 2): semi-implicit Euler with velocity mixing, N_delay,
  half step back and velocity reset on P ≤ 0, per-particle max-step clipping;
  the power P includes couples·angular velocities;
* ``"damped"``: explicit dynamics with Cundall's local non-viscous damping
  f ← f (1 − λ sgn(f v)) per degree of freedom (Cundall, 1987), the field's
  baseline.

Both use fictitious unit masses for translations and for the scaled rotations
ψ_i = r_i θ_i (so the generalized force of a couple m_i is m_i / r_i): every
degree of freedom then has the same contact time, which is what makes the
relaxation fast.  Physical masses play no role in a quasi-static solve.

The step is chosen from the binary contact time t_c = π √(m_eff / k_eff),
m_eff = ½, k_eff = max(k_n, 2 k_t): FIRE's Δt_max = t_c / 6 (below the stability
limit, docs/micro-model.md), damped dynamics Δt = t_c / 6 by default.  Beyond the
stability limit 2/ω_max the dynamics diverge; this is detected
(``UNSTABLE``/``OVERLAP``/``NOT_FINITE``) and returned as a failure, never as a stress.

Convergence: unbalanced-force ratio ū = mean_i |(f_i, m_i / r_i)| /
mean_c |f_c| < ``tol`` and relative change of the stress over the last
``check_interval`` iterations < ``stress_tol``.

The contact spring history is updated step by step from the actual
displacements (so FIRE's back-steps are accounted for as displacements,
slip once reached is kept) and committed only in the returned state of a
converged increment; the input state is never modified.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from micro_worker.dem.constraints import BC_CODES
from micro_worker.dem.frame import frame_constraint
from micro_worker.dem.relax.loop import OK, Control, History, relax_loop
from micro_worker.dem.relax.methods import METHODS, controls
from micro_worker.dem.relax.params import RelaxParams
from micro_worker.dem.relax.precondition import stiffness_preconditioner
from micro_worker.dem.relax.predictor import contacts_changed, predicted_start, slip_onsets
from micro_worker.dem.sparse import no_factor
from micro_worker.dem.state import RVEState
from micro_worker.dem.tangent import COMPONENTS, Condensation, condensed_tangent
from micro_worker.limits import MAX_STRETCH, overstretched
from micro_worker.status import RETRYABLE, describe_status

REFRESH_WINDOW = 50
"""Iterations without the residual halving after which the stiffness preconditioner is factored
again at the iterate (springs per increment only). 256 disks, seed 3, ε_f = 100 k_n, δ = 0.01,
20 increments of Δγ = 2e-4, iterations per increment: P 232 and S 154 against 412 and 265 with
no refresh (docs/probes/precon-2026-12-21/refresh.py; docs/micro-model.md, "The stiffness
preconditioner")."""
MAX_REFRESHES = 50
"""Refreshes per relaxation, after which the last factor is kept (and the stall window of
``RelaxParams.stall_window`` can act)."""


@dataclass(frozen=True, eq=False)
class RelaxResult:
    """Outcome of :func:`relax`.

    state : the relaxed state (the input state when the relaxation failed).
    sigma : (2, 2) symmetric Cauchy stress (tension positive), NaN on failure.
    P : (2, 2) first Piola–Kirchhoff stress J σ F⁻ᵀ, NaN on failure.
    status : bit flags (0 = converged), see :func:`describe_status`.
    iterations : relaxation iterations used.
    unbalanced : final unbalanced-force ratio.
    n_contacts : touching pairs at the end.
    max_overlap : largest δ / min(r_i, r_j) at the end.
    sigma_skew : |skew(σ_LW)| / |σ_LW| of the raw contact sum (→ 0 at equilibrium).
    dt_limit : guaranteed-stable step 2/√λ_G (Gershgorin bound of the stiffness).
    time_step : the requested Δt_max (FIRE) or Δt (damped).
    sigma_contacts : symmetric Love–Weber contact stress (= sigma in the periodic cell).
    constraint_violation : D max |x_q − F X_q|, P max |[[x]] − F[[X]]|,
        S |Σ x⊗A − |V|F| / |V| (0 in the periodic cell).
    A : (2, 2, 2, 2) tangent ∂P_iJ/∂F_kL when requested, else None.
    rebuilds : pair-list rebuilds during the relaxation (beyond the initial build).
    wall_s : wall time of the call.
    method : the method whose result this is (``params.fallback`` when it was used;
        ``iterations`` then counts both attempts).
    start : "affine" (the affine map of the committed state) or "predictor" (the linearized
        predictor, :mod:`micro_worker.dem.relax.predictor`) — where the returned relaxation
        started; ``iterations`` counts every attempt.
    predicted : the predictor was accepted without a relaxation iteration.
    path_from : under ``spring_update = "increment"``, the iteration from which the springs
        followed the relaxation's path because the increment's own iteration cycled
        (``RelaxParams.stall_window``); -1: never.
    """

    state: RVEState
    sigma: np.ndarray
    P: np.ndarray
    status: int
    iterations: int
    unbalanced: float
    n_contacts: int
    max_overlap: float
    sigma_skew: float
    dt_limit: float
    time_step: float
    sigma_contacts: np.ndarray
    constraint_violation: float
    wall_s: float
    A: np.ndarray | None = None
    rebuilds: int = 0
    method: str = "fire"
    start: str = "affine"
    predicted: bool = False
    path_from: int = -1

    @property
    def converged(self) -> bool:
        return self.status == OK

    @property
    def flags(self) -> list[str]:
        return describe_status(self.status)


# ----------------------------------------------------------------- driver
def polar_angle(dF: np.ndarray) -> float:
    """Rotation angle φ of the polar decomposition ΔF = R(φ) U (exact in 2D)."""
    return math.atan2(dF[1, 0] - dF[0, 1], dF[0, 0] + dF[1, 1])


def wrap_positions(x: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Map centres into the cell: x = h (s − ⌊s⌋) with s = h⁻¹ x."""
    s = np.linalg.solve(h, x.T).T
    s -= np.floor(s)
    return s @ h.T


def committed_history(state: RVEState) -> History:
    """The committed contact history of ``state`` as the loop takes it."""
    return History(
        np.ascontiguousarray(state.contact_pairs[:, 0]),
        np.ascontiguousarray(state.contact_pairs[:, 1]),
        np.asarray(state.contact_spring),
        np.ascontiguousarray(state.contact_normal),
        np.asarray(state.contact_offset),
    )


def within_reach(history: History, x, radii, h, gap: float, periodic: bool) -> History:
    """The pairs of ``history`` whose bounding circles are within ``gap`` of each other at x
    (through the minimum image of the cell h when ``periodic``)."""
    i, j = history.i, history.j
    d = x[j] - x[i]
    if periodic:
        s = np.linalg.solve(h, d.T).T
        d = (s - np.round(s)) @ h.T
    keep = np.hypot(d[:, 0], d[:, 1]) < radii[i] + radii[j] + gap
    fields = []
    for field in history:
        kept = np.ascontiguousarray(field[keep])
        # numba types a read-only array apart from a writable one: keep each field's kind, or
        # the loop would be compiled a second time for the refreshed history
        kept.setflags(write=field.flags.writeable)
        fields.append(kept)
    return History(*fields)


def loop_control(params: RelaxParams, r_min: float, min_iter: int = 0) -> Control:
    """The loop's settings for ``params`` with the skin in units of the smallest radius."""
    return Control(
        float(params.tol), float(params.stress_tol), float(params.overlap_limit),
        float(params.skin * r_min), float(params.diverge_factor), float(params.force_tol),
        int(params.max_iter), int(params.check_interval), bool(params.boundary.mass_scaling),
        int(min_iter), params.spring_update == "increment", params.stall_iterations(),
    )  # fmt: skip


def relax(
    state: RVEState,
    F_new,
    params: RelaxParams | None = None,
    frame=None,
    tangent: str | None = None,
    predictor: Condensation | None = None,
) -> RelaxResult:
    """Relax ``state`` to static equilibrium under the deformation gradient ``F_new``.

    A pure function: ``state`` is not modified; the returned state carries the
    new positions, rotations, F and the committed contact history.  When the
    relaxation fails (``status != 0``) the returned state is the input state
    and the stresses are NaN.

    With ``frame`` (see :func:`micro_worker.dem.frame.build_frame`) ``state`` is a
    framed aggregate and ``params.boundary.bc`` ("D", "P" or "S") selects the
    penalty constraint on its boundary frame; σ is then the support-force stress
    σ = 1/(2|v|) Σ_q (f_q ⊗ x_q + x_q ⊗ f_q) and ``sigma_contacts`` the
    (weighted) Love–Weber sum, equal to it at equilibrium.

    ``tangent`` = "condensed" (static condensation; sliding branch for contacts at
    the Coulomb limit) or "fd" (central differences of relaxations), for any
    constraint, also returns A = ∂P/∂F in ``RelaxResult.A`` (see
    :mod:`micro_worker.dem.tangent`).

    A failure in :data:`RETRYABLE` is retried by ``params.fallback`` (when set) from the
    same input state; ``RelaxResult.method`` says which method's result is returned.

    ``predictor``: the :class:`~micro_worker.dem.tangent.Condensation` of ``state`` (a relaxed
    state; :func:`micro_worker.dem.tangent.condense`).  The relaxation then starts from the
    linearized prediction x = affine(F_new) + dq_dF · ΔF, θ = θ₀ + Δψ/r
    (:mod:`micro_worker.dem.relax.predictor`) instead of the affine map.  The prediction is
    accepted with 0 iterations (``RelaxResult.predicted``) when one force evaluation there
    meets the convergence test and no contact opened, closed or began to slip; otherwise it
    is relaxed from there (at least one iteration, so the stress change is tested too), and
    if that fails it is relaxed from the affine map as without a predictor (``iterations``
    counts every attempt).
    """
    t0 = time.perf_counter()
    params = params or RelaxParams()
    # no increment, nothing to predict: the affine start is the committed state itself, and a
    # solve "avoided" there would inflate the predictor's count (a relaxation takes 0 iterations)
    if (
        predictor is not None
        and predictor.method == "sparse"
        and not np.array_equal(np.asarray(F_new, dtype=np.float64), state.F)
    ):
        result, wasted = _relax_predicted(state, F_new, params, frame, predictor, t0)
        if result is not None:
            return _with_tangent(result, params, frame, tangent)
    else:
        wasted = 0
    result = _relax_once(state, F_new, params, frame, tangent, t0)
    if result.status & RETRYABLE and params.fallback is not None:
        retry = _relax_once(
            state, F_new, params.with_(method=params.fallback, fallback=None), frame, tangent, t0
        )
        result = dataclasses.replace(retry, iterations=result.iterations + retry.iterations)
    if wasted:
        result = dataclasses.replace(result, iterations=result.iterations + wasted)
    return result


def _relax_predicted(state, F_new, params, frame, cond, t0):
    """(the relaxation from the predictor, 0), or (None, its iterations) when it failed
    and the affine start has to be used."""
    F_new = np.asarray(F_new, dtype=np.float64)
    periodic = frame is None
    start = predicted_start(state, F_new, cond, periodic)
    first = _relax_once(state, F_new, params, frame, None, t0, start=start)
    if first.converged and first.iterations == 0:
        if not contacts_changed(state, first.state) and not slip_onsets(
            state, start[0], start[1], F_new, params
        ):
            accepted = dataclasses.replace(
                first, start="predictor", predicted=True, wall_s=time.perf_counter() - t0
            )
            return accepted, 0
        # the residual holds but the linearization does not: relax, testing the stress too
        first = _relax_once(state, F_new, params, frame, None, t0, start=start, min_iter=1)
    if first.converged:
        return dataclasses.replace(first, start="predictor"), 0
    return None, first.iterations


def _with_tangent(result: RelaxResult, params, frame, tangent) -> RelaxResult:
    if tangent is None or not result.converged:
        return result
    if tangent not in ("fd", "condensed"):
        raise ValueError(f"tangent: {tangent!r} is not one of [None, 'fd', 'condensed']")
    A = (
        condensed_tangent(result.state, params, frame=frame)[0]
        if tangent == "condensed"
        else fd_tangent(result.state, params, frame=frame)
    )
    return dataclasses.replace(result, A=A)


def _relax_once(
    state, F_new, params, frame, tangent, t0, start=None, min_iter: int = 0
) -> RelaxResult:
    F_new = np.asarray(F_new, dtype=np.float64)
    if F_new.shape != (2, 2) or not np.all(np.isfinite(F_new)):
        raise ValueError(f"F_new: expected a finite (2, 2) array, got shape {F_new.shape}")
    J = float(np.linalg.det(F_new))
    if not J > 0.0:
        raise ValueError(f"F_new: det(F) = {J:g} must be > 0")
    if overstretched(F_new)[0]:
        raise ValueError(
            f"F_new: a principal stretch of {np.linalg.svd(F_new, compute_uv=False)} is outside "
            f"the admissible range [1/{MAX_STRETCH:g}, {MAX_STRETCH:g}]"
        )
    if tangent not in (None, "fd", "condensed"):
        raise ValueError(f"tangent: {tangent!r} is not one of [None, 'fd', 'condensed']")
    bc = BC_CODES[params.boundary.bc]
    if (frame is None) != (bc == 0):
        raise ValueError(
            f"boundary.bc = {params.boundary.bc!r} needs "
            + ("no frame" if frame is None else "a frame (micro_worker.dem.frame.build_frame)")
        )
    dF = F_new @ np.linalg.inv(state.F)
    h = F_new @ state.H
    theta_ref = np.array(state.rotations)
    if start is None:
        x = np.ascontiguousarray(state.positions @ dF.T)
        theta = theta_ref + (polar_angle(dF) if params.affine_rotation else 0.0)
    else:  # the predictor's rotations are total: no affine rotation on top
        x = np.array(start[0], dtype=np.float64)
        theta = np.array(start[1], dtype=np.float64)
    constraint = frame_constraint(frame, params, state)
    if frame is not None:
        h = 3.0 * h  # no periodic images: a search cell three times the RVE
    r_min = float(state.radii.min())
    history = committed_history(state)
    radii = np.asarray(state.radii)
    semi_minor = np.asarray(state.semi_minor)
    control = loop_control(params, r_min, min_iter)
    stiffness = params.effective_preconditioner() == "stiffness"
    done = 0
    rebuilds = 0
    refreshes = 0
    while True:
        # the stiffness preconditioner is factored at the iterate it starts from and, under the
        # per-increment map, again where the residual stops halving (loop.Control
        # .refresh_window), a bounded number of times: a fresh factor then fits the contacts
        # that opened, closed or slid since. A refresh restarts the springs from the committed
        # history, exact for that map; with springs per iteration it would replace the slip
        # kept along the path by one return map (docs/micro-model.md, "The stiffness
        # preconditioner")
        segment = control
        factor = no_factor()
        if stiffness:
            factor = stiffness_preconditioner(
                x, theta, radii, semi_minor, h, control.skin, constraint, history,
                params.contact.code, params.contact.array(), state.reference_volume,
                params.precon_shift,
            )  # fmt: skip
            refresh = control.increment and refreshes < MAX_REFRESHES
            window = REFRESH_WINDOW if refresh else 0
            segment = control._replace(max_iter=control.max_iter - done, refresh_window=window)
        out = relax_loop(
            x, theta, theta_ref, radii, semi_minor, h, history, params.contact.code,
            params.contact.array(), METHODS[params.method], segment, controls(params, r_min),
            constraint, F_new, state.reference_volume, factor,
        )  # fmt: skip
        done += out.iterations
        rebuilds += out.rebuilds
        if not out.stale:
            break
        refreshes += 1
        # a committed contact that has opened by more than half the skin since is out of the
        # pair list the next segment starts with: its history no longer applies
        history = within_reach(history, x, radii, h, 0.5 * control.skin, frame is None)
    status = out.status
    pi, pj, touching = out.pair_i, out.pair_j, out.touching
    volume = J * state.reference_volume
    raw = out.stress / volume
    sym = 0.5 * (raw + raw.T)
    norm = float(np.linalg.norm(raw))
    skew = float(np.linalg.norm(0.5 * (raw - raw.T)) / norm) if norm > 0 else 0.0
    if status == OK:
        new_state = state.replace(
            positions=wrap_positions(x, h) if frame is None else x,
            rotations=theta,
            F=F_new,
            contact_pairs=np.stack([pi[touching], pj[touching]], axis=1),
            contact_spring=out.spring[touching],
            contact_normal=out.normal[touching],
            contact_offset=out.offset[touching],
        )
        if frame is None:
            sigma = sym
        else:
            moment = out.support.T @ x / volume  # σ = sym Σ_q f_q ⊗ x_q / |v|
            sigma = 0.5 * (moment + moment.T)
        P = J * sigma @ np.linalg.inv(F_new).T
        sigma_contacts = sym
    else:
        new_state = state
        sigma = np.full((2, 2), np.nan)
        P = np.full((2, 2), np.nan)
        sigma_contacts = np.full((2, 2), np.nan)
    A = None
    if tangent is not None and status == OK:
        A = (
            condensed_tangent(new_state, params, frame=frame)[0]
            if tangent == "condensed"
            else fd_tangent(new_state, params, frame=frame)
        )
    return RelaxResult(
        state=new_state,
        sigma=sigma,
        P=P,
        status=int(status),
        iterations=int(done),
        unbalanced=float(out.unbalanced),
        n_contacts=int(out.n_contacts),
        max_overlap=float(out.max_overlap),
        sigma_skew=skew,
        dt_limit=float(out.dt_limit),
        time_step=params.time_step(),
        sigma_contacts=sigma_contacts,
        constraint_violation=float(out.violation),
        wall_s=time.perf_counter() - t0,
        A=A,
        rebuilds=int(rebuilds),
        path_from=int(out.path_from + done - out.iterations if out.path_from >= 0 else -1),
        method=params.method,
    )


def fd_tangent(state: RVEState, params: RelaxParams, frame=None, step: float = 1e-6, F=None):
    """A by central differences of relaxations from ``state`` to F ± step e_k ⊗ e_L.

    F defaults to ``state.F`` (the incremental stiffness of a relaxed state); another F gives
    the derivative of the map F → P(relax(state, F)), e.g. from a committed state.
    """
    F = np.asarray(state.F if F is None else F, dtype=np.float64)
    A = np.empty((2, 2, 2, 2))
    for k, L in COMPONENTS:
        dF = np.zeros((2, 2))
        dF[k, L] = step
        plus = relax(state, F + dF, params, frame=frame)
        minus = relax(state, F - dF, params, frame=frame)
        if not (plus.converged and minus.converged):
            raise RuntimeError(
                f"fd_tangent: relaxation at F ± h e_{k}{L} failed ({plus.flags or minus.flags})"
            )
        A[:, :, k, L] = (plus.P - minus.P) / (2 * step)
    return A
