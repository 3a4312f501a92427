"""The stiffness preconditioner (RelaxParams.preconditioner = "stiffness").

What it must be: the factored M = (K_net + K_pen)/c + δ I of micro_worker.dem.relax.precondition
(checked against dense matrices built independently: the consistent pair stiffness at vanishing
force, the penalties by central differences of the support forces, S's coupling as a dense
block); what it must do: the same equilibria as the penalty mass (the lattice moduli, D ≥ P ≥ S,
a jammed packing's stress), in far fewer iterations on the frames.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from micro_worker.dem.constraints import (
    mass_setup,
)
from micro_worker.dem.contact.geometry import CONTACT, pair_geometry
from micro_worker.dem.contact.laws import BRANCH_STICK, LinearCoulomb
from micro_worker.dem.contact.stiffness import ENTRIES_PER_PAIR, pair_stiffness
from micro_worker.dem.frame import build_frame, frame_constraint
from micro_worker.dem.packing import generate_packing
from micro_worker.dem.relax import BoundaryParams, RelaxParams, driver, precondition, relax
from micro_worker.dem.relax import loop as relax_loop_module
from micro_worker.dem.sparse import factor_matrix, factor_norm2, factor_solve

from helpers import (
    KN,
    KT,
    LATTICE_G,
    assert_mass_is,
    framed_lattice,
    penalty_by_differences,
    shear,
    sticking_params,
)

G_AFFINE = LATTICE_G
STICK = sticking_params()
SHIFT = RelaxParams.precon_shift


@pytest.fixture(scope="module")
def lattice():
    return framed_lattice(STICK)


# ---------------------------------------------------------------- the linear algebra
@pytest.mark.parametrize("rank", [0, 4])
def test_factor_solve_and_norm_against_dense(rank):
    """M⁻¹ b and vᵀ M v of M = M₀ + U Uᵀ (Woodbury) against the dense matrix."""
    rng = np.random.default_rng(7)
    size = 240
    a = sp.random(size, size, density=0.03, random_state=3)
    m0 = (a @ a.T + 0.05 * sp.identity(size)).tocsc()
    low_u = rng.normal(size=(size, rank)) * 4.0
    f = factor_matrix(m0, low_u)
    dense = m0.toarray() + low_u @ low_u.T
    b = rng.normal(size=size)
    out = np.zeros(size)
    factor_solve(f, b, out)
    np.testing.assert_allclose(dense @ out, b, atol=1e-9 * np.abs(b).max())
    assert factor_norm2(f, b) == pytest.approx(b @ dense @ b, rel=1e-12)


def test_factor_refuses_a_singular_matrix():
    m0 = sp.csc_matrix(np.diag([1.0, 0.0, 2.0]))
    with pytest.raises(np.linalg.LinAlgError, match="factor_matrix"):
        factor_matrix(m0)


# ---------------------------------------------------------------- the network stiffness
def _pair(semi_minor_j, overlap):
    """Two particles in contact: i a disk of radius 1 at the origin, j (a disk, or an ellipse
    of semi-axes 1.2 × semi_minor_j turned by 0.4) along a direction 0.3 rad off the x axis."""
    aj = 1.2 if semi_minor_j is not None else 0.8
    bj = semi_minor_j if semi_minor_j is not None else 0.8
    radii = np.array([1.0, aj])
    semi = np.array([1.0, bj])
    theta = np.array([0.1, 0.4])
    direction = np.array([np.cos(0.3), np.sin(0.3)])
    # the distance at which the pair just touches, by bisection on the kernel's geometry
    lo, hi = 0.5, 2.5
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        x = np.array([[0.0, 0.0], direction * mid])
        if _touching(x, theta, radii, semi):
            lo = mid
        else:
            hi = mid
    x = np.ascontiguousarray([[0.0, 0.0], direction * (lo - overlap)])
    return x, theta, radii, semi


def _touching(x, theta, radii, semi):
    out = _net(x, theta, radii, semi)
    return out[1] > 0


def _net(x, theta, radii, semi):
    law = LinearCoulomb(kn=KN, kt=KT, mu=0.5)
    pi, pj, sh = np.array([0]), np.array([1]), np.zeros((1, 2))
    rows = np.empty(ENTRIES_PER_PAIR, np.int64)
    cols = np.empty_like(rows)
    vals = np.zeros(ENTRIES_PER_PAIR)
    used = precondition.network_triplets(
        x, theta, radii, semi, pi, pj, sh, np.ones(1), np.zeros((1, 2)), np.zeros(1, bool),
        law.code, law.array(), rows, cols, vals,
    )  # fmt: skip
    return sp.csc_matrix((vals[:used], (rows[:used], cols[:used])), shape=(6, 6)).toarray(), used


@pytest.mark.parametrize("semi_minor_j", [None, 0.8], ids=["disks", "ellipse"])
def test_network_stiffness_is_psd_and_blind_to_rigid_motions(semi_minor_j):
    """K_net = Bᵀ diag(k_n, k_t) B: symmetric, positive semi-definite of rank 2, and a rigid
    translation or a rigid rotation of the pair (u = ω ẑ × x, ψ = a ω) strains no spring."""
    x, theta, radii, semi = _pair(semi_minor_j, 1e-3)
    K, used = _net(x, theta, radii, semi)
    assert used == ENTRIES_PER_PAIR
    np.testing.assert_allclose(K, K.T, atol=1e-9 * KN)
    eig = np.linalg.eigvalsh(K)
    assert eig.min() > -1e-9 * KN
    assert np.sum(eig > 1e-6 * KN) == 2
    for rigid in (
        [1.0, 0.0, 0.0, 1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0, 1.0, 0.0],
        [-x[0, 1], x[0, 0], radii[0], -x[1, 1], x[1, 0], radii[1]],
    ):
        np.testing.assert_allclose(K @ np.array(rigid), 0.0, atol=1e-9 * KN)


@pytest.mark.parametrize("semi_minor_j", [None, 0.8], ids=["disks", "ellipse"])
def test_network_stiffness_is_the_consistent_stiffness_at_vanishing_force(semi_minor_j):
    """At a vanishing overlap the geometric terms (∝ f) vanish and the consistent sticking
    stiffness of contact/stiffness.py (closed form for disks, differences of the kernel's
    geometry for an ellipse) is K_net: two independent derivations of the same matrix."""
    x, theta, radii, semi = _pair(semi_minor_j, 1e-5)  # beyond the ellipse differences
    K, _ = _net(x, theta, radii, semi)
    law = LinearCoulomb(kn=KN, kt=KT, mu=0.5)
    rows = np.empty(ENTRIES_PER_PAIR, np.int64)
    cols = np.empty_like(rows)
    vals = np.zeros(ENTRIES_PER_PAIR)
    pair = np.array([0]), np.array([1]), np.zeros((1, 2))
    d = x[1] - x[0]
    c, s = np.cos(theta), np.sin(theta)
    g = pair_geometry(
        *x[0], radii[0], semi[0], c[0], s[0], radii[1], semi[1], c[1], s[1], *d, 0.0, 0.0, False
    )
    assert g.status == CONTACT
    normal = np.array([[g.nx, g.ny]])  # the committed normal: no tangential force
    pair_stiffness(
        x, theta, radii, semi, *pair, np.zeros(1), normal,
        np.ones(1), law.code, law.array(), 1e-6, np.full(1, BRANCH_STICK, np.int64), np.eye(2),
        rows, cols, vals, np.zeros((6, 4)), np.zeros((4, 6)), np.zeros((4, 4)), np.zeros((2, 2)),
        np.zeros(1, bool), np.zeros(1, bool),
    )  # fmt: skip
    consistent = sp.csc_matrix((vals, (rows, cols)), shape=(6, 6)).toarray()
    np.testing.assert_allclose(K, consistent, atol=1e-4 * KN)


# ---------------------------------------------------------------- the assembled M
@pytest.mark.parametrize("bc", ["periodic", "D", "P", "S"])
def test_preconditioner_equals_the_dense_matrix(lattice, bc):
    """The factor's M⁻¹ f and vᵀ M v against M = (K_net + K_pen)/c + δ I assembled densely,
    K_pen by central differences of the support forces (S's coupling of every frame copy a
    dense block there, a rank-4 update in the factor)."""
    state, framed, frame = lattice
    params = STICK.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=50.0))
    if bc == "periodic":
        body, frame, h = state, None, np.asarray(state.H)
    else:
        body, h = framed, 3.0 * np.asarray(framed.H)
    cons = frame_constraint(frame, params, body)
    n = body.n_particles
    x = np.ascontiguousarray(body.positions)
    theta = np.array(body.rotations)
    radii = np.asarray(body.radii)
    semi = np.asarray(body.semi_minor)
    skin = params.skin * radii.min()
    law = params.contact
    volume = body.reference_volume
    f = precondition.stiffness_preconditioner(
        x, theta, radii, semi, h, skin, cons, driver.committed_history(body), law.code,
        law.array(), volume,
        SHIFT,
    )  # fmt: skip
    # the dense M, independently: K_net from the triplets, K_pen from the support forces
    pi, pj, sh, ok, weight = relax_loop_module.build(x, radii, h, skin, cons)
    rows = np.empty(ENTRIES_PER_PAIR * len(pi), np.int64)
    cols = np.empty_like(rows)
    vals = np.zeros(len(rows))
    m = len(pi)
    used = precondition.network_triplets(
        x, theta, radii, semi, pi, pj, sh, weight, np.zeros((m, 2)), np.zeros(m, bool),
        law.code, law.array(), rows, cols, vals,
    )  # fmt: skip
    K = sp.csc_matrix((vals[:used], (rows[:used], cols[:used])), shape=(3 * n, 3 * n)).toarray()
    if bc != "periodic":
        K += penalty_by_differences(cons, x, theta, radii, volume)
    c = relax_loop_module.stiffness_rows(x, radii, pi, pj, sh, law.code, law.array()).max()
    M = K / c + SHIFT * np.eye(3 * n)
    if bc == "S":
        assert f.low_u.shape[1] == 4
    assert_mass_is(M, cons, mass_setup(cons, n, radii, c, True, f), radii, seed=1, norm_rel=1e-10)


def _moduli(framed, frame, params, gamma=1e-4):
    moduli = {}
    for bc in ("D", "P", "S"):
        p = params.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=1000.0))
        r0 = relax(framed, np.eye(2), p, frame=frame)
        r1 = relax(r0.state, shear(gamma), p, frame=frame)
        assert r0.converged and r1.converged, (bc, r0.flags, r1.flags)
        moduli[bc] = (r1.sigma[0, 1] - r0.sigma[0, 1]) / gamma
    return moduli


def test_lattice_moduli_and_bounds_hold(lattice):
    """D and P give the lattice's exact modulus, S less, D ≥ P ≥ S: as with the penalty mass."""
    state, framed, frame = lattice
    got = _moduli(framed, frame, STICK.with_(preconditioner="stiffness"))
    ref = _moduli(framed, frame, STICK)
    for bc in ("D", "P"):
        assert got[bc] == pytest.approx(G_AFFINE, rel=5e-4)
    assert 0.95 * G_AFFINE < got["S"] < 0.999 * G_AFFINE
    assert got["D"] >= got["P"] * (1 - 2e-4) >= got["S"]
    for bc in ("D", "P", "S"):
        assert got[bc] == pytest.approx(ref[bc], rel=1e-6)


@pytest.fixture(scope="module")
def jammed_frames():
    """A 128-disk frictional packing fe2dem's tests were not written on (seed 5), framed."""
    packing = generate_packing(128, pressure=100.0, seed=5)[0]
    framed, frame = build_frame(packing)
    return packing, framed, frame


@pytest.mark.parametrize("bc", ["periodic", "D", "P", "S"])
def test_same_equilibrium_as_the_penalty_mass_in_fewer_iterations(jammed_frames, bc):
    """Per increment (backward Euler, a map of the increment alone) both masses reach one
    equilibrium: P within the tolerance's error; on the frames in a third of the iterations
    or fewer (about a tenth measured, bench/bench_frames.py)."""
    packing, framed, frame = jammed_frames
    params = RelaxParams(
        contact=LinearCoulomb(kn=KN, kt=KT, mu=0.5), spring_update="increment", tol=1e-7,
        stress_tol=1e-7, boundary=BoundaryParams(bc=bc),
    )  # fmt: skip
    body, frame = (packing, None) if bc == "periodic" else (framed, frame)
    start = relax(body, np.eye(2), params, frame=frame)
    assert start.converged, start.flags
    counts = {}
    stresses = {}
    for name in ("penalty", "stiffness"):
        p = params.with_(preconditioner=name)
        total = 0
        state = start.state
        for k in range(1, 4):
            r = relax(state, shear(2e-4 * k), p, frame=frame)
            assert r.converged, (name, k, r.flags)
            total += r.iterations
            state = r.state
        counts[name] = total
        stresses[name] = r.P
    scale = np.linalg.norm(stresses["penalty"])
    assert np.linalg.norm(stresses["stiffness"] - stresses["penalty"]) < 1e-4 * scale
    if bc != "periodic":
        assert counts["stiffness"] * 3 <= counts["penalty"], counts


def test_refreshed_factors_reach_the_same_equilibrium(jammed_frames, monkeypatch):
    """A relaxation that refactors its preconditioner every few stalled iterations (a window
    of 5 instead of 50) ends where one without refreshes does, under the per-increment map
    (its restarts from the committed history are then exact); and it did refresh."""
    packing, framed, frame = jammed_frames
    params = RelaxParams(
        contact=LinearCoulomb(kn=KN, kt=KT, mu=0.5), spring_update="increment", tol=1e-7,
        stress_tol=1e-7, boundary=BoundaryParams(bc="S"), preconditioner="stiffness",
    )  # fmt: skip
    start = relax(framed, np.eye(2), params, frame=frame)
    assert start.converged, start.flags
    F = shear(4e-4)
    once = relax(start.state, F, params.with_(precon_shift=1e-3), frame=frame)
    factored = []
    original = driver.stiffness_preconditioner

    def counting(*args):
        factored.append(1)
        return original(*args)

    monkeypatch.setattr(driver, "stiffness_preconditioner", counting)
    monkeypatch.setattr(driver, "REFRESH_WINDOW", 5)
    again = relax(start.state, F, params.with_(precon_shift=1e-3), frame=frame)
    assert once.converged and again.converged, (once.flags, again.flags)
    assert len(factored) > 1
    scale = np.linalg.norm(once.P)
    assert np.linalg.norm(again.P - once.P) < 1e-4 * scale


def test_within_reach_drops_only_pairs_beyond_the_gap():
    """Through the periodic image: a pair across the cell's edge is near, one in the middle of
    the cell is far."""
    h = np.diag([10.0, 10.0])
    x = np.array([[0.2, 5.0], [9.9, 5.0], [5.0, 5.0]])
    radii = np.full(3, 0.1)
    history = relax_loop_module.History(
        np.array([0, 0]), np.array([1, 2]), np.array([1.0, 2.0]), np.zeros((2, 2)), np.zeros(2)
    )
    history.spring.setflags(write=False)  # a committed state's arrays are read-only
    kept = driver.within_reach(history, x, radii, h, 0.2, True)
    np.testing.assert_array_equal(kept.j, [1])
    np.testing.assert_array_equal(kept.spring, [1.0])
    # each field keeps its kind: numba would compile the loop again for a writable one
    assert not kept.spring.flags.writeable and kept.i.flags.writeable
    assert len(driver.within_reach(history, x, radii, h, 0.2, False).i) == 0
