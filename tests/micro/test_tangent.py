"""Homogenized tangent: condensation against finite differences and the lattice modulus."""

import numpy as np
import pytest

from micro_worker.dem.frame import build_frame
from micro_worker.dem.relax import BoundaryParams, LinearCoulomb, RelaxParams, fd_tangent, relax
from micro_worker.dem.tangent import condensed_tangent, linearization

from helpers import KN, KT, shear, triangular_lattice

STICK = RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=1e9), tol=1e-9, stress_tol=1e-9)


def test_condensed_equals_finite_differences(packing64):
    res = relax(packing64, shear(1e-3), STICK, tangent="condensed")
    assert res.converged and res.A.shape == (2, 2, 2, 2)
    A_fd = fd_tangent(res.state, STICK)
    # measured 9.6e-7; the initial-stress term (∂(J F⁻ᵀ)/∂F at fixed σ) is 1.7e-3 of |A|:
    # dropping it or flipping its sign must fail this
    err = _rel(res.A, A_fd)
    assert err < 5e-6, err
    # major symmetry of a hyperelastic-like sticking state holds to the relax noise
    # (measured 6.7e-5)
    A4 = res.A.reshape(4, 4)
    asym = float(np.max(np.abs(A4 - A4.T)) / np.abs(A4).max())
    assert asym < 3e-4, asym


def test_condensed_tangent_of_the_lattice_is_analytic():
    r, spacing = 1.0, 2.0 - 1e-3
    state = relax(triangular_lattice(8, 8, r, spacing), np.eye(2), STICK).state
    A, info = condensed_tangent(state, STICK)
    p0 = np.sqrt(3) * KN * 1e-3 / spacing
    mu = np.sqrt(3) / 4 * (KN + KT) - 0.75 * p0
    assert A[0, 1, 0, 1] == pytest.approx(mu, rel=1e-4)  # ∂P12/∂F12 = ∂σ12/∂γ at F = I
    assert info["dofs"] == 3 * 64


def _rel(A, B):
    """max |A − B| / max |B|."""
    return float(np.max(np.abs(A - B)) / np.max(np.abs(B)))


def _framed(bc, eps=100.0, base=STICK):
    return base.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=eps), max_iter=300_000)


@pytest.fixture(scope="module")
def framed64(packing64):
    return build_frame(packing64)


@pytest.fixture(scope="module")
def sheared(packing64, framed64):
    """Relaxed states at F12 = 1e-3 (sticking contacts, tol 1e-9), per constraint, on demand."""
    cache = {}

    def get(bc):
        if bc not in cache:
            if bc == "periodic":
                res = relax(packing64, shear(1e-3), STICK)
                cache[bc] = (res, STICK, None)
            else:
                framed, frame = framed64
                params = _framed(bc)
                r0 = relax(framed, np.eye(2), params, frame=frame)
                assert r0.converged, r0.flags
                res = relax(r0.state, shear(1e-3), params, frame=frame)
                cache[bc] = (res, params, frame)
            assert cache[bc][0].converged, cache[bc][0].flags
        return cache[bc]

    return get


@pytest.fixture(scope="module")
def sliding(packing64):
    """μ = 0.1, sheared in five increments of 2e-4: some contacts at the Coulomb limit."""
    params = RelaxParams(
        contact=LinearCoulomb(kn=KN, kt=KT, mu=0.1), tol=1e-9, stress_tol=1e-9, max_iter=300_000
    )
    res = relax(packing64, np.eye(2), params)
    for k in range(1, 6):
        res = relax(res.state, shear(2e-4 * k), params)
        assert res.converged, res.flags
    return res, params


def test_fd_tangent_with_a_frame(packing64, framed64):
    framed, frame = framed64
    params = STICK.with_(
        tol=1e-8, stress_tol=1e-8, boundary=BoundaryParams(bc="P", eps_f_factor=1000.0)
    )
    res = relax(framed, np.eye(2), params, frame=frame, tangent="fd")
    periodic = relax(packing64, np.eye(2), STICK, tangent="condensed")
    # the penalty error at ε_f = 1000 k_n: measured 1.9e-4
    err = _rel(res.A, periodic.A)
    assert err < 6e-4, err
    # the condensed tangent of the frame (relax passes the frame through) is the FD one
    condensed = relax(framed, np.eye(2), params, frame=frame, tangent="condensed")
    err = _rel(condensed.A, res.A)  # measured 5.4e-5 (FD of relaxations to tol 1e-8)
    assert err < 3e-4, err


@pytest.mark.parametrize("bc", ["D", "P", "S"])
def test_condensed_equals_finite_differences_on_a_frame(sheared, bc):
    """D, P, S on the 64-disk packing: condensation (penalties and ties, every copy a degree
    of freedom, support-force stress) against central differences of relaxations (measured:
    2e-6 to 6e-6)."""
    res, params, frame = sheared(bc)
    A, info = condensed_tangent(res.state, params, frame=frame)
    A_fd = fd_tangent(res.state, params, frame=frame)
    err = _rel(A, A_fd)  # measured 3.5e-6 (D), 5.8e-6 (P), 3.2e-6 (S)
    assert err < 3e-5, err
    # the packing has rattlers: their modes are regularized, not an error
    assert info["rattlers"] > 0 and info["zero_modes"] >= 3 * info["rattlers"]
    assert info["dofs"] == 3 * res.state.n_particles  # every copy: x, y, ψ
    assert info["sliding"] == 0
    # relax(..., tangent="condensed") on a frame gives the same A
    again = relax(res.state, res.state.F, params, frame=frame, tangent="condensed")
    assert _rel(again.A, A) < 1e-12  # measured 0


@pytest.mark.parametrize("case", ["periodic", "D", "P", "S", "sliding"])
def test_linearized_stress_is_the_relaxation_stress(sheared, sliding, case):
    """At w = 0, F = F0 the linearization reproduces relax's P (frames: support − reaction;
    sliding: the slip branch at the cap gives back the committed spring)."""
    if case == "sliding":
        res, params = sliding
        frame = None
    else:
        res, params, frame = sheared(case)
    lin = linearization(res.state, params, frame=frame)
    if case == "sliding":
        assert lin.n_sliding > 0
    r, P = lin.evaluate(np.zeros(3 * lin.n))
    assert _rel(P, res.P) < 1e-8
    # and the residual is the relaxation's: equilibrium to the tolerance (|P| √|V|: a force scale)
    assert np.abs(r).max() < 1e-6 * np.abs(P).max() * np.sqrt(res.state.reference_volume)


def test_frame_p_condensed_tangent_approaches_the_periodic_one(packing64, framed64):
    """P on the frame → the periodic cell as ε_f grows, with the penalty error ~ 1/ε_f
    (measured 4.3e-2, 1.4e-3, 1.4e-4 for ε_f/k_n = 10, 100, 1000)."""
    framed, frame = framed64
    periodic = relax(packing64, np.eye(2), STICK, tangent="condensed")
    errors = []
    for eps in (10.0, 100.0, 1000.0):
        res = relax(framed, np.eye(2), _framed("P", eps), frame=frame, tangent="condensed")
        assert res.converged, res.flags
        errors.append(_rel(res.A, periodic.A))
    assert errors[2] < 0.02
    assert errors[1] < 0.2 * errors[0] and errors[2] < 0.2 * errors[1]


def test_sliding_branch_follows_the_loading(sliding):
    """Contacts at the Coulomb limit: the 'auto' (slip) tangent predicts the one-sided
    response to further shear, the sticking one does not (measured 0.6 % against 77 %)."""
    res, params = sliding
    A_auto, info = condensed_tangent(res.state, params)
    A_stick, info_stick = condensed_tangent(res.state, params, branch="sticking")
    assert info["sliding"] > 0 and info_stick["sliding"] == 0
    h = 1e-7  # small enough that hardly a contact changes its state, above the relax noise
    F = res.state.F.copy()
    F[0, 1] += h
    ahead = relax(res.state, F, params)
    assert ahead.converged
    column = (ahead.P - res.P) / h
    err_auto = _rel(A_auto[:, :, 0, 1], column)
    err_stick = _rel(A_stick[:, :, 0, 1], column)
    assert err_auto < 0.02
    assert err_auto < 0.1 * err_stick
    # sliding softens the shear response: the slip tangent is below the elastic one
    assert A_auto[0, 1, 0, 1] < A_stick[0, 1, 0, 1]
