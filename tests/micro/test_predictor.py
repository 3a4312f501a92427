"""The linearized predictor of the relaxation (micro_worker.dem.relax.predictor)."""

from __future__ import annotations

import numpy as np
import pytest

from micro_worker.dem.contact.laws import LinearCoulomb
from micro_worker.dem.frame import build_frame
from micro_worker.dem.packing import generate_packing
from micro_worker.dem.relax import BoundaryParams, RelaxParams, relax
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
    # no increment, nothing predicted: a solve at ΔF = 0 is not counted as one avoided
    still = relax(state, state.F, p, predictor=condense(state, p))
    assert still.converged and not still.predicted and still.start == "affine"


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
    # the per-increment springs' hand-over flag, optional the same way
    assert old["path_springs"].dtype == np.bool_ and not old["path_springs"].any()
    switched = wire.decode(
        wire.encode("solve_reply", path_springs=np.array([False, True]), **fields)
    )
    np.testing.assert_array_equal(switched["path_springs"], [False, True])
    with pytest.raises(wire.WireError, match="path_springs"):
        wire.decode(wire.encode("solve_reply", path_springs=np.zeros(1, bool), **fields))


# ------------------------------------------------------------------ boundary frames
# a packing the predictor was not written on (48 disks, seed 9), under D, P and S frames
FRAME_TOL = RelaxParams().tol  # the job's relaxation tolerance (1e-4)


def _rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def framed48():
    return build_frame(generate_packing(48, seed=9)[0])


def _framed_committed(framed48, bc, mu):
    """The frame's state relaxed far below the tolerance (the committed state), the params."""
    framed, frame = framed48
    p = RelaxParams(contact=LinearCoulomb(mu=mu), boundary=BoundaryParams(bc=bc))
    tight = p.with_(tol=1e-9, stress_tol=1e-9, max_iter=300_000)
    start = relax(framed, np.eye(2), tight, frame=frame)
    assert start.converged, start.flags
    return start.state, frame, p, tight


@pytest.mark.parametrize("bc", ["D", "P", "S"])
def test_accepted_on_a_frame_is_the_equilibrium_to_the_tolerance(framed48, bc):
    state, frame, p, tight = _framed_committed(framed48, bc, mu=1e9)
    F = _shear(1e-5)
    pred = relax(state, F, p, frame=frame, predictor=condense(state, p, frame))
    full = relax(state, F, p, frame=frame)
    exact = relax(state, F, tight, frame=frame)
    assert pred.converged and pred.predicted and pred.iterations == 0, pred.flags
    assert full.converged and exact.converged
    # sticking contacts, none opening or closing: the response is linear in ΔF up to O(ΔF²),
    # so the accepted prediction is an equilibrium at least as close to the exact one as a
    # relaxation to the same tolerance (measured: 1.1e-8..1.3e-8 of |P| from the exact
    # stress, the full relaxation 4.5e-5 (D), 1.8e-4 (P), 2.3e-4 (S))
    assert _rel(pred.P, exact.P) <= _rel(full.P, exact.P)
    # a wrong frame kinematics of the predictor (affine centres on a frame, say) would leave
    # the constraint violated: it is the relaxed one (D, P: the penalty's f/ε_f, 4.6e-5; S 1.2e-9)
    assert pred.constraint_violation <= 1.1 * exact.constraint_violation + 1e-12


@pytest.mark.parametrize("bc", ["D", "P", "S"])
def test_rejected_on_a_frame_at_slip_onset_equals_the_full_relaxation(framed48, bc):
    state, frame, p, _ = _framed_committed(framed48, bc, mu=0.5)
    cond = condense(state, p, frame)
    F = _shear(1e-4)  # sticking, this increment is accepted (the test above at 1e-5: also)
    x, theta = predicted_start(state, F, cond, periodic=False)
    assert slip_onsets(state, x, theta, F, p) > 0
    pred = relax(state, F, p, frame=frame, predictor=cond)
    full = relax(state, F, p, frame=frame)
    assert pred.converged and not pred.predicted and pred.iterations >= 1, pred.flags
    assert pred.start == "predictor" and full.converged
    # both meet the tolerance on the same slip path: each is within its relaxation error of
    # the equilibrium (measured up to 2.9e-4 |P| against relaxations to 1e-9 at tol 1e-4),
    # so they agree to twice that: 10 tol.  Measured 1.3e-4 (D), 2.0e-4 (P), 2.3e-4 (S)
    assert _rel(pred.P, full.P) <= 10 * FRAME_TOL


@pytest.mark.parametrize("bc", ["periodic", "D"])
def test_the_predictor_follows_the_quasi_static_path(framed48, bc):
    """On this packing a sticking increment of 1e-4 relaxed from the affine map lands on
    another equilibrium with the same contacts (its transient opens and recloses weak
    contacts, resetting their springs: spring differences up to 0.8 on forces of order 1,
    |ΔP| 2.6e-4..2.9e-4 |P|); the quasi-static path (the increment in four sub-steps, each
    relaxed to 1e-9) is the predictor's equilibrium."""
    if bc == "periodic":
        p = RelaxParams(contact=LinearCoulomb(mu=1e9))
        tight = p.with_(tol=1e-9, stress_tol=1e-9, max_iter=300_000)
        state, frame = relax(generate_packing(48, seed=9)[0], np.eye(2), tight).state, None
    else:
        state, frame, p, tight = _framed_committed(framed48, bc, mu=1e9)
    F = _shear(1e-4)
    pred = relax(state, F, p, frame=frame, predictor=condense(state, p, frame))
    assert pred.converged and pred.predicted, pred.flags
    path = state
    for k in range(1, 5):
        step = relax(path, _shear(2.5e-5 * k), tight, frame=frame)
        assert step.converged, step.flags
        path = step.state
    # the prediction's own residual is 3e-6..4e-6 (below tol): measured 4.6e-7 (periodic),
    # 1.1e-6 (D) of |P| from the quasi-static path, 250x closer than the affine start
    assert _rel(pred.P, step.P) <= 0.1 * FRAME_TOL
