"""The stiffness preconditioner: FIRE and damped dynamics stepping with M = (K_net + K_pen)/c + δ I.

Explicit relaxation converges in about √(λ_max / λ_min⁺) steps of M⁻¹K. On a boundary frame
the stiffness of the aggregate has many soft modes (particles held by few contacts next to the
cut; 17 eigenvalues of M⁻¹K below 10⁻³ c against 4 in the periodic cell,
docs/probes/frame-newton-2026-12-21) and the penalty mass M = I + K_pen / c leaves them slow.
Taking for M the stiffness itself makes M⁻¹K ≈ I on every mode the contacts carry:

    M = (K_net + K_pen) / c + δ I,

K_net the stiffness of the contact network at the start of the relaxation — per touching
pair a normal and a tangential spring at the contact point, ∂f_n/∂δ and −∂f_t/∂Δu_t of the
law's sticking branch, without the geometric terms, so that K_net = Σ_c Bᵀ diag(k_n, k_t) B is
positive semi-definite —, K_pen the penalties' stiffness
(:func:`micro_worker.dem.constraints.penalty_stiffness`; S's uniform-traction coupling of every
frame copy kept as a rank-4 update, never a dense block), c the contact bound of the loop
(so that the stable step stays 2/√c) and δ ``RelaxParams.precon_shift`` the floor that keeps M
positive definite on rattlers and rigid modes. M is factored at the start of a relaxation
(:func:`micro_worker.dem.sparse.factor_matrix`), and under the per-increment spring map again
where the residual stops halving (the driver's refresh); contacts that open, close or slide in
between make it inexact, and FIRE's power test and step clipping then guard the steps.

This is the preconditioned FIRE of ASE (``ase.optimize.precon``; Packwood et al., J. Chem.
Phys. 144 (2016) 164109) with the contact stiffness for the preconditioner: a quasi-Newton
iteration whose globalization is FIRE's inertia.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from numba import njit

from micro_worker.dem.constraints import (
    BC_P,
    BC_PERIODIC,
    BC_S,
    penalty_entries,
    penalty_stiffness,
)
from micro_worker.dem.contact.geometry import CONTACT, orientations, pair_geometry
from micro_worker.dem.contact.kernel import stiffness_rows
from micro_worker.dem.contact.laws import BRANCH_STICK, law_tangent
from micro_worker.dem.contact.stiffness import ENTRIES_PER_PAIR
from micro_worker.dem.neighbors import transfer_history
from micro_worker.dem.relax.loop import build
from micro_worker.dem.sparse import SparseFactor, factor_matrix


@njit(cache=True, nogil=True, error_model="numpy")
def network_triplets(
    x, theta, radii, semi_minor, pi, pj, sh, weight, normal, touching, law, law_params, rows,
    cols, vals,
):  # fmt: skip
    """K_net = Σ_c w_c Bᵀ diag(k_n, k_t) B_c as COO triplets (36 per touching pair).

    B maps the pair's degrees of freedom (x, y, ψ = a θ of i and j; 3p + 0, 1, 2) to the
    normal and tangential relative displacement of the contact point p, g = (n, t) · Δ with
    Δ = (u_j + θ_j ẑ × r_j) − (u_i + θ_i ẑ × r_i) and r = p − x the lever vectors of
    :func:`~micro_worker.dem.contact.geometry.pair_geometry`: for disks the tangential row
    is that of the kernel's δΔu = t·δd − (l_i/a_i) δψ_i − (l_j/a_j) δψ_j. Sliding contacts
    keep k_t (softening them did not lower the iterations: docs/micro-model.md, "The stiffness
    preconditioner"). normal, touching (m,) : the committed normals on the pair list, which
    warm-start an ellipse pair's common normal. Returns the number of triplets written.
    """
    n = x.shape[0]
    cos_t = np.empty(n)
    sin_t = np.empty(n)
    orientations(theta, radii, semi_minor, cos_t, sin_t)
    count = 0
    b = np.zeros((2, 6))
    for k in range(pi.shape[0]):
        i = pi[k]
        j = pj[k]
        dx = x[j, 0] - x[i, 0] + sh[k, 0]
        dy = x[j, 1] - x[i, 1] + sh[k, 1]
        g = pair_geometry(
            x[i, 0], x[i, 1], radii[i], semi_minor[i], cos_t[i], sin_t[i], radii[j],
            semi_minor[j], cos_t[j], sin_t[j], dx, dy, normal[k, 0], normal[k, 1], touching[k],
        )  # fmt: skip
        if g.status != CONTACT:
            continue
        dfn, _, _, dft_du, _ = law_tangent(law, law_params, g.delta, 0.0, 0.0, 0.0, BRANCH_STICK)
        k_n = dfn * weight[k]
        k_t = -dft_du * weight[k]
        nx, ny = g.nx, g.ny
        tx, ty = -ny, nx
        # row 0: g_n, row 1: g_t; n·(ẑ × r) = r × n, t·(ẑ × r) = r·n
        b[0, 0], b[0, 1], b[0, 3], b[0, 4] = -nx, -ny, nx, ny
        b[1, 0], b[1, 1], b[1, 3], b[1, 4] = -tx, -ty, tx, ty
        b[0, 2] = -(g.rix * ny - g.riy * nx) / radii[i]
        b[0, 5] = (g.rjx * ny - g.rjy * nx) / radii[j]
        b[1, 2] = -(g.rix * nx + g.riy * ny) / radii[i]
        b[1, 5] = (g.rjx * nx + g.rjy * ny) / radii[j]
        for u in range(6):
            du = 3 * (i if u < 3 else j) + u % 3
            for v in range(6):
                dv = 3 * (i if v < 3 else j) + v % 3
                rows[count] = du
                cols[count] = dv
                vals[count] = k_n * b[0, u] * b[0, v] + k_t * b[1, u] * b[1, v]
                count += 1
    return count


def stiffness_preconditioner(
    x, theta, radii, semi_minor, h, skin, cons, history, law, law_params, volume, shift
) -> SparseFactor:
    """The factored M = (K_net + K_pen)/c + δ I at (x, theta) (see the module).

    h, skin, cons : the relaxation loop's search cell, skin and constraint (its pair list
    and its contact bound c are the loop's own at the start); history : the committed
    contact history (:class:`~micro_worker.dem.relax.loop.History`); volume : the reference
    volume |V| of S; shift : δ. Raises ``np.linalg.LinAlgError`` when the factorization fails.
    """
    n = x.shape[0]
    size = 3 * n
    x = np.ascontiguousarray(x, dtype=np.float64)
    theta = np.ascontiguousarray(theta, dtype=np.float64)
    pi, pj, sh, ok, weight = build(x, radii, h, skin, cons)
    if not ok:
        raise np.linalg.LinAlgError("stiffness_preconditioner: the cell is too small")
    c = max(float(stiffness_rows(x, radii, pi, pj, sh, law, law_params).max(initial=0.0)), 1e-300)
    # the sparse part of the penalties: S's periodic ties and pin are P's (constraints.py)
    sparse_cons = cons._replace(bc=BC_P) if cons.bc == BC_S else cons
    extra = 0 if cons.bc == BC_PERIODIC else penalty_entries(sparse_cons)
    rows = np.empty(ENTRIES_PER_PAIR * pi.shape[0] + extra, np.int64)
    cols = np.empty_like(rows)
    vals = np.zeros(rows.shape[0])
    m = pi.shape[0]
    spring, normal, offset, touching = np.zeros(m), np.zeros((m, 2)), np.zeros(m), np.zeros(m, bool)
    transfer_history(
        n, history.i, history.j, history.spring, history.normal, history.offset,
        np.ones(history.i.shape[0], np.bool_), pi, pj, spring, normal, offset, touching,
    )  # fmt: skip
    used = network_triplets(
        x, theta, radii, semi_minor, pi, pj, sh, weight, normal, touching, law, law_params,
        rows, cols, vals,
    )  # fmt: skip
    if cons.bc != BC_PERIODIC:
        used += penalty_stiffness(
            sparse_cons, radii, volume, rows[used:], cols[used:], vals[used:], np.zeros((size, 4))
        )
    stiffness = sp.csc_matrix((vals[:used], (rows[:used], cols[:used])), shape=(size, size))
    m0 = stiffness / c + shift * sp.identity(size, format="csc")
    low_u = None
    if cons.bc == BC_S:
        # K_S = ε_f Σ_L a_L a_Lᵀ per component, a_L = (A_qL)_q: U's column 2 comp + L
        low_u = np.zeros((size, 4))
        scale = math.sqrt(cons.eps_f / c)
        for m, q in enumerate(cons.frame_idx):
            for comp in range(2):
                for L in range(2):
                    low_u[3 * q + comp, 2 * comp + L] += scale * cons.area_normal[m, L]
    return factor_matrix(m0, low_u)
