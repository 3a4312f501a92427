"""F-bar kinematics for bilinear quadrilaterals: the element's volume change taken at its centre.

Fully integrated bilinear elements lock when the material's flow constrains the volume
(isochoric or dilatant plastic flow, as in a granular shear band): four Gauss-point
volume constraints per element are too many for the band mode. The F-bar element
replaces the deformation gradient F of each Gauss point by

    F̄ = (J₀ / J)^{1/2} F,     J = det F,  J₀ = det F₀,     (plane: F is 2 × 2)

with F₀ the deformation gradient at the element centre, so det F̄ = J₀ is one value per
element while the isochoric part of F stays the Gauss point's own. Here the virtual
work is taken with the variation of F̄ itself (Moran, Ortiz & Shih 1990), which keeps
the discrete equations the derivative of a potential whenever P is, and makes the
tangent below exact:

    f_int = Σ_g B̄ᵀ P(F̄) dV,     dF̄ = B̄ du,
    B̄ = α [(𝕀 − ½ F ⊗ F⁻ᵀ) G + ½ F ⊗ F₀⁻ᵀ G₀],     α = (J₀ / J)^{1/2},

(G, G₀: the maps from element DOFs to dF at the point and at the centre), and

    K = Σ_g (B̄ᵀ A B̄ + H) dV,     H = ∂²(P* : F̄)/∂u²  at fixed P* = P(F̄),

    H = α s [¼ c₀c₀ᵀ − ½ T₀ + ¼ ccᵀ + ½ T − ¼ (c₀cᵀ + cc₀ᵀ)]
        + ½ α [(pc₀ᵀ + c₀pᵀ) − (pcᵀ + cpᵀ)],

with s = P* : F, c = F⁻ᵀ : G, c₀ = F₀⁻ᵀ : G₀, p = P* : G (rows over element DOFs) and
T_mn = tr(F⁻¹ G_m F⁻¹ G_n), T₀ the same at the centre.

References
----------
de Souza Neto, Perić, Dutko & Owen (1996), Design of simple low order finite elements
for large strain analysis of nearly incompressible solids, IJSS 33, 3277–3296.
Moran, Ortiz & Shih (1990), Formulation of implicit finite element methods for
multiplicative finite deformation plasticity, IJNME 29, 483–514.
"""

from __future__ import annotations

import numpy as np


def _inverse_transpose(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """det F and F⁻ᵀ for a stack of 2 × 2 matrices (..., 2, 2)."""
    det = F[..., 0, 0] * F[..., 1, 1] - F[..., 0, 1] * F[..., 1, 0]
    cof = np.empty_like(F)
    cof[..., 0, 0] = F[..., 1, 1]
    cof[..., 1, 1] = F[..., 0, 0]
    cof[..., 0, 1] = -F[..., 1, 0]
    cof[..., 1, 0] = -F[..., 0, 1]
    return det, cof / det[..., None, None]


def fbar_gradients(F: np.ndarray, F0: np.ndarray) -> np.ndarray:
    """F̄ = (det F₀ / det F)^{1/2} F for F (n_el, n_gp, 2, 2) and centre values F₀ (n_el, 2, 2).

    A nonpositive J or J₀ gives NaN entries (the material then reports the failure).
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        J = np.linalg.det(F)
        J0 = np.linalg.det(F0)[:, None]
        ratio = np.where((J > 0.0) & (J0 > 0.0), J0 / J, np.nan)
    return np.sqrt(ratio)[..., None, None] * F


def _volume_terms(F, F0, G, G0):
    """α = (J₀/J)^½, the rows c = F⁻ᵀ : G and c₀ = F₀⁻ᵀ : G₀ (broadcast to every point),
    F⁻ᵀ and F₀⁻ᵀ: what B̄ and H share."""
    n_el, n_gp = F.shape[:2]
    J, F_inv_T = _inverse_transpose(F)
    J0, F0_inv_T = _inverse_transpose(F0)
    alpha = np.sqrt(J0[:, None] / J)
    c = np.einsum("egj,egjm->egm", F_inv_T.reshape(n_el, n_gp, 4), G)
    c0 = np.broadcast_to(np.einsum("ej,ejm->em", F0_inv_T.reshape(-1, 4), G0)[:, None, :], c.shape)
    return alpha, c, c0, F_inv_T, F0_inv_T


def fbar_operator(F: np.ndarray, F0: np.ndarray, G: np.ndarray, G0: np.ndarray) -> np.ndarray:
    """B̄ with dF̄ = B̄ du per Gauss point: shape (n_el, n_gp, 4, n_local).

    F (n_el, n_gp, 2, 2), F₀ (n_el, 2, 2); G (n_el, n_gp, 4, n_local) and
    G₀ (n_el, 4, n_local) map element DOFs to dF (row-major 2 × 2) at the point and at
    the centre.
    """
    alpha, c, c0, _, _ = _volume_terms(F, F0, G, G0)
    vec_F = F.reshape(*F.shape[:2], 4)
    B = G + 0.5 * vec_F[..., :, None] * (c0 - c)[..., None, :]
    return alpha[..., None, None] * B


def fbar_geometric_stiffness(
    P: np.ndarray, F: np.ndarray, F0: np.ndarray, G: np.ndarray, G0: np.ndarray
) -> np.ndarray:
    """H = ∂²(P* : F̄)/∂u² at fixed P* = P (n_el, n_gp, 2, 2): shape (n_el, n_gp, m, m).

    The part of the tangent that comes from the curvature of u ↦ F̄ (the module
    docstring gives the formula); symmetric.
    """
    n_el, n_gp = F.shape[:2]
    m = G.shape[-1]
    alpha, c, c0, F_inv_T, F0_inv_T = _volume_terms(F, F0, G, G0)
    s = np.einsum("egij,egij->eg", P, F)
    p = np.einsum("egj,egjm->egm", P.reshape(n_el, n_gp, 4), G)
    # T_mn = tr(F⁻¹ G_m F⁻¹ G_n): with X_m = F⁻¹ G_m, T_mn = Σ_ij X_m,ij X_n,ji
    F_inv = np.swapaxes(F_inv_T, -1, -2)
    X = np.einsum("egik,egkjm->egijm", F_inv, G.reshape(n_el, n_gp, 2, 2, m))
    T = np.einsum("egijm,egjin->egmn", X, X)
    F0_inv = np.swapaxes(F0_inv_T, -1, -2)
    X0 = np.einsum("eik,ekjm->eijm", F0_inv, G0.reshape(n_el, 2, 2, m))
    T0 = np.einsum("eijm,ejin->emn", X0, X0)[:, None]

    def outer(a, b):
        return a[..., :, None] * b[..., None, :]

    volumetric = (
        0.25 * outer(c0, c0)
        - 0.5 * T0
        + 0.25 * outer(c, c)
        + 0.5 * T
        - 0.25 * (outer(c0, c) + outer(c, c0))
    )
    mixed = (outer(p, c0) + outer(c0, p)) - (outer(p, c) + outer(c, p))
    return alpha[..., None, None] * (s[..., None, None] * volumetric + 0.5 * mixed)
