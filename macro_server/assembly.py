"""Total-Lagrangian assembly of internal forces and the consistent tangent (plane, unit thickness).

The virtual work of the stresses, with δF = Σ_a δu_a ⊗ ∇_X N_a, gives the internal
force of node a, component i,

    f_int[a, i] = ∫_Ω0 P_iJ ∂N_a/∂X_J dV,

and its derivative with respect to u_b,k the material tangent

    K[(a, i), (b, k)] = ∫_Ω0 ∂N_a/∂X_J A_iJkL ∂N_b/∂X_L dV,     A_iJkL = ∂P_iJ/∂F_kL,

which contains the geometric stiffness because A is the derivative of P (not of S).
Both are Gauss sums with the weights of :class:`macro_server.elements.Kinematics`.
DOF numbering: 2·node + component. K is built as one vectorized COO array over all
elements (no Python loop) and converted to CSR, which sums the duplicate entries.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .elements import Kinematics


def element_dofs(elements: np.ndarray) -> np.ndarray:
    """DOFs of each element, node-major (2·a, 2·a + 1, ...): shape (n_el, 2k)."""
    return (2 * elements[:, :, None] + np.arange(2)).reshape(len(elements), -1)


def _per_element(kin: Kinematics, values: np.ndarray, trailing: tuple[int, ...]) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    expected = (kin.n_points, *trailing)
    if values.shape != expected:
        raise ValueError(f"expected Gauss-point values of shape {expected}, got {values.shape}")
    return values.reshape(kin.n_elements, kin.points_per_element, *trailing)


def internal_force(kin: Kinematics, P: np.ndarray) -> np.ndarray:
    """f_int = ∫ Bᵀ P dV for first Piola–Kirchhoff stresses P (n_gp_total, 2, 2): shape (n_dofs,)."""
    P = _per_element(kin, P, (2, 2))
    f_el = np.einsum("egiJ,egaJ,eg->eai", P, kin.grad_N, kin.dV)
    return np.bincount(element_dofs(kin.elements).ravel(), weights=f_el.ravel(),
                       minlength=kin.n_dofs)


def tangent_stiffness(kin: Kinematics, A: np.ndarray) -> sp.csr_matrix:
    """K = ∫ Bᵀ A B dV for tangents A[i, J, k, L] = ∂P_iJ/∂F_kL (n_gp_total, 2, 2, 2, 2).

    Returns a CSR matrix (n_dofs, n_dofs); symmetric when A has major symmetry.
    """
    A = _per_element(kin, A, (2, 2, 2, 2))
    n_el, n_gp, k = kin.grad_N.shape[:3]
    n_local = 2 * k
    # G[(i, J), (a, k)] = δ_ik ∂N_a/∂X_J maps element DOFs to δF, so K_e = Σ_g Gᵀ A G dV;
    # batched small matmuls are an order of magnitude faster here than one big einsum
    G = np.zeros((n_el, n_gp, 2, 2, k, 2))
    for i in range(2):
        G[:, :, i, :, :, i] = np.swapaxes(kin.grad_N, 2, 3)
    G = G.reshape(n_el, n_gp, 4, n_local)
    weighted = A.reshape(n_el, n_gp, 4, 4) * kin.dV[:, :, None, None]
    k_el = (np.swapaxes(G, 2, 3) @ weighted @ G).sum(axis=1)
    dofs = element_dofs(kin.elements)
    rows = np.repeat(dofs, n_local, axis=1).ravel()
    cols = np.tile(dofs, (1, n_local)).ravel()
    return sp.coo_matrix((k_el.ravel(), (rows, cols)), shape=(kin.n_dofs, kin.n_dofs)).tocsr()
