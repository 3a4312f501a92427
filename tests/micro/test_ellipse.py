"""Ellipse contact geometry against exact constructions, dense polygons and the disk law."""

import numpy as np
import pytest

from micro_worker.dem.contact.geometry import CONTACT, NOT_CONVERGED, SEPARATED, ellipse_contact


def shape_matrix(a, b, phi):
    R = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    return R @ np.diag([a * a, b * b]) @ R.T


def support_offset(a, b, phi, n):
    Q = shape_matrix(a, b, phi)
    return Q @ n / np.sqrt(n @ Q @ n)


def constructed_pair(rng, aspect, delta_rel):
    """Two ellipses overlapping by an exactly known δ along a known normal n.

    c₂ = c₁ + p̃₁(n) + p̃₂(n) − δ n puts both support points on one line along n,
    δ apart, so n is the common normal and δ the depth (for δ < ρ₁ + ρ₂)."""
    b1, b2 = rng.uniform(0.5, 1.0, 2)
    a1 = b1 * rng.uniform(1.0, aspect)
    a2 = b2 * rng.uniform(1.0, aspect)
    phi1, phi2 = rng.uniform(-np.pi, np.pi, 2)
    alpha = rng.uniform(-np.pi, np.pi)
    n = np.array([np.cos(alpha), np.sin(alpha)])
    delta = delta_rel * min(b1, b2)
    c1 = rng.uniform(-5, 5, 2)
    c2 = c1 + support_offset(a1, b1, phi1, n) + support_offset(a2, b2, phi2, n) - delta * n
    return (c1, a1, b1, phi1), (c2, a2, b2, phi2), n, delta


def contact(e1, e2, alpha0=0.0, warm=False):
    (c1, a1, b1, p1), (c2, a2, b2, p2) = e1, e2
    return ellipse_contact(c1[0], c1[1], a1, b1, p1, c2[0], c2[1], a2, b2, p2, alpha0, warm)


@pytest.mark.parametrize("aspect", [1.0001, 1.5, 3.0])
@pytest.mark.parametrize("delta_rel", [1e-8, 1e-4, 1e-2, 0.1])
def test_depth_and_normal_of_constructed_pairs(aspect, delta_rel):
    rng = np.random.default_rng(int(aspect * 1000) + int(-np.log10(delta_rel)))
    worst = 0.0
    for _ in range(1500):
        e1, e2, n, delta = constructed_pair(rng, aspect, delta_rel)
        status, depth, nx, ny, px, py, alpha, its = contact(e1, e2)
        assert status == CONTACT
        assert its <= 40
        worst = max(worst, abs(depth - delta) / min(e1[2], e2[2]))
        assert nx * n[0] + ny * n[1] > 1 - 1e-9
    assert worst < 1e-10


def test_warm_start_converges_in_few_iterations():
    rng = np.random.default_rng(5)
    iterations = []
    for _ in range(1000):
        e1, e2, n, delta = constructed_pair(rng, 3.0, 1e-3)
        alpha_true = np.arctan2(n[1], n[0])
        status, depth, *_, its = contact(e1, e2, alpha_true + rng.normal(0, 1e-3), warm=True)
        assert status == CONTACT and abs(depth - delta) < 1e-10
        iterations.append(its)
    assert np.mean(iterations) <= 4


@pytest.mark.parametrize("aspect", [1.0001, 3.0])
def test_separated_pairs_are_reported(aspect):
    rng = np.random.default_rng(11)
    for _ in range(1500):
        e1, e2, n, delta = constructed_pair(rng, aspect, -rng.uniform(1e-6, 0.3))
        status, *_ = contact(e1, e2)
        assert status == SEPARATED


def test_disk_law_is_reproduced_exactly():
    rng = np.random.default_rng(2)
    for _ in range(500):
        r1, r2 = rng.uniform(0.5, 0.7, 2)
        c1 = rng.uniform(-1, 1, 2)
        theta = rng.uniform(-np.pi, np.pi)
        dist = (r1 + r2) * rng.uniform(0.9, 0.999)
        c2 = c1 + dist * np.array([np.cos(theta), np.sin(theta)])
        status, depth, nx, ny, px, py, *_ = contact(
            (c1, r1, r1, rng.uniform()), (c2, r2, r2, rng.uniform())
        )
        assert status == CONTACT
        assert depth == pytest.approx(r1 + r2 - dist, abs=1e-13)
        np.testing.assert_allclose([nx, ny], (c2 - c1) / dist, atol=1e-12)
        lever = r1 - depth / 2
        np.testing.assert_allclose([px, py], c1 + lever * (c2 - c1) / dist, atol=1e-12)


def polygon(c, a, b, phi, m):
    t = np.linspace(0, 2 * np.pi, m, endpoint=False)
    pts = np.column_stack([a * np.cos(t), b * np.sin(t)])
    R = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    return pts @ R.T + c


@pytest.mark.slow
def test_against_dense_polygons_random_configurations():
    """Random (not constructed) overlapping pairs: the depth along the returned normal from
    polygons of 200 000 vertices, the minimality of that depth over directions, and the
    contact point inside the lens."""
    rng = np.random.default_rng(7)
    checked = 0
    while checked < 300:
        b1, b2 = rng.uniform(0.5, 1.0, 2)
        a1, a2 = b1 * rng.uniform(1, 3), b2 * rng.uniform(1, 3)
        phi1, phi2 = rng.uniform(-np.pi, np.pi, 2)
        c1 = np.zeros(2)
        c2 = rng.uniform(-1, 1, 2) * (a1 + a2)
        status, depth, nx, ny, px, py, *_ = contact((c1, a1, b1, phi1), (c2, a2, b2, phi2))
        if status != CONTACT:
            continue
        checked += 1
        n = np.array([nx, ny])
        P1 = polygon(c1, a1, b1, phi1, 200_000)
        P2 = polygon(c2, a2, b2, phi2, 200_000)
        depth_poly = (P1 @ n).max() - (P2 @ n).min()
        assert depth == pytest.approx(depth_poly, abs=1e-9 * max(a1, a2))
        # no other direction gives a smaller projected overlap (n is the minimizer)
        for da in (-1e-3, 1e-3, -0.1, 0.1):
            m = np.array([np.cos(np.arctan2(ny, nx) + da), np.sin(np.arctan2(ny, nx) + da)])
            assert (P1 @ m).max() - (P2 @ m).min() >= depth - 1e-9
        # contact point inside both ellipses
        for c, a, b, phi in ((c1, a1, b1, phi1), (c2, a2, b2, phi2)):
            q = np.array([px, py]) - c
            assert q @ np.linalg.solve(shape_matrix(a, b, phi), q) <= 1 + 1e-9


def test_non_convergence_is_flagged():
    e1 = (np.zeros(2), 3.0, 1.0, 0.3)
    e2 = (np.array([1.0, 0.5]), 3.0, 1.0, -0.4)
    status, *_ = ellipse_contact(*e1[0], *e1[1:], *e2[0], *e2[1:], 0.0, False, 1e-30, 1)
    assert status == NOT_CONVERGED
