"""Verlet lists through the deformed periodic cell against brute force over images."""

import numpy as np
import pytest

from micro_worker.dem.neighbors import build_pairs
from micro_worker.dem.relax import CELL_TOO_SMALL, relax
from micro_worker.dem.state import disk_state


def brute_force_pairs(x, radii, h, skin):
    """All pairs (i < j) with some image closer than r_i + r_j + skin (images |k| <= 3)."""
    found = {}
    ks = np.array([(a, b) for a in range(-3, 4) for b in range(-3, 4)])
    images = ks @ h.T
    s = np.linalg.solve(h, x.T).T
    for i in range(len(x)):
        for j in range(i + 1, len(x)):
            base = np.floor(s[j] - s[i]) @ h.T  # bring the pair into one cell first
            d = x[j] - x[i] - base + images
            dist = np.linalg.norm(d, axis=1)
            k = np.argmin(dist)
            if dist[k] < radii[i] + radii[j] + skin:
                found[(i, j)] = images[k] - base
    return found


@pytest.mark.parametrize(
    "F",
    [
        np.eye(2),
        np.array([[1.0, 0.5], [0.0, 1.0]]),
        np.array([[1.0, 1.0], [0.0, 1.0]]),
        np.array([[1.0, 1.6], [0.0, 1.0]]),
        np.array([[1.2, -0.8], [0.3, 0.9]]),
    ],
)
@pytest.mark.parametrize("n", [30, 400])  # brute-force branch and cell-list branch
def test_pairs_match_brute_force(F, n):
    rng = np.random.default_rng(n)
    side = np.sqrt(n) * 1.6
    H = np.diag([side, 1.1 * side])
    radii = rng.uniform(0.5, 0.7, n)
    h = F @ H
    x = rng.uniform(0, 1, (n, 2)) @ h.T
    x += (rng.integers(-2, 3, (n, 2))) @ h.T  # arbitrary unwrapped images
    skin = 0.3
    pi, pj, sh, ok = build_pairs(x, radii, h, skin)
    assert ok
    got = {(int(i), int(j)): s for i, j, s in zip(pi, pj, sh)}
    expected = brute_force_pairs(x, radii, h, skin)
    assert set(got) == set(expected)
    for key, s in expected.items():
        np.testing.assert_allclose(got[key], s, atol=1e-9 * side)
    keys = pi * n + pj
    assert np.all(np.diff(keys) > 0)


def test_cell_too_small_is_reported():
    state = disk_state([[0.5, 0.5], [1.5, 1.5]], [0.6, 0.6], np.eye(2) * 2.5)
    assert not build_pairs(np.ascontiguousarray(state.positions), state.radii, state.cell, 0.1)[3]
    res = relax(state, np.eye(2))
    assert res.status & CELL_TOO_SMALL and not res.converged
    assert np.all(np.isnan(res.sigma))
