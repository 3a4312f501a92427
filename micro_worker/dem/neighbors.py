"""Verlet pair lists in a deforming periodic cell, built with cell lists.

Binning is done in fractional coordinates s = h⁻¹ x of the current cell
h = F H.  Two points closer than r_c differ in s_a by at most r_c / w_a, where
w_a = |det h| / |h_b| is the distance between the faces s_a = 0 and s_a = 1,
so with n_a = ⌊w_a / r_c⌋ bins per direction every pair within r_c lies in
neighbouring bins, at any shear.  The minimum image (rounding the fractional
difference) is unique and correct while r_c < w_a / 2; beyond that the cell is
too small for the particles and the build reports it.

Pairs are returned sorted by the key i·n + j (i < j) so contact history can be
carried over between lists by a linear merge.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def cell_widths(h):
    """Distances between opposite faces of the parallelogram cell h (columns = edges)."""
    det = abs(h[0, 0] * h[1, 1] - h[0, 1] * h[1, 0])
    w0 = det / math.hypot(h[0, 1], h[1, 1])
    w1 = det / math.hypot(h[0, 0], h[1, 0])
    return w0, w1


@njit(cache=True, nogil=True, error_model="numpy")
def _inv2(h):
    det = h[0, 0] * h[1, 1] - h[0, 1] * h[1, 0]
    out = np.empty((2, 2))
    out[0, 0] = h[1, 1] / det
    out[0, 1] = -h[0, 1] / det
    out[1, 0] = -h[1, 0] / det
    out[1, 1] = h[0, 0] / det
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _pair_within(x, radii, h, hinv, skin, i, j, out_shift):
    """Minimum-image test of pair (i, j); writes the Cartesian image shift."""
    dx = x[j, 0] - x[i, 0]
    dy = x[j, 1] - x[i, 1]
    s0 = hinv[0, 0] * dx + hinv[0, 1] * dy
    s1 = hinv[1, 0] * dx + hinv[1, 1] * dy
    k0 = -math.floor(s0 + 0.5)
    k1 = -math.floor(s1 + 0.5)
    sx = h[0, 0] * k0 + h[0, 1] * k1
    sy = h[1, 0] * k0 + h[1, 1] * k1
    ex = dx + sx
    ey = dy + sy
    rc = radii[i] + radii[j] + skin
    if ex * ex + ey * ey < rc * rc:
        out_shift[0] = sx
        out_shift[1] = sy
        return True
    return False


class PairList(NamedTuple):
    """Candidate pairs (i < j) with their image vectors; ``ok`` False if the cell is too small
    for the minimum image (the lists are then empty)."""

    i: np.ndarray
    j: np.ndarray
    shift: np.ndarray
    ok: bool


@njit(cache=True, nogil=True, error_model="numpy")
def build_pairs(x, radii, h, skin):
    """All pairs with |x_j − x_i + image| < r_i + r_j + skin.

    Returns
    -------
    pair_i, pair_j : (m,) int64, shift : (m, 2) float, ok : bool
        ``ok`` is False when the cell is narrower than twice the cut-off
        (minimum image ambiguous); the lists are then empty.
    """
    n = x.shape[0]
    hinv = _inv2(h)
    rc = 2.0 * radii.max() + skin
    w0, w1 = cell_widths(h)
    empty_i = np.zeros(0, np.int64)
    if rc >= 0.5 * min(w0, w1):
        return PairList(empty_i, empty_i.copy(), np.zeros((0, 2)), np.bool_(False))
    most = 4 * n + 16
    nb0 = int(min(w0 / rc, most))  # in floats first: a huge cell must not overflow int64
    nb1 = int(min(w1 / rc, most))
    # bins wider than the cut-off are still exact (the 3 × 3 stencil covers it); capping their
    # number at ~4 n keeps a stretched cell (a wild F) from allocating a bin table by its area
    while nb0 * nb1 > most and max(nb0, nb1) > 3:
        if nb0 >= nb1:
            nb0 = max(3, nb0 // 2)
        else:
            nb1 = max(3, nb1 // 2)
    buf = np.zeros(2)
    if nb0 < 3 or nb1 < 3:
        # small cell: all pairs, minimum image
        count = 0
        for i in range(n):
            for j in range(i + 1, n):
                if _pair_within(x, radii, h, hinv, skin, i, j, buf):
                    count += 1
        pi = np.empty(count, np.int64)
        pj = np.empty(count, np.int64)
        sh = np.empty((count, 2))
        c = 0
        for i in range(n):
            for j in range(i + 1, n):
                if _pair_within(x, radii, h, hinv, skin, i, j, buf):
                    pi[c] = i
                    pj[c] = j
                    sh[c, 0] = buf[0]
                    sh[c, 1] = buf[1]
                    c += 1
        return PairList(pi, pj, sh, np.bool_(True))
    # counting sort of the particles by bin of their wrapped fractional coordinates
    s = np.empty((n, 2))
    bins = np.empty((n, 2), np.int64)
    start = np.zeros(nb0 * nb1 + 1, np.int64)
    for i in range(n):
        s0 = hinv[0, 0] * x[i, 0] + hinv[0, 1] * x[i, 1]
        s1 = hinv[1, 0] * x[i, 0] + hinv[1, 1] * x[i, 1]
        s[i, 0] = s0
        s[i, 1] = s1
        b0 = min(int((s0 - math.floor(s0)) * nb0), nb0 - 1)
        b1 = min(int((s1 - math.floor(s1)) * nb1), nb1 - 1)
        bins[i, 0] = b0
        bins[i, 1] = b1
        start[b0 * nb1 + b1 + 1] += 1
    for b in range(nb0 * nb1):
        start[b + 1] += start[b]
    fill = start[:-1].copy()
    members = np.empty(n, np.int64)
    for i in range(n):
        b = bins[i, 0] * nb1 + bins[i, 1]
        members[fill[b]] = i
        fill[b] += 1
    # pairs in key order: i ascending, and j ascending within i (insertion sort of a few)
    cap = 4 * n + 16
    pi = np.empty(cap, np.int64)
    pj = np.empty(cap, np.int64)
    sh = np.empty((cap, 2))
    c = 0
    for i in range(n):
        first = c
        for o0 in range(-1, 2):
            q0 = (bins[i, 0] + o0) % nb0
            for o1 in range(-1, 2):
                q = q0 * nb1 + (bins[i, 1] + o1) % nb1
                for m in range(start[q], start[q + 1]):
                    j = members[m]
                    if j <= i:
                        continue
                    d0 = s[j, 0] - s[i, 0]
                    d1 = s[j, 1] - s[i, 1]
                    k0 = -math.floor(d0 + 0.5)
                    k1 = -math.floor(d1 + 0.5)
                    d0 += k0
                    d1 += k1
                    ex = h[0, 0] * d0 + h[0, 1] * d1
                    ey = h[1, 0] * d0 + h[1, 1] * d1
                    rc_ij = radii[i] + radii[j] + skin
                    if ex * ex + ey * ey >= rc_ij * rc_ij:
                        continue
                    if c == cap:
                        cap *= 2
                        pi2 = np.empty(cap, np.int64)
                        pj2 = np.empty(cap, np.int64)
                        sh2 = np.empty((cap, 2))
                        pi2[:c] = pi[:c]
                        pj2[:c] = pj[:c]
                        sh2[:c] = sh[:c]
                        pi, pj, sh = pi2, pj2, sh2
                    # insertion into the run of i's pairs, sorted by j
                    pi[c] = i
                    a = c
                    while a > first and pj[a - 1] > j:
                        pj[a] = pj[a - 1]
                        sh[a, 0] = sh[a - 1, 0]
                        sh[a, 1] = sh[a - 1, 1]
                        a -= 1
                    pj[a] = j
                    sh[a, 0] = h[0, 0] * k0 + h[0, 1] * k1
                    sh[a, 1] = h[1, 0] * k0 + h[1, 1] * k1
                    c += 1
    return PairList(pi[:c].copy(), pj[:c].copy(), sh[:c].copy(), np.bool_(True))


@njit(cache=True, nogil=True, error_model="numpy")
def transfer_history(
    n,
    old_i,
    old_j,
    old_spring,
    old_normal,
    old_offset,
    old_touching,
    new_i,
    new_j,
    new_spring,
    new_normal,
    new_offset,
    new_touching,
):
    """Copy contact history from one key-sorted pair list to another (linear merge).

    Returns the number of touching old pairs that are missing from the new
    list (must be zero: the new list contains every pair within the cut-off).
    """
    new_spring[:] = 0.0
    new_normal[:, :] = 0.0
    new_offset[:] = 0.0
    new_touching[:] = False
    a = 0
    missing = 0
    m_new = new_i.shape[0]
    for k in range(old_i.shape[0]):
        if not old_touching[k]:
            continue
        key = old_i[k] * n + old_j[k]
        while a < m_new and new_i[a] * n + new_j[a] < key:
            a += 1
        if a < m_new and new_i[a] * n + new_j[a] == key:
            new_spring[a] = old_spring[k]
            new_normal[a, 0] = old_normal[k, 0]
            new_normal[a, 1] = old_normal[k, 1]
            new_offset[a] = old_offset[k]
            new_touching[a] = True
        else:
            missing += 1
    return missing


def minimum_images(positions, cell, pair_i, pair_j) -> np.ndarray:
    """Integer lattice images (m, 2) of the pairs' minimum image through ``cell``:
    x_j − x_i + cell · image is the shortest branch vector of each pair (i, j)."""
    d = positions[pair_j] - positions[pair_i]
    return -np.round(np.linalg.solve(cell, d.T).T)
