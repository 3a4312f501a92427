"""Mixed stress/strain control of the periodic cell (micro_worker.dem.mixed): per component F or
σ prescribed, the stress-controlled components of F found by an outer Newton iteration on the
condensed tangent of the relaxation."""

import time

import numpy as np
import pytest

from micro_worker.dem.mixed import (
    MixedControl,
    MixedParams,
    cauchy_tangent,
    isotropic_compression,
    pressure_shear,
    run_mixed,
)
from micro_worker.dem.packing import generate_packing
from micro_worker.dem.relax import LinearCoulomb, RelaxParams, relax

from helpers import KN, KT, triangular_lattice

R = 1.0
OVERLAP0 = 1e-3
SPACING = 2 * R - OVERLAP0


def lattice_pressure(spacing):
    """p = √3 k_n δ / a (tests/micro/test_lattice.py)."""
    return np.sqrt(3) * KN * (2 * R - spacing) / spacing


def test_cauchy_tangent_is_the_derivative_of_sigma():
    """∂σ/∂F from A = ∂P/∂F against central differences of σ = sym(J⁻¹ P Fᵀ) for a smooth P(F)."""
    M = np.array([[2.0, 0.3], [-0.4, 1.5]])

    def piola(F):
        return F @ M + 0.7 * F @ F.T @ F - np.linalg.inv(F).T

    def cauchy(F):
        s = piola(F) @ F.T / np.linalg.det(F)
        return 0.5 * (s + s.T)

    F0 = np.array([[1.1, 0.2], [0.05, 0.9]])
    h = 1e-6
    A = np.empty((2, 2, 2, 2))
    D = np.empty((2, 2, 2, 2))
    for k in range(2):
        for L in range(2):
            dF = np.zeros((2, 2))
            dF[k, L] = h
            A[:, :, k, L] = (piola(F0 + dF) - piola(F0 - dF)) / (2 * h)
            D[:, :, k, L] = (cauchy(F0 + dF) - cauchy(F0 - dF)) / (2 * h)
    np.testing.assert_allclose(cauchy_tangent(A, piola(F0), F0), D, rtol=1e-7, atol=1e-8)


def test_public_api():
    import micro_worker
    from micro_worker.dem import mixed

    assert micro_worker.run_mixed is run_mixed and micro_worker.MixedControl is MixedControl
    assert micro_worker.MixedParams is mixed.MixedParams


def test_control_description_is_checked_and_frozen():
    with pytest.raises(ValueError, match="modes"):
        MixedControl(("sigma", "P", "F"), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="shape"):
        MixedControl(("sigma",) * 3, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="F22 must be > 0"):
        MixedControl(("sigma", "F", "F"), np.zeros((1, 3)))
    c = pressure_shear(100.0, 0.01, 4)
    assert c.modes == ("sigma", "F", "sigma") and c.steps == 4
    with pytest.raises(ValueError):
        c.targets[0, 0] = 1.0
    with pytest.raises(ValueError, match="max_step"):
        MixedParams(max_step=0.0)


@pytest.fixture(scope="module")
def lattice_params():
    return RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=10.0), tol=1e-10, stress_tol=1e-10)


def test_lattice_reaches_the_pressure_of_its_bulk_modulus(lattice_params):
    """Isotropic stress control of the perfect lattice to p = 2 p₀: the cell contracts
    isotropically to the exact finite-strain stretch, and the volumetric strain is the linear
    bulk modulus' Δp / K, K = −dp/d(det F) = √3 k_n r / a₀, to O(ε)."""
    state = triangular_lattice(8, 8, R, SPACING)
    p0 = lattice_pressure(SPACING)
    target = 2.0 * p0
    control = isotropic_compression(target, 1, p0)
    res = run_mixed(state, control, lattice_params, MixedParams(rtol=1e-8))
    assert res.status == "done", res.message
    F = np.array(res.F[-1])
    sigma = np.array(res.sigma[-1])
    np.testing.assert_allclose(sigma, -target * np.eye(2), rtol=1e-8, atol=1e-8 * target)
    assert abs(F[0, 1]) < 1e-10 and F[0, 0] == pytest.approx(F[1, 1], rel=1e-10)
    # exact: p = √3 k_n (2r / a − 1), a = λ a₀
    lam = 2 * R / (SPACING * (1 + target / (np.sqrt(3) * KN)))
    ev = res.volumetric_strain[-1]
    assert ev == pytest.approx(lam**2 - 1, rel=1e-6)
    bulk = np.sqrt(3) * KN * R / SPACING
    linear = -(target - p0) / bulk
    assert ev == pytest.approx(linear, rel=3e-3)  # O(ε) = 1e-3 apart
    assert res.outer[-1] <= 3, res.outer


def test_lattice_under_piola_stress_control(lattice_params):
    """P11 = P22 = −2 p₀, P12 = 0: under F = λ I, P = λ σ, so p = 2 p₀ / λ at the exact stretch
    of that pressure."""
    state = triangular_lattice(8, 8, R, SPACING)
    p0 = lattice_pressure(SPACING)
    targets = np.array([[-2 * p0, 0.0, -2 * p0]])
    control = MixedControl(("sigma",) * 3, targets, measure="piola")
    res = run_mixed(state, control, lattice_params, MixedParams(rtol=1e-8))
    assert res.status == "done" and res.measure == "piola", res.message
    P = np.array(res.P[-1])
    np.testing.assert_allclose(P, -2 * p0 * np.eye(2), rtol=1e-8, atol=1e-8 * p0)
    lam = np.array(res.F[-1])[0, 0]
    assert res.p[-1] == pytest.approx(2 * p0 / lam, rel=1e-8)
    assert res.p[-1] == pytest.approx(lattice_pressure(lam * SPACING), rel=1e-8)
    with pytest.raises(ValueError, match="measure"):
        MixedControl(("sigma",) * 3, targets, measure="kirchhoff")


def test_lattice_ramp_meets_every_target(lattice_params):
    """A compression–unloading–reloading cycle in stress, each increment within 1e-3."""
    state = triangular_lattice(8, 8, R, SPACING)
    p0 = lattice_pressure(SPACING)
    p = p0 * np.array([1.5, 2.0, 1.2, 0.6, 1.4, 2.5])
    targets = np.stack([-p, np.zeros_like(p), -p], axis=1)
    res = run_mixed(state, MixedControl(("sigma",) * 3, targets), lattice_params)
    assert res.status == "done", res.message
    assert max(res.stress_error) <= 1e-3
    np.testing.assert_allclose(res.p[1:], p, rtol=1e-3)
    # elastic: the strains follow the pressure back and forth (same p, same strain)
    ev = np.array(res.volumetric_strain)
    assert ev[2] < ev[1] < ev[3] < 0 < ev[4]


@pytest.fixture(scope="module")
def jammed():
    state, report = generate_packing(64, seed=1, pressure=100.0)
    return state, report.pressure


def _granular(update="path"):
    return RelaxParams(
        contact=LinearCoulomb(kn=KN, kt=KT, mu=0.5), tol=1e-5, stress_tol=1e-5,
        max_iter=200_000, spring_update=update, fallback="damped",
    )  # fmt: skip


@pytest.mark.parametrize(
    ("update", "jacobian"), [("path", "broyden"), ("increment", "broyden"), ("path", "newton")]
)
def test_constant_pressure_shear_holds_the_pressure(jammed, update, jacobian):
    """σ11 = σ22 = −p within 1e-3 of p at every increment while F12 grows to 0.01.

    Measured (64 disks, seed 1): outer iterations per increment 2–4 (mean 3.4) with the path
    springs and Broyden's update, 2–8 (4.6) with a fresh condensation at every iterate, 2–13
    (4.4) with the increment springs; q/p 0.38–0.41 at γ = 0.01."""
    state, _ = jammed
    p = 100.0
    res = run_mixed(
        state, pressure_shear(p, 0.01, 10), _granular(update), MixedParams(jacobian=jacobian)
    )
    assert res.status == "done", res.message
    assert len(res.sigma) == 11
    assert max(res.stress_error[1:]) <= 1e-3, res.stress_error
    for s in res.sigma[1:]:
        assert abs(s[0][0] + p) <= 1e-3 * p and abs(s[1][1] + p) <= 1e-3 * p
    assert [F[0][1] for F in res.F[1:]] == pytest.approx(np.linspace(0.001, 0.01, 10), abs=1e-15)
    # the packing is sheared: q/p mobilized, and it dilates or contracts freely
    assert res.q_over_p[-1] > 0.1
    print(update, jacobian, res.outer, res.stress_error, res.volumetric_strain[-1])
    assert max(res.outer) <= MixedParams().max_outer


def test_constant_piola_stress_shear(jammed):
    """P11 = P22 = −p (the nominal stress on the reference faces) while F12 grows."""
    state, _ = jammed
    p = 100.0
    control = MixedControl(
        ("sigma", "F", "sigma"), pressure_shear(p, 0.004, 4).targets, measure="piola"
    )
    res = run_mixed(state, control, _granular())
    assert res.status == "done", res.message
    for P in res.P[1:]:
        assert abs(P[0][0] + p) <= 1e-3 * p and abs(P[1][1] + p) <= 1e-3 * p


def test_stress_controlled_unloading_reloading_cycle(jammed):
    """Isotropic p: 200 → 400 → 200 → 500 on a frictional packing, every target within 1e-3;
    the unloading leaves a residual compaction (measured: ε_v at p = 200 −2.469e-3 loading,
    −2.541e-3 after the unloading; at 400 −6.617e-3 and −6.682e-3)."""
    state, _ = jammed
    p = np.array([200, 300, 400, 300, 200, 300, 400, 500.0])
    control = MixedControl(("sigma",) * 3, np.stack([-p, 0 * p, -p], axis=1))
    res = run_mixed(state, control, _granular())
    assert res.status == "done", res.message
    assert max(res.stress_error) <= 1e-3
    np.testing.assert_allclose(res.p[1:], p, rtol=1e-3)
    ev = res.volumetric_strain
    assert ev[3] < ev[2] < ev[1] < 0  # loading compacts
    assert ev[5] < ev[1] and ev[7] < ev[3]  # irreversible compaction over the cycle
    assert ev[8] < ev[7]


def test_tension_on_a_cohesionless_packing_collapses(jammed):
    """σ = +0.2 p I is out of reach without cohesion: detected and reported, not looped on."""
    state, p0 = jammed
    targets = np.array([[-0.5 * p0, 0.0, -0.5 * p0], [0.2 * p0, 0.0, 0.2 * p0]])
    t0 = time.perf_counter()
    res = run_mixed(state, MixedControl(("sigma",) * 3, targets), _granular(), MixedParams())
    wall = time.perf_counter() - t0
    assert res.status == "collapse", (res.status, res.message)
    assert "increment 2" in res.message and "collapses" in res.message
    assert len(res.sigma) == 2  # the first increment (half the pressure) was followed
    assert res.stress_error[1] <= 1e-3
    assert wall < 120
    print(res.message, wall)


def test_shear_stress_beyond_the_strength_collapses(jammed):
    """σ12 = 0.9 p under σ11 = σ22 = −p: beyond the strength of a μ = 0.5 packing."""
    state, _ = jammed
    p = 100.0
    q = np.array([0.2, 0.9]) * p
    targets = np.stack([-np.full(2, p), q, -np.full(2, p)], axis=1)
    t0 = time.perf_counter()
    res = run_mixed(state, MixedControl(("sigma",) * 3, targets), _granular())
    wall = time.perf_counter() - t0
    assert res.status == "collapse", (res.status, res.message)
    assert "increment 2" in res.message
    assert res.stress_error[1] <= 1e-3
    assert wall < 180
    print(res.message, wall, res.cutbacks)


def test_strain_only_control_is_the_relaxation(jammed):
    state, _ = jammed
    params = _granular()
    targets = np.array([[1.0, 2e-3, 1.0]])
    res = run_mixed(state, MixedControl(("F",) * 3, targets), params)
    direct = relax(relax(state, np.eye(2), params).state, [[1.0, 2e-3], [0.0, 1.0]], params)
    np.testing.assert_array_equal(np.array(res.sigma[-1]), direct.sigma)


# ------------------------------------------------------------------ re-anchoring
def _iterate(state, shift):
    """A stand-in for a relaxation result: ``state`` with its centres moved by ``shift``."""
    from types import SimpleNamespace

    return SimpleNamespace(state=state.replace(positions=np.asarray(state.positions) + shift))


def test_the_anchor_is_the_best_iterate_past_the_jump(jammed):
    from micro_worker.dem import mixed as M

    state, _ = jammed
    n, r = state.n_particles, float(np.mean(state.radii))
    rng = np.random.default_rng(0)
    near = _iterate(state, 0.0)  # no rearrangement: the near side of the jump
    far = [_iterate(state, rng.normal(0, 0.2 * r, (n, 2))) for _ in range(2)]
    # a whole cell vector is no displacement (the periodic image)
    image = _iterate(state, np.asarray(state.cell)[:, 0])
    reason = "outer iteration 3: no step along the Newton direction reduced the stress error"
    mp = MixedParams()
    seen = [(near, 0.01), (far[0], 0.4), (far[1], 0.3), (image, 0.02)]
    att = M._Attempt(ok=False, reason=reason, seen=seen)
    assert M._anchor(att, state, mp) == (far[1], 0.3)  # the best of the rearranged ones
    # nothing rearranged: the best iterate overall (the periodic image counts as not moved)
    att = M._Attempt(ok=False, reason=reason, seen=[(near, 0.05), (image, 0.02)])
    assert M._anchor(att, state, mp) == (image, 0.02)
    # beyond anchor_tol, or a failure no anchor can help: none
    assert M._anchor(att, state, MixedParams(anchor_tol=0.01)) is None
    for why in ("the stress-controlled strain ran away", "the packing came apart", "is singular"):
        assert M._anchor(M._Attempt(ok=False, reason=why, seen=seen), state, mp) is None


def test_after_an_anchor_the_strain_only_moves_forwards(jammed, monkeypatch):
    """An anchor rebases the increment: the cut-backs that follow interpolate from the anchor,
    so the prescribed F22 never steps back towards the increment's start; a run that then fails
    keeps the last recorded increment as its final state (not the off-target anchor)."""
    from micro_worker.dem import mixed as M

    state, p0 = jammed
    params = _granular()
    control = MixedControl(("sigma", "F", "F"), [[-p0, 0.0, 0.996]])
    calls = []

    def fake_attempt(start, target, s, params, mp, s_floor, measure, frame):
        calls.append(float(target[2]))
        if len(calls) > 1:  # every later attempt fails, with nothing to anchor at
            return M._Attempt(ok=False, reason="outer iteration 1: no step reduced the error")
        u = M._components(start.res.state.F)
        u[~s] = target[~s]
        res = relax(start.res.state, M._matrix(u), params)
        assert res.converged
        return M._Attempt(ok=False, reason="outer iteration 2: no step", seen=[(res, 0.1)])

    monkeypatch.setattr(M, "_attempt", fake_attempt)
    res = run_mixed(state, control, params, MixedParams(max_cutbacks=2))
    assert res.status == "failed"
    assert calls[0] == 0.996 and len(calls) == 4  # anchored, retried, cut back twice
    assert all(c == pytest.approx(0.996, abs=1e-15) for c in calls[1:])
    assert len(res.F) == 1 and np.array_equal(res.final_state.F, state.F)
