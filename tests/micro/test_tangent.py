"""Homogenized tangent: condensation (sparse and dense) against finite differences of
relaxations, against each other, and the lattice modulus."""

import numpy as np
import pytest

import micro_worker.dem.tangent as tangent_module
from micro_worker.dem.contact.stiffness import ENTRIES_PER_PAIR, pair_stiffness
from micro_worker.dem.frame import build_frame
from micro_worker.dem.packing import generate_packing
from micro_worker.dem.relax import BoundaryParams, LinearCoulomb, RelaxParams, fd_tangent, relax
from micro_worker.dem.tangent import condense, condensed_tangent, linearization

from helpers import KN, KT, max_rel_diff, shear, triangular_lattice

STICK = RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=1e9), tol=1e-9, stress_tol=1e-9)


def test_condensed_equals_finite_differences(packing64):
    """relax(..., tangent="condensed") gives the sparse condensation."""
    res = relax(packing64, shear(1e-3), STICK, tangent="condensed")
    assert res.converged and res.A.shape == (2, 2, 2, 2)
    A_fd = fd_tangent(res.state, STICK)
    # measured 9.6e-7; the initial-stress term (∂(J F⁻ᵀ)/∂F at fixed σ) is 1.7e-3 of |A|:
    # dropping it or flipping its sign must fail this
    err = max_rel_diff(res.A, A_fd)
    assert err < 5e-6, err
    # major symmetry of a hyperelastic-like sticking state holds to the relax noise
    # (measured 6.7e-5)
    A4 = res.A.reshape(4, 4)
    asym = float(np.max(np.abs(A4 - A4.T)) / np.abs(A4).max())
    assert asym < 3e-4, asym


@pytest.mark.parametrize("method", ["sparse", "dense"])
def test_condensed_tangent_of_the_lattice_is_analytic(method):
    r, spacing = 1.0, 2.0 - 1e-3
    state = relax(triangular_lattice(8, 8, r, spacing), np.eye(2), STICK).state
    A, info = condensed_tangent(state, STICK, method=method)
    p0 = np.sqrt(3) * KN * 1e-3 / spacing
    mu = np.sqrt(3) / 4 * (KN + KT) - 0.75 * p0
    assert A[0, 1, 0, 1] == pytest.approx(mu, rel=1e-4)  # ∂P12/∂F12 = ∂σ12/∂γ at F = I
    # sparse: one particle's translation holds the rigid mode; dense: the SVD drops it
    assert info["dofs"] == 3 * 64 - (2 if method == "sparse" else 0)
    assert info["method"] == method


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
    err = max_rel_diff(res.A, periodic.A)
    assert err < 6e-4, err
    # the condensed tangent of the frame (relax passes the frame through) is the FD one
    condensed = relax(framed, np.eye(2), params, frame=frame, tangent="condensed")
    err = max_rel_diff(condensed.A, res.A)  # measured 5.4e-5 (FD of relaxations to tol 1e-8)
    assert err < 3e-4, err


@pytest.mark.parametrize("method", ["sparse", "dense"])
@pytest.mark.parametrize("bc", ["D", "P", "S"])
def test_condensed_equals_finite_differences_on_a_frame(sheared, bc, method):
    """D, P, S on the 64-disk packing: condensation (penalties and ties, every copy a degree
    of freedom, support-force stress) against central differences of relaxations (measured:
    2e-6 to 6e-6)."""
    res, params, frame = sheared(bc)
    A, info = condensed_tangent(res.state, params, frame=frame, method=method)
    A_fd = fd_tangent(res.state, params, frame=frame)
    err = max_rel_diff(A, A_fd)  # measured 3.5e-6 (D), 5.8e-6 (P), 3.2e-6 (S)
    assert err < 3e-5, err
    assert info["rattlers"] > 0 and info["sliding"] == 0
    if method == "dense":  # the rattlers' modes are regularized, not an error
        assert info["zero_modes"] >= 3 * info["rattlers"]
        assert info["dofs"] == 3 * res.state.n_particles  # every copy: x, y, ψ
    else:  # the rattlers are removed (3 dofs each), every other copy keeps x, y, ψ
        assert info["removed"] >= info["rattlers"] and info["method"] == "sparse"
        assert info["dofs"] == 3 * (res.state.n_particles - info["removed"])
    # relax(..., tangent="condensed") on a frame gives the sparse route's A
    again = relax(res.state, res.state.F, params, frame=frame, tangent="condensed")
    sparse, _ = condensed_tangent(res.state, params, frame=frame)
    assert max_rel_diff(again.A, sparse) < 1e-12  # measured 0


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
    assert max_rel_diff(P, res.P) < 1e-8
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
        errors.append(max_rel_diff(res.A, periodic.A))
    assert errors[2] < 0.02
    assert errors[1] < 0.2 * errors[0] and errors[2] < 0.2 * errors[1]


@pytest.mark.parametrize("method", ["sparse", "dense"])
def test_sliding_branch_follows_the_loading(sliding, method):
    """Contacts at the Coulomb limit: the 'auto' (slip) tangent predicts the one-sided
    response to further shear, the sticking one does not (measured 0.6 % against 77 %)."""
    res, params = sliding
    A_auto, info = condensed_tangent(res.state, params, method=method)
    A_stick, info_stick = condensed_tangent(res.state, params, branch="sticking", method=method)
    assert info["sliding"] > 0 and info_stick["sliding"] == 0
    h = 1e-7  # small enough that hardly a contact changes its state, above the relax noise
    F = res.state.F.copy()
    F[0, 1] += h
    ahead = relax(res.state, F, params)
    assert ahead.converged
    column = (ahead.P - res.P) / h
    err_auto = max_rel_diff(A_auto[:, :, 0, 1], column)
    err_stick = max_rel_diff(A_stick[:, :, 0, 1], column)
    assert err_auto < 0.01, err_auto
    assert err_auto < 0.1 * err_stick
    # sliding softens the shear response: the slip tangent is below the elastic one
    assert A_auto[0, 1, 0, 1] < A_stick[0, 1, 0, 1]


# ---------------------------------------------------------------- the sparse route
@pytest.fixture(scope="module")
def packings():
    """Packings the tangent was not written on: 64 disks of seed 5 (two particles with a
    single contact, which must be removed together with that contact) and 64 ellipses of
    aspect 1.5."""
    return {
        "disk": generate_packing(64, seed=5)[0],
        "ellipse": generate_packing(64, seed=7, aspect=1.5)[0],
    }


@pytest.fixture(scope="module")
def loaded(packings):
    """(state, params, frame, committed) after three shear increments of 2e-4, per case."""
    cache = {}

    def get(shape, bc, mu):
        key = (shape, bc, mu)
        if key not in cache:
            base = RelaxParams(
                contact=LinearCoulomb(kn=KN, kt=KT, mu=mu), tol=1e-9, stress_tol=1e-9,
                max_iter=300_000,
            )  # fmt: skip
            state = packings[shape]
            frame = None
            params = base
            if bc != "periodic":
                state, frame = build_frame(state)
                params = base.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=100.0))
            res = relax(state, np.eye(2), params, frame=frame)
            for k in range(1, 4):
                committed = res.state
                res = relax(res.state, shear(2e-4 * k), params, frame=frame)
                assert res.converged, res.flags
            cache[key] = (res, params, frame, committed)
        return cache[key]

    return get


CASES = [
    ("disk", "periodic", 1e9),
    ("disk", "periodic", 0.1),
    ("disk", "D", 0.1),
    ("disk", "P", 1e9),
    ("disk", "S", 0.1),
    ("ellipse", "periodic", 1e9),
    ("ellipse", "D", 0.2),
    ("ellipse", "S", 0.2),
]


@pytest.mark.parametrize(("shape", "bc", "mu"), CASES)
def test_sparse_condensation_equals_the_dense_one(loaded, shape, bc, mu):
    """Two independent assemblies of the same linearization: the per-contact consistent
    stiffness (analytic for disks, differenced geometry for ellipses) with a sparse LU,
    against central differences of the whole kernel with a truncated SVD (measured
    4e-10 to 2e-8 for disks, 2e-6 to 5e-6 for ellipses)."""
    res, params, frame, _ = loaded(shape, bc, mu)
    c = condense(res.state, params, frame)
    A_dense, info = condensed_tangent(res.state, params, frame, method="dense")
    assert c.method == "sparse" and c.failed == 0 and c.residual < 1e-9
    assert c.sliding == info["sliding"]
    if mu < 1:
        assert c.sliding > 0  # the slip branch is exercised
    assert max_rel_diff(c.P, res.P) < 1e-9  # the linearization is taken at the relaxed state
    tol = 1e-7 if shape == "disk" else 2e-5
    assert max_rel_diff(c.A, A_dense) < tol, max_rel_diff(c.A, A_dense)


def test_removing_a_particle_removes_its_contact(loaded):
    """Seed 5 has particles with one contact: removing only their rows (keeping the contact's
    stiffness on the neighbour, as if they were held) was 3.7 % off; removing the contact too
    is exact (against the dense route, which keeps every particle)."""
    res, params, _, _ = loaded("disk", "periodic", 1e9)
    pairs = res.state.contact_pairs
    contacts = np.bincount(pairs.ravel(), minlength=res.state.n_particles)
    assert np.sum(contacts == 1) > 0
    c = condense(res.state, params)
    assert c.removed > c.rattlers
    A_dense, _ = condensed_tangent(res.state, params, method="dense")
    assert max_rel_diff(c.A, A_dense) < 1e-7


def test_disk_stiffness_equals_differenced_geometry(loaded):
    """The closed-form disk stiffness against the differenced geometry of the ellipse path
    (semi-minor axes 1e-9 below the radii), pair by pair: K, ∂r/∂F and ∂S/∂q."""
    res, params, _, _ = loaded("disk", "periodic", 0.1)
    state = res.state
    radii = np.asarray(state.radii)
    pi = np.ascontiguousarray(state.contact_pairs[:, 0])
    pj = np.ascontiguousarray(state.contact_pairs[:, 1])
    shift = tangent_module._periodic_shift(state, pi, pj)
    outputs = []
    weight = np.ones(len(pi))
    # the near-disks first: a contact overlapping by less than 1e-9 r separates there, and
    # is then left out (weight 0) of both
    for semi_minor in (radii * (1.0 - 1e-9), radii):
        m, size = len(pi), 3 * state.n_particles
        out = dict(
            rows=np.empty(ENTRIES_PER_PAIR * m, np.int64),
            cols=np.empty(ENTRIES_PER_PAIR * m, np.int64),
            vals=np.zeros(ENTRIES_PER_PAIR * m),
            dr_dF=np.zeros((size, 4)),
            dS_dq=np.zeros((4, size)),
            dS_dF=np.zeros((4, 4)),
            S=np.zeros((2, 2)),
            sliding=np.zeros(m, bool),
            touching=np.zeros(m, bool),
        )
        failed = pair_stiffness(
            np.ascontiguousarray(state.positions), np.asarray(state.rotations), radii,
            semi_minor, pi, pj, shift, np.asarray(state.contact_spring),
            np.ascontiguousarray(state.contact_normal), weight, params.contact.code,
            params.contact.array(), 1e-6, np.zeros(m, np.int64), np.linalg.inv(state.F),
            *out.values(),
        )  # fmt: skip
        assert failed == 0 and out["touching"].mean() > 0.95
        weight = out["touching"].astype(float)
        outputs.append(out)
    near, disk = outputs
    # the branch of the contacts both geometries see (one at δ = 8e-13 r, measured with numba
    # 0.68, is on the slip branch of the disk and separated in the near-disk)
    both = near["touching"]
    assert np.array_equal(disk["sliding"][both], near["sliding"][both])
    assert disk["sliding"][both].any()
    for key in ("vals", "dr_dF", "dS_dq", "dS_dF"):
        err = np.abs(disk[key] - near[key]).max() / np.abs(disk[key]).max()
        assert err < 1e-5, (key, err)


def test_fluctuation_response_predicts_the_relaxation(loaded):
    """Δw = dq_dF · ΔF, the linearized fluctuations, against a relaxation to F + ΔF
    (sticking contacts, ΔF = 1e-6: linear regime; measured 1e-4 relative)."""
    res, params, _, _ = loaded("disk", "periodic", 1e9)
    c = condense(res.state, params)
    dF = np.array([[0.4, 1.0], [-0.3, 0.7]]) * 1e-6
    F_new = res.state.F + dF
    after = relax(res.state, F_new, params)
    assert after.converged
    # fluctuations: x = F F₀⁻¹ x₀ + w, images unwrapped against the relaxed start
    affine = res.state.positions @ (F_new @ np.linalg.inv(res.state.F)).T
    cell = after.state.cell
    moved = after.state.positions - affine
    moved -= np.round(np.linalg.solve(cell, moved.T).T) @ cell.T
    predicted = c.dq_dF[:, :2, :] @ dF.ravel()
    held = np.abs(c.dq_dF).sum(axis=(1, 2)) > 0
    # the rigid translation is free in the relaxation, held in the condensation
    moved = moved - (moved[held] - predicted[held]).mean(axis=0)
    err = np.abs(moved[held] - predicted[held]).max() / np.abs(predicted[held]).max()
    assert err < 1e-2, err
    # and the stress: P(F + ΔF) = P + A : ΔF to second order
    linear = res.P + np.einsum("ijkl,kl->ij", c.A, dF)
    assert max_rel_diff(after.P - res.P, linear - res.P) < 1e-2


def test_a_failed_sparse_solve_hands_over_to_the_dense_route(loaded, monkeypatch):
    """A singular sparse solve is not used: the dense route gives the tangent, and says so."""
    res, params, _, _ = loaded("disk", "periodic", 1e9)
    monkeypatch.setattr(tangent_module, "_solve", lambda K, b: (None, np.inf))
    c = condense(res.state, params)
    assert c.method == "dense" and c.residual == np.inf
    A_dense, _ = condensed_tangent(res.state, params, method="dense")
    assert max_rel_diff(c.A, A_dense) < 1e-12


def test_condensed_tangent_rejects_an_unknown_method(packing64):
    with pytest.raises(ValueError, match="method: 'lu' is not one of"):
        condensed_tangent(packing64, STICK, method="lu")


def test_a_failed_pair_geometry_hands_over_to_the_dense_route(loaded, monkeypatch):
    """An ellipse pair whose differenced geometry fails leaves its stiffness out: the sparse
    result is not used, the dense route gives A, and the count is reported."""
    res, params, _, _ = loaded("ellipse", "periodic", 1e9)
    real = tangent_module.pair_stiffness
    monkeypatch.setattr(tangent_module, "pair_stiffness", lambda *a: real(*a) + 1)
    c = condense(res.state, params)
    assert c.method == "dense" and c.failed == 1
    A_dense, _ = condensed_tangent(res.state, params, method="dense")
    assert max_rel_diff(c.A, A_dense) < 1e-12
