"""Relaxation: equilibrium reached and verified independently, minimum energy, path behaviour,
flags."""

import numpy as np
import pytest
from scipy.optimize import minimize

from micro_worker.dem.homogenize import branch_vectors, contact_force_vectors, love_weber_stress
from micro_worker.dem.loading import run_path, simple_shear_path
from micro_worker.dem.neighbors import build_pairs
from micro_worker.dem.relax import MAX_ITER, LinearCoulomb, RelaxParams, relax

from helpers import KN, KT, shear, stored_case


def unbalanced_ratio(state, contact):
    """Independent (numpy) unbalanced-force ratio of a state from its committed springs."""
    f = contact_force_vectors(state, contact)  # on i by j
    l = branch_vectors(state)
    pairs = state.contact_pairs
    rho = np.linalg.norm(l, axis=1)
    delta = state.radii[pairs[:, 0]] + state.radii[pairs[:, 1]] - rho
    net = np.zeros((state.n_particles, 2))
    np.add.at(net, pairs[:, 0], f)
    np.add.at(net, pairs[:, 1], -f)
    torque = np.zeros(state.n_particles)
    np.add.at(torque, pairs[:, 0], -(state.radii[pairs[:, 0]] - delta / 2) * state.contact_spring)
    np.add.at(torque, pairs[:, 1], -(state.radii[pairs[:, 1]] - delta / 2) * state.contact_spring)
    res = np.hypot(np.linalg.norm(net, axis=1), torque / state.radii).mean()
    return res / np.linalg.norm(f, axis=1).mean()


def test_converged_increments_are_in_equilibrium(packing64, frictional):
    state = packing64
    for k in range(1, 6):
        res = relax(state, shear(1e-3 * k), frictional)
        assert res.converged, res.flags
        assert res.unbalanced < frictional.tol
        assert unbalanced_ratio(res.state, frictional.contact) < frictional.tol
        # the stress is the Love–Weber sum of the committed contacts (independent formula)
        np.testing.assert_allclose(
            love_weber_stress(res.state, frictional.contact),
            res.sigma,
            rtol=1e-10,
            atol=1e-10 * np.abs(res.sigma).max(),
        )
        # moment equilibrium makes the raw contact sum symmetric
        assert res.sigma_skew < 10 * frictional.tol
        # Coulomb holds for every committed spring
        pairs = res.state.contact_pairs
        delta = (
            res.state.radii[pairs[:, 0]]
            + res.state.radii[pairs[:, 1]]
            - np.linalg.norm(branch_vectors(res.state), axis=1)
        )
        assert np.all(np.abs(res.state.contact_spring) <= 0.5 * KN * (delta + 1e-12))
        state = res.state


def test_input_state_is_not_modified(packing64, frictional):
    before = packing64.replace()
    res = relax(packing64, shear(2e-3), frictional)
    assert res.converged
    assert packing64.equals(before)
    assert not res.state.equals(packing64)
    assert np.array_equal(res.state.F, shear(2e-3))


def test_failure_is_flagged_not_returned(packing64, frictional):
    res = relax(packing64, shear(5e-3), frictional.with_(max_iter=5))
    assert res.status & MAX_ITER and not res.converged
    assert "max_iterations" in res.flags
    assert np.all(np.isnan(res.sigma)) and np.all(np.isnan(res.P))
    assert res.state is packing64
    path = run_path(packing64, simple_shear_path(5e-3, 2), frictional.with_(max_iter=5))
    assert path.status == "failed" and "max_iterations" in path.message


# ------------------------------------------------------------ frictionless minimum
def _energy_and_gradient(q, radii, pairs):
    x = q.reshape(-1, 2)
    pi, pj, sh = pairs
    d = x[pj] - x[pi] + sh
    rho = np.linalg.norm(d, axis=1)
    delta = np.maximum(radii[pi] + radii[pj] - rho, 0.0)
    energy = 0.5 * KN * np.sum(delta**2)
    g = (KN * delta / rho)[:, None] * d  # dE/dx_i = +k δ n, dE/dx_j = −k δ n
    grad = np.zeros_like(x)
    np.add.at(grad, pi, g)
    np.add.at(grad, pj, -g)
    return energy, grad.ravel()


def test_fire_reaches_the_lbfgs_minimum(packing64):
    params = RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=0.0), tol=1e-9, stress_tol=1e-9)
    F = shear(1e-3)  # small enough to stay in the start's basin (at 3e-3 the packing rearranges)
    res = relax(packing64, F, params)
    assert res.converged
    # independent minimizer from the same affine start
    h = F @ packing64.H
    x0 = packing64.positions @ F.T
    radii = np.asarray(packing64.radii)
    pairs = build_pairs(np.ascontiguousarray(x0), radii, h, 0.5)[:3]
    opt = minimize(
        _energy_and_gradient,
        x0.ravel(),
        args=(radii, pairs),
        jac=True,
        method="L-BFGS-B",
        options={"gtol": 1e-12, "ftol": 1e-16, "maxiter": 50000, "maxcor": 50},
    )
    e_fire = _energy_and_gradient(
        np.ascontiguousarray(res.state.positions).ravel(),
        radii,
        build_pairs(np.ascontiguousarray(res.state.positions), radii, h, 0.5)[:3],
    )[0]
    assert e_fire == pytest.approx(opt.fun, rel=1e-10)
    # same stress: σ = (1/|v|) Σ f ⊗ l at the L-BFGS minimum
    x = opt.x.reshape(-1, 2)
    pi, pj, sh = pairs
    d = x[pj] - x[pi] + sh
    rho = np.linalg.norm(d, axis=1)
    fn = KN * np.maximum(radii[pi] + radii[pj] - rho, 0.0)
    sigma = -np.einsum("c,ci,cj->ij", fn / rho, d, d) / np.linalg.det(h)
    np.testing.assert_allclose(res.sigma, sigma, rtol=1e-5, atol=1e-5 * np.abs(sigma).max())


def test_frictionless_result_independent_of_increment_size(packing64):
    params = RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=0.0), tol=1e-8, stress_tol=1e-8)
    one = run_path(packing64, simple_shear_path(2e-3, 1), params)
    ten = run_path(packing64, simple_shear_path(2e-3, 10), params)
    assert one.status == ten.status == "done"
    s1, s10 = np.array(one.sigma[-1]), np.array(ten.sigma[-1])
    np.testing.assert_allclose(s1, s10, rtol=1e-5, atol=1e-5 * np.abs(s1).max())


def test_frictional_curve_converged_in_tol(packing256, frictional):
    path = simple_shear_path(4e-3, 20)
    loose = run_path(packing256, path, frictional)
    tight = run_path(packing256, path, frictional.with_(tol=frictional.tol / 10))
    assert loose.status == tight.status == "done"
    s_loose = np.array(loose.sigma)[:, 0, 1]
    s_tight = np.array(tight.sigma)[:, 0, 1]
    assert np.max(np.abs(s_loose - s_tight)) < 0.01 * np.max(np.abs(s_tight))
    assert s_tight[-1] > 0  # positive shear stress for positive shear


@pytest.mark.parametrize("method", ["fire", "damped"])
def test_methods_agree(packing64, frictional, method):
    """FIRE and damped dynamics relax to the same curve (friction: within 1 %)."""
    path = simple_shear_path(3e-3, 10)
    ref = run_path(packing64, path, frictional.with_(tol=1e-5))
    other = run_path(packing64, path, frictional.with_(method=method, tol=1e-5))
    assert other.status == "done"
    a, b = np.array(ref.sigma)[:, 0, 1], np.array(other.sigma)[:, 0, 1]
    assert np.max(np.abs(a - b)) < 0.01 * np.max(np.abs(a))


# ------------------------------------------------------------ objectivity
def rotation(phi):
    return np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])


def test_superposed_rotation(packing64, frictional):
    """P(R F) = R P(F): a rigid rotation of a relaxed state is again in equilibrium."""
    F = shear(4e-3)
    base = run_path(packing64, simple_shear_path(4e-3, 4), frictional).final_state
    res = relax(base, F, frictional)
    R = rotation(0.7)
    rot = relax(base, R @ F, frictional)
    assert rot.converged
    assert rot.iterations == 0  # already in equilibrium
    np.testing.assert_allclose(rot.P, R @ res.P, rtol=1e-9, atol=1e-9 * np.abs(res.P).max())
    np.testing.assert_allclose(rot.sigma, R @ res.sigma @ R.T, atol=1e-9 * np.abs(res.sigma).max())


def test_rotated_load_path(packing64, frictional):
    """The whole path R F(γ), frictional: P_rot = R P within the relaxation tolerance."""
    R = rotation(-1.1)
    path = simple_shear_path(3e-3, 6)
    ref = run_path(packing64, path, frictional)
    start = relax(packing64, R, frictional)
    assert start.converged
    rot = run_path(start.state, np.einsum("ij,kjl->kil", R, path), frictional)
    assert ref.status == rot.status == "done"
    P_ref = np.array(ref.P)
    P_rot = np.array(rot.P)
    expected = np.einsum("ij,kjl->kil", R, P_ref)
    assert np.max(np.abs(P_rot - expected)) < 2e-3 * np.abs(P_ref).max()


def test_backsteps_do_not_corrupt_sticking_springs(packing64):
    """With sticking contacts the springs are, up to terms of order δ/r (the incremental
    law with lever arms r − δ/2 is not exactly integrable), a function of the final
    configuration: FIRE (many back-steps and velocity resets) and damped dynamics, which
    take very different paths, must agree to that order (δ/r ~ 1e-3 here)."""
    params = RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=1e9), tol=1e-7, stress_tol=1e-7)
    path = simple_shear_path(2e-3, 4)
    fire = run_path(packing64, path, params)
    damped = run_path(packing64, path, params.with_(method="damped"))
    assert fire.status == damped.status == "done"
    a, b = np.array(fire.sigma), np.array(damped.sigma)
    assert np.max(np.abs(a - b)) < 3e-3 * np.abs(a).max()


def test_frictionless_relaxation_lowers_the_energy(packing64):
    """The relaxed configuration has no more elastic energy than the affine start."""
    params = RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=0.0), tol=1e-8, stress_tol=1e-8)
    for gamma in (1e-3, 5e-3, 2e-2):
        F = shear(gamma)
        h = F @ packing64.H
        radii = np.asarray(packing64.radii)
        x_affine = np.ascontiguousarray(packing64.positions @ F.T)
        e_affine = _energy_and_gradient(
            x_affine.ravel(), radii, build_pairs(x_affine, radii, h, 0.5)[:3]
        )[0]
        res = relax(packing64, F, params)
        assert res.converged
        x = np.ascontiguousarray(res.state.positions)
        e_relaxed = _energy_and_gradient(x.ravel(), radii, build_pairs(x, radii, h, 0.5)[:3])[0]
        assert e_relaxed < e_affine


def test_cut_back_halves_a_failing_increment_and_equals_the_refined_path(packing64, frictional):
    """An increment too large for the relaxation (the affine map alone overlaps beyond the
    limit) fails without cut-back; with cut-back it is relaxed in halves, and the result is
    exactly that of the path refined at the same points."""
    from micro_worker.dem.loading import relax_increment

    big = shear(0.3)
    res, _, fractions, cutbacks = relax_increment(packing64, big, frictional, max_cutbacks=0)
    assert not res.converged and "overlap" in res.flags and fractions == [] and cutbacks == 0
    res, its, fractions, cutbacks = relax_increment(packing64, big, frictional, max_cutbacks=4)
    assert res.converged and len(fractions) >= 2 and cutbacks >= 1
    assert fractions[-1] == 1.0 and np.all(np.diff(fractions) > 0)
    assert min(np.diff([0.0] + fractions)) >= 1.0 / 2**4  # the floor is respected
    assert np.allclose(res.state.F, big)
    refined = run_path(
        packing64, np.array([np.eye(2)] + [shear(0.3 * f) for f in fractions]), frictional
    )
    direct = run_path(packing64, np.array([np.eye(2), big]), frictional, max_cutbacks=4)
    assert refined.status == "done" and direct.status == "done"
    assert direct.cutbacks == cutbacks and direct.substeps[1] == len(fractions)
    assert np.array_equal(refined.final_state.positions, direct.final_state.positions)
    assert np.array_equal(refined.sigma[-1], direct.sigma[-1])
    # the floor reached: reported, not silent
    tiny = run_path(packing64, np.array([np.eye(2), shear(0.6)]), frictional, max_cutbacks=1)
    assert tiny.status == "failed" and "cut-backs" in tiny.message


# --------------------------------------------------------------- fallback method
def test_fire_cycle_is_retried_by_damped_dynamics():
    state, F = stored_case("fire_cycle.h5")  # FIRE cycles there per iteration
    params = RelaxParams(contact=LinearCoulomb(kn=1e5, kt=5e4, mu=0.5), max_iter=20_000)
    fire = relax(state, F, params)
    assert fire.status == MAX_ITER and fire.method == "fire"
    assert fire.unbalanced > 10 * params.tol  # a cycle, not a slow approach
    damped = relax(state, F, params.with_(method="damped"))
    assert damped.converged
    retried = relax(state, F, params.with_(fallback="damped"))
    assert retried.converged and retried.method == "damped"
    assert retried.iterations == params.max_iter + damped.iterations
    np.testing.assert_array_equal(retried.sigma, damped.sigma)
    np.testing.assert_array_equal(retried.state.positions, damped.state.positions)
    # the retry starts from the same committed state: equilibrium in a state near the input
    assert retried.n_contacts >= 0.9 * state.contact_pairs.shape[0]


def test_fallback_is_unused_when_the_method_converges(packing64, frictional):
    params = frictional
    F = shear(0.002)
    plain = relax(packing64, F, params)
    with_fallback = relax(packing64, F, params.with_(fallback="damped"))
    assert plain.converged and with_fallback.method == "fire"
    assert with_fallback.iterations == plain.iterations
    np.testing.assert_array_equal(with_fallback.sigma, plain.sigma)


@pytest.mark.parametrize("bad", ["fire", "newton"])
def test_fallback_must_be_another_method(bad):
    with pytest.raises(ValueError, match="fallback"):
        RelaxParams(method="fire", fallback=bad)
