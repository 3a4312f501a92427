"""Homogenized tangent A = ∂P/∂F (2×2×2×2) of a relaxed RVE.

Two independent routes:

* :func:`condensed_tangent` — static condensation, the discrete analogue of
  Miehe's condensation for continua (Miehe, CMAME 192 (2003) 559–591): with the
  degrees of freedom w (fluctuations in the periodic cell, absolute centres of
  every copy on a boundary frame) and the scaled rotations ψ, equilibrium
  r(w, F) = 0 gives

      A = ∂P/∂F|_w + ∂P/∂w · K⁻¹ · ∂r/∂F|_w,     K = −∂r/∂w,

  every block assembled by central differences of the contact kernel (and, on a
  frame, of the penalty support forces) at the relaxed state with the committed
  springs (:class:`micro_worker.dem.linearize.Linearization`), and K⁻¹ regularized on
  its zero modes (rigid translation of the periodic cell, rattlers, rolling modes).
  Sticking contacts give the elastic tangent; contacts at the Coulomb limit may be
  put on the sliding branch (the non-symmetric slip tangent).
* :func:`micro_worker.dem.relax.fd_tangent` — central differences of four extra pairs of
  relaxations (F ± h e_a ⊗ e_b), for any boundary constraint: the oracle.

Index convention: A[i, J, k, L] = ∂P_iJ / ∂F_kL.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from micro_worker.dem.constraints import BC_CODES
from micro_worker.dem.frame import frame_constraint
from micro_worker.dem.linearize import Linearization
from micro_worker.dem.state import RVEState

if TYPE_CHECKING:  # the relaxation uses this module, not the other way round
    from micro_worker.dem.relax.params import RelaxParams

COMPONENTS = [(0, 0), (0, 1), (1, 0), (1, 1)]
"""The (k, L) order of the four components of F in flattened tangents."""


def linearization(
    state: RVEState, params: RelaxParams, frame=None, branch: str = "auto", slip_tol: float = 1e-6
) -> Linearization:
    """The :class:`Linearization` of a relaxed state under the constraint of ``params``.

    ``frame`` is required exactly when ``params.boundary.bc`` is "D", "P" or "S";
    the penalty data are those the relaxation kernel gets (:func:`frame_constraint`).
    """
    bc = BC_CODES[params.boundary.bc]
    if (frame is None) != (bc == 0):
        raise ValueError(
            f"boundary.bc = {params.boundary.bc!r} needs "
            + ("no frame" if frame is None else "a frame")
        )
    return Linearization(
        state,
        params.contact.code,
        params.contact.array(),
        params.skin * float(state.radii.min()),
        branch=branch,
        slip_tol=slip_tol,
        constraint=frame_constraint(frame, params, state),
    )


def condensed_tangent(
    state: RVEState,
    params: RelaxParams,
    frame=None,
    step: float | None = None,
    regularization: float = 1e-9,
    branch: str = "auto",
    slip_tol: float = 1e-6,
):
    """A = ∂P/∂F by static condensation of the linearized equilibrium.

    With the generalized residual r(w, F) (contact forces and couples/r, plus on a
    frame the penalty support forces of D, P or S) over the free degrees of freedom
    w and the stress P(w, F) as :func:`micro_worker.dem.relax.relax` reports it,

        A = ∂P/∂F|_w + ∂P/∂w · K⁺ · ∂r/∂F|_w,     K = −∂r/∂w,

    K⁺ the pseudo-inverse of K truncated at singular values below
    ``regularization`` · s_max (zero modes: the rigid translation of the periodic
    cell, rattlers, a rolling particle; equilibrium loads none of them).

    Parameters
    ----------
    state : RVEState
        A relaxed (converged) state: periodic, or a framed aggregate relaxed with ``frame``.
    params : RelaxParams
        Contact law and constraint (``params.boundary``), as used for the relaxation.
    frame : Frame, optional
        The boundary frame; required for bc in D, P, S.  Every copy is a degree of
        freedom (absolute centre and ψ); the constraints act through their penalties.
    step : float, optional
        Finite-difference step of w (default 1e-7 · min radius); F is perturbed by 1e-7.
    regularization : float
        Relative singular-value threshold of the zero modes.
    branch : {"auto", "sticking"}
        "sticking": μ = ∞ for all contacts (elastic tangent of the incremental law).
        "auto" (default): contacts at the Coulomb limit |f_t| >= μ f_n (1 − slip_tol)
        slide, f_t = sgn(f_t) μ f_n (the non-symmetric slip tangent), the others stick.
        Without contacts at the limit both are the same.
    slip_tol : float
        Relative tolerance of the Coulomb limit.

    Returns
    -------
    A : (2, 2, 2, 2) ndarray, A[i, J, k, L] = ∂P_iJ/∂F_kL
    info : dict
        dofs (free degrees of freedom), zero_modes (singular values of K below the
        threshold), rattlers (free particles without contacts), sliding (contacts
        on the sliding branch), branch.
    """
    if branch not in ("auto", "sticking"):
        raise ValueError(f"branch: {branch!r} is not one of ['auto', 'sticking']")
    lin = linearization(state, params, frame, branch, slip_tol)
    dofs = lin.dofs
    size = len(dofs)
    h = step if step is not None else 1e-7 * float(lin.radii.min())
    F0 = lin.F0
    zero = np.zeros(3 * lin.n)
    K = np.empty((size, size))
    dPdw = np.empty((4, size))
    e = np.zeros(3 * lin.n)
    for c, b in enumerate(dofs):
        e[b] = h
        plus = lin.evaluate(e, F0)
        e[b] = -h
        minus = lin.evaluate(e, F0)
        e[b] = 0.0
        K[:, c] = -(plus.r - minus.r)[dofs] / (2 * h)
        dPdw[:, c] = (plus.P - minus.P).ravel() / (2 * h)
    hF = 1e-7
    dfdF = np.empty((size, 4))
    dPdF = np.empty((4, 4))
    for c, (k, L) in enumerate(COMPONENTS):
        dF = np.zeros((2, 2))
        dF[k, L] = hF
        plus = lin.evaluate(zero, F0 + dF)
        minus = lin.evaluate(zero, F0 - dF)
        dfdF[:, c] = (plus.r - minus.r)[dofs] / (2 * hF)
        dPdF[:, c] = (plus.P - minus.P).ravel() / (2 * hF)
    # K is kept as it is: non-symmetric with sliding contacts (and, slightly, through the
    # initial-stress terms of the incremental law).  Truncated SVD instead of a diagonal
    # shift: the zero modes are dropped without perturbing the soft genuine modes, whose
    # stiffness can be far below the penalties' ε_f that dominate s_max on a frame.
    U, s, Vt = np.linalg.svd(K)
    keep = s > regularization * s[0]
    dw = Vt[keep].T @ ((U[:, keep].T @ dfdF) / s[keep, None])
    A4 = dPdF + dPdw @ dw
    A = np.empty((2, 2, 2, 2))
    for r, (i, J) in enumerate(COMPONENTS):
        for c, (k, L) in enumerate(COMPONENTS):
            A[i, J, k, L] = A4[r, c]
    return A, {
        "dofs": size,
        "zero_modes": int(np.sum(~keep)),
        "rattlers": lin.rattlers,
        "sliding": lin.n_sliding,
        "branch": branch,
    }
