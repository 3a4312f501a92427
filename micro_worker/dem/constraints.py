"""The boundary constraints of an RVE: their codes, their kernel data and their penalty forces.

This module is the one home of the constraint codes (``BC_NAMES``, ``BC_CODES``). The
kernels receive a constraint as one :class:`Constraint` named tuple (numba compiles named
tuples like structs) and the relaxation's preconditioning mass as one :class:`Mass`.
The constraints themselves (Miehe & Dettmar, IJNME 2010):

* D: x_q = F X_q and θ_q = Θ_q on the frame copies q;
* P: [[x]] = F [[X]] and [[θ]] = 0 between the copies of a frame particle (ties);
* S: Σ_q x_q ⊗ A_q = |V| F (uniform traction), each imposed by a penalty ε_f (ε_c for
  rotations). :mod:`micro_worker.dem.frame` builds the frame.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from micro_worker.dem.sparse import SparseFactor, factor_norm2, factor_solve

BC_PERIODIC = 0
BC_D = 1
BC_P = 2
BC_S = 3

BC_NAMES = ["periodic", "D", "P", "S"]
"""Boundary constraints by name, in the order of their codes (``BC_NAMES[code]``)."""
BC_CODES = {name: code for code, name in enumerate(BC_NAMES)}
"""Name → kernel code."""


class Constraint(NamedTuple):
    """A boundary constraint as the kernels read it (empty frame arrays: periodic cell).

    bc : constraint code (``BC_CODES``); frame_idx (M,) the frame copies, frame_X (M, 2)
    and frame_theta (M,) their reference centres and rotations, area_normal (M, 2) their
    area normals A_q; ties (K, 2) pairs of copies of one particle, tie_jump (K, 2) their
    [[X]]; pin, pin_X the copy held against rigid translation (P, S) and its reference;
    eps_f, eps_c the penalties; preload_force (n, 2), preload_couple (n,) the S preload;
    copy_of (n,) the particle of each copy, offset (n, 2) its lattice offset, and
    copy_start, copy_members the CSR table of the copies of each particle.
    """

    bc: int
    frame_idx: np.ndarray
    frame_X: np.ndarray
    frame_theta: np.ndarray
    area_normal: np.ndarray
    ties: np.ndarray
    tie_jump: np.ndarray
    pin: int
    pin_X: np.ndarray
    eps_f: float
    eps_c: float
    preload_force: np.ndarray
    preload_couple: np.ndarray
    copy_of: np.ndarray
    offset: np.ndarray
    copy_start: np.ndarray
    copy_members: np.ndarray


_PERIODIC: dict[int, Constraint] = {}


def periodic_constraint(n: int) -> Constraint:
    """The periodic cell's :class:`Constraint` for n particles: no frame, every particle
    its own copy (built once per n and shared; the kernels never write to it)."""
    if n not in _PERIODIC:
        ints = np.zeros(0, np.int64)
        arrays = [
            ints,
            np.zeros((0, 2)),
            np.zeros(0),
            np.zeros((0, 2)),
            np.zeros((0, 2), np.int64),
            np.zeros((0, 2)),
            np.zeros(2),
            np.zeros((n, 2)),
            np.zeros(n),
            np.arange(n, dtype=np.int64),
            np.zeros((n, 2), np.int64),
            np.arange(n + 1, dtype=np.int64),
            np.arange(n, dtype=np.int64),
        ]
        (idx, fx, ft, an, ties, jump, pin_x, pf, pc, copy_of, off, start, members) = arrays
        _PERIODIC[n] = Constraint(
            BC_PERIODIC, idx, fx, ft, an, ties, jump, 0, pin_x, 0.0, 0.0, pf, pc, copy_of, off,
            start, members,
        )  # fmt: skip
    return _PERIODIC[n]


class Mass(NamedTuple):
    """The preconditioning mass M = I + K_pen / c of :func:`mass_setup` (see there), or the
    factored stiffness of :mod:`micro_worker.dem.relax.precondition` when ``sparse.enabled``.

    enabled : False → M = I; c : the contact stiffness bound it is scaled with; sparse : the
    :class:`~micro_worker.dem.sparse.SparseFactor` of M (then the other arrays are unused).
    """

    enabled: bool
    c: float
    diag: np.ndarray
    diag_r: np.ndarray
    g_start: np.ndarray
    g_members: np.ndarray
    g_inv: np.ndarray
    g_inv_r: np.ndarray
    s_rows: np.ndarray
    s_z: np.ndarray
    s_inv: np.ndarray
    sparse: SparseFactor


@njit(cache=True, nogil=True, error_model="numpy")
def _frame_moment(vec, frame_idx, area_normal):
    """Σ_q vec_q ⊗ A_q over the frame copies."""
    g00 = 0.0
    g01 = 0.0
    g10 = 0.0
    g11 = 0.0
    for m in range(frame_idx.shape[0]):
        q = frame_idx[m]
        g00 += vec[q, 0] * area_normal[m, 0]
        g01 += vec[q, 0] * area_normal[m, 1]
        g10 += vec[q, 1] * area_normal[m, 0]
        g11 += vec[q, 1] * area_normal[m, 1]
    return g00, g01, g10, g11


@njit(cache=True, nogil=True, error_model="numpy")
def support_forces(c, x, theta, F, volume, force, torque, support):
    """Add the applied support forces/couples of the :class:`Constraint` ``c`` to
    ``force``/``torque``.

    ``c.preload_force``/``c.preload_couple`` (n, 2)/(n,): S only — the boundary forces of
    the periodic equilibrium, so that S prescribes uniform *increments* of traction
    from the packing's state (zero arrays: the total form of the seed).

    ``support`` (n, 2) receives the support forces alone (for σ = Σ f_q ⊗ x_q / |v|).
    ``ties``: P — every pair of copies of a frame particle; S — the ties of the
    frame particles kept periodic under S (those that cannot carry a traction).

    Returns the constraint violation: D max |x_q − F X_q|, P max |[[x]] − F[[X]]|,
    S |Σ x ⊗ A − |V| F| / |V|.
    """
    bc = c.bc
    frame_idx, frame_X, frame_theta, area_normal = (
        c.frame_idx,
        c.frame_X,
        c.frame_theta,
        c.area_normal,
    )
    ties, tie_jump, pin, pin_X, eps_f, eps_c = c.ties, c.tie_jump, c.pin, c.pin_X, c.eps_f, c.eps_c
    preload_force, preload_couple = c.preload_force, c.preload_couple
    support[:, :] = 0.0
    violation = 0.0
    if bc == BC_D:
        for m in range(frame_idx.shape[0]):
            q = frame_idx[m]
            ex = x[q, 0] - (F[0, 0] * frame_X[m, 0] + F[0, 1] * frame_X[m, 1])
            ey = x[q, 1] - (F[1, 0] * frame_X[m, 0] + F[1, 1] * frame_X[m, 1])
            support[q, 0] -= eps_f * ex
            support[q, 1] -= eps_f * ey
            torque[q] -= eps_c * (theta[q] - frame_theta[m])
            violation = max(violation, math.sqrt(ex * ex + ey * ey))
    elif bc == BC_P or bc == BC_S:
        # P: all ties; S: the ties of frame particles kept periodic (Frame.periodic_ties)
        for k in range(ties.shape[0]):
            a = ties[k, 0]
            b = ties[k, 1]
            ex = x[b, 0] - x[a, 0] - (F[0, 0] * tie_jump[k, 0] + F[0, 1] * tie_jump[k, 1])
            ey = x[b, 1] - x[a, 1] - (F[1, 0] * tie_jump[k, 0] + F[1, 1] * tie_jump[k, 1])
            support[b, 0] -= eps_f * ex
            support[b, 1] -= eps_f * ey
            support[a, 0] += eps_f * ex
            support[a, 1] += eps_f * ey
            et = theta[b] - theta[a]
            torque[b] -= eps_c * et
            torque[a] += eps_c * et
            if bc == BC_P:
                violation = max(violation, math.sqrt(ex * ex + ey * ey))
        if bc == BC_S:
            g00, g01, g10, g11 = _frame_moment(x, frame_idx, area_normal)
            g00 -= volume * F[0, 0]
            g01 -= volume * F[0, 1]
            g10 -= volume * F[1, 0]
            g11 -= volume * F[1, 1]
            for m in range(frame_idx.shape[0]):
                q = frame_idx[m]
                support[q, 0] -= eps_f * (g00 * area_normal[m, 0] + g01 * area_normal[m, 1])
                support[q, 1] -= eps_f * (g10 * area_normal[m, 0] + g11 * area_normal[m, 1])
                support[q, 0] += preload_force[q, 0]
                support[q, 1] += preload_force[q, 1]
                torque[q] += preload_couple[q]
            violation = math.sqrt(g00 * g00 + g01 * g01 + g10 * g10 + g11 * g11) / volume
        # pin against rigid translation (its force vanishes at equilibrium)
        ex = x[pin, 0] - (F[0, 0] * pin_X[0] + F[0, 1] * pin_X[1])
        ey = x[pin, 1] - (F[1, 0] * pin_X[0] + F[1, 1] * pin_X[1])
        support[pin, 0] -= eps_f * ex
        support[pin, 1] -= eps_f * ey
    for q in range(x.shape[0]):
        force[q, 0] += support[q, 0]
        force[q, 1] += support[q, 1]
    return violation


@njit(cache=True, nogil=True, error_model="numpy")
def penalty_rows(c, n, radii):
    """Gershgorin row sums (n, 3) of the penalty stiffness in q = (x, y, rθ)."""
    bc, frame_idx, area_normal, ties, pin = c.bc, c.frame_idx, c.area_normal, c.ties, c.pin
    eps_f, eps_c = c.eps_f, c.eps_c
    rows = np.zeros((n, 3))
    if bc == BC_D:
        for m in range(frame_idx.shape[0]):
            q = frame_idx[m]
            rows[q, 0] += eps_f
            rows[q, 1] += eps_f
            rows[q, 2] += eps_c / radii[q] ** 2
    if bc == BC_P or bc == BC_S:
        for k in range(ties.shape[0]):
            for q in (ties[k, 0], ties[k, 1]):
                rows[q, 0] += 2.0 * eps_f
                rows[q, 1] += 2.0 * eps_f
                rows[q, 2] += 2.0 * eps_c / radii[q] ** 2
    if bc == BC_S:
        total = 0.0
        for m in range(frame_idx.shape[0]):
            total += math.hypot(area_normal[m, 0], area_normal[m, 1])
        for m in range(frame_idx.shape[0]):
            q = frame_idx[m]
            a = math.hypot(area_normal[m, 0], area_normal[m, 1]) * total * eps_f
            rows[q, 0] += a
            rows[q, 1] += a
    if bc == BC_P or bc == BC_S:
        rows[pin, 0] += eps_f
        rows[pin, 1] += eps_f
    return rows


@njit(cache=True, nogil=True, error_model="numpy")
def penalty_eigen_lower(c, inv_m, inv_mr, radii):
    """A lower bound of λ_max(M⁻¹ K_penalty): a step beyond 2/√ of it is surely unstable.

    D: ε_f / m and ε_c / (r² m_ψ) per frame copy (exact, the penalty is diagonal);
    P: ε (1/m_a + 1/m_b) of one tie; S: ε_f λ_max(Σ_q A_q A_qᵀ / m_q) (exact).
    """
    bc, frame_idx, area_normal, ties = c.bc, c.frame_idx, c.area_normal, c.ties
    eps_f, eps_c = c.eps_f, c.eps_c
    lam = 0.0
    if bc == BC_D:
        for m in range(frame_idx.shape[0]):
            q = frame_idx[m]
            lam = max(lam, eps_f * inv_m[q], eps_c * inv_mr[q] / radii[q] ** 2)
    if bc == BC_P or bc == BC_S:
        for k in range(ties.shape[0]):
            a = ties[k, 0]
            b = ties[k, 1]
            lam = max(
                lam,
                eps_f * (inv_m[a] + inv_m[b]),
                eps_c * (inv_mr[a] / radii[a] ** 2 + inv_mr[b] / radii[b] ** 2),
            )
    if bc == BC_S:
        s00 = 0.0
        s01 = 0.0
        s11 = 0.0
        for m in range(frame_idx.shape[0]):
            q = frame_idx[m]
            s00 += inv_m[q] * area_normal[m, 0] ** 2
            s01 += inv_m[q] * area_normal[m, 0] * area_normal[m, 1]
            s11 += inv_m[q] * area_normal[m, 1] ** 2
        mean = 0.5 * (s00 + s11)
        lam = max(lam, eps_f * (mean + math.sqrt(0.25 * (s00 - s11) ** 2 + s01 * s01)))
    return lam


@njit(cache=True, nogil=True, error_model="numpy")
def pair_weights(pi, pj, copy_of, offset, copy_start, copy_members, weight):
    """weight_k = 1 / (number of copy pairs realizing the same contact as pair k).

    Pair (a, b) of copies of particles (i, j) with lattice offsets t_a, t_b is
    realized again by every (a', b') with t_b' − t_a' = t_b − t_a.
    """
    for k in range(pi.shape[0]):
        a = pi[k]
        b = pj[k]
        i = copy_of[a]
        j = copy_of[b]
        d0 = offset[b, 0] - offset[a, 0]
        d1 = offset[b, 1] - offset[a, 1]
        count = 0
        for u in range(copy_start[i], copy_start[i + 1]):
            ca = copy_members[u]
            for v in range(copy_start[j], copy_start[j + 1]):
                cb = copy_members[v]
                if offset[cb, 0] - offset[ca, 0] == d0 and offset[cb, 1] - offset[ca, 1] == d1:
                    count += 1
        weight[k] = 1.0 / max(count, 1)


# ---------------------------------------------------------------- preconditioning mass
# Penalties of stiffness ε >> k_n would force the explicit step down by √(ε/k_n).  The
# relaxation therefore uses the fictitious mass matrix M = I + K_pen / c (c: the Gershgorin
# bound of the contact stiffness): then K = K_c + K_pen <= c M, so λ_max(M⁻¹K) <= c and the
# stable step is that of the contacts alone, for any ε; and the common motion of tied
# copies keeps unit mass, so the relaxation does not slow down as ε grows.  M is diagonal
# for D, block-diagonal over the copies of one particle for P, and identity plus a rank-2
# term for S (inverted by the Woodbury identity).


@njit(cache=True, nogil=True, error_model="numpy")
def mass_setup(cons, n, radii, c, enabled, factor):
    """M = I + K_pen/c (translation) and its rotational analogue for :class:`Constraint` cons.

    ``factor``: a :class:`~micro_worker.dem.sparse.SparseFactor`; when enabled it is M
    (the stiffness preconditioner), and the penalty mass below is not built.

    The :class:`Mass` holds diag, diag_r (n,): diagonal of M outside groups (D, pin, unit
    elsewhere);
    groups (P): copies of one particle, with dense inverses of their blocks;
    s_rows (M,) frame copies with their A (S), s_z (n, 2) the columns D⁻¹ a_b of the
    Woodbury update (a_b: the b-th component of A_q placed at the free frame copies;
    D the diagonal/group part, which under S holds the ties of periodic frame
    particles) and s_inv (2, 2) the core (c/ε + Āᵀ D⁻¹ Ā)⁻¹.
    With ``enabled`` False, M = I (the step must then respect the penalties).
    Returns a :class:`Mass`.
    """
    bc, frame_idx, area_normal, ties, pin = (
        cons.bc, cons.frame_idx, cons.area_normal, cons.ties, cons.pin,
    )  # fmt: skip
    eps_f, eps_c, copy_of = cons.eps_f, cons.eps_c, cons.copy_of
    diag = np.ones(n)
    diag_r = np.ones(n)
    g_start = np.zeros(1, np.int64)
    g_members = np.zeros(0, np.int64)
    g_inv = np.zeros(0)
    g_inv_r = np.zeros(0)
    s_rows = np.zeros(0, np.int64)
    s_z = np.zeros((n, 2))
    s_inv = np.zeros((2, 2))
    if factor.enabled:
        return Mass(
            True, c, diag, diag_r, g_start, g_members, g_inv, g_inv_r, s_rows, s_z, s_inv, factor
        )
    if not enabled or bc == BC_PERIODIC:
        return Mass(
            enabled, c, diag, diag_r, g_start, g_members, g_inv, g_inv_r, s_rows, s_z, s_inv,
            factor,
        )  # fmt: skip
    beta = eps_f / c
    if bc == BC_D:
        for m in range(frame_idx.shape[0]):
            q = frame_idx[m]
            diag[q] += beta
            diag_r[q] += eps_c / (radii[q] ** 2 * c)
    if bc == BC_P or bc == BC_S:
        diag[pin] += beta
    if bc == BC_P or bc == BC_S:
        # groups: the copies of each tied particle (ties are (canonical, other))
        owner = -np.ones(n, np.int64)
        count = 0
        for k in range(ties.shape[0]):
            for q in (ties[k, 0], ties[k, 1]):
                if owner[q] < 0:
                    owner[q] = copy_of[q]
                    count += 1
        g_members = np.empty(count, np.int64)
        groups = np.unique(owner[owner >= 0])
        g_start = np.zeros(groups.shape[0] + 1, np.int64)
        pos = 0
        sizes = 0
        for g in range(groups.shape[0]):
            for q in range(n):
                if owner[q] == groups[g]:
                    g_members[pos] = q
                    pos += 1
            g_start[g + 1] = pos
            sizes += (g_start[g + 1] - g_start[g]) ** 2
        g_inv = np.zeros(sizes)
        g_inv_r = np.zeros(sizes)
        off = 0
        for g in range(groups.shape[0]):
            a = g_start[g]
            size = g_start[g + 1] - a
            block = np.zeros((size, size))
            block_r = np.zeros((size, size))
            for u in range(size):
                block[u, u] = diag[g_members[a + u]]
                block_r[u, u] = 1.0
            for k in range(ties.shape[0]):
                ua = -1
                ub = -1
                for u in range(size):
                    if g_members[a + u] == ties[k, 0]:
                        ua = u
                    if g_members[a + u] == ties[k, 1]:
                        ub = u
                if ua >= 0 and ub >= 0:
                    br = eps_c / (radii[ties[k, 0]] ** 2 * c)
                    block[ua, ua] += beta
                    block[ub, ub] += beta
                    block[ua, ub] -= beta
                    block[ub, ua] -= beta
                    block_r[ua, ua] += br
                    block_r[ub, ub] += br
                    block_r[ua, ub] -= br
                    block_r[ub, ua] -= br
            inv = np.linalg.inv(block)
            inv_r = np.linalg.inv(block_r)
            for u in range(size):
                for t in range(size):
                    g_inv[off + u * size + t] = inv[u, t]
                    g_inv_r[off + u * size + t] = inv_r[u, t]
            off += size * size
    if bc == BC_S:
        cnt = frame_idx.shape[0]
        s_rows = np.empty(cnt, np.int64)
        abar = np.zeros((n, 2))
        cnt = 0
        for m in range(frame_idx.shape[0]):
            q = frame_idx[m]
            s_rows[cnt] = m
            cnt += 1
            abar[q, 0] += area_normal[m, 0]
            abar[q, 1] += area_normal[m, 1]
        # Z = D⁻¹ Ā: the two columns of Ā are treated as the two "components" of a field
        _apply_groups(
            abar,
            np.zeros(n),
            diag,
            diag_r,
            g_start,
            g_members,
            g_inv,
            g_inv_r,
            s_z,
            np.zeros(n),
        )
        core = np.zeros((2, 2))
        for k in range(cnt):
            q = frame_idx[s_rows[k]]
            for a in range(2):
                for b in range(2):
                    core[a, b] += abar[q, a] * s_z[q, b]
        core[0, 0] += 1.0 / beta
        core[1, 1] += 1.0 / beta
        s_inv = np.ascontiguousarray(np.linalg.inv(core))
    return Mass(
        enabled, c, diag, diag_r, g_start, g_members, g_inv, g_inv_r, s_rows, s_z, s_inv, factor
    )


@njit(cache=True, nogil=True, error_model="numpy")
def _apply_groups(force, gen, diag, diag_r, g_start, g_members, g_inv, g_inv_r, acc, acc_r):
    """acc = D⁻¹ force, acc_r = D_r⁻¹ gen: the diagonal and tie-group part of M."""
    n = force.shape[0]
    for i in range(n):
        acc[i, 0] = force[i, 0] / diag[i]
        acc[i, 1] = force[i, 1] / diag[i]
        acc_r[i] = gen[i] / diag_r[i]
    off = 0
    for g in range(g_start.shape[0] - 1):
        a = g_start[g]
        size = g_start[g + 1] - a
        for u in range(size):
            q = g_members[a + u]
            s0 = 0.0
            s1 = 0.0
            sr = 0.0
            for t in range(size):
                p = g_members[a + t]
                s0 += g_inv[off + u * size + t] * force[p, 0]
                s1 += g_inv[off + u * size + t] * force[p, 1]
                sr += g_inv_r[off + u * size + t] * gen[p]
            acc[q, 0] = s0
            acc[q, 1] = s1
            acc_r[q] = sr
        off += size * size


@njit(cache=True, nogil=True, error_model="numpy")
def apply_inverse_mass(c, mass, force, gen, acc, acc_r):
    """acc = M⁻¹ force (translations), acc_r = M_r⁻¹ gen (scaled rotations)."""
    f = mass.sparse
    if f.enabled:  # degrees of freedom 3p + (0, 1, 2) for (x, y, ψ)
        for p in range(force.shape[0]):
            f.rhs[3 * p] = force[p, 0]
            f.rhs[3 * p + 1] = force[p, 1]
            f.rhs[3 * p + 2] = gen[p]
        factor_solve(f, f.rhs, f.sol)
        for p in range(force.shape[0]):
            acc[p, 0] = f.sol[3 * p]
            acc[p, 1] = f.sol[3 * p + 1]
            acc_r[p] = f.sol[3 * p + 2]
        return
    _apply_groups(
        force, gen, mass.diag, mass.diag_r, mass.g_start, mass.g_members, mass.g_inv,
        mass.g_inv_r, acc, acc_r,
    )  # fmt: skip
    if c.bc == BC_S:
        s_inv, s_z = mass.s_inv, mass.s_z
        # Woodbury: M⁻¹ f = D⁻¹f − Z (c/ε + Āᵀ Z)⁻¹ Āᵀ D⁻¹ f per component, Z = D⁻¹ Ā
        t00, t01, t10, t11 = _frame_moment(acc, c.frame_idx, c.area_normal)
        u00 = t00 * s_inv[0, 0] + t01 * s_inv[1, 0]
        u01 = t00 * s_inv[0, 1] + t01 * s_inv[1, 1]
        u10 = t10 * s_inv[0, 0] + t11 * s_inv[1, 0]
        u11 = t10 * s_inv[0, 1] + t11 * s_inv[1, 1]
        for q in range(acc.shape[0]):
            acc[q, 0] -= u00 * s_z[q, 0] + u01 * s_z[q, 1]
            acc[q, 1] -= u10 * s_z[q, 0] + u11 * s_z[q, 1]


@njit(cache=True, nogil=True, error_model="numpy")
def mass_norm2(cons, mass, v, w, radii):
    """vᵀ M v + wᵀ M_r w for the :class:`Mass` of :func:`mass_setup`."""
    f = mass.sparse
    if f.enabled:
        for p in range(v.shape[0]):
            f.rhs[3 * p] = v[p, 0]
            f.rhs[3 * p + 1] = v[p, 1]
            f.rhs[3 * p + 2] = w[p]
        return factor_norm2(f, f.rhs)
    diag, diag_r, c = mass.diag, mass.diag_r, mass.c
    bc, ties, eps_f, eps_c = cons.bc, cons.ties, cons.eps_f, cons.eps_c
    total = 0.0
    for i in range(v.shape[0]):
        total += diag[i] * (v[i, 0] ** 2 + v[i, 1] ** 2) + diag_r[i] * w[i] ** 2
    if not mass.enabled:
        return total
    beta = eps_f / c
    if bc == BC_P or bc == BC_S:
        for k in range(ties.shape[0]):
            a = ties[k, 0]
            b = ties[k, 1]
            total += beta * ((v[b, 0] - v[a, 0]) ** 2 + (v[b, 1] - v[a, 1]) ** 2)
            total += eps_c / (radii[a] ** 2 * c) * (w[b] - w[a]) ** 2
    if bc == BC_S:
        g00, g01, g10, g11 = _frame_moment(v, cons.frame_idx, cons.area_normal)
        total += beta * (g00 * g00 + g01 * g01 + g10 * g10 + g11 * g11)
    return total


# ---------------------------------------------------------------- the penalties' stiffness
def penalty_entries(c: Constraint) -> int:
    """An upper bound of the triplets :func:`penalty_stiffness` writes for ``c``."""
    frame = c.frame_idx.shape[0]
    return 3 * frame + 12 * c.ties.shape[0] + 2 + (2 * frame * frame if c.bc == BC_S else 0)


@njit(cache=True, nogil=True, error_model="numpy")
def penalty_stiffness(c, radii, volume, rows, cols, vals, dr_dF):
    """The stiffness K = −∂r/∂q of the penalty support forces of :func:`support_forces` as
    COO triplets, and their derivative ∂r/∂F_kL (added into ``dr_dF`` (3n, 4), column 2k + L).

    The support forces are linear in (x, θ, F), so these are exact:
    D: ε_f on x_q, ε_c / r_q² on ψ_q, ∂s_q/∂F_kL = ε_f e_k X_qL;
    P (and the periodic ties of S): a spring ε_f between the copies of a tie (ε_c on their
    rotations), ∂s_b/∂F_kL = −∂s_a/∂F_kL = ε_f e_k [[X]]_L;
    S: ε_f A_q · A_q' between the same components of every two frame copies,
    ∂s_q/∂F_kL = ε_f |V| e_k A_qL; the pin of P and S: ε_f on its x, y.
    Degrees of freedom as in :func:`micro_worker.dem.contact.stiffness.pair_stiffness`
    (3p + 0, 1, 2 for x, y, ψ).  Returns the number of triplets written.
    """
    bc = c.bc
    eps_f, eps_c = c.eps_f, c.eps_c
    count = 0
    if bc == BC_D:
        for m in range(c.frame_idx.shape[0]):
            q = c.frame_idx[m]
            for comp in range(2):
                rows[count] = 3 * q + comp
                cols[count] = 3 * q + comp
                vals[count] = eps_f
                count += 1
                dr_dF[3 * q + comp, 2 * comp] += eps_f * c.frame_X[m, 0]
                dr_dF[3 * q + comp, 2 * comp + 1] += eps_f * c.frame_X[m, 1]
            rows[count] = 3 * q + 2
            cols[count] = 3 * q + 2
            vals[count] = eps_c / radii[q] ** 2
            count += 1
    if bc == BC_P or bc == BC_S:
        for k in range(c.ties.shape[0]):
            a = c.ties[k, 0]
            b = c.ties[k, 1]
            for comp in range(3):
                if comp < 2:
                    ka = eps_f
                    kb = eps_f
                    kab = eps_f
                    for L in range(2):
                        dr_dF[3 * b + comp, 2 * comp + L] += eps_f * c.tie_jump[k, L]
                        dr_dF[3 * a + comp, 2 * comp + L] -= eps_f * c.tie_jump[k, L]
                else:
                    ka = eps_c / radii[a] ** 2
                    kb = eps_c / radii[b] ** 2
                    kab = eps_c / (radii[a] * radii[b])
                ra = 3 * a + comp
                rb = 3 * b + comp
                rows[count] = ra
                cols[count] = ra
                vals[count] = ka
                rows[count + 1] = rb
                cols[count + 1] = rb
                vals[count + 1] = kb
                rows[count + 2] = ra
                cols[count + 2] = rb
                vals[count + 2] = -kab
                rows[count + 3] = rb
                cols[count + 3] = ra
                vals[count + 3] = -kab
                count += 4
        for comp in range(2):
            rows[count] = 3 * c.pin + comp
            cols[count] = 3 * c.pin + comp
            vals[count] = eps_f
            count += 1
            dr_dF[3 * c.pin + comp, 2 * comp] += eps_f * c.pin_X[0]
            dr_dF[3 * c.pin + comp, 2 * comp + 1] += eps_f * c.pin_X[1]
    if bc == BC_S:
        an = c.area_normal
        for m in range(c.frame_idx.shape[0]):
            q = c.frame_idx[m]
            for comp in range(2):
                for L in range(2):
                    dr_dF[3 * q + comp, 2 * comp + L] += eps_f * volume * an[m, L]
            for u in range(c.frame_idx.shape[0]):
                p = c.frame_idx[u]
                value = eps_f * (an[m, 0] * an[u, 0] + an[m, 1] * an[u, 1])
                for comp in range(2):
                    rows[count] = 3 * q + comp
                    cols[count] = 3 * p + comp
                    vals[count] = value
                    count += 1
    return count


def penalized_copies(c: Constraint) -> np.ndarray:
    """The copies a penalty of ``c`` acts on (frame copies, tied copies, the pin)."""
    if c.bc == BC_PERIODIC:
        return np.zeros(0, np.int64)
    parts = [c.frame_idx, c.ties.ravel()]
    if c.bc in (BC_P, BC_S):
        parts.append(np.array([c.pin], np.int64))
    return np.unique(np.concatenate(parts).astype(np.int64))
