"""Homogenized tangent A = ∂P/∂F (2×2×2×2) of a relaxed RVE.

Three routes:

* :func:`condense` (``condensed_tangent(..., method="sparse")``, the default) — static
  condensation with the stiffness assembled per contact from each law's consistent
  stiffness (:mod:`micro_worker.dem.contact.stiffness`) and the penalties' exact stiffness
  (:func:`micro_worker.dem.constraints.penalty_stiffness`), particles that cannot carry load
  removed, one sparse LU factorization and four back-substitutions; it also gives the
  fluctuation increment per unit ∂F (the linearized response the relaxation can start from).
* ``condensed_tangent(..., method="dense")`` — static condensation, the discrete analogue of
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
  (a dense SVD: ~0.8 s at 256 disks; the independent check of the sparse route).
* :func:`micro_worker.dem.relax.fd_tangent` — central differences of four extra pairs of
  relaxations (F ± h e_a ⊗ e_b), for any boundary constraint: the oracle.

Index convention: A[i, J, k, L] = ∂P_iJ / ∂F_kL.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from micro_worker.dem.constraints import (
    BC_CODES,
    BC_PERIODIC,
    pair_weights,
    penalized_copies,
    penalty_entries,
    penalty_stiffness,
    support_forces,
)
from micro_worker.dem.contact.laws import BRANCH_AUTO, BRANCH_STICK
from micro_worker.dem.contact.stiffness import ENTRIES_PER_PAIR, pair_stiffness
from micro_worker.dem.frame import frame_constraint
from micro_worker.dem.linearize import Linearization
from micro_worker.dem.neighbors import minimum_images
from micro_worker.dem.state import RVEState

if TYPE_CHECKING:  # the relaxation uses this module, not the other way round
    from micro_worker.dem.relax.params import RelaxParams

COMPONENTS = [(0, 0), (0, 1), (1, 0), (1, 1)]
"""The (k, L) order of the four components of F in flattened tangents."""


TANGENT_METHODS = ("sparse", "dense")
"""The condensation routes of :func:`condensed_tangent`."""

RESIDUAL_TOL = 1e-6
"""The largest relative residual |K Δw − b| / |b| of the condensed solve taken as a solution;
beyond it (a singular system the removal of unloaded particles did not cure) the sparse
route hands over to the dense one, whose truncated SVD drops the zero modes."""

_SHIFT = 1e-12
"""Relative diagonal shift ε |K_ii| of the sparse solve: it makes an exactly singular mode
(the rotation of a particle whose contacts all slide, which no force depends on) solvable
without perturbing genuine soft modes, whose stiffness is many orders above it."""


class Condensation(NamedTuple):
    """The linearized equilibrium of a relaxed RVE, condensed onto F (:func:`condense`).

    A : (2, 2, 2, 2) the tangent A[i, J, k, L] = ∂P_iJ/∂F_kL.
    P : (2, 2) the stress of the linearization at the state (= the relaxation's P).
    dq_dF : (n, 3, 4) the increment of (w_x, w_y, ψ) of every particle per unit increment of
        F_kL (column 2k + L, :data:`COMPONENTS`): Δw = dq_dF · ΔF, w the fluctuations in the
        periodic cell, the absolute centres on a frame; zero on removed particles.
    dofs : free degrees of freedom of the solve; removed : particles taken out (no contact, or
        one contact and no penalty: they follow the aggregate without loading it);
    rattlers : particles without a contact; sliding : contacts on the slip branch;
    residual : |K Δw − b|_∞ / |b|_∞ of the solve; failed : ellipse pairs whose geometry failed
        under the difference step (then the dense route gives A);
    method : "sparse", or "dense" when the sparse route handed over (a failed solve or failed
        pairs).
    """

    A: np.ndarray
    P: np.ndarray
    dq_dF: np.ndarray
    dofs: int
    removed: int
    rattlers: int
    sliding: int
    residual: float
    failed: int
    method: str


def _periodic_shift(state: RVEState, pi, pj):
    """Image vectors of the pairs: the minimum image through the current cell."""
    cell = state.cell
    return np.ascontiguousarray(minimum_images(state.positions, cell, pi, pj) @ cell.T)


_STICK_ROUNDS = 4
"""Assemblies at most: the first, and rounds that make a contact stick (below)."""


def _stick_one_per_free_rotation(n, pi, pj, alive, sliding, spring, branches) -> bool:
    """Make the least loaded contact of every particle whose contacts all slide stick.

    If every contact of a particle slides, nothing resists its rotation and its torque
    balance becomes one more condition on its neighbours' motion: the linearized system is
    singular and, in general, inconsistent — one of its contacts must stick.  The contact
    with the smallest |f_t| (the farthest below its limit, for a common f_n) is taken.
    Returns whether a branch changed (then the stiffness is assembled and solved again).
    """
    sticks = alive & ~sliding
    stuck = np.bincount(pi[sticks], minlength=n) + np.bincount(pj[sticks], minlength=n)
    loaded = np.bincount(pi[alive], minlength=n) + np.bincount(pj[alive], minlength=n)
    free = np.flatnonzero((stuck == 0) & (loaded > 0))
    changed = False
    for p in free:
        own = np.flatnonzero(alive & ((pi == p) | (pj == p)))
        k = own[np.argmin(np.abs(spring[own]))]
        if branches[k] != BRANCH_STICK:
            branches[k] = BRANCH_STICK
            changed = True
    return changed


def _held_particles(n, pi, pj, anchored):
    """Particles that carry load, and the pairs between them: the 2-core of the contact
    graph, the copies a penalty holds (``anchored``) kept.

    A particle with one contact and no penalty is a mechanism: it follows its contact point
    without loading it (its rolling mode is singular), so it and its contact add nothing to
    the condensed stiffness; removing it may leave a neighbour with one contact, hence the
    repetition.  Returns (held (n,) bool, alive (m,) bool).
    """
    held = np.ones(n, bool)
    while True:
        alive = held[pi] & held[pj]
        count = np.bincount(pi[alive], minlength=n) + np.bincount(pj[alive], minlength=n)
        now = ((count >= 2) | anchored) & held
        if np.array_equal(now, held):
            return held, alive
        held = now


def condense(
    state: RVEState,
    params: RelaxParams,
    frame=None,
    branch: str = "auto",
    slip_tol: float = 1e-6,
) -> Condensation:
    """A = ∂P/∂F of a relaxed state by sparse static condensation (module docstring).

    With the generalized forces r(w, F) = (f_x, f_y, m/r) over the degrees of freedom
    w = (x, y, ψ = r θ) and the stress P(w, F) as :func:`micro_worker.dem.relax.relax`
    reports it (Love–Weber in the periodic cell, σ = sym Σ_q s_q ⊗ x_q / |v| of the penalty
    support forces s on a frame; P = J σ F⁻ᵀ), equilibrium r = 0 gives

        A = ∂P/∂F|_w + ∂P/∂w · Δw,     K Δw = ∂r/∂F|_w,     K = −∂r/∂w,

    K assembled per contact (:func:`micro_worker.dem.contact.stiffness.pair_stiffness`: the
    law's consistent stiffness on the sticking or sliding branch and the geometric terms)
    plus the penalties' (:func:`micro_worker.dem.constraints.penalty_stiffness`); particles
    that carry no load (no contact; one contact and no penalty) are removed and, in the
    periodic cell, one particle's translation is held (the rigid mode, which the loads do
    not excite); then one sparse LU factorization of K (shifted by 1e-12 |K_ii|) and four
    back-substitutions.  A solve whose residual exceeds :data:`RESIDUAL_TOL` is repeated with
    one contact sticking at every particle whose contacts all slide (its rotation is free
    and its torque balance overdetermines its neighbours), and then, if it still fails,
    handed over to the dense route (``method`` says which gave the result).

    Parameters
    ----------
    state : RVEState
        A relaxed state: periodic, or a framed aggregate relaxed with ``frame``.
    params : RelaxParams
        Contact law and constraint, as used for the relaxation.
    frame : Frame, optional
        Required exactly for bc in D, P, S.
    branch : {"auto", "sticking"}
        "auto": contacts whose |f_t| is at the Coulomb limit within ``slip_tol`` slide
        (the slip tangent), the others stick; "sticking": all stick (μ = ∞).
    slip_tol : float
        Relative tolerance of the Coulomb limit.

    Returns
    -------
    Condensation

    References
    ----------
    Miehe, CMAME 192 (2003) 559–591 (condensation of the fluctuation field); Miehe &
    Dettmar, CMAME 193 (2004) 225–256 (the D, P, S constraints of particle aggregates).
    """
    if branch not in ("auto", "sticking"):
        raise ValueError(f"branch: {branch!r} is not one of ['auto', 'sticking']")
    bc = BC_CODES[params.boundary.bc]
    if (frame is None) != (bc == BC_PERIODIC):
        raise ValueError(
            f"boundary.bc = {params.boundary.bc!r} needs "
            + ("no frame" if frame is None else "a frame")
        )
    constraint = frame_constraint(frame, params, state)
    n = state.n_particles
    pi = np.ascontiguousarray(state.contact_pairs[:, 0])
    pj = np.ascontiguousarray(state.contact_pairs[:, 1])
    m = len(pi)
    periodic = bc == BC_PERIODIC
    weight = np.ones(m)
    if periodic:
        shift = _periodic_shift(state, pi, pj)
    else:
        shift = np.zeros((m, 2))
        c = constraint
        pair_weights(pi, pj, c.copy_of, c.offset, c.copy_start, c.copy_members, weight)
    # particles that carry load; a pair with a removed particle contributes nothing (the
    # particle follows it), so its weight is set to zero rather than only its rows removed
    anchored = np.zeros(n, bool)
    if not periodic:
        anchored[penalized_copies(constraint)] = True
    contacts = np.bincount(pi, minlength=n) + np.bincount(pj, minlength=n)
    rattlers = int(np.sum(contacts == 0))
    held, alive = _held_particles(n, pi, pj, anchored)
    weight = np.where(alive, weight, 0.0)
    free = np.repeat(held, 3)
    if periodic and held.any():  # hold the rigid translation at the best-connected particle
        pin = int(np.flatnonzero(held)[np.argmax(contacts[held])])
        free[3 * pin : 3 * pin + 2] = False
    nfree = int(free.sum())
    index = np.full(3 * n, -1, np.int64)
    index[free] = np.arange(nfree)
    branches = np.full(m, BRANCH_STICK if branch == "sticking" else BRANCH_AUTO, np.int64)
    spring = np.asarray(state.contact_spring)
    for _ in range(_STICK_ROUNDS):
        lin = _assemble(state, params, constraint, pi, pj, shift, weight, branches, slip_tol)
        if not nfree:
            dw, residual = np.zeros((0, 4)), 0.0
            break
        keep = (index[lin.rows] >= 0) & (index[lin.cols] >= 0)
        K = sp.csc_matrix(
            (lin.vals[keep], (index[lin.rows[keep]], index[lin.cols[keep]])),
            shape=(nfree, nfree),
        )
        dw, residual = _solve(K, lin.dr_dF[free])
        if dw is not None or not _stick_one_per_free_rotation(
            n, pi, pj, alive & lin.touching, lin.sliding, spring, branches
        ):
            break
    counts = (nfree, int(n - held.sum()), rattlers, int(lin.sliding.sum()))
    if dw is None or lin.failed:  # singular, or pairs whose differenced geometry failed
        A, _ = _dense_tangent(state, params, frame, branch=branch, slip_tol=slip_tol)
        return Condensation(A, lin.P, np.zeros((n, 3, 4)), *counts, residual, lin.failed, "dense")
    dq = np.zeros((3 * n, 4))
    dq[free] = dw
    A4 = lin.dP_dF + lin.dP_dq @ dq
    A = np.empty((2, 2, 2, 2))
    for r, (i, J) in enumerate(COMPONENTS):
        for c, (k, L) in enumerate(COMPONENTS):
            A[i, J, k, L] = A4[r, c]
    return Condensation(
        A, lin.P, dq.reshape(n, 3, 4), *counts, residual, lin.failed, "sparse"
    )  # fmt: skip


class _Linear(NamedTuple):
    """The assembled linearization: K as COO triplets, ∂r/∂F, P and its derivatives."""

    rows: np.ndarray
    cols: np.ndarray
    vals: np.ndarray
    dr_dF: np.ndarray
    P: np.ndarray
    dP_dq: np.ndarray
    dP_dF: np.ndarray
    sliding: np.ndarray
    touching: np.ndarray
    failed: int


def _assemble(state, params, constraint, pi, pj, shift, weight, branches, slip_tol) -> _Linear:
    """The contacts' and the penalties' stiffness, ∂r/∂F and the stress derivatives.

    Periodic cell: P = sym(S) F⁻ᵀ / |V| with S = Σ_c f_c ⊗ l_c; frame: S = Σ_q s_q ⊗ x_q of
    the support forces s, linear in (x, F): ∂S_ab/∂x_pc = −Σ_q K_pen[(q,a),(p,c)] x_qb
    + s_pa δ_bc.  δF⁻ᵀ = −F⁻ᵀ δFᵀ F⁻ᵀ.
    """
    n = state.n_particles
    m = len(pi)
    size = 3 * n
    x = np.ascontiguousarray(state.positions)
    theta = np.asarray(state.rotations)
    radii = np.asarray(state.radii)
    F = np.asarray(state.F)
    F_inv = np.linalg.inv(F)
    V = state.reference_volume
    periodic = constraint.bc == BC_PERIODIC
    extra = 0 if periodic else penalty_entries(constraint)
    rows = np.empty(ENTRIES_PER_PAIR * m + extra, np.int64)
    cols = np.empty_like(rows)
    vals = np.zeros(len(rows))
    dr_dF = np.zeros((size, 4))
    dS_dq = np.zeros((4, size))
    dS_dF = np.zeros((4, 4))
    S = np.zeros((2, 2))
    sliding = np.zeros(m, bool)
    touching = np.zeros(m, bool)
    failed = pair_stiffness(
        x, theta, radii, np.asarray(state.semi_minor), pi, pj, shift,
        np.asarray(state.contact_spring), np.ascontiguousarray(state.contact_normal), weight,
        params.contact.code, params.contact.array(), slip_tol, branches, F_inv,
        rows, cols, vals, dr_dF, dS_dq, dS_dF, S, sliding, touching,
    )  # fmt: skip
    used = ENTRIES_PER_PAIR * m
    if not periodic:
        # on a frame F enters only through the penalty targets, and the stress is the
        # support forces'
        dr_dF = np.zeros((size, 4))
        used += penalty_stiffness(
            constraint, radii, V, rows[used:], cols[used:], vals[used:], dr_dF
        )
        pen = slice(ENTRIES_PER_PAIR * m, used)
        support = np.zeros((n, 2))
        support_forces(constraint, x, theta, F, V, np.zeros((n, 2)), np.zeros(n), support)
        S = support.T @ x
        K_pen = sp.csr_matrix((vals[pen], (rows[pen], cols[pen])), shape=(size, size))
        for a in range(2):
            for b in range(2):
                v = np.zeros(size)
                v[3 * np.arange(n) + a] = x[:, b]
                dS_dq[2 * a + b] = -(K_pen.T @ v)
                dS_dq[2 * a + b, 3 * np.arange(n) + b] += support[:, a]
                dS_dF[2 * a + b] = v @ dr_dF
    FinvT = F_inv.T

    def sym(D):  # rows 2a + b of S_ab → rows of sym(S)
        D = D.reshape(2, 2, -1)
        return 0.5 * (D + D.transpose(1, 0, 2))

    S_sym = 0.5 * (S + S.T)
    dP_dq = np.einsum("abr,bc->acr", sym(dS_dq), FinvT).reshape(4, size) / V
    dP_dF = np.einsum("abr,bc->acr", sym(dS_dF), FinvT).reshape(4, 4) / V
    for col, (k, L) in enumerate(COMPONENTS):
        E = np.zeros((2, 2))
        E[L, k] = 1.0
        dP_dF[:, col] -= (S_sym @ FinvT @ E @ FinvT).ravel() / V
    return _Linear(
        rows[:used], cols[:used], vals[:used], dr_dF, S_sym @ FinvT / V, dP_dq, dP_dF,
        sliding, touching, int(failed),
    )  # fmt: skip


# SuperLU orderings, fastest first: the contact stiffness is structurally symmetric (and
# symmetric when every contact sticks), so a minimum-degree order of A + Aᵀ without pivoting
# halves the fill of the default (measured at 256 disks: 40k against 81k entries, 1.5 ms
# against 2.8 ms); partial pivoting is the fallback for a pivot that this order breaks on.
_ORDERINGS = (
    dict(permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True)),
    dict(permc_spec="COLAMD"),
)


def _solve(K: sp.csc_matrix, b: np.ndarray):
    """Δw = K⁻¹ b by sparse LU (shifted by :data:`_SHIFT` |K_ii|), and its relative residual.

    Returns (None, residual) when no ordering gives a residual within :data:`RESIDUAL_TOL`.
    """
    diag = np.abs(K.diagonal())
    shifted = (K + sp.diags(_SHIFT * diag)).tocsc()
    scale = max(float(np.abs(b).max()), 1e-300)
    residual = np.inf
    for options in _ORDERINGS:
        try:
            dw = spla.splu(shifted, **options).solve(b)
        except RuntimeError:  # an exactly singular pivot
            continue
        residual = float(np.abs(K @ dw - b).max()) / scale
        if np.isfinite(residual) and residual <= RESIDUAL_TOL:
            return dw, residual
    return None, residual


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
    method: str = "sparse",
):
    """A = ∂P/∂F by static condensation: ``method`` "sparse" (:func:`condense`) or "dense".

    Returns (A, info); info: dofs, rattlers, sliding, branch, method, and for "sparse"
    removed, residual, failed (:class:`Condensation`), for "dense" zero_modes.
    ``step`` and ``regularization`` are the dense route's (:func:`_dense_tangent`).
    """
    if method not in TANGENT_METHODS:
        raise ValueError(f"method: {method!r} is not one of {list(TANGENT_METHODS)}")
    if method == "dense":
        A, info = _dense_tangent(state, params, frame, step, regularization, branch, slip_tol)
        return A, {**info, "method": "dense"}
    c = condense(state, params, frame, branch=branch, slip_tol=slip_tol)
    return c.A, {
        "dofs": c.dofs,
        "removed": c.removed,
        "rattlers": c.rattlers,
        "sliding": c.sliding,
        "residual": c.residual,
        "failed": c.failed,
        "branch": branch,
        "method": c.method,
    }


def _dense_tangent(
    state: RVEState,
    params: RelaxParams,
    frame=None,
    step: float | None = None,
    regularization: float = 1e-9,
    branch: str = "auto",
    slip_tol: float = 1e-6,
):
    """A = ∂P/∂F by static condensation of the linearized equilibrium, dense.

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
