"""Mixed stress/strain control on the boundary frames D, P, S (micro_worker.dem.mixed with a
frame): the stress-controlled components of F are the unknowns, the frame's prescribed F
follows them, and the controlled stress is the frame's support-force stress."""

import time

import numpy as np
import pytest

from micro_worker.dem.frame import build_frame
from micro_worker.dem.mixed import (
    MixedControl,
    MixedParams,
    isotropic_compression,
    pressure_shear,
    run_mixed,
)
from micro_worker.dem.packing import generate_packing, packing_report
from micro_worker.dem.relax import BoundaryParams, LinearCoulomb, RelaxParams, relax

from helpers import KN, KT, triangular_lattice

R = 1.0
SPACING = 2 * R - 1e-3
P0 = np.sqrt(3) * KN * (2 * R - SPACING) / SPACING  # p = √3 k_n δ / a (test_lattice.py)
LATTICE = RelaxParams(
    contact=LinearCoulomb(kn=KN, kt=KT, mu=10.0), tol=1e-8, stress_tol=1e-8, max_iter=300_000
)


def on_frame(params, bc, eps_f=100.0):
    return params.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=eps_f))


def exact_volumetric_strain(p):
    """det F − 1 of the perfect lattice at pressure p: p = √3 k_n (2r / a − 1), a = λ a₀."""
    lam = 2 * R / (SPACING * (1 + p / (np.sqrt(3) * KN)))
    return lam**2 - 1


@pytest.fixture(scope="module")
def lattice():
    state = relax(triangular_lattice(8, 8, R, SPACING, offset=(0.3, 0.2)), np.eye(2), LATTICE).state
    framed, frame = build_frame(state)
    return framed, frame


def _compress(lattice, bc, eps_f):
    framed, frame = lattice
    control = isotropic_compression(2 * P0, 2, P0)  # p = 1.5 p₀, 2 p₀
    res = run_mixed(
        framed, control, on_frame(LATTICE, bc, eps_f), MixedParams(rtol=1e-8), frame=frame
    )
    assert res.status == "done", res.message
    for sigma, target in zip(res.sigma[1:], control.targets, strict=True):
        np.testing.assert_allclose(
            np.array(sigma)[[0, 0, 1], [0, 1, 1]], target, rtol=0, atol=1e-8 * 2 * P0
        )
    assert max(res.stress_error) <= 1e-8
    return res, control


def _strain_errors(res, control):
    """(det F − 1) / exact − 1 at every increment."""
    p = -control.targets[:, 0]
    return np.array(res.volumetric_strain[1:]) / exact_volumetric_strain(p) - 1


@pytest.mark.parametrize("bc", ["D", "P"])
def test_lattice_on_d_and_p_frames_reaches_the_pressure_of_its_bulk_modulus(lattice, bc):
    """Isotropic stress control of the perfect lattice to 2 p₀ on a D or P frame: its affine
    response is the periodic cell's, so the frame contracts to the exact finite-strain stretch
    of each pressure up to the penalty's compliance, O(k_n / ε_f) (the frame copies lag
    F X by f / ε_f): measured 7.1e-4 (D) and 3.6e-4 (P) at 2 p₀, 1.1e-3 and 5.5e-4 at 1.5 p₀,
    with ε_f = 10³ k_n, ten times that at 10² k_n. The tolerance 2e-3 is twice k_n / ε_f; the
    linear bulk modulus K = √3 k_n r / a₀ gives the strain to O(ε) = 1e-3 more (3e-3 in the
    periodic test)."""
    res, control = _compress(lattice, bc, 1000.0)
    errors = _strain_errors(res, control)
    assert np.all(np.abs(errors) < 2e-3), errors
    F = np.array(res.F[-1])
    assert abs(F[0, 1]) < 1e-6 and F[0, 0] == pytest.approx(F[1, 1], rel=1e-6)
    bulk = np.sqrt(3) * KN * R / SPACING
    linear = -(2 * P0 - P0) / bulk
    assert res.volumetric_strain[-1] == pytest.approx(linear, rel=5e-3)
    assert max(res.outer) <= 4, res.outer
    # the deviation is the penalty's: ten times the penalty, a tenth of the error
    coarse, _ = _compress(lattice, bc, 100.0)
    ratio = _strain_errors(coarse, control) / errors
    assert np.all((ratio > 7) & (ratio < 13)), ratio


def test_lattice_on_an_s_frame_is_softer(lattice):
    """S on the same lattice meets the stress targets too, but its response is not affine:
    the uniform traction increments on the polygon's lumped (zig-zag) normals are not the
    support forces the affine field needs, and the boundary layer gives way. Measured: det F − 1
    2.53 % beyond the exact value at both ε_f = 10² and 10³ k_n (not a penalty error), with a
    shear F12 = 2.9e-5 under the isotropic stress (3 % of |det F − 1|)."""
    errors = {}
    for eps in (100.0, 1000.0):
        res, control = _compress(lattice, "S", eps)
        errors[eps] = _strain_errors(res, control)
        assert np.all((errors[eps] > 0.01) & (errors[eps] < 0.05)), errors[eps]
        F = np.array(res.F[-1])
        assert 0.01 < abs(F[0, 1] / res.volumetric_strain[-1]) < 0.06
    np.testing.assert_allclose(errors[1000.0], errors[100.0], atol=1e-3)


def test_frame_and_bc_must_agree(lattice):
    framed, frame = lattice
    control = isotropic_compression(2 * P0, 1, P0)
    with pytest.raises(ValueError, match="'periodic' needs no frame"):
        run_mixed(framed, control, LATTICE, frame=frame)
    with pytest.raises(ValueError, match="'P' needs a frame"):
        run_mixed(framed, control, on_frame(LATTICE, "P"))
    with pytest.raises(ValueError, match="apart"):
        MixedParams(apart=1.5)


@pytest.fixture(scope="module")
def jammed():
    state, report = generate_packing(64, seed=1, pressure=100.0)
    framed, frame = build_frame(state)
    return state, framed, frame, report.pressure


def _granular():
    return RelaxParams(
        contact=LinearCoulomb(kn=KN, kt=KT, mu=0.5), tol=1e-5, stress_tol=1e-5,
        max_iter=200_000, fallback="damped",
    )  # fmt: skip


def test_constant_pressure_shear_on_frames_holds_the_pressure_and_brackets(jammed):
    """σ11 = σ22 = −p within 1e-3 of p at every increment on D, P and S while F12 grows to
    0.01, and the shear stress increments bracket: D ≥ P ≥ S at every increment, P the
    periodic cell within 5 % (measured on seeds 1–3: D ≥ P ≥ S at every increment; at γ = 0.01,
    seed 1, Δσ12 = 74.1 (D), 55.0 (P), 53.9 (S), 55.0 (periodic))."""
    state, framed, frame, _ = jammed
    p = 100.0
    control = pressure_shear(p, 0.01, 5)
    params = _granular()
    runs = {"periodic": run_mixed(state, control, params)}
    for bc in ("D", "P", "S"):
        runs[bc] = run_mixed(framed, control, on_frame(params, bc), frame=frame)
    for bc, res in runs.items():
        assert res.status == "done", (bc, res.message)
        assert len(res.sigma) == 6
        assert max(res.stress_error[1:]) <= 1e-3, (bc, res.stress_error)
        for s in res.sigma[1:]:
            assert abs(s[0][0] + p) <= 1e-3 * p and abs(s[1][1] + p) <= 1e-3 * p, (bc, s)
        assert [F[0][1] for F in res.F[1:]] == pytest.approx(np.linspace(0.002, 0.01, 5))
        assert max(res.outer) <= MixedParams().max_outer
    # Z over the packing's particles: a frame starts from the periodic packing's contacts
    periodic_z = runs["periodic"].coordination[0]
    for bc in ("D", "P", "S"):
        assert runs[bc].coordination[0] == pytest.approx(periodic_z, rel=1e-12)
    # (over the copies it would be another number: a frame copy realizes part of its contacts)
    assert packing_report(framed, np.zeros((2, 2)), 2).coordination != pytest.approx(periodic_z)
    d12 = {bc: np.array(r.sigma)[1:, 0, 1] - r.sigma[0][0][1] for bc, r in runs.items()}
    assert np.all(d12["D"] >= d12["P"]) and np.all(d12["P"] >= d12["S"]), d12
    scale = np.max(np.abs(d12["periodic"]))
    assert np.max(np.abs(d12["P"] - d12["periodic"])) < 0.05 * scale, d12


def test_tension_on_a_frame_collapses(jammed):
    """σ = +0.2 p I on a P frame of a cohesionless packing: the relaxations beyond zero stress
    diverge as the contacts open (the ties keep forces where the contacts are gone, no
    stress-free equilibrium as in the periodic cell): "the packing came apart", a collapse,
    reported after the cut-backs, not looped on."""
    _, framed, frame, p0 = jammed
    targets = np.array([[-0.5 * p0, 0.0, -0.5 * p0], [0.2 * p0, 0.0, 0.2 * p0]])
    t0 = time.perf_counter()
    res = run_mixed(framed, MixedControl(("sigma",) * 3, targets), on_frame(_granular(), "P"),
                    frame=frame)  # fmt: skip
    wall = time.perf_counter() - t0
    assert res.status == "collapse", (res.status, res.message)
    assert "increment 2" in res.message and "came apart" in res.message
    assert len(res.sigma) == 2  # the first increment (half the pressure) was followed
    assert res.stress_error[1] <= 1e-3
    assert wall < 60
    print(res.message, wall)


def test_unloading_an_s_frame_in_one_increment_passes_its_jump(jammed):
    """Unloading S from p to p/2 in one increment: near the target the S stress jumps with F
    (the boundary layer lands in another equilibrium), which stopped this path as a false
    "collapse" (limit point) before re-anchoring; now one anchor carries it through."""
    _, framed, frame, p0 = jammed
    control = isotropic_compression(0.5 * p0, 1, p0)
    res = run_mixed(framed, control, on_frame(_granular(), "S"), MixedParams(), frame=frame)
    assert res.status == "done", res.message
    assert res.stress_error[-1] <= 1e-3
    assert res.p[-1] == pytest.approx(0.5 * p0, rel=1e-3)
    assert 1 <= res.anchors[-1] <= MixedParams().max_anchors
    assert res.anchor_error[-1] <= MixedParams().anchor_tol
