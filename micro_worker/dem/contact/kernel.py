"""Contact laws for 2D disks as stateless numba kernels (LAMMPS GRANULAR style).

A law is selected by an integer code and parametrized by a float array, so new
laws (rolling resistance, Hertz) slot in without changing the call sites and
without globals or dispatch through objects inside ``@njit`` code.

Geometry of a pair (i, j) with branch vector d = x_j − x_i (through the
periodic image), ρ = |d|, normal n = d/ρ from i to j, tangent t = ẑ × n,
overlap δ = r_i + r_j − ρ and lever arms l_i = r_i − δ/2, l_j = r_j − δ/2
(so l_i + l_j = ρ).

``LAW_LINEAR_COULOMB`` (params ``[k_n, k_t, μ]``), per unit thickness:

    f_n = k_n δ                       for δ > 0 (no tension)
    f_t ← f_t − k_t Δu_t,   |f_t| ≤ μ f_n (reset to the cap when exceeded)
    Δu_t = ρ Δα − l_i Δθ_i − l_j Δθ_j

Δα is the signed rotation of the normal since the spring was last updated, so
ρ Δα − (l_i + l_j) Δθ vanishes exactly for a rigid rotation: the law is
objective, and the scalar spring along t rotates with the contact.  The force
on j is f_n n + f_t t (its negative acts on i); the couples are
m_i = −l_i f_t and m_j = −l_j f_t.  Slip is kept once it has happened (the
spring is reset to the cap step by step, as LAMMPS and YADE do).

Reference: Cundall & Strack, Géotechnique 29 (1979) 47–65; Luding, Granular
Matter 10 (2008) 235–246 (objective tangential springs).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from micro_worker.dem.contact.geometry import CONTACT, NOT_CONVERGED, ellipse_contact_n
from micro_worker.dem.contact.laws import LAW_LINEAR_COULOMB


@njit(cache=True, nogil=True, error_model="numpy")
def _normal_rotation(nx0, ny0, nx, ny):
    """Signed angle from unit vector n0 to n (exact; series for small angles)."""
    c = nx0 * ny - ny0 * nx
    d = nx0 * nx + ny0 * ny
    if d > 0.0 and abs(c) < 1e-2:
        c2 = c * c
        return c * (1.0 + c2 * (1.0 / 6.0 + 0.075 * c2))  # asin series, error < 1e-15
    return math.atan2(c, d)


@njit(cache=True, nogil=True, error_model="numpy")
def contact_forces(
    x,
    theta,
    theta_prev,
    radii,
    pair_i,
    pair_j,
    shift,
    spring,
    normal_prev,
    touching,
    law,
    law_params,
    force,
    torque,
    stress,
    weight,
):
    """Disk contacts: :func:`contact_forces_shaped` with b = a (see there)."""
    offset = np.zeros(pair_i.shape[0])
    n_contacts, sum_force, max_overlap, _ = contact_forces_shaped(
        x,
        theta,
        theta_prev,
        radii,
        radii,
        pair_i,
        pair_j,
        shift,
        spring,
        normal_prev,
        offset,
        touching,
        law,
        law_params,
        force,
        torque,
        stress,
        weight,
    )
    return n_contacts, sum_force, max_overlap


@njit(cache=True, nogil=True, error_model="numpy")
def contact_forces_shaped(
    x,
    theta,
    theta_prev,
    radii,
    semi_minor,
    pair_i,
    pair_j,
    shift,
    spring,
    normal_prev,
    offset_prev,
    touching,
    law,
    law_params,
    force,
    torque,
    stress,
    weight,
):
    """Contact forces, couples and the Love–Weber stress sum over a pair list.

    Disks (b = a) use the closed form; a pair with an ellipse uses the common
    normal (:func:`micro_worker.dem.contact.geometry.ellipse_contact`, warm-started from the
    previous normal), contact point p and lever vectors r = p − x.  The
    tangential increment is then Δu_t = (d·n) Δα + Δ(d·t) + Δθ_j (r_j·n) − Δθ_i (r_i·n),
    which is exactly zero for a rigid rotation (d + r_j − r_i = 0) and reduces to
    the disk law ρΔα − l_iΔθ_i − l_jΔθ_j for disks (d·t = 0, r·n = ±l).
    ``offset_prev`` (m,) keeps d·t of each pair at its last update (in place).
    Returns additionally the number of pairs whose common normal did not converge.

    Parameters
    ----------
    x : (n, 2) float          current centres (unwrapped; images via ``shift``)
    theta, theta_prev : (n,)  rotations now and at the previous call
    radii : (n,) float
    pair_i, pair_j : (m,) int candidate pairs (i < j)
    shift : (m, 2) float      image vector added to x_j − x_i
    spring : (m,) float       tangential spring f_t (updated in place)
    normal_prev : (m, 2)      normal at the previous update (updated in place)
    touching : (m,) bool      pair was in contact at the previous update (in place)
    law : int, law_params : (k,) float
    weight : (m,) float       share of the contact carried by this pair (1 in a periodic
                              cell; 1/k for a contact realized by k pairs of frame copies)
    force : (n, 2), torque : (n,), stress : (2, 2)   outputs, overwritten;
        ``stress`` receives Σ_c f_c ⊗ l_c with f_c the force on i by j and
        l_c = x_j − x_i (divide by |v| for the Cauchy stress, tension positive).

    Returns
    -------
    n_contacts : int, sum_force : float (Σ_c |f_c|), max_overlap : float
        (max δ / min(r_i, r_j))
    """
    force[:, :] = 0.0
    torque[:] = 0.0
    stress[:, :] = 0.0
    kn = law_params[0]
    kt = law_params[1]
    mu = law_params[2]
    n_contacts = 0
    n_failed = 0
    sum_force = 0.0
    max_overlap = 0.0
    # orientations' cos/sin, computed once per call when the first ellipse pair comes up
    have_trig = False
    cos_t = np.empty(x.shape[0])
    sin_t = np.empty(x.shape[0])
    for k in range(pair_i.shape[0]):
        i = pair_i[k]
        j = pair_j[k]
        dx = x[j, 0] - x[i, 0] + shift[k, 0]
        dy = x[j, 1] - x[i, 1] + shift[k, 1]
        d2 = dx * dx + dy * dy
        rsum = radii[i] + radii[j]
        if d2 >= rsum * rsum or d2 == 0.0:  # bounding circles apart
            touching[k] = False
            spring[k] = 0.0
            continue
        # ---- geometry: overlap δ, normal n, lever vectors r_i, r_j (contact point − centre)
        if semi_minor[i] != radii[i] or semi_minor[j] != radii[j]:
            if not have_trig:
                for q in range(x.shape[0]):
                    cos_t[q] = math.cos(theta[q])
                    sin_t[q] = math.sin(theta[q])
                have_trig = True
            status, delta, nx, ny, px, py, _ = ellipse_contact_n(
                x[i, 0],
                x[i, 1],
                radii[i],
                semi_minor[i],
                cos_t[i],
                sin_t[i],
                x[i, 0] + dx,
                x[i, 1] + dy,
                radii[j],
                semi_minor[j],
                cos_t[j],
                sin_t[j],
                normal_prev[k, 0],
                normal_prev[k, 1],
                touching[k],
                1e-9,
                60,
            )
            if status != CONTACT or delta <= 0.0:
                if status == NOT_CONVERGED:
                    n_failed += 1
                touching[k] = False
                spring[k] = 0.0
                continue
            rix = px - x[i, 0]
            riy = py - x[i, 1]
            rjx = rix - dx
            rjy = riy - dy
            d_n = dx * nx + dy * ny
            d_t = -dx * ny + dy * nx
        else:
            d_n = math.sqrt(d2)
            delta = rsum - d_n
            if delta <= 0.0:  # d2 < rsum² can still round to ρ = rsum
                touching[k] = False
                spring[k] = 0.0
                continue
            nx = dx / d_n
            ny = dy / d_n
            li = radii[i] - 0.5 * delta
            lj = radii[j] - 0.5 * delta
            rix = li * nx
            riy = li * ny
            rjx = -lj * nx
            rjy = -lj * ny
            d_t = 0.0
        if not touching[k]:
            touching[k] = True
            spring[k] = 0.0
            normal_prev[k, 0] = nx
            normal_prev[k, 1] = ny
            offset_prev[k] = d_t
        # ---- contact law
        if law == LAW_LINEAR_COULOMB:
            dalpha = _normal_rotation(normal_prev[k, 0], normal_prev[k, 1], nx, ny)
            du_t = (
                d_n * dalpha
                + (d_t - offset_prev[k])
                + (theta[j] - theta_prev[j]) * (rjx * nx + rjy * ny)
                - (theta[i] - theta_prev[i]) * (rix * nx + riy * ny)
            )
            fn = kn * delta
            ft = spring[k] - kt * du_t
            cap = mu * fn
            if ft > cap:
                ft = cap
            elif ft < -cap:
                ft = -cap
        else:
            fn = 0.0
            ft = 0.0
        spring[k] = ft
        normal_prev[k, 0] = nx
        normal_prev[k, 1] = ny
        offset_prev[k] = d_t
        # ---- force on j (its negative acts on i), t = (−n_y, n_x), applied at the contact point
        wk = weight[k]
        fn *= wk
        ft *= wk
        fx = fn * nx - ft * ny
        fy = fn * ny + ft * nx
        force[j, 0] += fx
        force[j, 1] += fy
        force[i, 0] -= fx
        force[i, 1] -= fy
        torque[i] -= rix * fy - riy * fx
        torque[j] += rjx * fy - rjy * fx
        stress[0, 0] -= fx * dx
        stress[0, 1] -= fx * dy
        stress[1, 0] -= fy * dx
        stress[1, 1] -= fy * dy
        n_contacts += 1
        sum_force += math.sqrt(fn * fn + ft * ft)
        r_small = min(semi_minor[i], semi_minor[j])
        if delta > max_overlap * r_small:
            max_overlap = delta / r_small
    return n_contacts, sum_force, max_overlap, n_failed


@njit(cache=True, nogil=True, error_model="numpy")
def stiffness_rows(x, radii, pair_i, pair_j, shift, law, law_params):
    """Gershgorin row sums (n, 3) of the stiffness in q = (x, y, rθ); λ_max(K) <= their max.

    Every listed pair is counted as a sticking contact (the stiffest branch),
    so the bound also covers contacts that close during the relaxation; the
    initial-stress terms f_n/ρ are small against k_n and included.  The
    explicit step 2/√λ_G is then guaranteed stable.
    """
    n = x.shape[0]
    rows = np.zeros((n, 3))
    kn = law_params[0]
    kt = law_params[1]
    for k in range(pair_i.shape[0]):
        i = pair_i[k]
        j = pair_j[k]
        dx = x[j, 0] - x[i, 0] + shift[k, 0]
        dy = x[j, 1] - x[i, 1] + shift[k, 1]
        rho = math.sqrt(dx * dx + dy * dy)
        if rho == 0.0:
            continue
        nx = dx / rho
        ny = dy / rho
        delta = max(radii[i] + radii[j] - rho, 0.0)
        geo = kn * delta / rho
        # translational block D = k_n n nᵀ + k_t t tᵀ + geo·1 appears on i–i, j–j, i–j
        dxx = abs(kn * nx * nx + kt * ny * ny) + geo
        dyy = abs(kn * ny * ny + kt * nx * nx) + geo
        dxy = abs((kn - kt) * nx * ny)
        ai = (radii[i] - 0.5 * delta) / radii[i]
        aj = (radii[j] - 0.5 * delta) / radii[j]
        for p, a_own in ((i, ai), (j, aj)):
            rows[p, 0] += 2.0 * (dxx + dxy) + kt * abs(ny) * (ai + aj)
            rows[p, 1] += 2.0 * (dyy + dxy) + kt * abs(nx) * (ai + aj)
            # ψ row: k_t a_own (2 |t|_1 + a_i + a_j)
            rows[p, 2] += kt * a_own * (2.0 * (abs(nx) + abs(ny)) + ai + aj)
    return rows
