"""Explicit dynamics with Cundall's local non-viscous damping, as a step function.

Each generalized force is damped against its velocity, f ← f (1 − λ sgn(f v)) per degree
of freedom (Cundall, "Distinct element models of rock and soil structure", in Analytical
and Computational Methods in Engineering Rock Mechanics, 1987), then v ← v + Δt M⁻¹ f and
x ← x + Δt v with a fixed Δt: the field's baseline relaxation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from micro_worker.dem.checks import check_range
from micro_worker.dem.constraints import apply_inverse_mass
from micro_worker.dem.relax.integrator import Integrator, StepOutcome, advance


@dataclass(frozen=True)
class DampedParams:
    """Explicit dynamics with Cundall local damping λ, step Δt = dt_factor · t_c."""

    dt_factor: float = 1.0 / 6.0
    damping: float = 0.7

    def __post_init__(self):
        check_range("damped.dt_factor", self.dt_factor, 0.0, 100.0, low_open=True)
        check_range("damped.damping", self.damping, 0.0, 1.0)


def time_step(params) -> float:
    """Δt = dt_factor · t_c (``params``: RelaxParams)."""
    return params.damped.dt_factor * params.contact.contact_time()


class DampedControl(NamedTuple):
    """Δt (absolute) and the damping λ (:class:`~micro_worker.dem.relax.params.DampedParams`)."""

    dt: float
    damping: float


def control(params, r_min: float) -> DampedControl:
    """The constants of damped dynamics for ``params`` (RelaxParams)."""
    return DampedControl(float(time_step(params)), float(params.damped.damping))


@njit(cache=True, nogil=True, error_model="numpy")
def init(ctl):
    """A fixed step: Δt = Δt_max = Δt_min."""
    return Integrator(ctl.dt, ctl.dt, ctl.dt, 0.0, 0, 0)


@njit(cache=True, nogil=True, error_model="numpy")
def cap(s, ctl, dt_limit):
    """The step is the user's: never capped (an unstable one is detected as UNSTABLE)."""
    return s


@njit(cache=True, nogil=True, error_model="numpy")
def step(s, ctl, force, gen, x, theta, inv_r, x_build, motion, cons, mass):
    """Damp the forces, v ← v + Δt M⁻¹ f_damped, move; a :class:`StepOutcome`."""
    damping = ctl.damping
    v = motion.v
    w = motion.w
    damped_force = motion.work_force
    damped_gen = motion.work_gen
    for i in range(x.shape[0]):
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
    if mass.enabled:
        acc = motion.acc
        acc_r = motion.acc_r
        apply_inverse_mass(cons, mass, damped_force, damped_gen, acc, acc_r)
    else:
        acc = damped_force
        acc_r = damped_gen
    dt = s.dt
    for i in range(x.shape[0]):
        v[i, 0] += dt * acc[i, 0]
        v[i, 1] += dt * acc[i, 1]
        w[i] += dt * acc_r[i]
    disp2, step2_max = advance(x, theta, inv_r, x_build, motion, dt, math.inf)
    return StepOutcome(s, np.int64(0), disp2, step2_max)
