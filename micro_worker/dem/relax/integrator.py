"""The state every relaxation method steps, and the move of the particles they share.

Degrees of freedom are the centres x and the scaled rotations ψ_i = r_i θ_i, each with a
fictitious unit mass (or the preconditioning mass of :mod:`micro_worker.dem.constraints`),
so that every degree of freedom has the same contact time.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit


class Integrator(NamedTuple):
    """Scalar state of a method: step Δt, its bounds, FIRE's mixing α and its counters.

    dt_max : the largest step (FIRE) or the fixed step (damped dynamics); dt_min : the
    smallest step FIRE cuts back to; alpha, n_pos, n_neg : FIRE's mixing factor and its
    counts of steps with power P > 0 and P <= 0 (unused by damped dynamics).
    """

    dt: float
    dt_max: float
    dt_min: float
    alpha: float
    n_pos: int
    n_neg: int


class StepOutcome(NamedTuple):
    """A method step: the new :class:`Integrator`, a failure flag (0: none; a
    :class:`~micro_worker.status.Status` bit), the largest squared displacement since the
    pair list was built, the largest squared move of this step."""

    state: Integrator
    failed: int
    disp2: float
    step2_max: float


class Motion(NamedTuple):
    """Arrays a step updates in place: velocities v (n, 2) and w = r ω (n,), the last
    displacement (dx, dy, dψ) (n, 3), the accelerations acc (n, 2), acc_r (n,), and
    scratch for a method's modified forces (n, 2), (n,)."""

    v: np.ndarray
    w: np.ndarray
    last_step: np.ndarray
    acc: np.ndarray
    acc_r: np.ndarray
    work_force: np.ndarray
    work_gen: np.ndarray


@njit(cache=True, nogil=True, error_model="numpy")
def advance(x, theta, inv_r, x_build, motion, dt, max_step):
    """Move every particle by Δt (v, w), each move clipped to |(dx, dy, dψ)| <= max_step.

    Returns (the largest squared displacement since the pair list was built, the largest
    squared translation of this step); ``max_step`` = inf disables the clipping.
    """
    v = motion.v
    w = motion.w
    last_step = motion.last_step
    disp2 = 0.0
    step2_max = 0.0
    max_step2 = max_step * max_step
    for i in range(x.shape[0]):
        dx = dt * v[i, 0]
        dy = dt * v[i, 1]
        dpsi = dt * w[i]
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
    return disp2, step2_max
