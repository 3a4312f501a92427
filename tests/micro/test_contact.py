"""Contact kernel: forces are −∂E/∂q, Newton's third law, moment balance, Coulomb, objectivity."""

import numpy as np
import pytest

from micro_worker.dem.contact.kernel import contact_forces
from micro_worker.dem.contact.laws import LAW_LINEAR_COULOMB
from micro_worker.dem.neighbors import build_pairs

from helpers import KN, KT


def evaluate(x, theta, theta_prev, radii, pairs, spring, normal, touching, law_params):
    """Call the kernel on copies; return forces, torques, stress, updated springs."""
    n = len(radii)
    force = np.zeros((n, 2))
    torque = np.zeros(n)
    stress = np.zeros((2, 2))
    spring = spring.copy()
    normal = normal.copy()
    touching = touching.copy()
    pi, pj, sh = pairs
    out = contact_forces(
        x,
        theta,
        theta_prev,
        radii,
        pi,
        pj,
        sh,
        spring,
        normal,
        touching,
        LAW_LINEAR_COULOMB,
        law_params,
        force,
        torque,
        stress,
        np.ones(len(pi)),
    )
    return force, torque, stress, spring, touching, out


def elastic_energy(x, theta, x0, theta0, radii, pairs, spring0, normal0, touching0, law_params):
    """E = Σ ½ k_n δ² + f_t² / (2 k_t), f_t the trial spring after the step q0 → q."""
    pi, pj, sh = pairs
    _, _, _, spring, touching, _ = evaluate(
        x, theta, theta0, radii, pairs, spring0, normal0, touching0, law_params
    )
    d = x[pj] - x[pi] + sh
    delta = radii[pi] + radii[pj] - np.linalg.norm(d, axis=1)
    delta = np.where(touching, delta, 0.0)
    return 0.5 * law_params[0] * np.sum(delta**2) + np.sum(spring**2) / (2 * law_params[1])


@pytest.fixture
def loaded_packing(packing64):
    """The jammed packing with random sticking springs committed at the current normals."""
    rng = np.random.default_rng(7)
    x = np.ascontiguousarray(packing64.positions)
    radii = np.asarray(packing64.radii)
    theta = rng.uniform(-1, 1, len(radii))
    pairs = build_pairs(x, radii, packing64.cell, 0.1)[:3]
    pi, pj, sh = pairs
    d = x[pj] - x[pi] + sh
    rho = np.linalg.norm(d, axis=1)
    touching = rho < radii[pi] + radii[pj]
    normal = d / rho[:, None]
    fn = KN * np.maximum(radii[pi] + radii[pj] - rho, 0)
    spring = np.where(touching, rng.uniform(-0.8, 0.8, len(pi)) * 0.5 * fn, 0.0)
    return x, theta, radii, pairs, spring, normal, touching


def _cross(a, b):
    return a[0] * b[1] - a[1] * b[0]


def test_forces_are_energy_gradient(loaded_packing):
    x0, theta0, radii, pairs, spring, normal, touching = loaded_packing
    assert touching.sum() > 50
    law = np.array([KN, KT, 1e9])  # sticking
    force, torque, *_ = evaluate(x0, theta0, theta0, radii, pairs, spring, normal, touching, law)
    h = 1e-7
    rng = np.random.default_rng(1)
    for i in rng.choice(len(radii), 12, replace=False):
        for comp in range(3):
            xp, xm = x0.copy(), x0.copy()
            tp, tm = theta0.copy(), theta0.copy()
            if comp < 2:
                xp[i, comp] += h
                xm[i, comp] -= h
            else:
                tp[i] += h
                tm[i] -= h
            ep = elastic_energy(xp, tp, x0, theta0, radii, pairs, spring, normal, touching, law)
            em = elastic_energy(xm, tm, x0, theta0, radii, pairs, spring, normal, touching, law)
            fd = -(ep - em) / (2 * h)
            analytic = force[i, comp] if comp < 2 else torque[i]
            scale = np.abs(force).max()
            assert fd == pytest.approx(analytic, abs=1e-6 * scale), (i, comp)


def test_newton_third_law_and_moment_balance(loaded_packing):
    x0, theta0, radii, pairs, spring, normal, touching = loaded_packing
    law = np.array([KN, KT, 0.5])
    # move and rotate a little so springs change (and some slide)
    rng = np.random.default_rng(3)
    x = x0 + rng.normal(0, 1e-3, x0.shape)
    theta = theta0 + rng.normal(0, 1e-3, theta0.shape)
    force, torque, stress, *_ = evaluate(
        x, theta, theta0, radii, pairs, spring, normal, touching, law
    )
    scale = np.abs(force).max()
    np.testing.assert_allclose(force.sum(axis=0), 0.0, atol=1e-10 * scale * len(radii))
    # pair by pair: f_i + f_j = 0 and x_i × f_i + x_j' × f_j + m_i + m_j = 0 (x_j' the image)
    pi, pj, sh = pairs
    for k in np.flatnonzero(touching)[:40]:
        one = tuple(a[k : k + 1] for a in pairs)
        f, m, *_ = evaluate(
            x,
            theta,
            theta0,
            radii,
            one,
            spring[k : k + 1],
            normal[k : k + 1],
            touching[k : k + 1],
            law,
        )
        i, j = pi[k], pj[k]
        xj = x[j] + sh[k]
        np.testing.assert_allclose(f[i] + f[j], 0.0, atol=1e-9 * scale)
        moment = _cross(x[i], f[i]) + _cross(xj, f[j]) + m[i] + m[j]
        assert abs(moment) < 1e-9 * scale * np.abs(x).max()


def two_disks(gap, r=1.0):
    x = np.array([[0.0, 0.0], [2 * r - gap, 0.0]])
    pairs = (np.array([0]), np.array([1]), np.zeros((1, 2)))
    return x, np.full(2, r), pairs


def test_no_tension_and_spring_reset():
    x, radii, pairs = two_disks(gap=-0.01)  # separated
    law = np.array([KN, KT, 0.5])
    f, m, _, spring, touching, out = evaluate(
        x,
        np.zeros(2),
        np.zeros(2),
        radii,
        pairs,
        np.array([3.0]),
        np.array([[1.0, 0.0]]),
        np.array([True]),
        law,
    )
    assert np.all(f == 0) and np.all(m == 0)
    assert spring[0] == 0.0 and not touching[0] and out.n_contacts == 0


def test_coulomb_cap_and_slip_is_kept():
    delta = 1e-3
    x0, radii, pairs = two_disks(gap=delta)
    law = np.array([KN, KT, 0.5])
    cap0 = 0.5 * KN * delta
    spring = np.zeros(1)
    normal = np.array([[1.0, 0.0]])
    touching = np.array([True])
    x = x0.copy()

    def step(x_new, spring, normal, touching):
        f, m, _, spring, touching, _ = evaluate(
            x_new, np.zeros(2), np.zeros(2), radii, pairs, spring, normal, touching, law
        )
        d = x_new[1] - x_new[0]
        return f, spring, (d / np.linalg.norm(d))[None], touching, KN * (2 - np.linalg.norm(d))

    # slide disk 1 along +t = +y by 5x the elastic range, in 100 steps
    for _ in range(100):
        x[1, 1] += 5 * cap0 / KT / 100
        f, spring, normal, touching, fn = step(x, spring, normal, touching)
    assert spring[0] < 0  # resists the slip
    assert spring[0] == pytest.approx(-0.5 * fn, rel=1e-12)  # at the (current) cap
    assert np.hypot(*f[1]) == pytest.approx(np.hypot(fn, spring[0]), rel=1e-12)
    # move back by half the elastic range: elastic unloading from the cap, slip is kept
    u_back = 0.5 * cap0 / KT
    x[1, 1] -= u_back
    f, spring_back, normal, touching, fn = step(x, spring, normal, touching)
    # measured 3.2e-6 (the normal turns while the disk moves along y); a lever arm of
    # r_i + r_j instead of the centre distance d_n in Δu_t = d_n Δα is 5e-4 off
    assert spring_back[0] == pytest.approx(spring[0] + KT * u_back, rel=1.5e-5)
    assert abs(spring_back[0]) < 0.5 * fn


def test_rigid_rotation_is_objective(loaded_packing):
    """Rotating centres, images and rotations by φ rotates forces and keeps the springs."""
    x0, theta0, radii, pairs, spring, normal, touching = loaded_packing
    law = np.array([KN, KT, 0.5])
    force0, torque0, stress0, spring0, *_ = evaluate(
        x0, theta0, theta0, radii, pairs, spring, normal, touching, law
    )
    phi = 0.6
    R = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    pi, pj, sh = pairs
    rotated_pairs = (pi, pj, sh @ R.T)
    force1, torque1, stress1, spring1, *_ = evaluate(
        x0 @ R.T, theta0 + phi, theta0, radii, rotated_pairs, spring, normal, touching, law
    )
    scale = np.abs(force0).max()
    np.testing.assert_allclose(spring1, spring0, atol=1e-9 * scale)
    np.testing.assert_allclose(force1, force0 @ R.T, atol=1e-9 * scale)
    np.testing.assert_allclose(torque1, torque0, atol=1e-9 * scale)
    np.testing.assert_allclose(stress1, R @ stress0 @ R.T, atol=1e-9 * np.abs(stress0).max())
