"""A boundary-value problem (mesh, material, boundary conditions) and its residual.

The discrete equilibrium equations at load factor λ are

    R(u, λ) = f_int(u) − f_ext(u, λ) = 0   on the free DOFs,
    u_p = ū(λ)                             on the prescribed DOFs,

with the tangent ∂R/∂u = K_material − K_load (K_load from follower pressures).
The residual on the prescribed DOFs is the vector of reactions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from macro_server.fe.assembly import internal_force, tangent_stiffness
from macro_server.fe.bc import (
    BodyForce,
    Dirichlet,
    Pressure,
    body_force_vector,
    prescribed_dofs,
    prescribed_values,
    pressure_forces,
    reactions,
)
from macro_server.fe.elements import Kinematics, deformation_gradients
from macro_server.fe.material import (
    Material,
    MaterialResponse,
    inverted_response,
    unevaluable_status,
)
from macro_server.fe.mesh import Mesh


@dataclass(frozen=True, eq=False)
class Problem:
    """Mesh + material + loads; the kinematics and the DOF partition are derived once.

    Attributes
    ----------
    mesh : Mesh
    material : Material
    dirichlet : tuple of Dirichlet
    pressures : tuple of Pressure
    body_forces : tuple of BodyForce
    fbar : bool
        F-bar quadrilaterals (:mod:`macro_server.fe.fbar`).
    kinematics : Kinematics
        Built from the mesh.
    fixed_dofs : ndarray of int, shape (n_fixed,)
        Sorted prescribed DOFs.
    free_dofs : ndarray of int, shape (n_free,)
        The others.
    """

    mesh: Mesh
    material: Material
    dirichlet: tuple[Dirichlet, ...] = ()
    pressures: tuple[Pressure, ...] = ()
    body_forces: tuple[BodyForce, ...] = ()
    fbar: bool = False
    kinematics: Kinematics = field(init=False)
    fixed_dofs: np.ndarray = field(init=False)
    free_dofs: np.ndarray = field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "dirichlet", tuple(self.dirichlet))
        object.__setattr__(self, "pressures", tuple(self.pressures))
        object.__setattr__(self, "body_forces", tuple(self.body_forces))
        for load in self.pressures:
            if load.edge_set not in self.mesh.edge_sets:
                raise KeyError(
                    f"no edge set {load.edge_set!r}; the mesh has {sorted(self.mesh.edge_sets)}"
                )
        fixed = prescribed_dofs(self.mesh, self.dirichlet)
        # check the values' shapes and consistency now rather than in the first step
        prescribed_values(self.mesh, self.dirichlet, 1.0)
        object.__setattr__(self, "kinematics", Kinematics.from_mesh(self.mesh, self.fbar))
        object.__setattr__(self, "fixed_dofs", fixed)
        object.__setattr__(self, "free_dofs", np.setdiff1d(np.arange(self.mesh.n_dofs), fixed))

    @property
    def n_dofs(self) -> int:
        return self.mesh.n_dofs

    def fixed_values(self, lam: float) -> np.ndarray:
        """ū(λ) on :attr:`fixed_dofs`."""
        return prescribed_values(self.mesh, self.dirichlet, lam)

    def reactions(self, residual: np.ndarray) -> dict[str, np.ndarray]:
        """[R_x, R_y] per Dirichlet node set from a residual f_int − f_ext."""
        return reactions(self.mesh, self.dirichlet, residual)


@dataclass(frozen=True, eq=False)
class Evaluation:
    """Residual (and tangent) of a problem at one (u, λ), from given committed states.

    Attributes
    ----------
    residual : ndarray, shape (n_dofs,)
        f_int − f_ext; on the fixed DOFs these are the reactions.
    f_ext : ndarray, shape (n_dofs,)
    tangent : scipy.sparse.csr_matrix (n_dofs, n_dofs) or None
        ∂residual/∂u = K_material − K_load.
    response : MaterialResponse
    """

    residual: np.ndarray
    f_ext: np.ndarray
    tangent: sp.csr_matrix | None
    response: MaterialResponse


def evaluate(
    problem: Problem,
    u: np.ndarray,
    lam: float,
    committed_states: Sequence[Any] | None,
    need_tangent: bool = True,
    tangent_update: Callable[[np.ndarray, MaterialResponse], np.ndarray] | None = None,
) -> Evaluation:
    """One material call for all Gauss points, then f_int, f_ext and (optionally) the tangent.

    ``tangent_update(F, response)``, when given, returns the material tangent (n_gp, 2, 2,
    2, 2) to assemble instead of ``response.A`` (a solver's secant correction of it).

    If the material reports a failure (any nonzero status) the residual is NaN where
    the stress is; callers check ``evaluation.response.ok`` first. An iterate that
    inverts a Gauss point (det F <= 0, or F not finite) or, for a material of RVEs, stretches
    it beyond :data:`micro_worker.limits.MAX_STRETCH` is such a failure, reported without calling
    the material (status ``STATUS_NONPOSITIVE_JACOBIAN`` or ``STATUS_STRETCH_LIMIT``): the
    solvers then cut the step back.
    """
    kin = problem.kinematics
    F = deformation_gradients(kin, u)
    unevaluable = unevaluable_status(F, getattr(problem.material, "holds_rve_states", False))
    if unevaluable.any():
        response = inverted_response(unevaluable, need_tangent)
    else:
        response = problem.material.evaluate(F, committed_states, need_tangent=need_tangent)
    loads = pressure_forces(problem.mesh, problem.pressures, u, lam, need_tangent)
    f_ext, K_load = loads.f_ext, loads.K_load
    if problem.body_forces:
        f_ext = f_ext + body_force_vector(kin, problem.body_forces, lam)
    residual = internal_force(kin, response.P, u) - f_ext
    tangent = None
    if need_tangent and response.ok:
        if response.A is None:
            raise ValueError(
                f"material {problem.material.name!r} returned no tangent although it was requested"
            )
        A = response.A if tangent_update is None else tangent_update(F, response)
        tangent = tangent_stiffness(kin, A, u, response.P)
        if K_load is not None:
            tangent = (tangent - K_load).tocsr()
    return Evaluation(residual, f_ext, tangent, response)
