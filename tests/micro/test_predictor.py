"""The linearized predictor of the relaxation (micro_worker.dem.relax.predictor)."""

from __future__ import annotations

import numpy as np
import pytest

from micro_worker.dem.contact.laws import LinearCoulomb
from micro_worker.dem.packing import generate_packing
from micro_worker.dem.relax import RelaxParams, relax
from micro_worker.dem.relax.predictor import CondensationCache, predicted_start, slip_onsets
from micro_worker.dem.tangent import condense
from micro_worker.service.batch import TangentSettings, evaluate_points


def _shear(g):
    return np.array([[1.0, g], [0.0, 1.0]])


@pytest.fixture(scope="module")
def tight():
    """A 64-disk packing relaxed far below the job tolerance (sticking and μ = 0.5)."""
    out = {}
    for mu in (1e9, 0.5):
        p = RelaxParams(contact=LinearCoulomb(mu=mu))
        s = generate_packing(64, seed=1)[0]
        out[mu] = (relax(s, np.eye(2), p.with_(tol=1e-9, stress_tol=1e-9)).state, p)
    return out


def test_accepted_on_a_small_sticking_increment(tight):
    state, p = tight[1e9]
    full = relax(state, _shear(1e-6), p)
    pred = relax(state, _shear(1e-6), p, predictor=condense(state, p))
    assert pred.converged and pred.predicted and pred.iterations == 0
    assert pred.start == "predictor" and full.iterations > 0
    # both meet the relaxation tolerance: their stresses agree to it
    assert np.linalg.norm(pred.P - full.P) <= 1e-4 * np.linalg.norm(full.P)
    # the committed history is the kernel's update for the predicted configuration
    x, theta = predicted_start(state, _shear(1e-6), condense(state, p), periodic=True)
    again = relax(state, _shear(1e-6), p, predictor=condense(state, p))
    np.testing.assert_array_equal(again.state.contact_spring, pred.state.contact_spring)
    np.testing.assert_array_equal(again.state.rotations, theta)


def test_rejected_on_slip_onset_and_relaxed(tight):
    state, _ = tight[0.5]
    # a loose tolerance that the prediction meets, and a friction that slips: only the
    # slip-onset test can reject it
    p = RelaxParams(contact=LinearCoulomb(mu=0.02), tol=0.5, stress_tol=1e-4)
    cond = condense(state, p)
    F = _shear(2e-3)
    x, theta = predicted_start(state, F, cond, periodic=True)
    assert slip_onsets(state, x, theta, F, p) > 0
    pred = relax(state, F, p, predictor=cond)
    assert pred.converged and not pred.predicted and pred.iterations >= 1
    full = relax(state, F, p)
    assert np.linalg.norm(pred.P - full.P) <= 0.05 * np.linalg.norm(full.P)


def test_rejected_result_equals_the_full_relaxation(tight):
    state, p = tight[0.5]
    F = _shear(5e-4)  # contacts change at this increment
    pred = relax(state, F, p, predictor=condense(state, p))
    full = relax(state, F, p)
    assert pred.converged and not pred.predicted and pred.iterations > 0
    # measured 2.2e-3 (|ΔP_12| / |P_12| 2.6 %): with slip the equilibrium reached depends on
    # the relaxation's path, from either start; both meet the tolerance
    assert np.linalg.norm(pred.P - full.P) <= 5e-3 * np.linalg.norm(full.P)


def test_fewer_iterations_from_the_predictor_on_a_frictional_path():
    p = RelaxParams(contact=LinearCoulomb(mu=0.5))
    state = relax(generate_packing(64, seed=1)[0], np.eye(2), p).state
    affine = predicted = 0
    for k in range(1, 6):
        F = _shear(2e-5 * k)
        a = relax(state, F, p)
        b = relax(state, F, p, predictor=condense(state, p))
        assert a.converged and b.converged
        affine += a.iterations
        predicted += b.iterations
        state = b.state
    # measured 130 against 172 iterations on this packing (2026-12-16)
    assert predicted < 0.9 * affine


def test_batch_with_the_predictor_does_not_depend_on_cache_hits(tight, monkeypatch):
    from micro_worker.service import batch as batch_module

    state, p = tight[0.5]
    F = np.stack([_shear(1e-5), _shear(-1e-5)])
    settings = TangentSettings(predictor=True)
    runs = []
    for _ in range(2):  # a cold cache, then a warm one
        cache = CondensationCache()
        monkeypatch.setattr(batch_module, "CONDENSATIONS", cache)
        runs.append(evaluate_points([state, state], F, [p, p], None, True, settings))
        runs.append(evaluate_points([state, state], F, [p, p], None, True, settings))
        assert cache.hits >= 2
    for r in runs[1:]:
        np.testing.assert_array_equal(r.P, runs[0].P)
        np.testing.assert_array_equal(r.A, runs[0].A)
        np.testing.assert_array_equal(r.iterations, runs[0].iterations)
        np.testing.assert_array_equal(r.predicted, runs[0].predicted)
    off = evaluate_points([state, state], F, [p, p], None, False, TangentSettings())
    assert not off.predicted.any()
    np.testing.assert_allclose(runs[0].P, off.P, rtol=1e-3)


def test_bad_predictor_setting_is_rejected():
    with pytest.raises(ValueError, match="predictor"):
        TangentSettings(predictor="yes")
    from pydantic import ValidationError

    from macro_server.job.schema import RVEMaterialSpec

    with pytest.raises(ValidationError, match="predictor"):
        RVEMaterialSpec(predictor="maybe")
    assert RVEMaterialSpec(predictor=True).predictor is True


def test_wire_carries_predicted_and_reads_old_replies():
    from micro_worker.service import wire

    k = 2
    fields = dict(
        request="ab" * 8, worker="w", points=np.arange(k), P=np.zeros((k, 2, 2)),
        sigma=np.zeros((k, 2, 2)), A=None, status=np.zeros(k, np.int64),
        iterations=np.zeros(k, np.int64), contacts=np.zeros(k, np.int64),
        n_particles=np.zeros(k, np.int64), fallbacks=np.zeros(k, bool), trial=None,
        trial_sha256=None, timing={}, cache_hits=0, cache_misses=0,
    )  # fmt: skip
    old = wire.decode(wire.encode("solve_reply", **fields))
    assert old["predicted"].dtype == np.bool_ and not old["predicted"].any()
    new = wire.decode(wire.encode("solve_reply", predicted=np.array([True, False]), **fields))
    np.testing.assert_array_equal(new["predicted"], [True, False])
    with pytest.raises(wire.WireError, match="predicted"):
        wire.decode(wire.encode("solve_reply", predicted=np.ones(3, bool), **fields))
