"""The relaxation loop (numba): forces → residual → convergence → one method step → pair list.

The loop lives here once; a method (:mod:`.fire`, :mod:`.damped`) only provides ``init``,
``cap`` and ``step`` over the :class:`~micro_worker.dem.relax.integrator.Integrator` state,
dispatched by its code in :mod:`.methods`.

Convergence: unbalanced-force ratio ū = mean_i |(f_i, m_i / r_i)| / mean_c |f_c| < ``tol``
(or mean |net force| < ``force_tol``) and a relative change of the stress below
``stress_tol`` over the last ``check_interval`` iterations. Divergence (residual growth by
``diverge_factor``, a step of half the skin, overlap beyond ``overlap_limit``, NaN) ends
the loop with its flag, never with a stress.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from micro_worker.dem.constraints import (
    BC_PERIODIC,
    mass_setup,
    pair_weights,
    penalty_eigen_lower,
    penalty_rows,
    support_forces,
)
from micro_worker.dem.contact.kernel import contact_forces_shaped, stiffness_rows
from micro_worker.dem.neighbors import build_pairs, transfer_history
from micro_worker.dem.relax.integrator import Motion
from micro_worker.dem.relax.methods import method_cap, method_init, method_step
from micro_worker.status import Status

# numba reads module-level ints as constants; the values come from Status
OK = int(Status.OK)
FIRE_STALLED = int(Status.FIRE_STALLED)
CELL_TOO_SMALL = int(Status.CELL_TOO_SMALL)
CONTACT_NOT_CONVERGED = int(Status.CONTACT_NOT_CONVERGED)
HISTORY_LOST = int(Status.HISTORY_LOST)
MAX_ITER = int(Status.MAX_ITER)
NO_PROGRESS = int(Status.NO_PROGRESS)
NOT_FINITE = int(Status.NOT_FINITE)
OVERLAP = int(Status.OVERLAP)
PENALTY_UNSTABLE = int(Status.PENALTY_UNSTABLE)
UNSTABLE = int(Status.UNSTABLE)


class Control(NamedTuple):
    """The loop's settings in absolute units (:class:`~micro_worker.dem.relax.params.RelaxParams`).

    skin : Verlet skin (length); mass_scaling : precondition penalties with their mass;
    min_iter : iterations before the loop may stop (0: a start that already meets ``tol``
    returns at once — the acceptance test of the predictor, :mod:`.predictor`; 1: the
    stress change is checked at least once, for a predicted start rejected for a contact
    change or slip onset).
    increment : the tangential springs follow the increment, not the relaxation's path: every
    force evaluation starts from the committed history (springs, normals, offsets, rotations
    ``theta_ref``), so f_t = clip(f_t⁰ − k_t Δu_t) with Δu_t over the whole increment (the
    backward-Euler return map; ``RelaxParams.spring_update = "increment"``).
    stall_window : when the smallest residual so far has not halved within this many
    iterations (0: never) — a relaxation caught in a stick–slip cycle: per increment, continue
    from where it is with the springs updated per iteration (slip then dissipates; the window
    is then closed); per iteration, stop with ``NO_PROGRESS``.
    refresh_window : with the stiffness preconditioner, stop (``Outcome.stale``) when the
    smallest residual has not halved within this many iterations, so that the driver factors
    the preconditioner again at the iterate reached (0: never).
    """

    tol: float
    stress_tol: float
    overlap_limit: float
    skin: float
    diverge_factor: float
    force_tol: float
    max_iter: int
    check_interval: int
    mass_scaling: bool
    min_iter: int = 0
    increment: bool = False
    stall_window: int = 0
    refresh_window: int = 0


class History(NamedTuple):
    """Committed contact history: pairs (i, j), tangential springs, normals, d·t offsets."""

    i: np.ndarray
    j: np.ndarray
    spring: np.ndarray
    normal: np.ndarray
    offset: np.ndarray


class Outcome(NamedTuple):
    """What the loop returns (positions and rotations are updated in place)."""

    status: int
    iterations: int
    unbalanced: float
    n_contacts: int
    max_overlap: float
    stress: np.ndarray  # Σ_c f_c ⊗ l_c (raw, not divided by the volume)
    pair_i: np.ndarray
    pair_j: np.ndarray
    spring: np.ndarray
    normal: np.ndarray
    offset: np.ndarray
    touching: np.ndarray
    dt_limit: float
    support: np.ndarray  # penalty support forces on the frame copies
    violation: float
    rebuilds: int
    path_from: int  # the iteration from which the springs followed the path (-1: never)
    stale: bool  # stopped by ``refresh_window``: continue with a new preconditioner


@njit(cache=True, nogil=True, error_model="numpy")
def stable_step(rows, previous):
    """min(previous, 2/√λ_G) with λ_G = max row sum >= λ_max(K) (Gershgorin, unit masses)."""
    bound = 0.0
    for i in range(rows.shape[0]):
        bound = max(bound, rows[i, 0], rows[i, 1], rows[i, 2])
    return min(previous, 2.0 / math.sqrt(max(bound, 1e-300)))


@njit(cache=True, nogil=True, error_model="numpy")
def build(x, radii, h, skin, cons):
    """Pair list and contact weights (1, or 1/k for contacts shared by frame copies)."""
    pairs = build_pairs(x, radii, h, skin)
    weight = np.ones(pairs.i.shape[0])
    if cons.bc != BC_PERIODIC:
        pair_weights(
            pairs.i, pairs.j, cons.copy_of, cons.offset, cons.copy_start, cons.copy_members,
            weight,
        )  # fmt: skip
    return pairs.i, pairs.j, pairs.shift, pairs.ok, weight


@njit(cache=True, nogil=True, error_model="numpy")
def relax_loop(
    x, theta, theta_ref, radii, semi_minor, h, history, law, law_params, method, ctl,
    method_ctl, cons, F, volume, factor,
):  # fmt: skip
    """Relax x, theta (in place) to static equilibrium; returns an :class:`Outcome`.

    ctl : the loop's :class:`Control`; method_ctl : every method's constants
    (:class:`~micro_worker.dem.relax.methods.MethodControls`), ``method`` picks one;
    theta_ref : rotations at which the history springs were last updated; h : the
    periodic cell, or for a framed aggregate a cell large enough to have no images;
    cons : the :class:`~micro_worker.dem.constraints.Constraint` (periodic: bc = 0);
    factor : the stiffness preconditioner (:mod:`micro_worker.dem.relax.precondition`), the
    methods' mass when enabled (built at these x, theta with the same contact bound c).
    """
    n = x.shape[0]
    status = 0
    stress = np.zeros((2, 2))
    stress_ref = np.zeros((2, 2))
    force = np.zeros((n, 2))
    torque = np.zeros(n)
    support = np.zeros((n, 2))
    motion = Motion(
        np.zeros((n, 2)), np.zeros(n), np.zeros((n, 3)), np.zeros((n, 2)), np.zeros(n),
        np.zeros((n, 2)), np.zeros(n),
    )  # fmt: skip
    v = motion.v
    w = motion.w
    gen = np.zeros(n)  # generalized rotational force m_i / r_i
    inv_r = 1.0 / radii
    theta_prev = theta_ref.copy()
    violation = 0.0
    bc = cons.bc
    skin = ctl.skin

    # pair list with the committed history
    pi, pj, sh, ok, weight = build(x, radii, h, skin, cons)
    if not ok:
        return Outcome(
            CELL_TOO_SMALL, 0, math.inf, 0, 0.0, stress, pi, pj, np.zeros(0),
            np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.bool_), 0.0, support, violation, 0, -1,
            False,
        )  # fmt: skip
    m = pi.shape[0]
    spring = np.zeros(m)
    normal = np.zeros((m, 2))
    tan_offset = np.zeros(m)
    touching = np.zeros(m, np.bool_)
    hist_touch = np.ones(history.i.shape[0], np.bool_)
    lost = transfer_history(
        n, history.i, history.j, history.spring, history.normal, history.offset, hist_touch,
        pi, pj, spring, normal, tan_offset, touching,
    )  # fmt: skip
    if lost > 0:
        status |= HISTORY_LOST
    increment = ctl.increment
    if increment:  # the committed history on the pair list, restored before every evaluation
        c_spring, c_normal, c_offset, c_touching = (
            spring.copy(), normal.copy(), tan_offset.copy(), touching.copy(),
        )  # fmt: skip
    else:
        c_spring, c_normal, c_offset, c_touching = spring, normal, tan_offset, touching
    x_build = x.copy()
    half_skin2 = (0.5 * skin) ** 2

    # fictitious masses: unit for the contacts; with penalties the preconditioning mass
    # M = I + K_pen / c keeps the stable step at that of the contacts (constraints.py); the
    # stiffness preconditioner M = (K_net + K_pen) / c + δ I keeps it too (precondition.py)
    rows = stiffness_rows(x, radii, pi, pj, sh, law, law_params)
    pen = penalty_rows(cons, n, radii)
    contact_max = 0.0
    for i in range(n):
        for d in range(3):
            contact_max = max(contact_max, rows[i, d])
    contact_max = max(contact_max, 1e-300)
    use_mass = (ctl.mass_scaling and bc != BC_PERIODIC) or factor.enabled
    mass = mass_setup(cons, n, radii, contact_max, use_mass, factor)
    ones = np.ones(n)
    if use_mass:
        dt_limit = 2.0 / math.sqrt(contact_max)
    else:
        dt_limit = stable_step(rows + pen, math.inf)
    integ = method_cap(method, method_init(method, method_ctl), method_ctl, dt_limit)
    if not use_mass:
        lam_pen = penalty_eigen_lower(cons, ones, ones, radii)
        if integ.dt_max * integ.dt_max * lam_pen > 4.0:
            # the penalty alone is unstable at this step: refuse instead of diverging
            return Outcome(
                PENALTY_UNSTABLE, 0, math.inf, 0, 0.0, stress, pi, pj, spring, normal,
                tan_offset, touching, dt_limit, support, violation, 0, -1, False,
            )  # fmt: skip

    unbalanced = math.inf
    unbalanced0 = -1.0
    best = math.inf  # the smallest residual that halved the previous best, and when
    best_it = 0
    path_from = -1
    stall_window = ctl.stall_window
    n_contacts = 0
    max_overlap = 0.0
    it = 0
    failed_streak = 0
    rebuilds = 0
    stale = False
    while True:
        if increment:
            spring[:] = c_spring
            normal[:, :] = c_normal
            tan_offset[:] = c_offset
            touching[:] = c_touching
            theta_prev[:] = theta_ref
        totals = contact_forces_shaped(
            x, theta, theta_prev, radii, semi_minor, pi, pj, sh, spring, normal, tan_offset,
            touching, law, law_params, force, torque, stress, weight,
        )  # fmt: skip
        n_contacts = totals.n_contacts
        sum_force = totals.sum_force
        max_overlap = totals.max_overlap
        n_failed = totals.n_failed
        if bc != BC_PERIODIC:
            violation = support_forces(cons, x, theta, F, volume, force, torque, support)
        # one pass: residual, the power P = f·v, |f|², |v|² (generalized coordinates)
        res = 0.0
        power = 0.0
        ff = 0.0
        vv = 0.0
        for i in range(n):
            theta_prev[i] = theta[i]
            gi = torque[i] * inv_r[i]
            gen[i] = gi
            fi2 = force[i, 0] * force[i, 0] + force[i, 1] * force[i, 1] + gi * gi
            res += math.sqrt(fi2)
            ff += fi2
            power += force[i, 0] * v[i, 0] + force[i, 1] * v[i, 1] + gi * w[i]
            vv += v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1] + w[i] * w[i]
        res /= max(n, 1)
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
        if max_overlap > ctl.overlap_limit:
            status |= OVERLAP
            break
        if unbalanced0 < 0.0:
            unbalanced0 = max(unbalanced, ctl.tol)
        elif unbalanced > ctl.diverge_factor * unbalanced0:
            status |= UNSTABLE
            break
        if unbalanced < 0.5 * best:
            best = unbalanced
            best_it = it
        elif stall_window > 0 and it - best_it > stall_window:
            if not increment:
                status |= NO_PROGRESS
                break
            # per increment the cycle does not dissipate: go on from this iterate with the
            # springs it reached, updated per iteration from now on
            increment = False
            path_from = it
            stall_window = 0  # per iteration slip dissipates: the iteration budget bounds it
        if unbalanced < ctl.tol or res < ctl.force_tol:
            if it == 0 and ctl.min_iter == 0:
                break
            if it >= ctl.min_iter:
                ds = 0.0
                sn = 0.0
                for a in range(2):
                    for b in range(2):
                        ds += (stress[a, b] - stress_ref[a, b]) ** 2
                        sn += stress[a, b] ** 2
                if ds <= (ctl.stress_tol * ctl.stress_tol) * sn:
                    break
        if ctl.refresh_window > 0 and it - best_it > ctl.refresh_window:
            stale = True  # the preconditioner no longer fits the iterate: refactor it here
            break
        if it % ctl.check_interval == 0:
            stress_ref[:, :] = stress
        if it >= ctl.max_iter:
            status |= MAX_ITER
            break
        it += 1

        # one step of the method (the table of methods: methods.py)
        step = method_step(
            method, integ, method_ctl, it, power, ff, vv, force, gen, x, theta, radii, inv_r,
            x_build, motion, cons, mass,
        )  # fmt: skip
        integ = step.state
        if step.failed:
            status |= step.failed
            break
        disp2 = step.disp2
        step2_max = step.step2_max
        if step2_max > half_skin2:
            # no quasi-static relaxation moves a particle half the skin in one step
            status |= UNSTABLE
            break
        if disp2 > half_skin2:
            rebuilds += 1
            npi, npj, nsh, ok, nweight = build(x, radii, h, skin, cons)
            if not ok:
                status |= CELL_TOO_SMALL
                break
            m = npi.shape[0]
            nspring = np.zeros(m)
            nnormal = np.zeros((m, 2))
            noffset = np.zeros(m)
            ntouch = np.zeros(m, np.bool_)
            lost = transfer_history(
                n, pi, pj, spring, normal, tan_offset, touching, npi, npj, nspring, nnormal,
                noffset, ntouch,
            )  # fmt: skip
            if lost > 0 and not increment:
                status |= HISTORY_LOST
            if increment:
                # the committed history again (a committed pair no longer listed is out of reach)
                c_spring = np.zeros(m)
                c_normal = np.zeros((m, 2))
                c_offset = np.zeros(m)
                c_touching = np.zeros(m, np.bool_)
                transfer_history(
                    n, history.i, history.j, history.spring, history.normal, history.offset,
                    hist_touch, npi, npj, c_spring, c_normal, c_offset, c_touching,
                )  # fmt: skip
            pi, pj, sh, weight = npi, npj, nsh, nweight
            spring, normal, tan_offset, touching = nspring, nnormal, noffset, ntouch
            x_build[:, :] = x
            rows = stiffness_rows(x, radii, pi, pj, sh, law, law_params)
            if use_mass:
                dt_limit = min(dt_limit, 2.0 / math.sqrt(max(rows.max(), contact_max)))
            else:
                dt_limit = stable_step(rows + pen, dt_limit)
            integ = method_cap(method, integ, method_ctl, dt_limit)
    return Outcome(
        status, it, unbalanced, n_contacts, max_overlap, stress, pi, pj, spring, normal,
        tan_offset, touching, dt_limit, support, violation, rebuilds, path_from, stale,
    )  # fmt: skip
