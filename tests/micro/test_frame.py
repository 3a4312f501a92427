"""Boundary frame and the D / P / S constraints (Miehe & Dettmar)."""

import numpy as np
import pytest

from micro_worker.dem.constraints import (
    BC_D,
    BC_P,
    BC_S,
    mass_setup,
)
from micro_worker.dem.frame import build_frame, frame_constraint
from micro_worker.dem.homogenize import love_weber_stress
from micro_worker.dem.relax import (
    PENALTY_UNSTABLE,
    BoundaryParams,
    LinearCoulomb,
    RelaxParams,
    relax,
)
from micro_worker.dem.sparse import no_factor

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


@pytest.fixture(scope="module")
def lattice():
    return framed_lattice(STICK)


@pytest.fixture(scope="module")
def jammed(packing256):
    framed, frame = build_frame(packing256)
    return packing256, framed, frame


def test_frame_geometry(jammed):
    state, framed, frame = jammed
    V = np.linalg.det(state.H)
    X = frame.reference[frame.frame]
    np.testing.assert_allclose(X.T @ frame.area_normal, V * np.eye(2), atol=1e-10 * V)
    np.testing.assert_allclose(frame.area_normal.sum(axis=0), 0.0, atol=1e-10 * np.sqrt(V))
    poly = frame.reference[frame.polygon]
    area = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    assert area == pytest.approx(V, rel=1e-12)
    # copies: one per interior particle, two per edge particle, four per corner particle
    counts = np.bincount(frame.copy_of)
    assert set(counts) <= {1, 2, 4} and (counts == 4).sum() >= 1
    assert np.all(np.isin(frame.polygon, frame.frame))
    # every copy of a particle sits one lattice vector from the others
    for k, (i, off) in enumerate(zip(frame.copy_of, frame.offset)):
        base = frame.reference[(frame.copy_of == i) & np.all(frame.offset == 0, axis=1)][0]
        np.testing.assert_allclose(frame.reference[k] - base, state.H @ off, atol=1e-12)


def test_face_area_normals(jammed):
    """The alternative 'faces' normals are face-normal, and Σ X⊗A = |V| 1 holds too."""
    state, _, _ = jammed
    framed, frame = build_frame(state, area_normals="faces")
    V = np.linalg.det(state.H)
    np.testing.assert_allclose(
        frame.reference[frame.frame].T @ frame.area_normal, V * np.eye(2), atol=1e-10 * V
    )
    # rectangular cell: every A_q is a sum of axis-aligned face normals
    corner_like = np.all(np.abs(frame.area_normal) > 1e-12, axis=1)
    assert corner_like.sum() <= 4 * 4  # only copies on two faces have two components
    with pytest.raises(ValueError, match="area_normals"):
        build_frame(state, area_normals="sphere")


def test_framed_aggregate_carries_the_packings_contacts(jammed):
    """Weights 1/k over the k realizations: the weighted contact sum is the periodic one."""
    state, framed, frame = jammed
    realizations = {}
    for a, b in framed.contact_pairs:
        key = tuple(sorted((frame.copy_of[a], frame.copy_of[b])))
        realizations[key] = realizations.get(key, 0) + 1
    periodic = {tuple(p) for p in state.contact_pairs.tolist()}
    assert set(realizations) == periodic
    assert max(realizations.values()) >= 2  # some contacts are shared by two pairs of copies
    # weighted Love–Weber sum of the copies (plain branch vectors) = periodic stress
    law = LinearCoulomb(kn=KN, kt=KT, mu=0.5)
    pairs = framed.contact_pairs
    d = framed.positions[pairs[:, 1]] - framed.positions[pairs[:, 0]]
    rho = np.linalg.norm(d, axis=1)
    fn = KN * (framed.radii[pairs[:, 0]] + framed.radii[pairs[:, 1]] - rho)
    weights = np.array(
        [1.0 / realizations[tuple(sorted((frame.copy_of[a], frame.copy_of[b])))] for a, b in pairs]
    )
    sigma = -np.einsum("c,ci,cj->ij", weights * fn / rho, d, d) / frame.volume
    np.testing.assert_allclose(
        sigma, love_weber_stress(state, law), rtol=1e-12, atol=1e-12 * np.abs(sigma).max()
    )


def _relaxed(framed, frame, bc, eps, F=None, params=STICK):
    p = params.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=eps))
    r0 = relax(framed, np.eye(2), p, frame=frame)
    assert r0.converged, r0.flags
    if F is None:
        return r0, None
    r1 = relax(r0.state, F, p, frame=frame)
    assert r1.converged, r1.flags
    return r0, r1


@pytest.mark.parametrize("bc", ["D", "P", "S"])
def test_support_stress_equals_love_weber(lattice, bc):
    state, framed, frame = lattice
    r0, r1 = _relaxed(framed, frame, bc, 100.0, shear(2e-4))
    for r in (r0, r1):
        np.testing.assert_allclose(r.sigma, r.sigma_contacts, atol=1e-5 * np.abs(r.sigma).max())
        assert r.constraint_violation > 0


def test_bounds_on_the_lattice(lattice):
    """D >= P >= S; P and D approach the exact (affine) modulus as ε_f grows."""
    state, framed, frame = lattice
    gamma = 1e-4
    moduli = {}
    for bc in ("D", "P", "S"):
        for eps in (100.0, 1000.0):
            r0, r1 = _relaxed(framed, frame, bc, eps, shear(gamma))
            moduli[bc, eps] = (r1.sigma[0, 1] - r0.sigma[0, 1]) / gamma
    # penalty error shrinks ~1/ε for D and P
    for bc in ("D", "P"):
        assert abs(moduli[bc, 1000.0] / G_AFFINE - 1) < abs(moduli[bc, 100.0] / G_AFFINE - 1)
        assert moduli[bc, 1000.0] == pytest.approx(G_AFFINE, rel=5e-4)
    # S: a lower bound, with a boundary-layer deficit of order (frame / cell)
    assert 0.95 * G_AFFINE < moduli["S", 1000.0] < 0.999 * G_AFFINE
    assert moduli["D", 1000.0] >= moduli["P", 1000.0] * (1 - 2e-4) >= moduli["S", 1000.0]


def test_frame_p_converges_to_the_periodic_cell(jammed):
    state, framed, frame = jammed
    gamma = 1e-4
    params = STICK.with_(tol=1e-6, stress_tol=1e-6)
    p0 = relax(state, np.eye(2), params)
    p1 = relax(p0.state, shear(gamma), params)
    g_periodic = (p1.sigma[0, 1] - p0.sigma[0, 1]) / gamma
    errors = []
    for eps in (10.0, 100.0, 1000.0):
        r0, r1 = _relaxed(framed, frame, "P", eps, shear(gamma), params)
        errors.append(abs((r1.sigma[0, 1] - r0.sigma[0, 1]) / gamma / g_periodic - 1))
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 2e-3
    # and the D constraint is stiffer than the periodic cell
    r0, r1 = _relaxed(framed, frame, "D", 1000.0, shear(gamma), params)
    assert (r1.sigma[0, 1] - r0.sigma[0, 1]) / gamma > g_periodic


@pytest.mark.parametrize("bc", ["D", "P", "S"])
def test_stable_step_independent_of_penalty(lattice, bc):
    state, framed, frame = lattice
    params = STICK.with_(max_iter=10)  # the step is fixed before the first iteration
    limits = [
        relax(
            framed,
            shear(1e-4),
            params.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=eps)),
            frame=frame,
        ).dt_limit
        for eps in (10.0, 1e3, 1e6)
    ]
    np.testing.assert_allclose(limits, limits[0], rtol=1e-12)
    periodic = relax(state, shear(1e-4), params).dt_limit
    assert limits[0] == pytest.approx(periodic, rel=0.05)


def test_penalty_beyond_the_step_is_flagged(lattice):
    """Without the preconditioning mass, a penalty the explicit step cannot carry is refused."""
    state, framed, frame = lattice
    p = STICK.with_(
        method="damped", boundary=BoundaryParams(bc="D", eps_f_factor=100.0, mass_scaling=False)
    )
    res = relax(framed, np.eye(2), p, frame=frame)
    assert res.status & PENALTY_UNSTABLE and np.all(np.isnan(res.sigma))
    ok = p.with_(boundary=BoundaryParams(bc="D", eps_f_factor=0.1, mass_scaling=False))
    assert relax(framed, np.eye(2), ok, frame=frame).converged


@pytest.mark.parametrize("bc, support_contacts", [(BC_D, 3), (BC_P, 3), (BC_S, 3), (BC_S, 4)])
def test_inverse_mass_against_dense_matrix(lattice, bc, support_contacts):
    """acc = M⁻¹ f with M = I + K_pen / c, K_pen from central differences of the support forces
    (S with 4 support contacts: part of the frame tied, the block + Woodbury inverse)."""
    state, framed, frame = lattice
    name = {BC_D: "D", BC_P: "P", BC_S: "S"}[bc]
    params = STICK.with_(
        boundary=BoundaryParams(bc=name, eps_f_factor=50.0, s_support_contacts=support_contacts)
    )
    cons = frame_constraint(frame, params, framed)
    ties = cons.ties
    if support_contacts == 4:
        assert 0 < len(ties) < len(frame.ties)
    n = framed.n_particles
    x0 = np.ascontiguousarray(framed.positions)
    theta0 = np.array(framed.rotations)
    radii = np.asarray(framed.radii)
    K = penalty_by_differences(cons, x0, theta0, radii, frame.volume)
    c = 3.7e5
    M = np.eye(3 * n) + K / c
    mass = mass_setup(cons, n, radii, c, True, no_factor())
    assert_mass_is(M, cons, mass, radii, seed=0, norm_rel=1e-8)


@pytest.mark.parametrize("bc", ["D", "P", "S"])
def test_all_constraints_start_from_the_periodic_equilibrium(jammed, bc):
    state, framed, frame = jammed
    params = RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=0.5))
    periodic = relax(state, np.eye(2), params)
    r0 = relax(
        framed,
        np.eye(2),
        params.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=1000.0)),
        frame=frame,
    )
    assert r0.converged
    np.testing.assert_allclose(r0.sigma, periodic.sigma, atol=5e-3 * np.abs(periodic.sigma).max())


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_bound_ordering_frictional_disks(seed):
    """D >= P >= S: small-strain stiffness, and the stress on average over a curve."""
    from micro_worker.dem.loading import run_path, simple_shear_path
    from micro_worker.dem.packing import generate_packing

    state, _ = generate_packing(64, 0.5, 0.7, pressure=100.0, seed=seed, kn=KN)
    framed, frame = build_frame(state)
    params = RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=0.5), max_iter=300_000)
    path = simple_shear_path(4e-3, 10)
    curves = {}
    for bc in ("D", "P", "S"):
        res = run_path(
            framed,
            path,
            params.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=100.0)),
            frame=frame,
        )
        assert res.status == "done", res.message
        curves[bc] = np.array(res.sigma)[:, 0, 1]
    periodic = np.array(run_path(state, path, params).sigma)[:, 0, 1]
    stiffness = {bc: c[1] - c[0] for bc, c in curves.items()}
    assert stiffness["D"] >= stiffness["P"] >= stiffness["S"]
    mean = {bc: np.mean(c[1:] - c[0]) for bc, c in curves.items()}
    assert mean["D"] > mean["P"] > mean["S"]
    # P on the frame is the periodic cell within the penalty error (and friction's path sensitivity)
    assert np.max(np.abs(curves["P"] - periodic)) < 0.05 * np.max(np.abs(periodic))


def test_s_keeps_weakly_supported_frame_particles_periodic(jammed):
    """The S tie rule, recomputed from the framed aggregate's contacts: a frame particle is
    kept periodic iff it is load-free or one of its copies realizes < 3 contacts; tied copies
    carry no dead preload, the others carry the periodic equilibrium's boundary force."""
    state, framed, frame = jammed
    params = RelaxParams(
        contact=LinearCoulomb(kn=KN, kt=KT, mu=0.5), boundary=BoundaryParams(bc="S")
    )
    realized = np.bincount(framed.contact_pairs.ravel(), minlength=frame.n_copies)
    mask = frame.periodic_ties(3)
    for (a, _b), tied in zip(frame.ties, mask, strict=True):
        copies = frame.frame[frame.copy_of[frame.frame] == frame.copy_of[a]]
        weak = bool(np.any(realized[copies] < 3) or frame.slaved[a])
        assert tied == weak
    assert 0 < mask.sum() < len(mask)
    cons = frame_constraint(frame, params, framed)
    ties, preload = cons.ties, cons.preload_force
    force, _ = frame.preload(params.contact)
    tied = np.zeros(frame.n_copies, bool)
    tied[ties.ravel()] = True
    assert np.all(preload[tied] == 0.0)
    np.testing.assert_array_equal(preload[~tied], force[~tied])


def test_s_with_every_frame_particle_tied_is_p(jammed):
    """Periodic jumps satisfy Σ x ⊗ A = |V| F exactly (opposite chains are translates), so S
    with all frame particles kept periodic is P: the S constraint sits between S and P."""
    from micro_worker.dem.loading import run_path, simple_shear_path

    state, framed, frame = jammed
    params = RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=0.5), tol=1e-6, stress_tol=1e-6)
    path = simple_shear_path(2e-3, 4)
    curves = {}
    for bc, support in (("P", 3), ("S", 100), ("S", 3)):
        res = run_path(
            framed,
            path,
            params.with_(
                boundary=BoundaryParams(bc=bc, eps_f_factor=100.0, s_support_contacts=support)
            ),
            frame=frame,
        )
        assert res.status == "done", res.message
        curves[bc, support] = np.array(res.sigma)[:, 0, 1]
    scale = np.abs(curves["P", 3]).max()
    assert np.max(np.abs(curves["S", 100] - curves["P", 3])) < 1e-3 * scale
    # the traction-carrying particles make it softer than P
    assert curves["S", 3][-1] - curves["S", 3][0] < curves["P", 3][-1] - curves["P", 3][0]
