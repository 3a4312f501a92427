"""Stability where methods fail: time steps beyond 2/ω_max are detected, never returned as
stress."""

import numpy as np
import pytest

from micro_worker.dem.neighbors import build_pairs
from micro_worker.dem.relax import DampedParams, FireParams, relax
from micro_worker.dem.stability import critical_time_step, stiffness_matrix

from helpers import shear


@pytest.fixture(scope="module")
def sheared(packing64):
    from micro_worker.dem.relax import LinearCoulomb, RelaxParams

    params = RelaxParams(contact=LinearCoulomb(kn=1e5, kt=5e4, mu=0.5))
    res = relax(packing64, shear(2e-3), params)
    assert res.converged
    return res.state, params, critical_time_step(res.state, params)


def test_stiffness_is_positive_semidefinite_and_matches_analytic_bound(sheared):
    state, params, dt_crit = sheared
    K = stiffness_matrix(state, params)
    lam = np.linalg.eigvalsh(0.5 * (K + K.T))
    # 3 zero modes at most are negative by round-off; the largest is bounded by Gershgorin
    assert lam.min() > -1e-6 * lam.max()
    assert lam.max() <= np.abs(K).sum(axis=1).max() * (1 + 1e-12)
    # a single contact's largest eigenvalue 2 k_n bounds ω_max from below
    assert lam.max() >= 2 * params.contact.kn


def _contact_stiffness(state, kn, kt):
    """Material stiffness Σ_c k_n b_n b_nᵀ + k_t b_t b_tᵀ of the touching sticking contacts in
    q = (x, y, ψ = r θ), assembled here from the contact geometry: Δu_n = n·(Δx_j − Δx_i),
    Δu_t = t·(Δx_j − Δx_i) − (l_i/r_i) Δψ_i − (l_j/r_j) Δψ_j, l = r − δ/2.  It leaves out the
    geometric terms (f/d, a fraction δ/d ≈ 1e-3 of it)."""
    x = np.ascontiguousarray(state.positions)
    r = np.asarray(state.radii, dtype=float)
    n = len(r)
    pi, pj, sh = build_pairs(x, r, state.cell, 0.1 * r.min())[:3]
    K = np.zeros((3 * n, 3 * n))
    contacts = 0
    for i, j, s in zip(pi, pj, sh, strict=True):
        d = x[j] + s - x[i]
        rho = np.linalg.norm(d)
        if rho >= r[i] + r[j]:
            continue
        contacts += 1
        normal = d / rho
        t = np.array([-normal[1], normal[0]])
        delta = r[i] + r[j] - rho
        bn = np.zeros(3 * n)
        bt = np.zeros(3 * n)
        bn[3 * i : 3 * i + 2], bn[3 * j : 3 * j + 2] = -normal, normal
        bt[3 * i : 3 * i + 2], bt[3 * j : 3 * j + 2] = -t, t
        bt[3 * i + 2] = -(r[i] - delta / 2) / r[i]
        bt[3 * j + 2] = -(r[j] - delta / 2) / r[j]
        K += kn * np.outer(bn, bn) + kt * np.outer(bt, bt)
    return K, contacts


def test_critical_step_is_that_of_the_contact_network(sheared):
    """Δt_crit = 2/ω_max against the largest eigenvalue of the stiffness assembled from the
    contacts (not the kernel): measured 2.0e-4 apart (the geometric terms), K itself 1.3e-3."""
    state, params, dt_crit = sheared
    K_ana, contacts = _contact_stiffness(state, params.contact.kn, params.contact.kt)
    assert contacts == len(state.contact_pairs) > 64
    K = stiffness_matrix(state, params)
    assert np.abs(K - K_ana).max() < 5e-3 * np.abs(K_ana).max()
    lam_max = np.linalg.eigvalsh(K_ana).max()
    assert dt_crit == pytest.approx(2 / np.sqrt(lam_max), rel=1e-3)


def test_default_steps_are_inside_the_limit(sheared):
    state, params, dt_crit = sheared
    assert params.time_step() < 0.7 * dt_crit
    assert params.with_(method="damped").time_step() < 0.7 * dt_crit


@pytest.mark.parametrize("factor", [1.05, 1.5, 3.0])
def test_damped_beyond_limit_is_flagged(sheared, factor):
    state, params, dt_crit = sheared
    tc = params.contact.contact_time()
    res = relax(
        state,
        shear(2.5e-3),
        params.with_(method="damped", damped=DampedParams(dt_factor=factor * dt_crit / tc)),
    )
    assert not res.converged
    assert set(res.flags) & {"unstable", "overlap", "not_finite"}
    assert np.all(np.isnan(res.sigma)) and res.state is state


def test_damped_inside_its_limit_converges(sheared):
    """Cundall damping scales a decelerating force by (1 + λ): stable for Δt < 2/(ω √(1+λ))."""
    state, params, dt_crit = sheared
    tc = params.contact.contact_time()
    lam = 0.7
    dt = 0.9 * dt_crit / np.sqrt(1 + lam)
    res = relax(
        state,
        shear(2.5e-3),
        params.with_(method="damped", damped=DampedParams(dt_factor=dt / tc, damping=lam)),
    )
    assert res.converged, res.flags


@pytest.mark.parametrize("factor", [1.2, 2.0, 4.0])
def test_fire_without_cutback_beyond_limit_is_flagged(sheared, factor):
    state, params, dt_crit = sheared
    tc = params.contact.contact_time()
    fire = FireParams(
        dt_max_factor=factor * dt_crit / tc, dt_start_factor=1.0, dt_min_factor=1.0, limit_dt=False
    )
    res = relax(state, shear(2.5e-3), params.with_(fire=fire))
    assert not res.converged
    assert set(res.flags) & {"unstable", "overlap", "not_finite", "fire_stalled"}
    assert np.all(np.isnan(res.sigma))


def test_fire_inside_limit_converges(sheared):
    state, params, dt_crit = sheared
    tc = params.contact.contact_time()
    fire = FireParams(dt_max_factor=0.9 * dt_crit / tc, limit_dt=False)
    assert relax(state, shear(2.5e-3), params.with_(fire=fire)).converged


@pytest.mark.parametrize("factor", [1.5, 3.0, 10.0])
def test_fire_step_beyond_limit_is_capped(sheared, factor):
    """A Δt_max beyond the limit is cut back to the guaranteed-stable step: same answer."""
    state, params, dt_crit = sheared
    tc = params.contact.contact_time()
    ref = relax(state, shear(2.5e-3), params.with_(tol=1e-6))
    fire = FireParams(dt_max_factor=factor * dt_crit / tc, dt_start_factor=1.0)
    res = relax(state, shear(2.5e-3), params.with_(fire=fire, tol=1e-6))
    assert res.converged, res.flags
    assert res.time_step > dt_crit > res.dt_limit
    np.testing.assert_allclose(res.sigma, ref.sigma, atol=2e-3 * np.abs(ref.sigma).max())


def test_dt_limit_is_a_lower_bound_of_the_true_limit(sheared):
    state, params, dt_crit = sheared
    res = relax(state, shear(2.5e-3), params)
    assert 0.4 * dt_crit < res.dt_limit <= dt_crit
