"""Total-Lagrangian assembly of internal forces and the consistent tangent (plane, unit thickness).

With B the map from element DOFs to the variation of the material's deformation
gradient (dF = B du_e; B = G, δ_ik ∂N_a/∂X_J, for the compatible element), the virtual
work of the stresses gives the internal force

    f_int = Σ_e Σ_g B_egᵀ P_eg dV_eg      (f_int[a, i] = ∫_Ω0 P_iJ ∂N_a/∂X_J dV for B = G),

and its derivative with respect to u the tangent

    K = Σ_e Σ_g (B_egᵀ A_eg B_eg + H_eg) dV_eg,     A_iJkL = ∂P_iJ/∂F_kL,

which contains the geometric stiffness because A is the derivative of P (not of S);
H = ∂B/∂u · P is zero for B = G and the F-bar curvature term otherwise
(:mod:`macro_server.fe.fbar`). Weights from :class:`macro_server.fe.elements.Kinematics`.
DOF numbering: 2·node + component. K is built as one vectorized COO array over all
elements (no Python loop) and converted to CSR, which sums the duplicate entries.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from macro_server.fe.elements import Kinematics, compatible_gradients, element_dofs, strain_operator
from macro_server.fe.fbar import fbar_geometric_stiffness

__all__ = ["element_dofs", "internal_force", "tangent_stiffness"]


def _per_element(kin: Kinematics, values: np.ndarray, trailing: tuple[int, ...]) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    expected = (kin.n_points, *trailing)
    if values.shape != expected:
        raise ValueError(f"expected Gauss-point values of shape {expected}, got {values.shape}")
    return values.reshape(kin.n_elements, kin.points_per_element, *trailing)


def internal_force(kin: Kinematics, P: np.ndarray, u: np.ndarray) -> np.ndarray:
    """f_int = Σ Bᵀ P dV for first Piola–Kirchhoff stresses P (n_gp_total, 2, 2) at the
    displacements u (B depends on u only for F-bar): shape (n_dofs,)."""
    P = _per_element(kin, P, (2, 2)).reshape(kin.n_elements, kin.points_per_element, 4)
    B = strain_operator(kin, u)
    f_el = np.einsum("egj,egjm,eg->em", P, B, kin.dV)
    return np.bincount(
        element_dofs(kin.elements).ravel(), weights=f_el.ravel(), minlength=kin.n_dofs
    )


def tangent_stiffness(
    kin: Kinematics, A: np.ndarray, u: np.ndarray, P: np.ndarray | None = None
) -> sp.csr_matrix:
    """K = Σ (Bᵀ A B + H) dV for tangents A[i, J, k, L] = ∂P_iJ/∂F_kL (n_gp_total, 2, 2, 2, 2).

    ``P`` (n_gp_total, 2, 2) is needed for the F-bar curvature term H. Returns a CSR
    matrix (n_dofs, n_dofs); symmetric when A has major symmetry.
    """
    A = _per_element(kin, A, (2, 2, 2, 2))
    n_el, n_gp = kin.n_elements, kin.points_per_element
    B = strain_operator(kin, u)
    weighted = A.reshape(n_el, n_gp, 4, 4) * kin.dV[:, :, None, None]
    # batched small matmuls are an order of magnitude faster here than one big einsum
    k_el = (np.swapaxes(B, 2, 3) @ weighted @ B).sum(axis=1)
    if kin.fbar:
        if P is None:
            raise ValueError("the F-bar tangent needs the stresses P")
        P = _per_element(kin, P, (2, 2))
        g = compatible_gradients(kin, u)
        H = fbar_geometric_stiffness(P, g.F, g.F0, kin.gradient_operator, kin.centre_operator)
        k_el = k_el + np.einsum("egmn,eg->emn", H, kin.dV)
    n_local = B.shape[-1]
    dofs = element_dofs(kin.elements)
    rows = np.repeat(dofs, n_local, axis=1).ravel()
    cols = np.tile(dofs, (1, n_local)).ravel()
    return sp.coo_matrix((k_el.ravel(), (rows, cols)), shape=(kin.n_dofs, kin.n_dofs)).tocsr()
