"""Contact forces of 2D disks and ellipses as stateless numba kernels (LAMMPS GRANULAR style).

Per pair, :func:`pair_forces` runs geometry → history → law → accumulation:
:func:`micro_worker.dem.contact.geometry.pair_geometry` (overlap, normal, lever vectors),
the tangential increment Δu_t against the pair's history (spring, normal, d·t),
:func:`law_force` (f_n, f_t) and the sums of forces, couples and Σ f ⊗ l.

A law is selected by an integer code and parametrized by a float array (the record's
``array()`` in :mod:`micro_worker.dem.contact.laws`, which also says how to add one), so new
laws (rolling resistance, Hertz) slot in without changing the call sites and without
globals or dispatch through objects inside ``@njit`` code: their ``if law == CODE``
branches live in ``law_force`` and ``law_stiffness`` of the laws' module only.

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
from collections import namedtuple
from typing import NamedTuple

import numpy as np
from numba import njit

from micro_worker.dem.contact.geometry import (
    CONTACT,
    NOT_CONVERGED,
    orientations,
    pair_geometry,
)
from micro_worker.dem.contact.laws import law_force, law_stiffness

Bodies = namedtuple("Bodies", ["x", "theta", "theta_prev", "radii", "semi_minor"])
"""x (n, 2) centres (unwrapped; images via the pairs' shift), θ now and at the previous
call (n,), semi-axes a = radii and b = semi_minor (n,) (b = a: a disk)."""

Pairs = namedtuple("Pairs", ["i", "j", "shift", "weight"])
"""Candidate pairs i < j (m,), image vectors (m, 2) added to x_j − x_i, and the share
(m,) of the contact a pair carries (1 in a periodic cell; 1/k for a contact realized by
k pairs of frame copies)."""

History = namedtuple("History", ["spring", "normal", "offset", "touching"])
"""Per pair, updated in place: tangential spring f_t (m,), normal (m, 2) and d·t (m,) at
the last update, and whether it was touching then (m,) bool."""

Sums = namedtuple("Sums", ["force", "torque", "stress"])
"""Outputs, overwritten: force (n, 2), torque (n,), Σ_c f_c ⊗ l_c (2, 2)."""


class ContactTotals(NamedTuple):
    """Totals of one pass over a pair list: touching pairs, Σ_c |f_c|, the largest
    δ / min(r_i, r_j), and the ellipse pairs whose common normal did not converge."""

    n_contacts: int
    sum_force: float
    max_overlap: float
    n_failed: int


# the per-pair helpers are inlined by numba (inline="always"): as calls they cost the kernel
# ~15 % (bench/bench_kernel.py, 2026-12-16)
@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def normal_rotation(nx0, ny0, nx, ny):
    """Signed angle from unit vector n0 to n (exact; series for small angles)."""
    c = nx0 * ny - ny0 * nx
    d = nx0 * nx + ny0 * ny
    if d > 0.0 and abs(c) < 1e-2:
        c2 = c * c
        return c * (1.0 + c2 * (1.0 / 6.0 + 0.075 * c2))  # asin series, error < 1e-15
    return math.atan2(c, d)


# ---------------------------------------------------------------- kinematics and history
@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def tangential_increment(n0x, n0y, nx, ny, d_n, d_t, d_t0, dth_i, dth_j, rix, riy, rjx, rjy):
    """Δu_t = (d·n) Δα + Δ(d·t) + Δθ_j (r_j·n) − Δθ_i (r_i·n) since the last update."""
    dalpha = normal_rotation(n0x, n0y, nx, ny)
    return (
        d_n * dalpha + (d_t - d_t0) + dth_j * (rjx * nx + rjy * ny) - dth_i * (rix * nx + riy * ny)
    )


# ---------------------------------------------------------------- the pair loop
@njit(cache=True, nogil=True, error_model="numpy")
def pair_forces(bodies, pairs, history, law, law_params, out):
    """:func:`contact_forces_shaped` on named tuples (:data:`Bodies`, :data:`Pairs`,
    :data:`History`, :data:`Sums`); same returns."""
    x, theta, theta_prev, radii, semi_minor = bodies
    pair_i, pair_j, shift, weight = pairs
    spring, normal_prev, offset_prev, touching = history
    force, torque, stress = out
    force[:, :] = 0.0
    torque[:] = 0.0
    stress[:, :] = 0.0
    n_contacts = 0
    n_failed = 0
    sum_force = 0.0
    max_overlap = 0.0
    cos_t = np.empty(x.shape[0])
    sin_t = np.empty(x.shape[0])
    orientations(theta, radii, semi_minor, cos_t, sin_t)
    for k in range(pair_i.shape[0]):
        i = pair_i[k]
        j = pair_j[k]
        dx = x[j, 0] - x[i, 0] + shift[k, 0]
        dy = x[j, 1] - x[i, 1] + shift[k, 1]
        # ---- geometry: overlap δ, normal n, lever vectors r_i, r_j (contact point − centre)
        g = pair_geometry(
            x[i, 0],
            x[i, 1],
            radii[i],
            semi_minor[i],
            cos_t[i],
            sin_t[i],
            radii[j],
            semi_minor[j],
            cos_t[j],
            sin_t[j],
            dx,
            dy,
            normal_prev[k, 0],
            normal_prev[k, 1],
            touching[k],
        )
        if g.status != CONTACT:
            if g.status == NOT_CONVERGED:
                n_failed += 1
            touching[k] = False
            spring[k] = 0.0
            continue
        delta, nx, ny, d_n, d_t = g.delta, g.nx, g.ny, g.d_n, g.d_t
        rix, riy, rjx, rjy = g.rix, g.riy, g.rjx, g.rjy
        # ---- history: a new contact starts unloaded with its current frame
        if not touching[k]:
            touching[k] = True
            spring[k] = 0.0
            normal_prev[k, 0] = nx
            normal_prev[k, 1] = ny
            offset_prev[k] = d_t
        du_t = tangential_increment(
            normal_prev[k, 0],
            normal_prev[k, 1],
            nx,
            ny,
            d_n,
            d_t,
            offset_prev[k],
            theta[i] - theta_prev[i],
            theta[j] - theta_prev[j],
            rix,
            riy,
            rjx,
            rjy,
        )
        # ---- contact law
        fn, ft = law_force(law, law_params, delta, du_t, spring[k])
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
    return ContactTotals(n_contacts, sum_force, max_overlap, n_failed)


# ---------------------------------------------------------------- the entry points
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
    """Disk contacts: :func:`contact_forces_shaped` with b = a (see there); a
    :class:`ContactTotals`."""
    offset = np.zeros(pair_i.shape[0])
    return pair_forces(
        Bodies(x, theta, theta_prev, radii, radii),
        Pairs(pair_i, pair_j, shift, weight),
        History(spring, normal_prev, offset, touching),
        law,
        law_params,
        Sums(force, torque, stress),
    )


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
    The same as :func:`pair_forces` with the arguments grouped in named tuples.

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
        (max δ / min(r_i, r_j)), n_failed : int
    """
    return pair_forces(
        Bodies(x, theta, theta_prev, radii, semi_minor),
        Pairs(pair_i, pair_j, shift, weight),
        History(spring, normal_prev, offset_prev, touching),
        law,
        law_params,
        Sums(force, torque, stress),
    )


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
    kn, kt = law_stiffness(law, law_params)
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
