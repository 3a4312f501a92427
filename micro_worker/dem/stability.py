"""Stiffness of a relaxed RVE and the stability limit of explicit relaxation.

The relaxation integrates M q̈ = f(q) for q = (x_i, y_i, ψ_i = r_i θ_i) with
unit fictitious masses.  Semi-implicit Euler (and FIRE's MD step) is stable
for Δt < 2 / ω_max with ω_max² the largest eigenvalue of the stiffness
K = −∂f/∂q (Hairer, Lubich & Wanner, Geometric Numerical Integration, §I.1).
K is obtained here by central differences of the contact kernel itself, with
sticking contacts (μ → ∞: the stiffest, hence the conservative, branch),
which makes it an independent check of both the kernel and the step choice.
"""

from __future__ import annotations

import numpy as np

from micro_worker.dem.linearize import Linearization
from micro_worker.dem.relax import RelaxParams
from micro_worker.dem.state import RVEState


def stiffness_matrix(
    state: RVEState,
    params: RelaxParams | None = None,
    sticking: bool = True,
    step: float | None = None,
) -> np.ndarray:
    """Dense stiffness K = −∂f/∂q (3n × 3n) by central differences of the contact kernel."""
    params = params or RelaxParams()
    lin = Linearization(
        state,
        params.contact.code,
        params.contact.array(),
        0.2 * float(state.radii.min()),
        sticking=sticking,
    )
    h = step if step is not None else 1e-7 * float(state.radii.min())
    size = 3 * state.n_particles
    K = np.empty((size, size))
    e = np.zeros(size)
    for b in range(size):
        e[b] = h
        fp = lin.evaluate(e).r
        e[b] = -h
        fm = lin.evaluate(e).r
        e[b] = 0.0
        K[:, b] = -(fp - fm) / (2 * h)
    return K


def critical_time_step(state: RVEState, params: RelaxParams | None = None) -> float:
    """Stability limit Δt_crit = 2 / ω_max of the unit-mass relaxation dynamics."""
    K = stiffness_matrix(state, params)
    lam = np.linalg.eigvalsh(0.5 * (K + K.T))
    return 2.0 / float(np.sqrt(lam.max()))
