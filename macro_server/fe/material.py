"""Constitutive interface of the macro solver, and a neo-Hookean reference material.

A material answers ONE batched call for all Gauss points of the mesh,

    evaluate(F (n_gp, 2, 2), committed_states) -> MaterialResponse(P, A, trial_states, status),

with P the first Piola–Kirchhoff stress and A[i, J, k, L] = ∂P_iJ/∂F_kL. The call
is batched because the production material is a DEM RVE per Gauss point, farmed
out to workers: one round trip per global iteration, never one per point.

States: a material with history returns trial states computed *from the committed
states it was given*; it never keeps them itself. The solver holds the committed
states and replaces them by the trial states only when a load step converges, so a
rejected (cut-back) step leaves them untouched. Stateless materials use ``None``.

A material that owns granular RVEs says so with ``holds_rve_states = True`` (the job runner
then checkpoints their states, writes RVE statistics and closes the material's workers);
other materials may leave the attribute out (False).

Status: one integer per Gauss point, 0 = ok. A material must not raise on a bad
point (inverted element, RVE not relaxed...): it sets a nonzero status (its own
codes) and may return NaN there; the solver rejects the step and cuts it back.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from micro_worker.limits import MAX_STRETCH, overstretched
from micro_worker.status import Status

# Plain ints (the status arrays are int64), their values from the one table of flags.
STATUS_OK = int(Status.OK)
"""Converged: the point's stress (and tangent) are valid."""
STATUS_NONPOSITIVE_JACOBIAN = int(Status.NONPOSITIVE_JACOBIAN)
"""det F <= 0 or F not finite: the point is inverted and was not evaluated."""
STATUS_STRETCH_LIMIT = int(Status.STRETCH_LIMIT)
"""A principal stretch beyond micro_worker.limits.MAX_STRETCH at a point of an RVE material:
not evaluated."""


@dataclass(frozen=True, eq=False)
class MaterialResponse:
    """Answer of :meth:`Material.evaluate` for all n_gp Gauss points.

    Attributes
    ----------
    P : ndarray, shape (n_gp, 2, 2)
        First Piola–Kirchhoff stress (NaN allowed where status != 0).
    A : ndarray, shape (n_gp, 2, 2, 2, 2), or None
        Tangent A[g, i, J, k, L] = ∂P_iJ/∂F_kL; None when it was not requested.
    trial_states : sequence of length n_gp, or None
        States after this evaluation, to be committed by the solver on convergence.
    status : ndarray of int, shape (n_gp,)
        0 = ok, anything else = this point failed.
    """

    P: np.ndarray
    A: np.ndarray | None
    trial_states: Sequence[Any] | None
    status: np.ndarray

    @property
    def ok(self) -> bool:
        return bool(np.all(self.status == STATUS_OK))

    def failure_summary(self) -> str:
        """``"material status nonzero at 3 of 64 Gauss points (codes [1])"``, or ``""``."""
        bad = np.flatnonzero(self.status != STATUS_OK)
        if bad.size == 0:
            return ""
        inverted = np.flatnonzero(self.status & STATUS_NONPOSITIVE_JACOBIAN)
        if inverted.size:
            return (
                f"inverted deformation (det F <= 0 or not finite) at {inverted.size} of "
                f"{self.status.size} Gauss points (first point {inverted[0]})"
            )
        stretched = np.flatnonzero(self.status & STATUS_STRETCH_LIMIT)
        if stretched.size:
            return (
                f"a principal stretch beyond [1/{MAX_STRETCH:g}, {MAX_STRETCH:g}] at "
                f"{stretched.size} of {self.status.size} Gauss points (first point {stretched[0]})"
            )
        return (
            f"material status nonzero at {bad.size} of {self.status.size} Gauss points "
            f"(codes {sorted(set(int(s) for s in self.status[bad]))}, first point {bad[0]})"
        )


def inverted_points(F: np.ndarray) -> np.ndarray:
    """Mask (n,) of the deformation gradients (n, 2, 2) that are not finite or have det F <= 0."""
    F = np.asarray(F, dtype=float)
    with np.errstate(invalid="ignore"):
        det = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
        return ~(np.isfinite(F).all(axis=(1, 2)) & (det > 0.0))


def unevaluable_status(F: np.ndarray, rve: bool = False) -> np.ndarray:
    """Per deformation gradient (n, 2, 2) the status of a point no material is called at:
    :data:`STATUS_NONPOSITIVE_JACOBIAN` (not finite, det F <= 0); for a material of RVEs
    (``rve``: its ``holds_rve_states``) also :data:`STATUS_STRETCH_LIMIT` (a principal stretch
    beyond :data:`micro_worker.limits.MAX_STRETCH`: no granular RVE is meaningful there, and
    a continuum law is left alone); else OK."""
    status = np.where(inverted_points(F), STATUS_NONPOSITIVE_JACOBIAN, STATUS_OK)
    if not rve:
        return status
    return np.where(overstretched(F), STATUS_STRETCH_LIMIT, status)


def inverted_response(status: np.ndarray, need_tangent: bool) -> MaterialResponse:
    """The answer for a call with points that cannot be evaluated (``status`` of
    :func:`unevaluable_status`), given without calling the material (an RVE cannot be
    deformed by det F <= 0, nor stretched a hundredfold): NaN everywhere, those points flagged."""
    n = status.shape[0]
    return MaterialResponse(
        np.full((n, 2, 2), np.nan),
        np.full((n, 2, 2, 2, 2), np.nan) if need_tangent else None,
        None,
        np.asarray(status),
    )


@runtime_checkable
class Material(Protocol):
    """What the macro solver needs from a constitutive model (see the module docstring)."""

    name: str

    def initial_states(self, n_points: int) -> Sequence[Any] | None:
        """Committed states of an undeformed body with ``n_points`` Gauss points."""
        ...

    def evaluate(
        self, F: np.ndarray, committed_states: Sequence[Any] | None, need_tangent: bool = True
    ) -> MaterialResponse:
        """P, A (unless ``need_tangent`` is False), trial states and status at all points.

        ``need_tangent=False`` lets explicit solvers skip the tangent, which for a DEM
        RVE costs more than the stress; a material may compute it anyway.
        """
        ...


def _inverse_and_det(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    J = F[:, 0, 0] * F[:, 1, 1] - F[:, 0, 1] * F[:, 1, 0]
    adjugate = np.empty_like(F)
    adjugate[:, 0, 0], adjugate[:, 1, 1] = F[:, 1, 1], F[:, 0, 0]
    adjugate[:, 0, 1], adjugate[:, 1, 0] = -F[:, 0, 1], -F[:, 1, 0]
    return adjugate / J[:, None, None], J


@dataclass(frozen=True)
class NeoHooke:
    """Compressible plane-strain neo-Hookean solid (per unit thickness).

    Strain energy, with C = FᵀF and J = det F (2×2),

        ψ = μ/2 (tr C − 2 − 2 ln J) + λ/2 (ln J)²,

    first Piola–Kirchhoff stress and tangent

        P = μ (F − F⁻ᵀ) + λ ln J F⁻ᵀ,
        A_iJkL = μ δ_ik δ_JL + (μ − λ ln J) F⁻¹_Li F⁻¹_Jk + λ F⁻¹_Ji F⁻¹_Lk.

    At small strain this is linear elasticity with Lamé constants μ, λ. Stateless.
    Points with det F <= 0 get status :data:`STATUS_NONPOSITIVE_JACOBIAN` and NaN
    stress and tangent (never an exception).
    """

    mu: float
    lam: float
    name: str = "neo-Hooke"
    holds_rve_states: ClassVar[bool] = False  # stateless (see macro_server.job.runner)

    def initial_states(self, n_points: int) -> None:
        return None

    def evaluate(
        self, F: np.ndarray, committed_states=None, need_tangent: bool = True
    ) -> MaterialResponse:
        F = np.asarray(F, dtype=float)
        _, J = _inverse_and_det(F)
        inverted = ~(J > 0.0)  # also catches NaN
        # evaluate the good points only; an identity stands in for the inverted ones
        F_safe = np.where(inverted[:, None, None], np.eye(2), F)
        F_inv, J = _inverse_and_det(F_safe)
        F_inv_T = np.swapaxes(F_inv, 1, 2)
        log_J = np.log(J)
        P = self.mu * (F_safe - F_inv_T) + self.lam * log_J[:, None, None] * F_inv_T
        A = None
        if need_tangent:
            eye = np.eye(2)
            A = (
                self.mu * np.einsum("ik,JL->iJkL", eye, eye)[None]
                + (self.mu - self.lam * log_J)[:, None, None, None, None]
                * np.einsum("gLi,gJk->giJkL", F_inv, F_inv)
                + self.lam * np.einsum("gJi,gLk->giJkL", F_inv, F_inv)
            )
            A[inverted] = np.nan
        P[inverted] = np.nan
        status = np.where(inverted, STATUS_NONPOSITIVE_JACOBIAN, STATUS_OK)
        return MaterialResponse(P, A, None, status)


@dataclass(frozen=True)
class SofteningElastic:
    """A softening elastic solid with an exact tangent: the oracle for solvers past a peak.

    With the small-strain measure ε = sym(F − 1) (no frame indifference: meant for
    problems without rotations, such as a bar in uniaxial strain), the elastic energy
    W = λ/2 (tr ε)² + μ ε:ε and its stress S = λ tr ε 1 + 2μ ε,

        ψ = w₀ ln(1 + W/w₀),      g = 1 / (1 + W/w₀),
        P = g S,
        A_iJkL = g (λ δ_iJ δ_kL + μ (δ_ik δ_JL + δ_iL δ_Jk)) − g² S_iJ S_kL / w₀.

    In uniaxial strain ε₁₁ = ε the stress M ε / (1 + M ε²/(2 w₀)) (M = λ + 2μ) peaks at
    ε_p = √(2 w₀/M) and then softens as 1/ε, with a slope no steeper than −M/8 (at
    ε = √3 ε_p), gentle enough that a bar of two elements, one weaker, has no snap-back
    under displacement control: the bar of such points under displacement control
    passes a limit point of its weakest part, where the tangent stiffness vanishes and
    turns negative (the classic failure case of plain Newton; Crisfield, Non-linear Finite
    Element Analysis of Solids and Structures, vol. 1, Wiley 1991, §9.3).

    ``w0`` is a scalar or one value per Gauss point (a weaker zone). States: the trial
    state of a point is its energy W at the evaluated F (it does not change the stress; it
    lets tests check which evaluation's trial states a solver returns).
    """

    mu: float
    lam: float
    w0: float | tuple[float, ...]
    name: str = "softening elastic"
    holds_rve_states: ClassVar[bool] = False

    def initial_states(self, n_points: int) -> list[float]:
        return [0.0] * n_points

    def evaluate(
        self, F: np.ndarray, committed_states=None, need_tangent: bool = True
    ) -> MaterialResponse:
        F = np.asarray(F, dtype=float)
        w0 = np.broadcast_to(np.asarray(self.w0, dtype=float), F.shape[:1])
        eye = np.eye(2)
        eps = 0.5 * (F + np.swapaxes(F, 1, 2)) - eye
        tr = eps[:, 0, 0] + eps[:, 1, 1]
        S = self.lam * tr[:, None, None] * eye + 2.0 * self.mu * eps
        W = 0.5 * self.lam * tr**2 + self.mu * np.einsum("gij,gij->g", eps, eps)
        g = 1.0 / (1.0 + W / w0)
        P = g[:, None, None] * S
        A = None
        if need_tangent:
            C = self.lam * np.einsum("iJ,kL->iJkL", eye, eye) + self.mu * (
                np.einsum("ik,JL->iJkL", eye, eye) + np.einsum("iL,Jk->iJkL", eye, eye)
            )
            A = g[:, None, None, None, None] * C[None] - (g**2 / w0)[
                :, None, None, None, None
            ] * np.einsum("giJ,gkL->giJkL", S, S)
        return MaterialResponse(P, A, [float(w) for w in W], np.zeros(F.shape[0], dtype=int))
