"""Analytic moduli of a perfect triangular lattice of equal disks (affine by symmetry)."""

import numpy as np
import pytest

from micro_worker.dem.relax import LinearCoulomb, RelaxParams, relax

from helpers import KN, KT, shear, triangular_lattice

R = 1.0
OVERLAP0 = 1e-3
SPACING = 2 * R - OVERLAP0


def lattice_pressure(spacing):
    """p = √3 k_n δ / a: 3 bonds per particle of area (√3/2) a², Σ n⊗n = 3/2 I."""
    return np.sqrt(3) * KN * (2 * R - spacing) / spacing


@pytest.fixture(scope="module")
def lattice_params():
    # μ large: no sliding; tight tolerances so the error is the model's, not the solver's
    return RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=10.0), tol=1e-10, stress_tol=1e-10)


@pytest.fixture(scope="module")
def relaxed_lattice(lattice_params):
    res = relax(triangular_lattice(8, 8, R, SPACING), np.eye(2), lattice_params)
    assert res.converged
    return res


def test_initial_pressure_and_sign(relaxed_lattice):
    p0 = lattice_pressure(SPACING)
    sigma = relaxed_lattice.sigma
    assert relaxed_lattice.n_contacts == 3 * 64
    # compression is negative (tension-positive convention)
    np.testing.assert_allclose(sigma, -p0 * np.eye(2), rtol=1e-10, atol=1e-9 * p0)


@pytest.mark.parametrize("method", ["fire", "damped"])
def test_shear_modulus(relaxed_lattice, lattice_params, method):
    """σ12 = μγ with μ = (√3/4)(k_n + k_t) − (3/4) p₀ (initial-stress term)."""
    gamma = 1e-4
    p0 = lattice_pressure(SPACING)
    mu_analytic = np.sqrt(3) / 4 * (KN + KT) - 0.75 * p0
    res = relax(relaxed_lattice.state, shear(gamma), lattice_params.with_(method=method))
    assert res.converged, res.flags
    assert res.sigma[0, 1] / gamma == pytest.approx(mu_analytic, rel=2e-3)
    # and much tighter in fact: the lattice deforms affinely
    assert res.sigma[0, 1] / gamma == pytest.approx(mu_analytic, rel=1e-6)


def test_frictionless_shear_modulus(relaxed_lattice):
    """With μ = 0 the tangential springs carry nothing: μ = (√3/4) k_n − (3/4) p₀."""
    gamma = 1e-4
    p0 = lattice_pressure(SPACING)
    params = RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=0.0), tol=1e-10, stress_tol=1e-10)
    res = relax(relaxed_lattice.state, shear(gamma), params)
    assert res.converged
    assert res.sigma[0, 1] / gamma == pytest.approx(np.sqrt(3) / 4 * KN - 0.75 * p0, rel=1e-6)


@pytest.mark.parametrize("strain", [1e-4, -1e-4, 2e-4])
def test_isotropic_strain(relaxed_lattice, lattice_params, strain):
    """Under F = (1+ε) I: p = √3 k_n (2r − a)/a with a = (1+ε) a₀ (exact, finite strain)."""
    F = (1 + strain) * np.eye(2)
    res = relax(relaxed_lattice.state, F, lattice_params)
    assert res.converged
    p = lattice_pressure((1 + strain) * SPACING)
    np.testing.assert_allclose(res.sigma, -p * np.eye(2), rtol=1e-8, atol=1e-8 * p)
    # P = J σ F^-T
    np.testing.assert_allclose(res.P, (1 + strain) ** 2 * res.sigma / (1 + strain), rtol=1e-12)
