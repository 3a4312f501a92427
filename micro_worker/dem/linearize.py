"""Forces and stress of a relaxed state as functions of perturbations (w, F), springs frozen.

Used for the finite-difference stiffness (stability.py) and the condensed tangent
(tangent.py).  The committed springs are updated by the kernel's own incremental
law from the relaxed state (one trial step), so every block of the linearization
is the kernel's, not a re-derivation of it.

Kinematics
----------
* Periodic cell: centres x = (F F₀⁻¹) x₀ + w (fluctuations w about the affine map),
  images through the cell h = F H.
* Boundary frame (D, P, S; :mod:`micro_worker.dem.frame`): the framed aggregate has no
  periodic images and its centres are absolute, so the copies are x = x₀ + w. F enters
  only through the penalty targets of :func:`micro_worker.dem.constraints.support_forces`.
  (Mapping the copies affinely too would only reparametrize w; the condensed tangent is
  the same.)

Scaled rotations ψ = r (θ − θ₀) are the rotational degrees of freedom in both cases.

Branches of the Coulomb law
---------------------------
``"sticking"``: μ = ∞ for every contact (the elastic tangent, f_t = f_t⁰ − k_t Δu_t);
``"auto"``: contacts at the Coulomb limit |f_t⁰| >= μ f_n (1 − slip_tol) of the relaxed
state slide, f_t = sgn(f_t⁰) μ f_n (the tangential force follows the normal force: the
non-symmetric slip tangent), the others stick; ``"law"``: the incremental law as it is
(μ finite for all; one-sided at the cap, so only for the stiffness bound of stability.py).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from micro_worker.dem.constraints import (
    BC_PERIODIC,
    Constraint,
    pair_weights,
    periodic_constraint,
    support_forces,
)
from micro_worker.dem.contact.kernel import contact_forces_shaped
from micro_worker.dem.contact.laws import law_from_array
from micro_worker.dem.neighbors import build_pairs, minimum_images, transfer_history
from micro_worker.dem.state import RVEState

BRANCHES = ("sticking", "auto", "law")

# A committed spring this large always exceeds the Coulomb cap μ f_n, so the kernel's
# trial step returns f_t = sgn · μ f_n(x) for any small perturbation: the sliding branch
# is imposed through the kernel's own cap, without a second implementation of the law.
_SLIDE_SPRING = 1e300


class LinearResponse(NamedTuple):
    """Generalized forces r (3n,) = (f_x, f_y, m/r) per particle and the stress P (2, 2)."""

    r: np.ndarray
    P: np.ndarray


class Linearization:
    """Generalized forces r(w, F) and P(w, F) of a relaxed state, springs frozen.

    Parameters
    ----------
    state : RVEState
        Relaxed state (periodic, or the framed aggregate relaxed with ``frame``).
    law_code, law_params : contact law (code and kernel array,
        :mod:`micro_worker.dem.contact.laws`) of the kernels.
    skin : float
        Absolute pair-list skin (pairs closer than r_i + r_j + skin are linearized).
    sticking : bool
        True → ``branch="sticking"``, False → ``"law"``: the two branches of the stiffness
        matrix of :mod:`micro_worker.dem.stability`.
    branch : {"sticking", "auto", "law"} or None
        Branch of the Coulomb law (module docstring); overrides ``sticking``.
    slip_tol : float
        Relative tolerance of the Coulomb limit for ``branch="auto"``.
    constraint : Constraint or None
        The boundary constraint as the relaxation kernel gets it
        (:func:`micro_worker.dem.frame.frame_constraint`); None: the periodic cell.

    Attributes
    ----------
    n : number of particles (copies); dofs : (3n,) indices of the degrees of freedom in
    the (3n,) vectors; n_sliding : contacts on the sliding branch; rattlers : particles
    without a touching contact.
    """

    def __init__(
        self,
        state: RVEState,
        law_code: int,
        law_params: np.ndarray,
        skin: float,
        sticking: bool = True,
        *,
        branch: str | None = None,
        slip_tol: float = 1e-6,
        constraint: Constraint | None = None,
    ):
        if branch is None:
            branch = "sticking" if sticking else "law"
        if branch not in BRANCHES:
            raise ValueError(f"branch: {branch!r} is not one of {list(BRANCHES)}")
        self.state = state
        self.F0 = np.asarray(state.F)
        self.x0 = np.ascontiguousarray(state.positions)
        self.theta0 = np.array(state.rotations)
        self.radii = np.asarray(state.radii)
        self.semi_minor = np.asarray(state.semi_minor)
        self.code = law_code
        n = state.n_particles
        self.constraint = constraint if constraint is not None else periodic_constraint(n)
        self.bc = self.constraint.bc
        self.branch = branch
        self.n = n
        self.V = state.reference_volume
        self.periodic = self.bc == BC_PERIODIC
        if self.periodic:
            pairs = build_pairs(self.x0, self.radii, state.cell, skin)
            pi, pj = pairs.i, pairs.j
            if not pairs.ok:
                raise ValueError("cell too small for the minimum image")
            weight = np.ones(len(pi))
            # integer images of the pairs, kept while F changes
            self.images = minimum_images(self.x0, state.cell, pi, pj)
            self.shift = None
        else:
            # as in relax: no periodic images, a search cell three times the RVE; its
            # shifts are zero and stay so while F changes
            pairs = build_pairs(self.x0, self.radii, 3.0 * state.cell, skin)
            pi, pj, sh = pairs.i, pairs.j, pairs.shift
            if not pairs.ok:
                raise ValueError("framed aggregate: pair search failed")
            c = self.constraint
            weight = np.ones(len(pi))
            pair_weights(pi, pj, c.copy_of, c.offset, c.copy_start, c.copy_members, weight)
            self.images = None
            self.shift = np.ascontiguousarray(sh)
        self.dofs = np.arange(3 * n)
        self.pi, self.pj = pi, pj
        m = len(pi)
        spring = np.zeros(m)
        normal = np.zeros((m, 2))
        offset_t = np.zeros(m)
        touching = np.zeros(m, bool)
        transfer_history(
            n,
            state.contact_pairs[:, 0].copy(),
            state.contact_pairs[:, 1].copy(),
            np.array(state.contact_spring),
            np.array(state.contact_normal),
            np.array(state.contact_offset),
            np.ones(len(state.contact_pairs), bool),
            pi,
            pj,
            spring,
            normal,
            offset_t,
            touching,
        )
        self.spring, self.normal, self.offset, self.touching = spring, normal, offset_t, touching
        self.weight = weight
        law = np.array(law_params, dtype=np.float64)
        record = law_from_array(law_code, law)
        stick = record.sticking().array()
        sliding = np.zeros(m, bool)
        if branch == "auto" and np.isfinite(record.slip_limit(1.0)):
            fn = self._normal_forces(record.normal_force_probe().array())
            cap = record.slip_limit(fn)
            sliding = touching & (fn > 0.0) & (np.abs(spring) >= cap * (1.0 - slip_tol))
        self.sliding = sliding
        self.n_sliding = int(sliding.sum())
        contacts = np.zeros(n, np.int64)
        np.add.at(contacts, pi[touching], 1)
        np.add.at(contacts, pj[touching], 1)
        self.rattlers = int(np.sum(contacts == 0))
        # pair groups, each with its own law and committed springs (a per-contact branch
        # without per-contact parameters in the kernel): (indices, law, springs)
        if branch == "law":
            specs = [(np.arange(m), law, spring)]
        else:
            slide = np.flatnonzero(sliding)
            specs = [(np.flatnonzero(~sliding), stick, spring[~sliding])]
            if len(slide):
                specs.append(
                    (slide, law, np.where(spring[slide] >= 0.0, _SLIDE_SPRING, -_SLIDE_SPRING))
                )
        self._groups = []
        for idx, group_law, group_spring in specs:
            self._groups.append(
                dict(
                    pi=np.ascontiguousarray(pi[idx]),
                    pj=np.ascontiguousarray(pj[idx]),
                    idx=idx,
                    law=group_law,
                    spring=np.array(group_spring, dtype=np.float64),
                    normal=np.ascontiguousarray(normal[idx]),
                    offset=np.array(offset_t[idx]),
                    touching=np.array(touching[idx]),
                    weight=np.ascontiguousarray(weight[idx]),
                )
            )

    # ------------------------------------------------------------------ helpers
    def _normal_forces(self, probe):
        """f_n of every pair at the relaxed state (:func:`normal_forces`)."""
        return normal_forces(
            self.x0, self.theta0, self.theta0, self.radii, self.semi_minor, self.pi, self.pj,
            self._shift_all(self.F0), self.normal, self.offset, self.touching, self.code, probe,
        )  # fmt: skip

    def _shift_all(self, F):
        if self.periodic:
            return np.ascontiguousarray(self.images @ (F @ self.state.H).T)
        return self.shift

    def positions(self, dq: np.ndarray, F: np.ndarray):
        """Centres and rotations at the perturbation dq (3n,) and deformation F."""
        dq = np.asarray(dq).reshape(self.n, 3)
        if self.periodic:
            x = self.x0 @ (F @ np.linalg.inv(self.F0)).T + dq[:, :2]
        else:
            x = self.x0 + dq[:, :2]
        theta = self.theta0 + dq[:, 2] / self.radii
        return np.ascontiguousarray(x), theta

    def contacts(self, x, theta, F):
        """Weighted contact forces (n, 2), torques (n,) and Σ f ⊗ l (2, 2), all groups."""
        n = self.n
        force = np.zeros((n, 2))
        torque = np.zeros(n)
        stress = np.zeros((2, 2))
        f_g = np.zeros((n, 2))
        t_g = np.zeros(n)
        s_g = np.zeros((2, 2))
        shift = self._shift_all(F)
        for g in self._groups:
            if len(g["idx"]) == 0:
                continue
            contact_forces_shaped(
                x,
                theta,
                self.theta0,
                self.radii,
                self.semi_minor,
                g["pi"],
                g["pj"],
                np.ascontiguousarray(shift[g["idx"]]),
                g["spring"].copy(),
                g["normal"].copy(),
                g["offset"].copy(),
                g["touching"].copy(),
                self.code,
                g["law"],
                f_g,
                t_g,
                s_g,
                g["weight"],
            )
            force += f_g
            torque += t_g
            stress += s_g
        return force, torque, stress

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, dq: np.ndarray, F: np.ndarray | None = None):
        """Generalized forces r (3n,) = (f_x, f_y, m/r) and P (2, 2) at w, ψ = dq and F.

        Periodic cell: σ = sym(Σ_c f_c ⊗ l_c) / (J |V|) (Love–Weber).  Frame: the
        support-force stress of :func:`micro_worker.dem.relax.relax`,
        σ = sym(Σ_q s_q ⊗ x_q) / (J |V|), s the penalty support forces.  P = J σ F⁻ᵀ.
        """
        F = self.F0 if F is None else np.asarray(F, dtype=np.float64)
        x, theta = self.positions(dq, F)
        force, torque, stress = self.contacts(x, theta, F)
        J = np.linalg.det(F)
        if self.periodic:
            sigma = stress / (J * self.V)
        else:
            support = np.zeros((self.n, 2))
            support_forces(self.constraint, x, theta, F, self.V, force, torque, support)
            sigma = support.T @ x / (J * self.V)
        sigma = 0.5 * (sigma + sigma.T)
        r = np.column_stack([force, torque / self.radii]).ravel()
        return LinearResponse(r, J * sigma @ np.linalg.inv(F).T)


def normal_forces(
    x, theta, theta_prev, radii, semi_minor, pi, pj, shift, normal, offset, touching, law, probe
):
    """f_n of every pair (0 where it does not touch) from the kernel's own geometry.

    With the law's probe variant ``probe`` (μ = 1: ``ContactLaw.normal_force_probe``) and a
    committed spring above any cap, the kernel's trial step returns the capped spring
    f_t = f_n per pair; ``touching``, ``normal``, ``offset`` are the history it starts from
    (not changed).  Pairs not touching in that history give 0.
    """
    m = len(pi)
    n = x.shape[0]
    spring = np.full(m, _SLIDE_SPRING)
    contact_forces_shaped(
        x, theta, theta_prev, radii, semi_minor, pi, pj, shift, spring, normal.copy(),
        offset.copy(), touching.copy(), law, probe, np.zeros((n, 2)), np.zeros(n),
        np.zeros((2, 2)), np.ones(m),
    )  # fmt: skip
    return np.where(touching, spring, 0.0)
