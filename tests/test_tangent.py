"""Homogenized tangent: condensation against finite differences and the lattice modulus."""
import numpy as np
import pytest

from micro_worker.frame import build_frame
from micro_worker.relax import BoundaryParams, LinearCoulomb, RelaxParams, relax
from micro_worker.tangent import condensed_tangent, fd_tangent
from conftest import KN, KT, shear, triangular_lattice

STICK = RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=1e9), tol=1e-9, stress_tol=1e-9)


def test_condensed_equals_finite_differences(packing64):
    res = relax(packing64, shear(1e-3), STICK, tangent="condensed")
    assert res.converged and res.A.shape == (2, 2, 2, 2)
    A_fd = fd_tangent(res.state, STICK)
    assert np.max(np.abs(res.A - A_fd)) < 0.01 * np.max(np.abs(A_fd))
    # major symmetry of a hyperelastic-like sticking state holds approximately
    A4 = res.A.reshape(4, 4)
    assert np.max(np.abs(A4 - A4.T)) < 0.05 * np.abs(A4).max()


def test_condensed_tangent_of_the_lattice_is_analytic():
    r, spacing = 1.0, 2.0 - 1e-3
    state = relax(triangular_lattice(8, 8, r, spacing), np.eye(2), STICK).state
    A, info = condensed_tangent(state, STICK)
    p0 = np.sqrt(3) * KN * 1e-3 / spacing
    mu = np.sqrt(3) / 4 * (KN + KT) - 0.75 * p0
    assert A[0, 1, 0, 1] == pytest.approx(mu, rel=1e-4)  # ∂P12/∂F12 = ∂σ12/∂γ at F = I
    assert info["dofs"] == 3 * 64


def test_fd_tangent_with_a_frame(packing64):
    framed, frame = build_frame(packing64)
    params = STICK.with_(tol=1e-8, stress_tol=1e-8,
                         boundary=BoundaryParams(bc="P", eps_f_factor=1000.0))
    res = relax(framed, np.eye(2), params, frame=frame, tangent="fd")
    periodic = relax(packing64, np.eye(2), STICK, tangent="condensed")
    assert np.max(np.abs(res.A - periodic.A)) < 0.02 * np.max(np.abs(periodic.A))
    with pytest.raises(ValueError, match="periodic cell only"):
        relax(framed, np.eye(2), params, frame=frame, tangent="condensed")
