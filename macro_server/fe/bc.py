"""Boundary conditions: prescribed displacements, dead and follower pressures, reactions.

Every load is scaled by the load factor λ of the path: a float value v means v·λ,
a callable value means v(λ).

Pressure p (positive = compression, pushing into the body, as in fe2dem's sign
convention) on a straight two-node edge a → b with the body on its left gives the
traction −p n and the consistent nodal forces (linear shape functions, ∫N_a ds = ℓ/2)

    f_a = f_b = −p/2 (Δy, −Δx),     (Δx, Δy) = x_b − x_a,

where x are the reference coordinates X for a *dead* pressure (its force never
changes) and the current coordinates X + u for a *follower* pressure (it stays normal
to the deformed edge). The follower force depends on u: its derivative

    ∂f_a,x/∂u_a,y = +p/2,  ∂f_a,x/∂u_b,y = −p/2,  ∂f_a,y/∂u_a,x = −p/2,  ∂f_a,y/∂u_b,x = +p/2

(the same for f_b) is the load stiffness, not symmetric, part of the Newton tangent
∂(f_int − f_ext)/∂u.

A body force b (per unit reference volume, dead) adds f_a = ∫_Ω0 N_a b dV, integrated
with the element's own Gauss rule.

Reactions of a named node set: the sum over the set's constrained DOFs of the
residual f_int − f_ext, as [R_x, R_y] (the force the supports exert on the body
is its negative).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from macro_server.fe.elements import Kinematics
from macro_server.fe.mesh import Mesh

Value = float | np.ndarray | Callable[[float], float | np.ndarray]


def scaled_value(value: Value, lam: float) -> float | np.ndarray:
    """v(λ) for a callable, v·λ otherwise."""
    if callable(value):
        return value(lam)
    return np.asarray(value, dtype=float) * lam


@dataclass(frozen=True, eq=False)
class Dirichlet:
    """Prescribed displacement component u_component = value at every node of a node set.

    Parameters
    ----------
    node_set : str
        Name of a node set of the mesh.
    component : int
        0 (x) or 1 (y).
    value : float, array (m,), or callable λ -> float | array (m,)
        Scaled by λ unless callable; an array gives one value per node of the set
        (in the set's order), e.g. u = (F − 1) X for a patch test.
    """

    node_set: str
    component: int
    value: Value = 0.0

    def __post_init__(self):
        if self.component not in (0, 1):
            raise ValueError(f"Dirichlet component must be 0 or 1, got {self.component}")


@dataclass(frozen=True, eq=False)
class Pressure:
    """Uniform pressure on a named edge set (positive pushes into the body).

    Parameters
    ----------
    edge_set : str
        Name of an edge set of the mesh (edges oriented with the body on the left).
    pressure : float or callable λ -> float
        Scaled by λ unless callable.
    follower : bool
        False: dead load on the reference normal. True: follows the current normal
        and contributes a (non-symmetric) load stiffness.
    """

    edge_set: str
    pressure: float | Callable[[float], float]
    follower: bool = False


@dataclass(frozen=True, eq=False)
class BodyForce:
    """Dead body force per unit reference volume (e.g. ρ₀ g).

    Parameters
    ----------
    value : array (2,), or callable (X (n_points, 2), λ) -> array (n_points, 2) or (2,)
        A constant vector is scaled by λ; a callable gets the Gauss-point reference
        coordinates and λ (manufactured solutions, non-uniform fields).
    """

    value: np.ndarray | Callable[[np.ndarray, float], np.ndarray]


def body_force_vector(
    kin: Kinematics, body_forces: tuple[BodyForce, ...], lam: float
) -> np.ndarray:
    """f_ext[a, i] = Σ_g N_a(ξ_g) b_i(X_g) dV_g summed over the body forces: shape (n_dofs,)."""
    f = np.zeros(kin.n_dofs)
    for load in body_forces:
        if callable(load.value):
            b = np.broadcast_to(
                np.asarray(load.value(kin.points, lam), dtype=float), (kin.n_points, 2)
            )
        else:
            b = np.broadcast_to(np.asarray(load.value, dtype=float) * lam, (kin.n_points, 2))
        b = b.reshape(kin.n_elements, kin.points_per_element, 2)
        f_el = np.einsum("ga,egi,eg->eai", kin.shape_values, b, kin.dV)
        dofs = (2 * kin.elements[:, :, None] + np.arange(2)).ravel()
        f += np.bincount(dofs, weights=f_el.ravel(), minlength=kin.n_dofs)
    return f


def _node_set(mesh: Mesh, name: str) -> np.ndarray:
    if name not in mesh.node_sets:
        raise KeyError(f"no node set {name!r}; the mesh has {sorted(mesh.node_sets)}")
    return mesh.node_sets[name]


def _edge_set(mesh: Mesh, name: str) -> np.ndarray:
    if name not in mesh.edge_sets:
        raise KeyError(f"no edge set {name!r}; the mesh has {sorted(mesh.edge_sets)}")
    return mesh.edge_sets[name]


def prescribed_dofs(mesh: Mesh, dirichlet: tuple[Dirichlet, ...]) -> np.ndarray:
    """Sorted unique DOFs (2·node + component) fixed by the Dirichlet conditions."""
    if not dirichlet:
        return np.zeros(0, dtype=np.int64)
    return np.unique(
        np.concatenate([2 * _node_set(mesh, bc.node_set) + bc.component for bc in dirichlet])
    )


def prescribed_values(mesh: Mesh, dirichlet: tuple[Dirichlet, ...], lam: float) -> np.ndarray:
    """Values at λ of the DOFs of :func:`prescribed_dofs`, in the same order.

    A DOF fixed by several conditions must get the same value from each (to 1e-12
    relative), else ValueError: silently letting one win hides a modelling error.
    """
    if not dirichlet:
        return np.zeros(0)
    dofs, values = [], []
    for bc in dirichlet:
        nodes = _node_set(mesh, bc.node_set)
        value = np.asarray(scaled_value(bc.value, lam), dtype=float)
        if value.shape not in ((), nodes.shape):
            raise ValueError(
                f"Dirichlet on {bc.node_set!r}: {value.shape} values for a set of "
                f"{nodes.size} nodes (give one value, or one per node)"
            )
        value = np.broadcast_to(value, nodes.shape)
        dofs.append(2 * nodes + bc.component)
        values.append(value)
    dofs, values = np.concatenate(dofs), np.concatenate(values)
    order = np.argsort(dofs, kind="stable")
    dofs, values = dofs[order], values[order]
    unique, first = np.unique(dofs, return_index=True)
    low = np.minimum.reduceat(values, first)
    high = np.maximum.reduceat(values, first)
    tolerance = 1e-12 * max(1.0, float(np.max(np.abs(values))))
    clash = np.flatnonzero(high - low > tolerance)
    if clash.size:
        dof = unique[clash[0]]
        raise ValueError(
            f"conflicting Dirichlet values at λ={lam}: node {dof // 2} component "
            f"{dof % 2} gets {low[clash[0]]} and {high[clash[0]]}"
        )
    return values[first]


class PressureForces(NamedTuple):
    """External nodal forces of the pressures and their follower-load stiffness."""

    f_ext: np.ndarray  # (n_dofs,)
    K_load: sp.csr_matrix | None  # ∂f_ext/∂u, None without follower loads or tangent


def pressure_forces(
    mesh: Mesh,
    pressures: tuple[Pressure, ...],
    u: np.ndarray,
    lam: float,
    need_tangent: bool = True,
) -> PressureForces:
    """External nodal forces f_ext (n_dofs,) of the pressures at λ and displacements u.

    Returns (f_ext, K_load) with K_load = ∂f_ext/∂u (CSR, non-symmetric) from the
    follower pressures, or None if there is no follower load or ``need_tangent`` is
    False. Note the sign: the residual tangent is K_material − K_load.
    """
    n_dofs = mesh.n_dofs
    f_ext = np.zeros(n_dofs)
    current = mesh.nodes + np.asarray(u, dtype=float).reshape(-1, 2)
    rows, cols, vals = [], [], []
    for load in pressures:
        edges = _edge_set(mesh, load.edge_set)
        if edges.size == 0:
            continue
        p = float(scaled_value(load.pressure, lam))
        coords = current if load.follower else mesh.nodes
        delta = coords[edges[:, 1]] - coords[edges[:, 0]]  # (m, 2)
        force = -0.5 * p * np.column_stack([delta[:, 1], -delta[:, 0]])  # per node of the edge
        for node in (edges[:, 0], edges[:, 1]):
            np.add.at(f_ext, 2 * node, force[:, 0])
            np.add.at(f_ext, 2 * node + 1, force[:, 1])
        if load.follower and need_tangent:
            a, b = edges[:, 0], edges[:, 1]
            half = np.full(len(edges), 0.5 * p)
            for node in (a, b):
                # f_x depends on u_y of a (+p/2) and b (−p/2); f_y on u_x of a (−p/2) and b (+p/2)
                rows += [2 * node, 2 * node, 2 * node + 1, 2 * node + 1]
                cols += [2 * a + 1, 2 * b + 1, 2 * a, 2 * b]
                vals += [half, -half, -half, half]
    K_load = None
    if rows:
        K_load = sp.coo_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(n_dofs, n_dofs),
        ).tocsr()
    return PressureForces(f_ext, K_load)


def reactions(
    mesh: Mesh, dirichlet: tuple[Dirichlet, ...], residual: np.ndarray
) -> dict[str, np.ndarray]:
    """[R_x, R_y] per node set carrying a Dirichlet condition: Σ (f_int − f_ext) over its
    constrained DOFs (a DOF counts if any condition fixes it; free DOFs of the set do not).
    """
    fixed = np.zeros(mesh.n_dofs, dtype=bool)
    fixed[prescribed_dofs(mesh, dirichlet)] = True
    result = {}
    for name in dict.fromkeys(bc.node_set for bc in dirichlet):
        nodes = _node_set(mesh, name)
        dofs = np.stack([2 * nodes, 2 * nodes + 1], axis=1)  # (m, 2)
        result[name] = np.sum(np.where(fixed[dofs], residual[dofs], 0.0), axis=0)
    return result


RIGID_MODES = ("translation in x", "translation in y", "rotation")


def free_rigid_modes(fixed_x, fixed_y) -> list[str]:
    """The plane rigid-body motions u = (a − θ y, b + θ x) that prescribed displacements on
    the points ``fixed_x`` (u_x given) and ``fixed_y`` (u_y given) leave free, named from
    :data:`RIGID_MODES` (empty: none; the stiffness of a body with a free one is singular).

    Each fixed point gives one row of the constraint on (a, b, θ): [1, 0, −y] for u_x,
    [0, 1, x] for u_y (coordinates taken about their centre and scaled); the modes are
    free when the rows have rank < 3 — no u_x anywhere leaves translation in x, no u_y
    translation in y, and u_x only on one horizontal line plus u_y at one point (or the
    like) the rotation."""
    px = np.asarray(fixed_x, dtype=float).reshape(-1, 2)
    py = np.asarray(fixed_y, dtype=float).reshape(-1, 2)
    free = []
    if len(px) == 0:
        free.append(RIGID_MODES[0])
    if len(py) == 0:
        free.append(RIGID_MODES[1])
    points = np.vstack([px, py])
    if len(points) == 0:
        return list(RIGID_MODES)
    centre = points.mean(axis=0)
    scale = max(float(np.abs(points - centre).max()), 1e-300)
    qx, qy = (px - centre) / scale, (py - centre) / scale
    rows = np.vstack(
        [
            np.column_stack([np.ones(len(qx)), np.zeros(len(qx)), -qx[:, 1]]),
            np.column_stack([np.zeros(len(qy)), np.ones(len(qy)), qy[:, 0]]),
        ]
    )
    if np.linalg.matrix_rank(rows, tol=1e-9) + len(free) < 3:
        free.append(RIGID_MODES[2])
    return free
