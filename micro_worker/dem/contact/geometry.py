"""Contact geometry of a pair: disks in closed form, ellipses by the common normal.

:func:`pair_geometry` is the one geometry the kernels call (overlap, normal, lever
vectors, d·n, d·t and a status); the rest of this module is the common normal of two
ellipses (or an ellipse and a disk):

An ellipse with centre c, semi-axes a >= b and orientation φ has the shape
matrix Q = R(φ) diag(a², b²) R(φ)ᵀ, the support function h(n) = √(nᵀQn) (the
distance from c to its tangent line of outward normal n), the support point
c + Qn/h(n) and the radius of curvature ρ(n) = a²b²/h(n)³ there.  Along a unit
direction n(α) = (cos α, sin α) two ellipses overlap by

    g(α) = h₁(n) + h₂(n) − d·n,     d = c₂ − c₁,

and they are separated as soon as some g(α) < 0 (a separating axis).  The
penetration depth is δ = min_α g(α) and the minimizer is the common normal:
g'(α) = (p̃₁ + p̃₂ − d)·t = 0 (t = ∂n/∂α, p̃ = Qn/h the support offsets), with
g''(α) = ρ₁ + ρ₂ − g.  The contact point is the midpoint of the two support
points c₁ + p̃₁(n) and c₂ − p̃₂(n), which lie on one line along n, δ apart.

The minimization is a safeguarded Newton iteration on α (the plain Newton on
g' = 0 fails or lands on a wrong stationary point for slender ellipses): a
Newton step only where g'' > 0, clipped to |Δα| <= 0.5, else a fixed 0.5 step
downhill, halved while g increases; warm-started from the previous normal.
For a = b it reproduces the disk law exactly (δ = r₁ + r₂ − |d|, n = d/|d|).

References: the common-normal formulation, e.g. Lin & Ng, Géotechnique 45 (1995);
support functions: Schneider, Convex Bodies (2014), §1.7.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

CONTACT = 0
SEPARATED = 1
NOT_CONVERGED = 2


@njit(cache=True, nogil=True, error_model="numpy")
def _support(a, b, c, s, nx, ny):
    """h(n) and the support offset p̃ = Q n / h, for the ellipse (a, b) at cos φ = c, sin φ = s."""
    # n in the ellipse's body frame
    u = c * nx + s * ny
    v = -s * nx + c * ny
    au = a * a * u
    bv = b * b * v
    h = math.sqrt(u * au + v * bv)
    # Q n = R diag(a², b²) Rᵀ n
    return h, (c * au - s * bv) / h, (s * au + c * bv) / h


@njit(cache=True, nogil=True, error_model="numpy")
def _gap(a1, b1, c1, s1, a2, b2, c2, s2, dx, dy, nx, ny):
    """g, g', g'' and the support offsets along the unit direction n."""
    h1, p1x, p1y = _support(a1, b1, c1, s1, nx, ny)
    h2, p2x, p2y = _support(a2, b2, c2, s2, nx, ny)
    g = h1 + h2 - (dx * nx + dy * ny)
    g1 = (p1x + p2x - dx) * (-ny) + (p1y + p2y - dy) * nx
    rho = a1 * a1 * b1 * b1 / (h1 * h1 * h1) + a2 * a2 * b2 * b2 / (h2 * h2 * h2)
    return g, g1, rho - g, p1x, p1y, p2x, p2y


@njit(cache=True, nogil=True, error_model="numpy")
def _turn(nx, ny, step):
    """Rotate the unit vector n by the angle ``step`` (series for small steps)."""
    if abs(step) < 1e-3:
        s2 = step * step
        c = 1.0 - 0.5 * s2 + s2 * s2 / 24.0
        s = step * (1.0 - s2 / 6.0 + s2 * s2 / 120.0)
    else:
        c = math.cos(step)
        s = math.sin(step)
    return c * nx - s * ny, s * nx + c * ny


@njit(cache=True, nogil=True, error_model="numpy")
def ellipse_contact_n(
    c1x, c1y, a1, b1, cos1, sin1, c2x, c2y, a2, b2, cos2, sin2, n0x, n0y, warm, tol, max_iter
):
    """:func:`ellipse_contact` with precomputed cos/sin of the orientations and the
    previous normal as a vector (the form the contact kernel calls)."""
    dx = c2x - c1x
    dy = c2y - c1y
    dist2 = dx * dx + dy * dy
    reach = a1 + a2
    if dist2 >= reach * reach:  # bounding circles apart
        return SEPARATED, 0.0, n0x, n0y, 0.0, 0.0, 0
    if warm:
        nx = n0x
        ny = n0y
    elif dist2 > 0.0:
        dist = math.sqrt(dist2)
        nx = dx / dist
        ny = dy / dist
    else:
        nx = 1.0
        ny = 0.0
    g, g1, g2, p1x, p1y, p2x, p2y = _gap(a1, b1, cos1, sin1, a2, b2, cos2, sin2, dx, dy, nx, ny)
    status = NOT_CONVERGED
    it = 0
    while it < max_iter:
        it += 1
        if g < 0.0:
            status = SEPARATED
            break
        if g2 > 0.0:
            step = -g1 / g2
            if step > 0.5:
                step = 0.5
            elif step < -0.5:
                step = -0.5
        else:
            step = -0.5 if g1 > 0.0 else 0.5
        # halve the step while g does not decrease (g' = 0 exactly: converged)
        accepted = False
        for _ in range(60):
            mx, my = _turn(nx, ny, step)
            gn, g1n, g2n, q1x, q1y, q2x, q2y = _gap(
                a1, b1, cos1, sin1, a2, b2, cos2, sin2, dx, dy, mx, my
            )
            if gn <= g:
                accepted = True
                break
            step *= 0.5
            if abs(step) < 1e-16:
                break
        if not accepted:
            status = CONTACT  # no descent left: n is the minimizer to round-off
            break
        nx = mx
        ny = my
        g, g1, g2, p1x, p1y, p2x, p2y = gn, g1n, g2n, q1x, q1y, q2x, q2y
        if abs(step) < tol:
            status = CONTACT if g >= 0.0 else SEPARATED
            break
    if status != CONTACT:
        return status, g, nx, ny, 0.0, 0.0, it
    # renormalize (the turns accumulate round-off) and take the support points' midpoint
    norm = math.sqrt(nx * nx + ny * ny)
    nx /= norm
    ny /= norm
    px = 0.5 * (c1x + p1x + c2x - p2x)
    py = 0.5 * (c1y + p1y + c2y - p2y)
    return CONTACT, g, nx, ny, px, py, it


class EllipseContact(NamedTuple):
    """Result of :func:`ellipse_contact`."""

    status: int
    delta: float
    nx: float
    ny: float
    px: float
    py: float
    alpha: float
    iterations: int


@njit(cache=True, nogil=True, error_model="numpy")
def ellipse_contact(
    c1x, c1y, a1, b1, phi1, c2x, c2y, a2, b2, phi2, alpha0, warm, tol=1e-12, max_iter=60
):
    """Overlap of ellipse 1 and ellipse 2 along their common normal.

    Parameters
    ----------
    c1x, c1y, a1, b1, phi1, c2x, c2y, a2, b2, phi2 : centres, semi-axes, orientations
    alpha0 : float   angle of the previous normal (used when ``warm``)
    warm : bool      warm start from alpha0; else start on the centre line
    tol : float      step tolerance on α (rad)

    Returns
    -------
    An :class:`EllipseContact`:
    status : int     CONTACT, SEPARATED or NOT_CONVERGED
    delta : float    penetration depth (> 0 for CONTACT)
    nx, ny : float   unit normal from 1 to 2
    px, py : float   contact point (midpoint of the two support points)
    alpha : float    angle of the normal (for the next warm start)
    iterations : int
    """
    status, g, nx, ny, px, py, it = ellipse_contact_n(
        c1x,
        c1y,
        a1,
        b1,
        math.cos(phi1),
        math.sin(phi1),
        c2x,
        c2y,
        a2,
        b2,
        math.cos(phi2),
        math.sin(phi2),
        math.cos(alpha0),
        math.sin(alpha0),
        warm,
        tol,
        max_iter,
    )
    return EllipseContact(np.int64(status), g, nx, ny, px, py, math.atan2(ny, nx), it)


# ---------------------------------------------------------------- the pair geometry of the kernels
@njit(cache=True, nogil=True, error_model="numpy")
def orientations(theta, radii, semi_minor, cos_t, sin_t):
    """cos θ, sin θ of every particle into ``cos_t``, ``sin_t`` if any is an ellipse (b < a).

    Returns whether it did (a disk-only system needs no orientations).
    """
    n = theta.shape[0]
    for q in range(n):
        if semi_minor[q] != radii[q]:
            for p in range(n):
                cos_t[p] = math.cos(theta[p])
                sin_t[p] = math.sin(theta[p])
            return True
    return False


class PairGeometry(NamedTuple):
    """Contact geometry of a pair (see :func:`pair_geometry`)."""

    status: int
    delta: float
    nx: float
    ny: float
    rix: float
    riy: float
    rjx: float
    rjy: float
    d_n: float
    d_t: float


# inlined by numba: called once per pair, a call costs the kernel ~15 % (bench/bench_kernel.py)
@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def pair_geometry(xi, yi, ai, bi, ci, si, aj, bj, cj, sj, dx, dy, n0x, n0y, warm):
    """Overlap, normal and lever vectors of the pair (i, j), disks or ellipses.

    Parameters
    ----------
    xi, yi : centre of i;  ai, bi, aj, bj : semi-axes a >= b (b = a: a disk)
    ci, si, cj, sj : cos/sin of the orientations (:func:`orientations`; read for ellipses)
    dx, dy : branch vector d = x_j − x_i through the pair's periodic image
    n0x, n0y, warm : previous normal, and whether to warm-start from it (ellipses)

    Returns
    -------
    status : CONTACT, SEPARATED (also: bounding circles apart, d = 0, δ <= 0) or
        NOT_CONVERGED (the common normal of an ellipse pair);
    delta : overlap δ > 0;  nx, ny : unit normal from i to j;
    rix, riy, rjx, rjy : lever vectors r = p − x of the contact point p (x_j through
        the image);  d_n, d_t : d·n and d·t, t = (−n_y, n_x).
    Disks (both b = a) have the closed form ρ = |d|, δ = a_i + a_j − ρ, n = d/ρ,
    r_i = l_i n, r_j = −l_j n with l = a − δ/2, d·n = ρ, d·t = 0; a pair with an
    ellipse uses the common normal (:func:`ellipse_contact_n`, tolerance 1e-9 rad,
    60 iterations) and the midpoint of the support points.
    """
    d2 = dx * dx + dy * dy
    rsum = ai + aj
    if d2 >= rsum * rsum or d2 == 0.0:  # bounding circles apart
        return PairGeometry(np.int64(SEPARATED), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    if bi != ai or bj != aj:
        status, delta, nx, ny, px, py, _ = ellipse_contact_n(
            xi, yi, ai, bi, ci, si, xi + dx, yi + dy, aj, bj, cj, sj, n0x, n0y, warm, 1e-9, 60
        )
        if status != CONTACT or delta <= 0.0:
            if status == CONTACT:
                status = SEPARATED
            return PairGeometry(np.int64(status), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        rix = px - xi
        riy = py - yi
        rjx = rix - dx
        rjy = riy - dy
        d_n = dx * nx + dy * ny
        d_t = -dx * ny + dy * nx
        return PairGeometry(np.int64(CONTACT), delta, nx, ny, rix, riy, rjx, rjy, d_n, d_t)
    d_n = math.sqrt(d2)
    delta = rsum - d_n
    if delta <= 0.0:  # d2 < rsum² can still round to ρ = rsum
        return PairGeometry(np.int64(SEPARATED), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    nx = dx / d_n
    ny = dy / d_n
    li = ai - 0.5 * delta
    lj = aj - 0.5 * delta
    return PairGeometry(
        np.int64(CONTACT), delta, nx, ny, li * nx, li * ny, -lj * nx, -lj * ny, d_n, 0.0
    )
