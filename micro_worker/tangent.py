"""Homogenized tangent A = ∂P/∂F (2×2×2×2) of a relaxed RVE.

Two independent routes:

* :func:`condensed_tangent` — static condensation, the discrete analogue of
  Miehe's condensation for continua (Miehe, CMAME 192 (2003) 559–591): with the
  centres written x = (F F₀⁻¹) x₀ + w and the scaled rotations ψ, equilibrium
  f(w, F) = 0 gives

      A = ∂P/∂F|_w + ∂P/∂w · K⁻¹ · ∂f/∂F|_w,     K = −∂f/∂w,

  every block assembled from the contact kernel at the relaxed state with the
  committed springs (the sticking branch, i.e. the elastic tangent of the
  incremental law) and K regularized on its zero modes (rigid translation,
  rattlers).  Periodic cell only for now.
* :func:`fd_tangent` — central differences of four extra pairs of relaxations
  (F ± h e_a ⊗ e_b), for any boundary constraint: the oracle.

Index convention: A[i, J, k, L] = ∂P_iJ / ∂F_kL.
"""
from __future__ import annotations

import numpy as np

from .linearize import Linearization
from .relax import RelaxParams, relax
from .state import RVEState

_COMPONENTS = [(0, 0), (0, 1), (1, 0), (1, 1)]


def fd_tangent(state: RVEState, params: RelaxParams, frame=None, step: float = 1e-6):
    """A by central differences of relaxations from ``state`` at F ± step e_k ⊗ e_L."""
    A = np.empty((2, 2, 2, 2))
    for k, L in _COMPONENTS:
        dF = np.zeros((2, 2))
        dF[k, L] = step
        plus = relax(state, state.F + dF, params, frame=frame)
        minus = relax(state, state.F - dF, params, frame=frame)
        if not (plus.converged and minus.converged):
            raise RuntimeError(f"fd_tangent: relaxation at F ± h e_{k}{L} failed "
                               f"({plus.flags or minus.flags})")
        A[:, :, k, L] = (plus.P - minus.P) / (2 * step)
    return A


def condensed_tangent(state: RVEState, params: RelaxParams, step: float | None = None,
                      regularization: float = 1e-9):
    """A by static condensation of the contact stiffness (periodic cell, sticking contacts).

    Returns (A, info) with info = {"dofs", "zero_modes"} (eigenvalues of K below
    ``regularization`` · max, regularized by adding that amount to the diagonal).
    """
    lin = Linearization(state, params.contact.code, params.contact.array(),
                        params.skin * float(state.radii.min()))
    n = lin.n
    size = 3 * n
    h = step if step is not None else 1e-7 * float(lin.radii.min())
    F0 = lin.F0
    zero = np.zeros(size)
    K = np.empty((size, size))
    dPdw = np.empty((4, size))
    e = np.zeros(size)
    for b in range(size):
        e[b] = h
        fp, Pp = lin.evaluate(e, F0)
        e[b] = -h
        fm, Pm = lin.evaluate(e, F0)
        e[b] = 0.0
        K[:, b] = -(fp - fm) / (2 * h)
        dPdw[:, b] = (Pp - Pm).ravel() / (2 * h)
    hF = 1e-7
    dfdF = np.empty((size, 4))
    dPdF = np.empty((4, 4))
    for c, (k, L) in enumerate(_COMPONENTS):
        dF = np.zeros((2, 2))
        dF[k, L] = hF
        fp, Pp = lin.evaluate(zero, F0 + dF)
        fm, Pm = lin.evaluate(zero, F0 - dF)
        dfdF[:, c] = (fp - fm) / (2 * hF)
        dPdF[:, c] = (Pp - Pm).ravel() / (2 * hF)
    K = 0.5 * (K + K.T) + 0.5 * (K - K.T)  # keep the (slightly) non-symmetric tangent
    scale = float(np.abs(np.diag(K)).max())
    diag = np.abs(np.diag(K))
    zero_modes = int(np.sum(diag < regularization * scale))
    Kr = K + regularization * scale * np.eye(size)
    dw = np.linalg.solve(Kr, dfdF)
    A4 = dPdF + dPdw @ dw
    A = np.empty((2, 2, 2, 2))
    for r, (i, J) in enumerate(_COMPONENTS):
        for c, (k, L) in enumerate(_COMPONENTS):
            A[i, J, k, L] = A4[r, c]
    return A, {"dofs": size, "zero_modes": zero_modes}
