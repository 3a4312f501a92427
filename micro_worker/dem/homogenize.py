"""Macroscopic stress of a periodic RVE.

Sign convention (used everywhere in fe2dem): **tension positive**; pressure
p = −tr σ / 2.  The Love–Weber contact sum

    σ = (1/|v|) Σ_c f_c ⊗ l_c,     |v| = det(F) |V|,

runs over contacts c = (i, j) with l_c = x_j − x_i the branch vector through
the periodic image and f_c the force exerted *by j on i* (a compressive
contact, f_c = −f_n n, gives a negative normal stress).  The first
Piola–Kirchhoff stress handed to the finite-element solver is P = J σ F⁻ᵀ.

References: Love, A Treatise on the Mathematical Theory of Elasticity (1927);
Weber, Cahiers Français de Rhéologie 2 (1966) 161–170; Christoffersen, Mehrabadi
& Nemat-Nasser, J. Appl. Mech. 48 (1981) 339–344.
"""

from __future__ import annotations

import numpy as np

from micro_worker.dem.contact.laws import LinearCoulomb
from micro_worker.dem.state import RVEState


def branch_vectors(state: RVEState) -> np.ndarray:
    """Minimum-image branch vectors l_c = x_j − x_i (m, 2) of the committed contacts."""
    h = state.cell
    pairs = state.contact_pairs
    d = state.positions[pairs[:, 1]] - state.positions[pairs[:, 0]]
    s = np.linalg.solve(h, d.T).T
    s -= np.round(s)
    return s @ h.T


def contact_force_vectors(state: RVEState, contact: LinearCoulomb) -> np.ndarray:
    """Force on i by j, f_c = −(k_n δ n + f_t t), of each committed contact (m, 2).

    An independent closed form for disks (δ = r_i + r_j − ρ) and the linear law
    (f_n = k_n δ); ellipses and other laws are refused.
    """
    if not isinstance(contact, LinearCoulomb):
        raise ValueError(
            f"contact_force_vectors: the closed form is for the linear_coulomb law, "
            f"not {type(contact).__name__}; use RelaxResult.sigma_contacts"
        )
    if not np.all(state.is_disk):
        raise ValueError(
            "contact_force_vectors: the closed form is for disks; for ellipses use "
            "RelaxResult.sigma_contacts"
        )
    l = branch_vectors(state)
    rho = np.linalg.norm(l, axis=1)
    n = l / rho[:, None]
    t = np.column_stack([-n[:, 1], n[:, 0]])
    pairs = state.contact_pairs
    delta = state.radii[pairs[:, 0]] + state.radii[pairs[:, 1]] - rho
    fn = contact.kn * np.maximum(delta, 0.0)
    return -(fn[:, None] * n + state.contact_spring[:, None] * t)


def love_weber_stress(
    state: RVEState, contact: LinearCoulomb, symmetric: bool = True
) -> np.ndarray:
    """Cauchy stress σ = (1/|v|) Σ_c f_c ⊗ l_c of a state (tension positive)."""
    sigma = np.einsum("ci,cj->ij", contact_force_vectors(state, contact), branch_vectors(state))
    sigma /= state.volume
    return 0.5 * (sigma + sigma.T) if symmetric else sigma


def first_piola(sigma: np.ndarray, F: np.ndarray) -> np.ndarray:
    """P = J σ F⁻ᵀ."""
    return np.linalg.det(F) * sigma @ np.linalg.inv(F).T


def pressure(sigma: np.ndarray) -> float:
    """Mean pressure p = −tr σ / 2 (positive in compression)."""
    return float(-0.5 * np.trace(sigma))
