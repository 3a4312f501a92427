"""The consistent stiffness of the contact forces, assembled per pair (sparse).

For every touching pair (i, j) of a relaxed state, with the committed springs, this module
gives the derivatives of what :func:`micro_worker.dem.contact.kernel.pair_forces` computes —
the generalized forces r = (f_x, f_y, m/r) of i and j and the pair's share of the stress sum
S = Σ_c f_c ⊗ l_c — with respect to the pair's degrees of freedom q = (x, y, ψ = r θ) of i
and j, and (in the periodic cell) to the deformation gradient F through the branch vector.

Per pair, with d = x_j − x_i (through the image), t = ẑ × n and the force on j
f = f_n n + f_t t (its negative on i), couples m_i = −r_i × f, m_j = r_j × f:

    δf = δf_n n + δf_t t + f_n δn + f_t δt,
    δf_n = ∂f_n/∂δ δδ + ∂f_n/∂Δu δΔu,   δf_t = ∂f_t/∂δ δδ + ∂f_t/∂Δu δΔu,
    δm_i = −(δr_i × f + r_i × δf),        δm_j = δr_j × f + r_j × δf,

the law's derivatives from :func:`micro_worker.dem.contact.laws.law_tangent` (sticking or
sliding branch) and the geometric ones (δδ, δn, δr, δΔu) in closed form for disks,

    δδ = −n·δd,  δn = t (t·δd)/ρ,  r_i = l_i n,  r_j = −l_j n,  l = a − δ/2,
    δΔu = t·δd − (l_i/a_i) δψ_i − (l_j/a_j) δψ_j,

and by central differences of the kernel's own geometry and tangential increment for a pair
with an ellipse (the common normal has no convenient closed-form derivative).  The geometry
depends on x_i and x_j only through d, so ∂/∂x_j = ∂/∂d = −∂/∂x_i, and in the periodic cell
d = F F₀⁻¹ d₀ gives ∂d/∂F_kL = e_k X_L with X = F⁻¹ d.

References: Kruyt & Rothenburg, J. Appl. Mech. 65 (1998) 348 (the stiffness of a contact
network with the geometric terms); Wriggers, Computational Contact Mechanics (2006), §5.2
(the slip branch).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from micro_worker.dem.contact.geometry import CONTACT, pair_geometry
from micro_worker.dem.contact.kernel import tangential_increment
from micro_worker.dem.contact.laws import law_force, law_tangent

ENTRIES_PER_PAIR = 36
"""Stiffness entries a pair contributes (6 × 6: x, y, ψ of i and j)."""

_FD_STEP = 1e-6
"""Central-difference step of an ellipse pair's geometry, relative to its smaller semi-axis:
the common normal converges quadratically far below it, truncation is O(step²)."""


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _geometry(xi, yi, ai, bi, thi, aj, bj, thj, dx, dy, n0x, n0y, ellipse):
    """The pair geometry at the rotations θ_i, θ_j (cos/sin evaluated only for ellipses)."""
    ci = 1.0
    si = 0.0
    cj = 1.0
    sj = 0.0
    if ellipse:
        ci = math.cos(thi)
        si = math.sin(thi)
        cj = math.cos(thj)
        sj = math.sin(thj)
    return pair_geometry(xi, yi, ai, bi, ci, si, aj, bj, cj, sj, dx, dy, n0x, n0y, True)


@njit(cache=True, nogil=True, error_model="numpy")
def pair_stiffness(
    x,
    theta,
    radii,
    semi_minor,
    pair_i,
    pair_j,
    shift,
    spring,
    normal,
    weight,
    law,
    law_params,
    slip_tol,
    branch,
    F_inv,
    rows,
    cols,
    vals,
    dr_dF,
    dS_dq,
    dS_dF,
    S,
    sliding,
    touching,
):
    """Stiffness K = −∂r/∂q of every pair as COO triplets, and the F- and stress derivatives.

    Parameters
    ----------
    x (n, 2), theta (n,), radii, semi_minor (n,) : the relaxed state (b = a: a disk).
    pair_i, pair_j (m,), shift (m, 2) : the touching pairs and their image vectors.
    spring (m,), normal (m, 2) : the committed tangential springs and normals.
    weight (m,) : the share of the contact each pair carries (1 in the periodic cell).
    law, law_params : the contact law (:mod:`micro_worker.dem.contact.laws`).
    slip_tol : the relative tolerance of the Coulomb limit; branch (m,) int: per pair the
        branch of :func:`law_tangent` (``BRANCH_AUTO``, ``BRANCH_STICK``, ``BRANCH_SLIDE``).
    F_inv (2, 2) : F⁻¹ of the state, for X = F⁻¹ d (∂d/∂F_kL = e_k X_L).

    Outputs (overwritten): rows, cols, vals (36 m,) the triplets of K (dof 3p + (0, 1, 2) for
    x, y, ψ of particle p); dr_dF (3n, 4) ∂r/∂F_kL through the branch vectors (column
    2k + L); dS_dq (4, 3n) and dS_dF (4, 4) the derivatives of S = Σ_c f_c ⊗ l_c (row 2a + b
    of S_ab); S (2, 2) the sum itself; sliding (m,) the pairs on the slip branch; touching (m,)
    the pairs the kernel's geometry finds in contact (the others contribute zeros).

    Returns the number of ellipse pairs whose geometry failed under the perturbation.
    """
    dr_dF[:, :] = 0.0
    dS_dq[:, :] = 0.0
    dS_dF[:, :] = 0.0
    S[:, :] = 0.0
    vals[:] = 0.0
    failed = 0
    Dd = np.zeros(4)
    Dn = np.zeros((2, 4))
    Dri = np.zeros((2, 4))
    Drj = np.zeros((2, 4))
    Du = np.zeros(4)
    Dr = np.zeros((6, 4))
    DS = np.zeros((4, 4))
    geo_p = np.zeros(8)
    geo_m = np.zeros(8)
    for k in range(pair_i.shape[0]):
        i = pair_i[k]
        j = pair_j[k]
        dofs = (3 * i, 3 * i + 1, 3 * i + 2, 3 * j, 3 * j + 1, 3 * j + 2)
        for a in range(6):
            for b in range(6):
                rows[ENTRIES_PER_PAIR * k + 6 * a + b] = dofs[a]
                cols[ENTRIES_PER_PAIR * k + 6 * a + b] = dofs[b]
        sliding[k] = False
        dx = x[j, 0] - x[i, 0] + shift[k, 0]
        dy = x[j, 1] - x[i, 1] + shift[k, 1]
        ai = radii[i]
        bi = semi_minor[i]
        aj = radii[j]
        bj = semi_minor[j]
        ellipse = bi != ai or bj != aj
        g = _geometry(
            x[i, 0], x[i, 1], ai, bi, theta[i], aj, bj, theta[j], dx, dy,
            normal[k, 0], normal[k, 1], ellipse,
        )  # fmt: skip
        touching[k] = g.status == CONTACT
        if not touching[k]:
            continue
        delta, nx, ny = g.delta, g.nx, g.ny
        tx = -ny
        ty = nx
        rix, riy, rjx, rjy = g.rix, g.riy, g.rjx, g.rjy
        if not ellipse:
            rho = g.d_n
            li = ai - 0.5 * delta
            lj = aj - 0.5 * delta
            # ∂/∂(d_x, d_y, ψ_i, ψ_j)
            for c in range(4):
                td = (tx if c == 0 else ty if c == 1 else 0.0) / rho
                nd = nx if c == 0 else ny if c == 1 else 0.0
                Dd[c] = -nd
                Dn[0, c] = tx * td
                Dn[1, c] = ty * td
                Dri[0, c] = 0.5 * nd * nx + li * Dn[0, c]
                Dri[1, c] = 0.5 * nd * ny + li * Dn[1, c]
                Drj[0, c] = -0.5 * nd * nx - lj * Dn[0, c]
                Drj[1, c] = -0.5 * nd * ny - lj * Dn[1, c]
                Du[c] = td * rho
            Du[2] = -li / ai
            Du[3] = -lj / aj
        else:
            h = _FD_STEP * min(bi, bj)
            ok = True
            for c in range(4):
                for side in range(2):
                    s = h if side == 0 else -h
                    ex = s if c == 0 else 0.0
                    ey = s if c == 1 else 0.0
                    dthi = s / ai if c == 2 else 0.0
                    dthj = s / aj if c == 3 else 0.0
                    gp = _geometry(
                        x[i, 0], x[i, 1], ai, bi, theta[i] + dthi, aj, bj, theta[j] + dthj,
                        dx + ex, dy + ey, nx, ny, True,
                    )  # fmt: skip
                    if gp.status != CONTACT:
                        ok = False
                        break
                    du = tangential_increment(
                        nx, ny, gp.nx, gp.ny, gp.d_n, gp.d_t, g.d_t, dthi, dthj,
                        gp.rix, gp.riy, gp.rjx, gp.rjy,
                    )  # fmt: skip
                    out = geo_p if side == 0 else geo_m
                    out[0] = gp.delta
                    out[1] = gp.nx
                    out[2] = gp.ny
                    out[3] = gp.rix
                    out[4] = gp.riy
                    out[5] = gp.rjx
                    out[6] = gp.rjy
                    out[7] = du
                if not ok:
                    break
                inv = 0.5 / h
                Dd[c] = (geo_p[0] - geo_m[0]) * inv
                Dn[0, c] = (geo_p[1] - geo_m[1]) * inv
                Dn[1, c] = (geo_p[2] - geo_m[2]) * inv
                Dri[0, c] = (geo_p[3] - geo_m[3]) * inv
                Dri[1, c] = (geo_p[4] - geo_m[4]) * inv
                Drj[0, c] = (geo_p[5] - geo_m[5]) * inv
                Drj[1, c] = (geo_p[6] - geo_m[6]) * inv
                Du[c] = (geo_p[7] - geo_m[7]) * inv
            if not ok:
                failed += 1
                touching[k] = False
                continue
        fn, ft = law_force(law, law_params, delta, 0.0, spring[k])
        kd_n, ku_n, kd_t, ku_t, slides = law_tangent(
            law, law_params, delta, 0.0, spring[k], slip_tol, branch[k]
        )
        sliding[k] = slides
        w = weight[k]
        fx = fn * nx + ft * tx
        fy = fn * ny + ft * ty
        for c in range(4):
            dfn = kd_n * Dd[c] + ku_n * Du[c]
            dft = kd_t * Dd[c] + ku_t * Du[c]
            # δt = (−δn_y, δn_x)
            dfx = dfn * nx + dft * tx + fn * Dn[0, c] - ft * Dn[1, c]
            dfy = dfn * ny + dft * ty + fn * Dn[1, c] + ft * Dn[0, c]
            dmi = -(Dri[0, c] * fy - Dri[1, c] * fx + rix * dfy - riy * dfx)
            dmj = Drj[0, c] * fy - Drj[1, c] * fx + rjx * dfy - rjy * dfx
            Dr[0, c] = -w * dfx
            Dr[1, c] = -w * dfy
            Dr[2, c] = w * dmi / ai
            Dr[3, c] = w * dfx
            Dr[4, c] = w * dfy
            Dr[5, c] = w * dmj / aj
            # S_ab −= f_a d_b:  δS_ab = −(δf_a d_b + f_a δd_b)
            DS[0, c] = -w * (dfx * dx + (fx if c == 0 else 0.0))
            DS[1, c] = -w * (dfx * dy + (fx if c == 1 else 0.0))
            DS[2, c] = -w * (dfy * dx + (fy if c == 0 else 0.0))
            DS[3, c] = -w * (dfy * dy + (fy if c == 1 else 0.0))
        S[0, 0] -= w * fx * dx
        S[0, 1] -= w * fx * dy
        S[1, 0] -= w * fy * dx
        S[1, 1] -= w * fy * dy
        # v = (d_x, d_y, ψ_i, ψ_j) → q = (x_i, y_i, ψ_i, x_j, y_j, ψ_j)
        base = ENTRIES_PER_PAIR * k
        for a in range(6):
            row = base + 6 * a
            vals[row + 0] = Dr[a, 0]  # −(−∂/∂d): K = −∂r/∂q and ∂/∂x_i = −∂/∂d
            vals[row + 1] = Dr[a, 1]
            vals[row + 2] = -Dr[a, 2]
            vals[row + 3] = -Dr[a, 0]
            vals[row + 4] = -Dr[a, 1]
            vals[row + 5] = -Dr[a, 3]
        X0 = F_inv[0, 0] * dx + F_inv[0, 1] * dy
        X1 = F_inv[1, 0] * dx + F_inv[1, 1] * dy
        for a in range(6):
            p = dofs[a]
            for kk in range(2):
                dr_dF[p, 2 * kk] += Dr[a, kk] * X0
                dr_dF[p, 2 * kk + 1] += Dr[a, kk] * X1
        for r in range(4):
            dS_dq[r, 3 * i] -= DS[r, 0]
            dS_dq[r, 3 * i + 1] -= DS[r, 1]
            dS_dq[r, 3 * i + 2] += DS[r, 2]
            dS_dq[r, 3 * j] += DS[r, 0]
            dS_dq[r, 3 * j + 1] += DS[r, 1]
            dS_dq[r, 3 * j + 2] += DS[r, 3]
            for kk in range(2):
                dS_dF[r, 2 * kk] += DS[r, kk] * X0
                dS_dF[r, 2 * kk + 1] += DS[r, kk] * X1
    return failed
