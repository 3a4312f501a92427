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

from .contact import contact_forces
from .neighbors import build_pairs, transfer_history
from .relax import RelaxParams
from .state import RVEState


class _Evaluator:
    """Forces of ``state`` as a function of the generalized coordinates q (3n,)."""

    def __init__(self, state: RVEState, law_params: np.ndarray, skin_factor: float = 0.2):
        self.state = state
        self.h = state.cell
        self.x0 = np.ascontiguousarray(state.positions)
        self.theta0 = np.array(state.rotations)
        self.radii = np.asarray(state.radii)
        n = state.n_particles
        pi, pj, sh, ok = build_pairs(self.x0, self.radii, self.h, skin_factor * self.radii.min())
        if not ok:
            raise ValueError("cell too small for the minimum image")
        self.pairs = (pi, pj, sh)
        self.spring0 = np.zeros(len(pi))
        self.normal0 = np.zeros((len(pi), 2))
        self.touch0 = np.zeros(len(pi), bool)
        transfer_history(n, state.contact_pairs[:, 0].copy(), state.contact_pairs[:, 1].copy(),
                         np.array(state.contact_spring), np.array(state.contact_normal),
                         np.ones(len(state.contact_pairs), bool),
                         pi, pj, self.spring0, self.normal0, self.touch0)
        self.law_params = law_params
        self.n = n

    def forces(self, dq: np.ndarray):
        """Generalized forces (f_x, f_y, m/r) at q0 + dq, springs from the committed history."""
        n = self.n
        dq = dq.reshape(n, 3)
        x = self.x0 + dq[:, :2]
        theta = self.theta0 + dq[:, 2] / self.radii
        force = np.zeros((n, 2))
        torque = np.zeros(n)
        stress = np.zeros((2, 2))
        pi, pj, sh = self.pairs
        contact_forces(x, theta, self.theta0, self.radii, pi, pj, sh, self.spring0.copy(),
                       self.normal0.copy(), self.touch0.copy(), 0, self.law_params,
                       force, torque, stress, np.ones(len(pi)))
        return np.column_stack([force, torque / self.radii]).ravel()


def stiffness_matrix(state: RVEState, params: RelaxParams | None = None, sticking: bool = True,
                     step: float | None = None) -> np.ndarray:
    """Dense stiffness K = −∂f/∂q (3n × 3n) by central differences of the contact kernel."""
    params = params or RelaxParams()
    law = params.contact.array().copy()
    if sticking:
        law[2] = np.inf
    ev = _Evaluator(state, law)
    h = step if step is not None else 1e-7 * float(state.radii.min())
    size = 3 * state.n_particles
    K = np.empty((size, size))
    e = np.zeros(size)
    for b in range(size):
        e[b] = h
        fp = ev.forces(e)
        e[b] = -h
        fm = ev.forces(e)
        e[b] = 0.0
        K[:, b] = -(fp - fm) / (2 * h)
    return K


def critical_time_step(state: RVEState, params: RelaxParams | None = None) -> float:
    """Stability limit Δt_crit = 2 / ω_max of the unit-mass relaxation dynamics."""
    K = stiffness_matrix(state, params)
    lam = np.linalg.eigvalsh(0.5 * (K + K.T))
    return 2.0 / float(np.sqrt(lam.max()))
