"""Forces and stress of a relaxed state as functions of perturbations (w, F), springs frozen.

Used for the finite-difference stiffness (stability.py) and the condensed tangent
(tangent.py).  Centres are x = (F F₀⁻¹) x₀ + w, scaled rotations ψ = r θ; the
committed springs are updated by the kernel's own incremental law from the
relaxed state (one trial step), on the sticking branch when ``sticking``.
"""
from __future__ import annotations

import numpy as np

from .contact import contact_forces_shaped
from .neighbors import build_pairs, transfer_history
from .state import RVEState


class Linearization:
    def __init__(self, state: RVEState, law_code: int, law_params: np.ndarray,
                 skin: float, sticking: bool = True):
        self.state = state
        self.F0 = np.asarray(state.F)
        self.x0 = np.ascontiguousarray(state.positions)
        self.theta0 = np.array(state.rotations)
        self.radii = np.asarray(state.radii)
        self.semi_minor = np.asarray(state.semi_minor)
        law = np.array(law_params, dtype=np.float64)
        if sticking:
            law[2] = np.inf
        self.law = law
        self.code = law_code
        n = state.n_particles
        pi, pj, _, ok = build_pairs(self.x0, self.radii, state.cell, skin)
        if not ok:
            raise ValueError("cell too small for the minimum image")
        self.pi, self.pj = pi, pj
        m = len(pi)
        self.spring = np.zeros(m)
        self.normal = np.zeros((m, 2))
        self.offset = np.zeros(m)
        self.touching = np.zeros(m, bool)
        transfer_history(n, state.contact_pairs[:, 0].copy(), state.contact_pairs[:, 1].copy(),
                         np.array(state.contact_spring), np.array(state.contact_normal),
                         np.array(state.contact_offset), np.ones(len(state.contact_pairs), bool),
                         pi, pj, self.spring, self.normal, self.offset, self.touching)
        d = self.x0[pj] - self.x0[pi]
        s = np.linalg.solve(state.cell, d.T).T
        self.images = -np.round(s)  # integer images of the pairs, kept while F changes
        self.n = n
        self.V = state.reference_volume

    def evaluate(self, dq: np.ndarray, F: np.ndarray | None = None):
        """Generalized forces (3n,) = (f_x, f_y, m/r) and P (2, 2) at w, ψ = dq and cell F H."""
        F = self.F0 if F is None else F
        n = self.n
        dq = dq.reshape(n, 3)
        x = np.ascontiguousarray(self.x0 @ (F @ np.linalg.inv(self.F0)).T + dq[:, :2])
        theta = self.theta0 + dq[:, 2] / self.radii
        shift = np.ascontiguousarray(self.images @ (F @ self.state.H).T)
        force = np.zeros((n, 2))
        torque = np.zeros(n)
        stress = np.zeros((2, 2))
        contact_forces_shaped(x, theta, self.theta0, self.radii, self.semi_minor, self.pi,
                              self.pj, shift, self.spring.copy(), self.normal.copy(),
                              self.offset.copy(), self.touching.copy(), self.code, self.law,
                              force, torque, stress, np.ones(len(self.pi)))
        J = np.linalg.det(F)
        sigma = stress / (J * self.V)
        sigma = 0.5 * (sigma + sigma.T)
        return np.column_stack([force, torque / self.radii]).ravel(), J * sigma @ np.linalg.inv(F).T
