"""The RVE material: batched evaluation equals standalone relaxations, in and out of process."""

import numpy as np
import pytest

from macro_server.rve.material import RVEMaterial, TangentSettings
from micro_worker.dem.frame import build_frame
from micro_worker.dem.relax import BoundaryParams, LinearCoulomb, RelaxParams, relax
from micro_worker.dem.tangent import condense, condensed_tangent

from helpers import KN, KT, shear

PARAMS = RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=0.5))


def _gradients():
    return np.array([shear(1e-3), np.diag([0.999, 1.0005]), [[1.0, -5e-4], [2e-4, 0.9995]]])


def test_batch_equals_standalone_relax_and_commits_nothing(packing64):
    material = RVEMaterial(
        initial=[packing64] * 3, params=PARAMS, workers=1, tangent=TangentSettings(method="fd")
    )
    committed = material.initial_states(3)
    F = _gradients()
    out = material.evaluate(F, committed, need_tangent=True)
    assert np.all(out.status == 0)
    for g in range(3):
        ref = relax(packing64, F[g], PARAMS)
        np.testing.assert_array_equal(out.P[g], ref.P)
        np.testing.assert_array_equal(out.trial_states[g].positions, ref.state.positions)
        # the consistent tangent: central differences of relaxations from the committed state
        tight = PARAMS.with_(tol=1e-8, stress_tol=1e-8)
        for k in range(2):
            for L in range(2):
                dF = np.zeros((2, 2))
                dF[k, L] = 1e-5
                column = (
                    relax(packing64, F[g] + dF, tight).P - relax(packing64, F[g] - dF, tight).P
                ) / 2e-5
                np.testing.assert_array_equal(out.A[g][:, :, k, L], column)
    assert committed[0] is packing64  # evaluation never touches the committed states
    # a second evaluation from the same committed states gives the same answer (stateless)
    again = material.evaluate(F, committed, need_tangent=False)
    np.testing.assert_array_equal(again.P, out.P)
    assert again.A is None


def test_default_tangent_is_the_condensed_one_of_the_trial_state(packing64):
    """The default RVE tangent: static condensation of each relaxed trial state (with its own
    parameters: an imperfect point keeps its μ)."""
    weak = PARAMS.with_(contact=LinearCoulomb(kn=KN, kt=KT, mu=0.25))
    material = RVEMaterial(initial=[packing64] * 3, params=[PARAMS, weak, PARAMS], workers=1)
    assert material.tangent.method == "condensed"
    F = _gradients()
    out = material.evaluate(F, material.initial_states(3), need_tangent=True)
    assert np.all(out.status == 0)
    for g, params in enumerate([PARAMS, weak, PARAMS]):
        np.testing.assert_array_equal(out.A[g], condense(out.trial_states[g], params).A)
    with pytest.raises(ValueError, match="tangent method: 'exact' is not one of"):
        TangentSettings(method="exact")


@pytest.mark.slow
def test_worker_processes_give_the_same_numbers(packing64):
    framed, frame = build_frame(packing64)
    params = PARAMS.with_(boundary=BoundaryParams(bc="P"))
    F = _gradients()
    serial = RVEMaterial(initial=[framed] * 3, params=params, frames=[frame] * 3, workers=1)
    with RVEMaterial(initial=[framed] * 3, params=params, frames=[frame] * 3, workers=2) as pool:
        parallel = pool.evaluate(F, pool.initial_states(3), need_tangent=True)
    ref = serial.evaluate(F, serial.initial_states(3), need_tangent=True)
    np.testing.assert_array_equal(parallel.P, ref.P)
    np.testing.assert_array_equal(parallel.A, ref.A)
    np.testing.assert_array_equal(parallel.status, ref.status)


def test_failure_is_a_status_not_an_exception(packing64):
    material = RVEMaterial(initial=[packing64] * 2, params=PARAMS.with_(max_iter=3), workers=1)
    out = material.evaluate(np.array([shear(2e-3), np.eye(2)]), material.initial_states(2))
    assert out.status[0] != 0 and np.all(np.isnan(out.P[0]))
    assert out.trial_states[0] is packing64
    with pytest.raises(ValueError, match="det F > 0"):
        material.evaluate(np.array([np.diag([1.0, -1.0]), np.eye(2)]), material.initial_states(2))
    with pytest.raises(ValueError, match="Gauss points"):
        material.initial_states(5)


@pytest.mark.slow
def test_trial_origin_tangent_is_the_incremental_stiffness_of_the_relaxed_state(packing64):
    """origin="trial": differences of relaxations from the relaxed trial state.  Sticking
    contacts: it is the condensed tangent of that state (a second formula: linearization and
    static condensation; measured 9.6e-7 and 8.6e-7), unlike the committed-origin tangent
    (3e-2 and 5e-5 away).  With friction (contacts at the Coulomb cap) the central difference
    averages continued loading and unloading: the shear column lies between the sliding and
    the sticking branch of the condensed tangent."""
    stick = PARAMS.with_(contact=LinearCoulomb(kn=KN, kt=KT, mu=1e9), tol=1e-9, stress_tol=1e-9)
    F = _gradients()[[0, 2]]
    settings = {"step": 1e-6, "tol": 1e-9, "method": "fd"}
    trial = RVEMaterial(
        initial=[packing64] * 2,
        params=stick,
        workers=1,
        tangent=TangentSettings(origin="trial", **settings),
    ).evaluate(F, [packing64] * 2)
    committed = RVEMaterial(
        initial=[packing64] * 2, params=stick, workers=1, tangent=TangentSettings(**settings)
    ).evaluate(F, [packing64] * 2)
    for g in range(2):
        A, info = condensed_tangent(trial.trial_states[g], stick)
        assert info["sliding"] == 0
        scale = np.abs(A).max()
        assert np.abs(trial.A[g] - A).max() < 5e-6 * scale
        assert np.abs(committed.A[g] - A).max() > 2e-5 * scale  # the origin is used

    material = RVEMaterial(
        initial=[packing64],
        params=PARAMS,
        workers=1,
        tangent=TangentSettings(origin="trial", method="fd"),
    )
    out = material.evaluate(_gradients()[:1], material.initial_states(1))
    state = out.trial_states[0]
    sliding, info = condensed_tangent(state, PARAMS)
    sticking, _ = condensed_tangent(state, PARAMS, branch="sticking")
    assert info["sliding"] > 0
    column = out.A[0][:, :, 0, 1]
    low = np.minimum(sliding, sticking)[:, :, 0, 1]
    high = np.maximum(sliding, sticking)[:, :, 0, 1]
    margin = 1e-3 * np.abs(sticking).max()
    assert np.all(column > low - margin) and np.all(column < high + margin)
    assert np.abs(column - sticking[:, :, 0, 1]).max() > 0.05 * np.abs(sticking).max()
    with pytest.raises(ValueError, match="origin"):
        TangentSettings(origin="elsewhere")
