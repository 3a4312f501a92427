"""Ellipses in the relaxation: energy-consistent forces and torques, objectivity, disk limit."""

import h5py
import numpy as np
import pytest

from micro_worker.dem.contact.geometry import CONTACT, ellipse_contact
from micro_worker.dem.contact.kernel import contact_forces_shaped
from micro_worker.dem.frame import build_frame
from micro_worker.dem.loading import run_path, simple_shear_path
from micro_worker.dem.neighbors import build_pairs, transfer_history
from micro_worker.dem.packing import generate_packing, load_packing_csv, save_packing_csv
from micro_worker.dem.relax import BoundaryParams, LinearCoulomb, RelaxParams, relax
from micro_worker.dem.state import load_state, save_state

from helpers import KN, KT, shear

PARAMS = RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=0.5))


@pytest.fixture(scope="module")
def ellipses64():
    state, report = generate_packing(64, 0.5, 0.7, pressure=100.0, seed=4, kn=KN, aspect=1.8)
    return state, report


def test_ellipse_packing(ellipses64, tmp_path):
    state, report = ellipses64
    assert report.pressure == pytest.approx(100.0, rel=0.02)
    assert 0.84 < report.packing_fraction < 0.92
    assert np.all(state.semi_minor < state.radii)
    np.testing.assert_allclose(state.radii / state.semi_minor, 1.8)
    path = tmp_path / "e.csv"
    save_packing_csv(path, state)
    back = load_packing_csv(path)
    np.testing.assert_array_equal(back.semi_minor, state.semi_minor)
    np.testing.assert_array_equal(back.rotations, state.rotations)
    with h5py.File(tmp_path / "e.h5", "w") as fh:
        save_state(fh.create_group("s"), state)
    with h5py.File(tmp_path / "e.h5", "r") as fh:
        assert load_state(fh["s"]).equals(state)


def _energy_and_forces(state, q, law):
    """E = Σ ½ k_n δ² + f_t²/(2 k_t) after the trial step q0 → q, and the kernel's forces at q."""
    n = state.n_particles
    x0 = np.ascontiguousarray(state.positions)
    theta0 = np.array(state.rotations)
    r, b = np.asarray(state.radii), np.asarray(state.semi_minor)
    pi, pj, sh, _ = build_pairs(x0, r, state.cell, 0.2)
    m = len(pi)
    spring, normal, offset, touch = np.zeros(m), np.zeros((m, 2)), np.zeros(m), np.zeros(m, bool)
    transfer_history(
        n,
        state.contact_pairs[:, 0].copy(),
        state.contact_pairs[:, 1].copy(),
        np.array(state.contact_spring),
        np.array(state.contact_normal),
        np.array(state.contact_offset),
        np.ones(len(state.contact_pairs), bool),
        pi,
        pj,
        spring,
        normal,
        offset,
        touch,
    )
    q = q.reshape(n, 3)
    x = np.ascontiguousarray(x0 + q[:, :2])
    theta = theta0 + q[:, 2]
    force, torque = np.zeros((n, 2)), np.zeros(n)
    contact_forces_shaped(
        x,
        theta,
        theta0,
        r,
        b,
        pi,
        pj,
        sh,
        spring,
        normal,
        offset,
        touch,
        0,
        law,
        force,
        torque,
        np.zeros((2, 2)),
        np.ones(m),
    )
    energy = 0.0
    for k in np.flatnonzero(touch):
        i, j = pi[k], pj[k]
        xj = x[j] + sh[k]
        status, delta, *_ = ellipse_contact(
            x[i, 0], x[i, 1], r[i], b[i], theta[i], xj[0], xj[1], r[j], b[j], theta[j], 0.0, False
        )
        assert status == CONTACT
        energy += 0.5 * law[0] * delta**2 + spring[k] ** 2 / (2 * law[1])
    return energy, np.column_stack([force, torque]).ravel()


@pytest.mark.parametrize("with_springs", [False, True])
def test_forces_and_torques_are_energy_gradients(ellipses64, with_springs):
    state, _ = ellipses64
    res = relax(state, shear(2e-3), PARAMS)  # frictional: springs are loaded
    assert res.converged
    s = res.state
    if not with_springs:
        s = s.replace(contact_spring=np.zeros_like(s.contact_spring))
    law = np.array([KN, KT, 1e9])
    _, f0 = _energy_and_forces(s, np.zeros(3 * s.n_particles), law)
    h = 1e-7
    rng = np.random.default_rng(0)
    scale = np.abs(f0[0::3]).max()
    for dof in rng.choice(3 * s.n_particles, 30, replace=False):
        e = np.zeros(3 * s.n_particles)
        e[dof] = h
        fd = -(_energy_and_forces(s, e, law)[0] - _energy_and_forces(s, -e, law)[0]) / (2 * h)
        # the common normal is solved to 1e-9 rad: consistency to ~1e-5 of the largest force
        assert fd == pytest.approx(f0[dof], abs=1e-4 * scale), dof
    # torques exist without friction: the normal force does not pass through the centres
    if not with_springs:
        assert np.abs(f0[2::3]).max() > 1e-3 * scale


def test_superposed_rotation_of_an_ellipse_packing(ellipses64):
    state, _ = ellipses64
    base = run_path(state, simple_shear_path(3e-3, 3), PARAMS).final_state
    res = relax(base, base.F, PARAMS)
    R = np.array([[np.cos(0.9), -np.sin(0.9)], [np.sin(0.9), np.cos(0.9)]])
    rot = relax(base, R @ base.F, PARAMS)
    assert rot.converged and rot.iterations <= 2
    np.testing.assert_allclose(rot.P, R @ res.P, atol=1e-6 * np.abs(res.P).max())


def test_nearly_circular_ellipses_are_disks(packing64):
    """b = a (1 − 1e-10) goes through the ellipse path and gives the disk response."""
    almost = packing64.replace(semi_minor=packing64.radii * (1 - 1e-10))
    path = simple_shear_path(2e-3, 4)
    disks = run_path(packing64, path, PARAMS.with_(tol=1e-7, stress_tol=1e-7))
    ellipses = run_path(almost, path, PARAMS.with_(tol=1e-7, stress_tol=1e-7))
    assert disks.status == ellipses.status == "done"
    np.testing.assert_allclose(
        np.array(ellipses.sigma),
        np.array(disks.sigma),
        atol=1e-4 * np.abs(np.array(disks.sigma)).max(),
    )


@pytest.mark.parametrize("bc", ["D", "P", "S"])
def test_frame_constraints_with_ellipses(ellipses64, bc):
    state, _ = ellipses64
    framed, frame = build_frame(state)
    p = PARAMS.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=100.0), max_iter=300_000)
    res = run_path(framed, simple_shear_path(1e-3, 2), p, frame=frame)
    assert res.status == "done", res.message
    np.testing.assert_allclose(
        np.array(res.sigma),
        np.array(res.sigma_contacts),
        atol=2e-3 * np.abs(np.array(res.sigma)).max(),
    )


def test_bound_ordering_with_ellipses(ellipses64):
    """D >= P >= S for elliptical particles (small-strain stiffness and mean stress)."""
    state, _ = ellipses64
    framed, frame = build_frame(state)
    path = simple_shear_path(2e-3, 5)
    curves = {}
    for bc in ("D", "P", "S"):
        p = PARAMS.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=100.0), max_iter=400_000)
        res = run_path(framed, path, p, frame=frame)
        assert res.status == "done", res.message
        curves[bc] = np.array(res.sigma)[:, 0, 1]
    gain = {bc: c[1:] - c[0] for bc, c in curves.items()}
    assert gain["D"][0] >= gain["P"][0] >= gain["S"][0]
    assert gain["D"].mean() > gain["P"].mean() > gain["S"].mean()


def test_disk_closed_form_refuses_ellipses(ellipses64):
    from micro_worker.dem.homogenize import love_weber_stress

    with pytest.raises(ValueError, match="for disks"):
        love_weber_stress(ellipses64[0], PARAMS.contact)
