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
m_eff = ½, k_eff = max(k_n, 2 k_t): FIRE's Δt_max = t_c / 6 (the textbook
10·Δt₀ overshoots the stability limit and triples the iteration count),
damped dynamics Δt = t_c / 6 by default.  Beyond the stability limit 2/ω_max
the dynamics diverge; this is detected (``UNSTABLE``/``OVERLAP``/``NOT_FINITE``)
and returned as a failure, never as a stress.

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
from numba import njit

from micro_worker.dem.constraints import (
    BC_NAMES,
    BC_PERIODIC,
    apply_inverse_mass,
    mass_norm2,
    mass_setup,
    pair_weights,
    penalty_eigen_lower,
    penalty_rows,
    support_forces,
)
from micro_worker.dem.contact.kernel import (
    contact_forces_shaped,
    stiffness_rows,
)
from micro_worker.dem.neighbors import build_pairs, transfer_history
from micro_worker.dem.relax.methods import METHOD_FIRE, METHODS
from micro_worker.dem.relax.params import (
    RelaxParams,
)
from micro_worker.dem.state import RVEState
from micro_worker.status import RETRYABLE, Status, describe_status

# the kernel's status codes (numba reads module-level ints; the values come from Status)
OK = int(Status.OK)
MAX_ITER = int(Status.MAX_ITER)
NOT_FINITE = int(Status.NOT_FINITE)
OVERLAP = int(Status.OVERLAP)
UNSTABLE = int(Status.UNSTABLE)
FIRE_STALLED = int(Status.FIRE_STALLED)
CELL_TOO_SMALL = int(Status.CELL_TOO_SMALL)
HISTORY_LOST = int(Status.HISTORY_LOST)
PENALTY_UNSTABLE = int(Status.PENALTY_UNSTABLE)
CONTACT_NOT_CONVERGED = int(Status.CONTACT_NOT_CONVERGED)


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

    @property
    def converged(self) -> bool:
        return self.status == OK

    @property
    def flags(self) -> list[str]:
        return describe_status(self.status)


# ----------------------------------------------------------------- kernel
@njit(cache=True, nogil=True, error_model="numpy")
def _stable_step(rows, inv_m, inv_mr, previous):
    """min(previous, 2/√λ_G) with λ_G = max_d row_d / m_d >= λ_max(M⁻¹ K) (Gershgorin)."""
    bound = 0.0
    for i in range(rows.shape[0]):
        bound = max(bound, rows[i, 0] * inv_m[i], rows[i, 1] * inv_m[i], rows[i, 2] * inv_mr[i])
    return min(previous, 2.0 / math.sqrt(max(bound, 1e-300)))


@njit(cache=True, nogil=True, error_model="numpy")
def _cap_steps(dt_limit, dt_max, dt, dt_min):
    """Cap FIRE's Δt_max (and with it Δt, Δt_min) at the stable step."""
    dt_max = min(dt_max, dt_limit)
    dt = min(dt, dt_max)
    return dt_max, dt, min(dt_min, dt)


@njit(cache=True, nogil=True, error_model="numpy")
def _build(x, radii, h, skin, bc, copy_of, offset, copy_start, copy_members):
    """Pair list and contact weights (1, or 1/k for contacts shared by frame copies)."""
    pi, pj, sh, ok = build_pairs(x, radii, h, skin)
    weight = np.ones(pi.shape[0])
    if bc != BC_PERIODIC:
        pair_weights(pi, pj, copy_of, offset, copy_start, copy_members, weight)
    return pi, pj, sh, ok, weight


@njit(cache=True, nogil=True, error_model="numpy")
def _relax_kernel(
    x,
    theta,
    theta_ref,
    radii,
    semi_minor,
    h,
    hist_i,
    hist_j,
    hist_spring,
    hist_normal,
    hist_offset,
    law,
    law_params,
    method,
    ctrl,
    ictrl,
    bc,
    F,
    volume,
    frame_idx,
    frame_X,
    frame_theta,
    area_normal,
    ties,
    tie_jump,
    pin,
    pin_X,
    eps_f,
    eps_c,
    preload_force,
    preload_couple,
    free,
    copy_of,
    offset,
    copy_start,
    copy_members,
):
    """Relaxation loop; x, theta are modified in place.

    ctrl  = [tol, stress_tol, overlap_limit, skin, diverge_factor, dt_max, dt_start,
             dt_min, f_inc, f_dec, alpha_start, f_alpha, max_step, damping, force_tol]
    ictrl = [max_iter, check_interval, n_delay, n_negative_max, initial_delay, limit_dt,
             mass_scaling]
    theta_ref: rotations at which the history springs were last updated.
    bc and the frame arrays: see :mod:`micro_worker.dem.constraints` (bc = 0: periodic cell).
    free: False for copies held kinematically (x = F X): no degree of freedom.
    h: the periodic cell, or for a framed aggregate a cell large enough to have no images.
    """
    tol = ctrl[0]
    stress_tol = ctrl[1]
    overlap_limit = ctrl[2]
    skin = ctrl[3]
    diverge_factor = ctrl[4]
    dt_max = ctrl[5]
    dt = ctrl[6]
    dt_min = ctrl[7]
    f_inc = ctrl[8]
    f_dec = ctrl[9]
    alpha_start = ctrl[10]
    f_alpha = ctrl[11]
    max_step = ctrl[12]
    damping = ctrl[13]
    force_tol = ctrl[14]
    max_iter = ictrl[0]
    check_interval = ictrl[1]
    n_delay = ictrl[2]
    n_negative_max = ictrl[3]
    initial_delay = ictrl[4] != 0
    limit_dt = ictrl[5] != 0
    mass_scaling = ictrl[6] != 0

    n = x.shape[0]
    status = 0
    stress = np.zeros((2, 2))
    stress_ref = np.zeros((2, 2))
    force = np.zeros((n, 2))
    torque = np.zeros(n)
    support = np.zeros((n, 2))
    reaction = np.zeros((n, 2))  # contact force on held copies (their support is −reaction)
    v = np.zeros((n, 2))
    w = np.zeros(n)  # scaled angular velocity r ω
    last_step = np.zeros((n, 3))  # displacement (dx, dy, dψ) actually applied last step
    gen = np.zeros(n)  # generalized rotational force m_i / r_i
    inv_r = 1.0 / radii
    theta_prev = theta_ref.copy()
    violation = 0.0

    # pair list with the committed history
    pi, pj, sh, ok, weight = _build(
        x, radii, h, skin, bc, copy_of, offset, copy_start, copy_members
    )
    if not ok:
        return (
            CELL_TOO_SMALL,
            0,
            math.inf,
            0,
            0.0,
            stress,
            pi,
            pj,
            np.zeros(0),
            np.zeros((0, 2)),
            np.zeros(0),
            np.zeros(0, np.bool_),
            0.0,
            support,
            reaction,
            violation,
            0,
        )
    m = pi.shape[0]
    spring = np.zeros(m)
    normal = np.zeros((m, 2))
    tan_offset = np.zeros(m)
    touching = np.zeros(m, np.bool_)
    hist_touch = np.ones(hist_i.shape[0], np.bool_)
    if (
        transfer_history(
            n,
            hist_i,
            hist_j,
            hist_spring,
            hist_normal,
            hist_offset,
            hist_touch,
            pi,
            pj,
            spring,
            normal,
            tan_offset,
            touching,
        )
        > 0
    ):
        status |= HISTORY_LOST
    x_build = x.copy()
    half_skin2 = (0.5 * skin) ** 2

    # fictitious masses: unit for the contacts; with penalties the preconditioning mass
    # M = I + K_pen / c keeps the stable step at that of the contacts (constraints.py)
    rows = stiffness_rows(x, radii, pi, pj, sh, law, law_params)
    pen = penalty_rows(bc, n, radii, frame_idx, area_normal, ties, pin, eps_f, eps_c)
    contact_max = 0.0
    for i in range(n):
        for d in range(3):
            contact_max = max(contact_max, rows[i, d])
    contact_max = max(contact_max, 1e-300)
    use_mass = mass_scaling and bc != BC_PERIODIC
    (m_diag, m_diag_r, g_start, g_members, g_inv, g_inv_r, s_rows, s_z, s_inv) = mass_setup(
        bc,
        n,
        free,
        radii,
        frame_idx,
        area_normal,
        ties,
        pin,
        eps_f,
        eps_c,
        contact_max,
        copy_of,
        use_mass,
    )
    ones = np.ones(n)
    if use_mass:
        dt_limit = 2.0 / math.sqrt(contact_max)
    else:
        dt_limit = _stable_step(rows + pen, ones, ones, math.inf)
    if method == METHOD_FIRE and limit_dt:
        dt_max, dt, dt_min = _cap_steps(dt_limit, dt_max, dt, dt_min)
    step_used = dt_max if method == METHOD_FIRE else dt
    if not use_mass:
        lam_pen = penalty_eigen_lower(
            bc, ones, ones, radii, frame_idx, area_normal, ties, eps_f, eps_c
        )
        if step_used * step_used * lam_pen > 4.0:
            # the penalty alone is unstable at this step: refuse instead of diverging
            return (
                PENALTY_UNSTABLE,
                0,
                math.inf,
                0,
                0.0,
                stress,
                pi,
                pj,
                spring,
                normal,
                tan_offset,
                touching,
                dt_limit,
                support,
                reaction,
                violation,
                0,
            )
    acc = force if not use_mass else np.zeros((n, 2))
    acc_r = gen if not use_mass else np.zeros(n)
    damped_force = np.zeros((n, 2))
    damped_gen = np.zeros(n)

    alpha = alpha_start
    n_pos = 0
    n_neg = 0
    unbalanced = math.inf
    unbalanced0 = -1.0
    n_contacts = 0
    max_overlap = 0.0
    it = 0
    n_free = 0
    failed_streak = 0
    rebuilds = 0
    for i in range(n):
        if free[i]:
            n_free += 1
    while True:
        n_contacts, sum_force, max_overlap, n_failed = contact_forces_shaped(
            x,
            theta,
            theta_prev,
            radii,
            semi_minor,
            pi,
            pj,
            sh,
            spring,
            normal,
            tan_offset,
            touching,
            law,
            law_params,
            force,
            torque,
            stress,
            weight,
        )
        if bc != BC_PERIODIC:
            violation = support_forces(
                bc,
                x,
                theta,
                F,
                volume,
                frame_idx,
                frame_X,
                frame_theta,
                area_normal,
                ties,
                tie_jump,
                pin,
                pin_X,
                eps_f,
                eps_c,
                preload_force,
                preload_couple,
                force,
                torque,
                support,
            )
        # one pass: residual, FIRE's power P = f·v, |f|², |v|² (generalized coordinates)
        res = 0.0
        power = 0.0
        ff = 0.0
        vv = 0.0
        for i in range(n):
            theta_prev[i] = theta[i]
            if not free[i]:
                reaction[i, 0] = force[i, 0]
                reaction[i, 1] = force[i, 1]
                force[i, 0] = 0.0
                force[i, 1] = 0.0
                gen[i] = 0.0
                continue
            gi = torque[i] * inv_r[i]
            gen[i] = gi
            fi2 = force[i, 0] * force[i, 0] + force[i, 1] * force[i, 1] + gi * gi
            res += math.sqrt(fi2)
            ff += fi2
            power += force[i, 0] * v[i, 0] + force[i, 1] * v[i, 1] + gi * w[i]
            vv += v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1] + w[i] * w[i]
        res /= max(n_free, 1)
        if n_contacts > 0:
            unbalanced = res / (sum_force / n_contacts)
        elif res == 0.0:
            unbalanced = 0.0
        else:
            unbalanced = math.inf
        if not math.isfinite(unbalanced) or not math.isfinite(sum_force):
            status |= NOT_FINITE
            break
        if n_failed > 0:
            failed_streak += 1
            if failed_streak > 20:  # a common normal that keeps failing: report, not ignore
                status |= CONTACT_NOT_CONVERGED
                break
        else:
            failed_streak = 0
        if max_overlap > overlap_limit:
            status |= OVERLAP
            break
        if unbalanced0 < 0.0:
            unbalanced0 = max(unbalanced, tol)
        elif unbalanced > diverge_factor * unbalanced0:
            status |= UNSTABLE
            break
        if unbalanced < tol or res < force_tol:
            if it == 0:
                break
            ds = 0.0
            sn = 0.0
            for a in range(2):
                for b in range(2):
                    ds += (stress[a, b] - stress_ref[a, b]) ** 2
                    sn += stress[a, b] ** 2
            if ds <= (stress_tol * stress_tol) * sn:
                break
        if it % check_interval == 0:
            stress_ref[:, :] = stress
        if it >= max_iter:
            status |= MAX_ITER
            break
        it += 1

        # ---------------------------------------------------------- integrator
        back_step = False
        keep = 1.0  # weight of the old velocity
        keep_dt = dt  # weight of the acceleration M⁻¹f
        push = 0.0  # weight of the force direction (FIRE mixing)
        if method == METHOD_FIRE:
            if power > 0.0:
                n_pos += 1
                n_neg = 0
                if n_pos > n_delay:
                    dt = min(dt * f_inc, dt_max)
                    alpha *= f_alpha
            else:
                n_pos = 0
                n_neg += 1
                if n_neg > n_negative_max:
                    status |= FIRE_STALLED
                    break
                if not (initial_delay and it < n_delay):
                    if dt * f_dec >= dt_min:
                        dt *= f_dec
                    alpha = alpha_start
                back_step = True  # half step back along the (clipped) step taken, v = 0
            # FIRE in the mass metric (y = M^½ q): a = M⁻¹f, v' = v + Δt a, mixing
            # v'' = (1−α) v' + α |v'|_M a / |f|_M⁻¹ with |v'|²_M = |v|²_M + 2Δt P + Δt² f·a
            if use_mass:
                apply_inverse_mass(
                    bc,
                    free,
                    force,
                    gen,
                    frame_idx,
                    area_normal,
                    m_diag,
                    m_diag_r,
                    g_start,
                    g_members,
                    g_inv,
                    g_inv_r,
                    s_rows,
                    s_z,
                    s_inv,
                    acc,
                    acc_r,
                )
                fa = 0.0
                for i in range(n):
                    fa += force[i, 0] * acc[i, 0] + force[i, 1] * acc[i, 1] + gen[i] * acc_r[i]
                vmv = (
                    0.0
                    if back_step
                    else mass_norm2(
                        bc,
                        free,
                        v,
                        w,
                        frame_idx,
                        area_normal,
                        ties,
                        m_diag,
                        m_diag_r,
                        eps_f,
                        eps_c,
                        radii,
                        contact_max,
                        True,
                    )
                )
            else:
                fa = ff
                vmv = 0.0 if back_step else vv
            p_used = 0.0 if back_step else power
            v_new2 = vmv + 2.0 * dt * p_used + dt * dt * fa
            keep = 1.0 - alpha
            keep_dt = (1.0 - alpha) * dt
            push = alpha * math.sqrt(v_new2 / fa) if fa > 0.0 else 0.0
        else:
            # Cundall damping on the forces, then the acceleration M⁻¹ f_damped
            for i in range(n):
                for a in range(2):
                    f = force[i, a]
                    if f * v[i, a] > 0.0:
                        f *= 1.0 - damping
                    elif f * v[i, a] < 0.0:
                        f *= 1.0 + damping
                    damped_force[i, a] = f
                g = gen[i]
                if g * w[i] > 0.0:
                    g *= 1.0 - damping
                elif g * w[i] < 0.0:
                    g *= 1.0 + damping
                damped_gen[i] = g
            if use_mass:
                apply_inverse_mass(
                    bc,
                    free,
                    damped_force,
                    damped_gen,
                    frame_idx,
                    area_normal,
                    m_diag,
                    m_diag_r,
                    g_start,
                    g_members,
                    g_inv,
                    g_inv_r,
                    s_rows,
                    s_z,
                    s_inv,
                    acc,
                    acc_r,
                )
            else:
                acc = damped_force
                acc_r = damped_gen
        # position update with max-step clipping (FIRE), rebuild check
        disp2 = 0.0
        step2_max = 0.0
        max_step2 = max_step * max_step
        for i in range(n):
            if not free[i]:
                continue
            if back_step:
                x[i, 0] -= 0.5 * last_step[i, 0]
                x[i, 1] -= 0.5 * last_step[i, 1]
                theta[i] -= 0.5 * last_step[i, 2] * inv_r[i]
                v[i, 0] = 0.0
                v[i, 1] = 0.0
                w[i] = 0.0
            if method == METHOD_FIRE:
                cm = keep_dt + push
                v[i, 0] = keep * v[i, 0] + cm * acc[i, 0]
                v[i, 1] = keep * v[i, 1] + cm * acc[i, 1]
                w[i] = keep * w[i] + cm * acc_r[i]
            else:
                v[i, 0] += dt * acc[i, 0]
                v[i, 1] += dt * acc[i, 1]
                w[i] += dt * acc_r[i]
            dx = dt * v[i, 0]
            dy = dt * v[i, 1]
            dpsi = dt * w[i]
            if method == METHOD_FIRE:
                s2 = dx * dx + dy * dy + dpsi * dpsi
                if s2 > max_step2:
                    c = max_step / math.sqrt(s2)
                    dx *= c
                    dy *= c
                    dpsi *= c
            s2 = dx * dx + dy * dy
            if s2 > step2_max:
                step2_max = s2
            x[i, 0] += dx
            x[i, 1] += dy
            theta[i] += dpsi * inv_r[i]
            last_step[i, 0] = dx
            last_step[i, 1] = dy
            last_step[i, 2] = dpsi
            ex = x[i, 0] - x_build[i, 0]
            ey = x[i, 1] - x_build[i, 1]
            if ex * ex + ey * ey > disp2:
                disp2 = ex * ex + ey * ey
        if step2_max > half_skin2:
            # no quasi-static relaxation moves a particle half the skin in one step
            status |= UNSTABLE
            break
        if disp2 > half_skin2:
            rebuilds += 1
            npi, npj, nsh, ok, nweight = _build(
                x, radii, h, skin, bc, copy_of, offset, copy_start, copy_members
            )
            if not ok:
                status |= CELL_TOO_SMALL
                break
            m = npi.shape[0]
            nspring = np.zeros(m)
            nnormal = np.zeros((m, 2))
            noffset = np.zeros(m)
            ntouch = np.zeros(m, np.bool_)
            if (
                transfer_history(
                    n,
                    pi,
                    pj,
                    spring,
                    normal,
                    tan_offset,
                    touching,
                    npi,
                    npj,
                    nspring,
                    nnormal,
                    noffset,
                    ntouch,
                )
                > 0
            ):
                status |= HISTORY_LOST
            pi, pj, sh, weight = npi, npj, nsh, nweight
            spring, normal, tan_offset, touching = nspring, nnormal, noffset, ntouch
            x_build[:, :] = x
            rows = stiffness_rows(x, radii, pi, pj, sh, law, law_params)
            if use_mass:
                dt_limit = min(dt_limit, 2.0 / math.sqrt(max(rows.max(), contact_max)))
            else:
                dt_limit = _stable_step(rows + pen, ones, ones, dt_limit)
            if method == METHOD_FIRE and limit_dt:
                dt_max, dt, dt_min = _cap_steps(dt_limit, dt_max, dt, dt_min)
    return (
        status,
        it,
        unbalanced,
        n_contacts,
        max_overlap,
        stress,
        pi,
        pj,
        spring,
        normal,
        tan_offset,
        touching,
        dt_limit,
        support,
        reaction,
        violation,
        rebuilds,
    )


# ----------------------------------------------------------------- driver
def polar_angle(dF: np.ndarray) -> float:
    """Rotation angle φ of the polar decomposition ΔF = R(φ) U (exact in 2D)."""
    return math.atan2(dF[1, 0] - dF[0, 1], dF[0, 0] + dF[1, 1])


def wrap_positions(x: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Map centres into the cell: x = h (s − ⌊s⌋) with s = h⁻¹ x."""
    s = np.linalg.solve(h, x.T).T
    s -= np.floor(s)
    return s @ h.T


def _control_arrays(params: RelaxParams, r_min: float):
    dt_max = params.time_step()
    fire = params.fire
    if params.method == "fire":
        dt_start = fire.dt_start_factor * dt_max
    else:
        dt_start = dt_max
    ctrl = np.array(
        [
            params.tol,
            params.stress_tol,
            params.overlap_limit,
            params.skin * r_min,
            params.diverge_factor,
            dt_max,
            dt_start,
            fire.dt_min_factor * dt_start,
            fire.f_inc,
            fire.f_dec,
            fire.alpha_start,
            fire.f_alpha,
            fire.max_step_factor * r_min,
            params.damped.damping,
            params.force_tol,
        ],
        dtype=np.float64,
    )
    ictrl = np.array(
        [
            params.max_iter,
            params.check_interval,
            fire.n_delay,
            fire.n_negative_max,
            int(fire.initial_delay),
            int(fire.limit_dt),
            int(params.boundary.mass_scaling),
        ],
        dtype=np.int64,
    )
    return ctrl, ictrl


_NO_FRAME = None


def _frame_arrays(frame, params, state):
    """Kernel arguments describing the constraint (empty arrays for the periodic cell)."""
    global _NO_FRAME
    n = state.n_particles
    if frame is None:
        if _NO_FRAME is None or _NO_FRAME[0] != n:
            ints = np.zeros(0, np.int64)
            _NO_FRAME = (
                n,
                (
                    ints,
                    np.zeros((0, 2)),
                    np.zeros(0),
                    np.zeros((0, 2)),
                    np.zeros((0, 2), np.int64),
                    np.zeros((0, 2)),
                    0,
                    np.zeros(2),
                    0.0,
                    0.0,
                    np.zeros((n, 2)),
                    np.zeros(n),
                    np.ones(n, np.bool_),
                    np.arange(n, dtype=np.int64),
                    np.zeros((n, 2), np.int64),
                    np.arange(n + 1, dtype=np.int64),
                    np.arange(n, dtype=np.int64),
                ),
            )
        return _NO_FRAME[1]
    if frame.n_copies != n:
        raise ValueError(f"frame: built for {frame.n_copies} copies, the state has {n} particles")
    eps_f = params.boundary.eps_f_factor * params.contact.kn
    eps_c = params.boundary.eps_c_factor * eps_f * float(np.mean(state.radii)) ** 2
    frame_idx = frame.frame
    start, members = frame.copy_table()
    ties = frame.ties
    if params.boundary.bc == "S":
        ties = ties[frame.periodic_ties(params.boundary.s_support_contacts)]
    tie_jump = frame.reference[ties[:, 1]] - frame.reference[ties[:, 0]]
    return (
        frame_idx,
        np.ascontiguousarray(frame.reference[frame_idx]),
        np.ascontiguousarray(frame.reference_rotation[frame_idx]),
        np.ascontiguousarray(frame.area_normal),
        np.ascontiguousarray(ties),
        np.ascontiguousarray(tie_jump),
        int(frame.pin),
        np.ascontiguousarray(frame.reference[frame.pin]),
        float(eps_f),
        float(eps_c),
        *_preload(frame, params, n, ties),
        ~frame.held(BC_NAMES.index(params.boundary.bc)),
        frame.copy_of,
        np.ascontiguousarray(frame.offset),
        start,
        members,
    )


def _preload(frame, params, n, ties):
    """S: the periodic equilibrium's boundary forces (incremental S), or zeros (total S).

    Copies kept periodic (``ties``) get none: their ties balance them as under P."""
    if params.boundary.bc == "S" and params.boundary.s_preload:
        force, couple = frame.preload(params.contact)
        force = np.array(force)
        couple = np.array(couple)
        force[ties.ravel()] = 0.0
        couple[ties.ravel()] = 0.0
        return np.ascontiguousarray(force), np.ascontiguousarray(couple)
    return np.zeros((n, 2)), np.zeros(n)


def relax(
    state: RVEState,
    F_new,
    params: RelaxParams | None = None,
    frame=None,
    tangent: str | None = None,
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
    """
    t0 = time.perf_counter()
    params = params or RelaxParams()
    result = _relax_once(state, F_new, params, frame, tangent, t0)
    if result.status & RETRYABLE and params.fallback is not None:
        retry = _relax_once(
            state, F_new, params.with_(method=params.fallback, fallback=None), frame, tangent, t0
        )
        result = dataclasses.replace(retry, iterations=result.iterations + retry.iterations)
    return result


def _relax_once(state, F_new, params, frame, tangent, t0) -> RelaxResult:
    F_new = np.asarray(F_new, dtype=np.float64)
    if F_new.shape != (2, 2) or not np.all(np.isfinite(F_new)):
        raise ValueError(f"F_new: expected a finite (2, 2) array, got shape {F_new.shape}")
    J = float(np.linalg.det(F_new))
    if J <= 0.0:
        raise ValueError(f"F_new: det(F) = {J:g} must be > 0")
    if tangent not in (None, "fd", "condensed"):
        raise ValueError(f"tangent: {tangent!r} is not one of [None, 'fd', 'condensed']")
    bc = BC_NAMES.index(params.boundary.bc)
    if (frame is None) != (bc == 0):
        raise ValueError(
            f"boundary.bc = {params.boundary.bc!r} needs "
            + ("no frame" if frame is None else "a frame (micro_worker.dem.frame.build_frame)")
        )
    dF = F_new @ np.linalg.inv(state.F)
    h = F_new @ state.H
    x = np.ascontiguousarray(state.positions @ dF.T)
    theta_ref = np.array(state.rotations)
    theta = theta_ref + (polar_angle(dF) if params.affine_rotation else 0.0)
    arrays = _frame_arrays(frame, params, state)
    if frame is not None:
        held = frame.held(bc)
        x[held] = frame.reference[held] @ F_new.T
        theta[held] = frame.reference_rotation[held]
        h = 3.0 * h  # no periodic images: a search cell three times the RVE
    ctrl, ictrl = _control_arrays(params, float(state.radii.min()))
    (
        status,
        iterations,
        unbalanced,
        n_contacts,
        max_overlap,
        stress_sum,
        pi,
        pj,
        spring,
        normal,
        offset,
        touching,
        dt_limit,
        support,
        reaction,
        violation,
        rebuilds,
    ) = _relax_kernel(
        x,
        theta,
        theta_ref,
        np.asarray(state.radii),
        np.asarray(state.semi_minor),
        h,
        np.ascontiguousarray(state.contact_pairs[:, 0]),
        np.ascontiguousarray(state.contact_pairs[:, 1]),
        np.asarray(state.contact_spring),
        np.ascontiguousarray(state.contact_normal),
        np.asarray(state.contact_offset),
        params.contact.code,
        params.contact.array(),
        METHODS[params.method],
        ctrl,
        ictrl,
        bc,
        F_new,
        state.reference_volume,
        *arrays,
    )
    volume = J * state.reference_volume
    raw = stress_sum / volume
    sym = 0.5 * (raw + raw.T)
    norm = float(np.linalg.norm(raw))
    skew = float(np.linalg.norm(0.5 * (raw - raw.T)) / norm) if norm > 0 else 0.0
    if status == OK:
        new_state = state.replace(
            positions=wrap_positions(x, h) if frame is None else x,
            rotations=theta,
            F=F_new,
            contact_pairs=np.stack([pi[touching], pj[touching]], axis=1),
            contact_spring=spring[touching],
            contact_normal=normal[touching],
            contact_offset=offset[touching],
        )
        if frame is None:
            sigma = sym
        else:
            f = support - reaction  # held copies: the support is the reaction to their contacts
            moment = f.T @ x / volume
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
        from micro_worker.dem.tangent import condensed_tangent, fd_tangent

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
        iterations=int(iterations),
        unbalanced=float(unbalanced),
        n_contacts=int(n_contacts),
        max_overlap=float(max_overlap),
        sigma_skew=skew,
        dt_limit=float(dt_limit),
        time_step=params.time_step(),
        sigma_contacts=sigma_contacts,
        constraint_violation=float(violation),
        wall_s=time.perf_counter() - t0,
        A=A,
        rebuilds=int(rebuilds),
        method=params.method,
    )
