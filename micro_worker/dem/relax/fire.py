"""FIRE 2.0 as a step function over :class:`~micro_worker.dem.relax.integrator.Integrator`.

FIRE (Bitzek et al., PRL 97 (2006) 170201) in the 2.0 form of Guénolé et al., Comput.
Mater. Sci. 175 (2020) 109584, Algorithm 2: semi-implicit Euler with the velocity mixing

    v ← (1 − α) v + α |v|_M M⁻¹f / |f|_M⁻¹,

Δt grown by f_inc (up to Δt_max) after N_delay steps with power P = f·v > 0; on P <= 0 a
half step back, v = 0, Δt cut by f_dec (not below Δt_min) and α reset; each particle's
move clipped to ``max_step``. In the mass metric y = M^½ q the mixing uses
|v'|²_M = |v|²_M + 2Δt P + Δt² f·M⁻¹f.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from micro_worker.dem.checks import check_range
from micro_worker.dem.constraints import apply_inverse_mass, mass_norm2
from micro_worker.dem.relax.integrator import Integrator, StepOutcome, advance
from micro_worker.status import Status

FIRE_STALLED = int(Status.FIRE_STALLED)


@dataclass(frozen=True)
class FireParams:
    """FIRE 2.0 constants (Guénolé et al. 2020, Table 1) and step control.

    dt_max_factor : Δt_max as a fraction of the contact time t_c.
    dt_start_factor : Δt₀ as a fraction of Δt_max.
    dt_min_factor : Δt_min as a fraction of Δt₀ (0.02).
    max_step_factor : max displacement per step as a fraction of min radius.
    limit_dt : cap Δt_max at the guaranteed-stable step 2/√λ_G (Gershgorin bound
        of the stiffness, about 0.65 of the true limit 2/ω_max on jammed packings):
        with friction an unstable transient slides contacts and changes the
        answer even when FIRE's cut-back later recovers, so it is prevented.
    """

    dt_max_factor: float = 1.0 / 6.0
    dt_start_factor: float = 0.5
    dt_min_factor: float = 0.02
    n_delay: int = 20
    f_inc: float = 1.1
    f_dec: float = 0.5
    alpha_start: float = 0.25
    f_alpha: float = 0.99
    n_negative_max: int = 2000
    max_step_factor: float = 0.05
    initial_delay: bool = True
    limit_dt: bool = True

    def __post_init__(self):
        check_range("fire.dt_max_factor", self.dt_max_factor, 0.0, 100.0, low_open=True)


def time_step(params) -> float:
    """Δt_max = dt_max_factor · t_c (``params``: RelaxParams)."""
    return params.fire.dt_max_factor * params.contact.contact_time()


class FireControl(NamedTuple):
    """FIRE's constants in absolute units (:class:`~micro_worker.dem.relax.params.FireParams`)."""

    dt_max: float
    dt_start: float
    dt_min: float
    f_inc: float
    f_dec: float
    alpha_start: float
    f_alpha: float
    max_step: float
    n_delay: int
    n_negative_max: int
    initial_delay: bool
    limit_dt: bool


def control(params, r_min: float) -> FireControl:
    """FIRE's constants for ``params`` (RelaxParams) and the smallest radius ``r_min``."""
    fire = params.fire
    dt_max = time_step(params)
    dt_start = fire.dt_start_factor * dt_max
    return FireControl(
        float(dt_max), float(dt_start), float(fire.dt_min_factor * dt_start),
        float(fire.f_inc), float(fire.f_dec), float(fire.alpha_start), float(fire.f_alpha),
        float(fire.max_step_factor * r_min), int(fire.n_delay), int(fire.n_negative_max),
        bool(fire.initial_delay), bool(fire.limit_dt),
    )  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def init(ctl):
    """Δt = Δt_start, α = α_start, no steps counted."""
    return Integrator(ctl.dt_start, ctl.dt_max, ctl.dt_min, ctl.alpha_start, 0, 0)


@njit(cache=True, nogil=True, error_model="numpy")
def cap(s, ctl, dt_limit):
    """Cap Δt_max (and with it Δt, Δt_min) at the stable step when ``limit_dt``."""
    if not ctl.limit_dt:
        return s
    dt_max = min(s.dt_max, dt_limit)
    dt = min(s.dt, dt_max)
    return Integrator(dt, dt_max, min(s.dt_min, dt), s.alpha, s.n_pos, s.n_neg)


@njit(cache=True, nogil=True, error_model="numpy")
def step(
    s, ctl, it, power, ff, vv, force, gen, x, theta, radii, inv_r, x_build, motion, cons, mass
):
    """One FIRE step: adapt Δt and α to the power P, mix the velocities, move.

    ``it`` counts the steps taken (this one included), ``ff`` = |f|², ``vv`` = |v|².
    Returns a :class:`StepOutcome`, failed with ``FIRE_STALLED`` when more than
    ``n_negative_max`` consecutive steps had P <= 0 (nothing moved then).
    """
    dt = s.dt
    alpha = s.alpha
    n_pos = s.n_pos
    n_neg = s.n_neg
    back_step = False
    if power > 0.0:
        n_pos += 1
        n_neg = 0
        if n_pos > ctl.n_delay:
            dt = min(dt * ctl.f_inc, s.dt_max)
            alpha *= ctl.f_alpha
    else:
        n_pos = 0
        n_neg += 1
        if n_neg > ctl.n_negative_max:
            state = Integrator(dt, s.dt_max, s.dt_min, alpha, n_pos, n_neg)
            return StepOutcome(state, np.int64(FIRE_STALLED), 0.0, 0.0)
        if not (ctl.initial_delay and it < ctl.n_delay):
            if dt * ctl.f_dec >= s.dt_min:
                dt *= ctl.f_dec
            alpha = ctl.alpha_start
        back_step = True  # half step back along the (clipped) step taken, v = 0
    if mass.enabled:
        acc = motion.acc
        acc_r = motion.acc_r
        apply_inverse_mass(cons, mass, force, gen, acc, acc_r)
        fa = 0.0
        for i in range(x.shape[0]):
            fa += force[i, 0] * acc[i, 0] + force[i, 1] * acc[i, 1] + gen[i] * acc_r[i]
        vmv = 0.0 if back_step else mass_norm2(cons, mass, motion.v, motion.w, radii)
    else:
        acc = force
        acc_r = gen
        fa = ff
        vmv = 0.0 if back_step else vv
    p_used = 0.0 if back_step else power
    v_new2 = vmv + 2.0 * dt * p_used + dt * dt * fa
    keep = 1.0 - alpha
    keep_dt = (1.0 - alpha) * dt
    push = alpha * math.sqrt(v_new2 / fa) if fa > 0.0 else 0.0
    v = motion.v
    w = motion.w
    last_step = motion.last_step
    cm = keep_dt + push
    for i in range(x.shape[0]):
        if back_step:
            x[i, 0] -= 0.5 * last_step[i, 0]
            x[i, 1] -= 0.5 * last_step[i, 1]
            theta[i] -= 0.5 * last_step[i, 2] * inv_r[i]
            v[i, 0] = 0.0
            v[i, 1] = 0.0
            w[i] = 0.0
        v[i, 0] = keep * v[i, 0] + cm * acc[i, 0]
        v[i, 1] = keep * v[i, 1] + cm * acc[i, 1]
        w[i] = keep * w[i] + cm * acc_r[i]
    disp2, step2_max = advance(x, theta, inv_r, x_build, motion, dt, ctl.max_step)
    return StepOutcome(
        Integrator(dt, s.dt_max, s.dt_min, alpha, n_pos, n_neg), np.int64(0), disp2, step2_max
    )
