"""A factored sparse symmetric positive definite matrix with a low-rank update, for the kernels.

M = M₀ + U Uᵀ with M₀ sparse (factored once, outside the kernels, by SuperLU:
P_r M₀ P_c = L U) and U a dense (m, k) block of small rank k. The kernels only apply M⁻¹ and
the norm vᵀ M v: the triangular solves on the compressed-column factors, and the update by
the Woodbury identity

    M⁻¹ b = y − Z (I + Uᵀ Z)⁻¹ Uᵀ y,   y = M₀⁻¹ b,  Z = M₀⁻¹ U,

so that M itself, dense wherever U is, is never formed (Golub & Van Loan, Matrix
Computations, 4th ed., §2.1.4 and §3.1). Built by :func:`factor_matrix`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba import njit


class SparseFactor(NamedTuple):
    """M = M₀ + U Uᵀ factored (see the module); ``enabled`` False: no matrix (empty arrays).

    perm_r, perm_c : SuperLU's row and column permutations; l_*, u_* : the compressed-column
    factors L (unit diagonal first in each column) and U (diagonal last), indices sorted;
    m_* : M₀ itself (for vᵀ M₀ v); low_u (m, k), low_z (m, k) = M₀⁻¹ U, low_core (k, k) =
    (I + Uᵀ Z)⁻¹; work, rhs, sol (m,) scratch of the solves and of their callers.
    """

    enabled: bool
    perm_r: np.ndarray
    perm_c: np.ndarray
    l_ptr: np.ndarray
    l_idx: np.ndarray
    l_val: np.ndarray
    u_ptr: np.ndarray
    u_idx: np.ndarray
    u_val: np.ndarray
    m_ptr: np.ndarray
    m_idx: np.ndarray
    m_val: np.ndarray
    low_u: np.ndarray
    low_z: np.ndarray
    low_core: np.ndarray
    work: np.ndarray
    rhs: np.ndarray
    sol: np.ndarray


def no_factor() -> SparseFactor:
    """The empty :class:`SparseFactor` (``enabled`` False) the kernels take when there is none."""
    ints = np.zeros(1, np.int64)
    empty = np.zeros(0)
    return SparseFactor(
        False, ints, ints, ints, ints, empty, ints, ints, empty, ints, ints, empty,
        np.zeros((0, 0)), np.zeros((0, 0)), np.zeros((0, 0)), empty, empty, empty,
    )  # fmt: skip


def _csc(matrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    matrix = sp.csc_matrix(matrix)
    matrix.sort_indices()
    return (
        matrix.indptr.astype(np.int64),
        matrix.indices.astype(np.int64),
        np.ascontiguousarray(matrix.data, dtype=np.float64),
    )


def factor_matrix(m0, low_u: np.ndarray | None = None) -> SparseFactor:
    """Factor the symmetric positive definite ``m0`` (scipy sparse, (m, m)) with the update
    U Uᵀ of ``low_u`` ((m, k) or None).

    SuperLU with the minimum-degree ordering of M₀ + M₀ᵀ and no pivoting off the diagonal
    (symmetric mode: the ordering then preserves the sparsity of a Cholesky factor).
    Raises ``np.linalg.LinAlgError`` when M₀ is singular or the factors are not finite.
    """
    m0 = sp.csc_matrix(m0, dtype=np.float64)
    size = m0.shape[0]
    try:
        lu = spla.splu(
            m0, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )  # fmt: skip
    except RuntimeError as exc:  # SuperLU: "Factor is exactly singular"
        raise np.linalg.LinAlgError(f"factor_matrix: {exc}") from exc
    l_ptr, l_idx, l_val = _csc(lu.L)
    u_ptr, u_idx, u_val = _csc(lu.U)
    if not (np.all(np.isfinite(l_val)) and np.all(np.isfinite(u_val))):
        raise np.linalg.LinAlgError("factor_matrix: the factors are not finite")
    m_ptr, m_idx, m_val = _csc(m0)
    if low_u is None:
        low_u = np.zeros((size, 0))
    low_u = np.ascontiguousarray(low_u, dtype=np.float64)
    low_z = np.ascontiguousarray(lu.solve(low_u)) if low_u.shape[1] else np.zeros((size, 0))
    core = np.eye(low_u.shape[1]) + low_u.T @ low_z
    low_core = np.ascontiguousarray(np.linalg.inv(core)) if low_u.shape[1] else np.zeros((0, 0))
    return SparseFactor(
        True, lu.perm_r.astype(np.int64), lu.perm_c.astype(np.int64), l_ptr, l_idx, l_val,
        u_ptr, u_idx, u_val, m_ptr, m_idx, m_val, low_u, low_z, low_core, np.zeros(size),
        np.zeros(size), np.zeros(size),
    )  # fmt: skip


@njit(cache=True, nogil=True, error_model="numpy")
def factor_solve(f, b, out):
    """out = M⁻¹ b for the :class:`SparseFactor` ``f`` (``out`` may not be ``b``)."""
    # the factor's arrays as locals: numba then keeps them out of the inner loops
    perm_r, perm_c, y = f.perm_r, f.perm_c, f.work
    l_ptr, l_idx, l_val = f.l_ptr, f.l_idx, f.l_val
    u_ptr, u_idx, u_val = f.u_ptr, f.u_idx, f.u_val
    size = b.shape[0]
    for i in range(size):  # P_r b
        y[perm_r[i]] = b[i]
    for j in range(size):  # L y = P_r b, unit diagonal first in each column
        yj = y[j] / l_val[l_ptr[j]]
        y[j] = yj
        for p in range(l_ptr[j] + 1, l_ptr[j + 1]):
            y[l_idx[p]] -= l_val[p] * yj
    for j in range(size - 1, -1, -1):  # U z = y, diagonal last in each column
        end = u_ptr[j + 1] - 1
        zj = y[j] / u_val[end]
        y[j] = zj
        for p in range(u_ptr[j], end):
            y[u_idx[p]] -= u_val[p] * zj
    for i in range(size):  # x = P_c z
        out[i] = y[perm_c[i]]
    low_u, low_z, low_core = f.low_u, f.low_z, f.low_core
    rank = low_u.shape[1]
    if rank > 0:  # Woodbury: out −= Z (I + Uᵀ Z)⁻¹ Uᵀ out
        t = np.zeros(rank)
        for i in range(size):
            for a in range(rank):
                t[a] += low_u[i, a] * out[i]
        c = np.zeros(rank)
        for a in range(rank):
            for e in range(rank):
                c[a] += low_core[a, e] * t[e]
        for i in range(size):
            s = 0.0
            for a in range(rank):
                s += low_z[i, a] * c[a]
            out[i] -= s


@njit(cache=True, nogil=True, error_model="numpy")
def factor_norm2(f, v):
    """vᵀ M v = vᵀ M₀ v + |Uᵀ v|² for the :class:`SparseFactor` ``f``."""
    m_ptr, m_idx, m_val, low_u = f.m_ptr, f.m_idx, f.m_val, f.low_u
    total = 0.0
    for j in range(v.shape[0]):
        s = 0.0
        for p in range(m_ptr[j], m_ptr[j + 1]):
            s += m_val[p] * v[m_idx[p]]
        total += s * v[j]
    for a in range(low_u.shape[1]):
        s = 0.0
        for i in range(v.shape[0]):
            s += low_u[i, a] * v[i]
        total += s * s
    return total
