"""Isoparametric linear elements: Gauss rules, shape functions and reference kinematics.

With shape functions N_a(ξ) and nodal reference coordinates X_a,

    X(ξ) = Σ_a N_a(ξ) X_a,     J = ∂X/∂ξ = Σ_a X_a ⊗ ∂N_a/∂ξ,     ∇_X N_a = J⁻ᵀ ∂N_a/∂ξ,

and for nodal displacements u_a the deformation gradient at a point is

    F = 1 + Σ_a u_a ⊗ ∇_X N_a.

Rules: quad4 uses 2×2 Gauss–Legendre (exact for the bilinear stiffness of an
undistorted element), tri3 its single centroid point (F is constant per triangle).
Gauss points are numbered element-major: point g of element e is e·n_gp + g.
With ``fbar`` (quad4 only) the material sees F̄ = (det F₀ / det F)^{1/2} F instead of F
(:mod:`macro_server.fe.fbar`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from macro_server.fe.element_types import element_type, fbar_types
from macro_server.fe.fbar import fbar_gradients, fbar_operator
from macro_server.fe.mesh import Mesh


class GaussRule(NamedTuple):
    """Reference points ξ (n_gp, 2) and weights (n_gp,) of an element's Gauss rule."""

    points: np.ndarray
    weights: np.ndarray


class CompatibleGradients(NamedTuple):
    """F at the Gauss points (n_el, n_gp, 2, 2) and F₀ at the element centres (n_el, 2, 2)."""

    F: np.ndarray
    F0: np.ndarray


def gauss_rule(kind: str) -> GaussRule:
    """Reference points (n_gp, 2) and weights (n_gp,) of the element's Gauss rule.

    quad4: 2×2 points ξ, η = ±1/√3 on [−1, 1]², weights 1 (sum 4 = reference area).
    tri3: the centroid (1/3, 1/3) of the unit triangle, weight 1/2 (its area).
    (:mod:`macro_server.fe.element_types` holds the rules.)
    """
    t = element_type(kind)
    return GaussRule(t.gauss_points.copy(), t.gauss_weights.copy())


def shape_functions(kind: str, xi: np.ndarray) -> np.ndarray:
    """Shape function values N_a(ξ) at reference points ``xi`` (n_pts, 2): shape (n_pts, k).

    quad4: N_a = ¼ (1 + ξ ξ_a)(1 + η η_a); tri3: N = (1 − ξ − η, ξ, η).
    """
    return element_type(kind).shape_functions(xi)


def shape_derivatives(kind: str, xi: np.ndarray) -> np.ndarray:
    """Reference gradients ∂N_a/∂ξ_j at ``xi`` (n_pts, 2): shape (n_pts, k, 2)."""
    return element_type(kind).shape_derivatives(xi)


@dataclass(frozen=True, eq=False)
class Kinematics:
    """Reference-configuration geometry of every Gauss point, built once per mesh.

    Attributes
    ----------
    kind : str
        Element kind of the mesh.
    elements : ndarray of int, shape (n_el, k)
        Connectivity (the mesh's).
    n_nodes : int
        Number of mesh nodes (2 DOFs each).
    shape_values : ndarray, shape (n_gp, k)
        N_a at the Gauss points of the reference element.
    grad_N : ndarray, shape (n_el, n_gp, k, 2)
        ∇_X N_a at every Gauss point.
    dV : ndarray, shape (n_el, n_gp)
        Gauss weight × det J (reference volume per unit thickness).
    points : ndarray, shape (n_el·n_gp, 2)
        Reference coordinates X of the Gauss points, element-major.
    gradient_operator : ndarray, shape (n_el, n_gp, 4, 2k)
        G with dF = G du_e (dF row-major, du_e the element DOFs node-major):
        G[(i, J), (a, k)] = δ_ik ∂N_a/∂X_J.
    centre_operator : ndarray, shape (n_el, 4, 2k)
        The same map at the element centre (``ElementType.centre``: ξ = 0 for quad4, the
        centroid for tri3).
    fbar : bool
        The material sees F̄ (element types with ``fbar``: quad4; a tri3's F is one value
        per element already).
    """

    kind: str
    elements: np.ndarray
    n_nodes: int
    shape_values: np.ndarray
    grad_N: np.ndarray
    dV: np.ndarray
    points: np.ndarray
    gradient_operator: np.ndarray
    centre_operator: np.ndarray
    fbar: bool = False

    @classmethod
    def from_mesh(cls, mesh: Mesh, fbar: bool = False) -> Kinematics:
        etype = element_type(mesh.kind)
        if fbar and not etype.fbar:
            raise ValueError(
                f"F-bar applies to {' and '.join(fbar_types())} elements, not {mesh.kind!r}"
            )
        xi, weights = gauss_rule(mesh.kind)
        N = etype.shape_functions(xi)
        grad_N, det_J = _reference_gradients(mesh, xi)
        centre = etype.centre[None, :].copy()
        grad_N_centre = _reference_gradients(mesh, centre)[0][:, 0]
        X = mesh.nodes[mesh.elements]  # (n_el, k, 2)
        points = np.einsum("ga,eai->egi", N, X).reshape(-1, 2)
        G = _gradient_operator(grad_N)
        G0 = _gradient_operator(grad_N_centre[:, None])[:, 0]
        arrays = [mesh.elements, N, grad_N, det_J * weights[None, :], points, G, G0]
        for array in arrays:
            array.setflags(write=False)
        return cls(
            mesh.kind,
            mesh.elements,
            mesh.n_nodes,
            N,
            grad_N,
            det_J * weights[None, :],
            points,
            G,
            G0,
            bool(fbar),
        )

    @property
    def n_elements(self) -> int:
        return self.grad_N.shape[0]

    @property
    def points_per_element(self) -> int:
        return self.grad_N.shape[1]

    @property
    def n_points(self) -> int:
        """Number of Gauss points in the mesh (n_el · n_gp)."""
        return self.grad_N.shape[0] * self.grad_N.shape[1]

    @property
    def n_dofs(self) -> int:
        return 2 * self.n_nodes


def _reference_gradients(mesh: Mesh, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """∇_X N_a (n_el, n_pts, k, 2) and det J (n_el, n_pts) at reference points ``xi``."""
    dN_dxi = shape_derivatives(mesh.kind, xi)  # (n_pts, k, 2)
    X = mesh.nodes[mesh.elements]  # (n_el, k, 2)
    J = np.einsum("eai,gaj->egij", X, dN_dxi)  # ∂X_i/∂ξ_j
    det_J = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
    if np.any(det_J <= 0.0):
        e = int(np.argwhere(det_J <= 0.0)[0, 0])
        raise ValueError(f"element {e} has det J <= 0 at a Gauss point")
    J_inv = np.linalg.inv(J)
    return np.einsum("gaj,egjJ->egaJ", dN_dxi, J_inv), det_J  # ∂N_a/∂ξ_j ∂ξ_j/∂X_J


def _gradient_operator(grad_N: np.ndarray) -> np.ndarray:
    """G[(i, J), (a, k)] = δ_ik ∂N_a/∂X_J from ∇N (n_el, n_pts, k, 2): (n_el, n_pts, 4, 2k)."""
    n_el, n_pts, k = grad_N.shape[:3]
    G = np.zeros((n_el, n_pts, 2, 2, k, 2))
    for i in range(2):
        G[:, :, i, :, :, i] = np.swapaxes(grad_N, 2, 3)
    return G.reshape(n_el, n_pts, 4, 2 * k)


def element_dofs(elements: np.ndarray) -> np.ndarray:
    """DOFs of each element, node-major (2·a, 2·a + 1, ...): shape (n_el, 2k)."""
    return (2 * elements[:, :, None] + np.arange(2)).reshape(len(elements), -1)


def nodal_array(kin: Kinematics, u: np.ndarray) -> np.ndarray:
    """Displacements as (n_nodes, 2) from a DOF vector (2·node + component) or (n_nodes, 2)."""
    u = np.asarray(u, dtype=float)
    if u.shape == (kin.n_dofs,):
        return u.reshape(-1, 2)
    if u.shape == (kin.n_nodes, 2):
        return u
    raise ValueError(
        f"displacements of shape {u.shape}; expected ({kin.n_dofs},) or ({kin.n_nodes}, 2)"
    )


def compatible_gradients(kin: Kinematics, u: np.ndarray) -> CompatibleGradients:
    """F = 1 + Σ_a u_a ⊗ ∇_X N_a at the Gauss points (n_el, n_gp, 2, 2) and at the
    element centres (n_el, 2, 2)."""
    u_el = nodal_array(kin, u)[kin.elements].reshape(kin.n_elements, -1)  # (n_el, 2k)
    F = np.einsum("egjm,em->egj", kin.gradient_operator, u_el).reshape(
        kin.n_elements, kin.points_per_element, 2, 2
    ) + np.eye(2)
    F0 = np.einsum("ejm,em->ej", kin.centre_operator, u_el).reshape(-1, 2, 2) + np.eye(2)
    return CompatibleGradients(F, F0)


def deformation_gradients(kin: Kinematics, u: np.ndarray) -> np.ndarray:
    """The deformation gradient the material sees at every Gauss point: shape (n_el·n_gp, 2, 2).

    F = 1 + Σ_a u_a ⊗ ∇_X N_a, or F̄ = (det F₀ / det F)^{1/2} F with ``kin.fbar``.
    """
    g = compatible_gradients(kin, u)
    F = fbar_gradients(g.F, g.F0) if kin.fbar else g.F
    return F.reshape(-1, 2, 2)


def strain_operator(kin: Kinematics, u: np.ndarray) -> np.ndarray:
    """B with d(deformation_gradients) = B du_e per Gauss point: shape (n_el, n_gp, 4, 2k).

    The constant G of the compatible element, or B̄(u) of the F-bar element.
    """
    if not kin.fbar:
        return kin.gradient_operator
    g = compatible_gradients(kin, u)
    return fbar_operator(g.F, g.F0, kin.gradient_operator, kin.centre_operator)


def interpolate(kin: Kinematics, nodal_values: np.ndarray) -> np.ndarray:
    """Σ_a N_a v_a at every Gauss point for nodal values (n_nodes, m): shape (n_el·n_gp, m)."""
    values = np.asarray(nodal_values, dtype=float)
    return np.einsum("ga,eam->egm", kin.shape_values, values[kin.elements]).reshape(
        -1, values.shape[1]
    )
