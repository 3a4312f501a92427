"""The tangential springs updated per increment (backward Euler) against per iteration (path).

Per increment the relaxation solves one fixed nonlinear system (the committed springs plus the
trial over the increment, capped): its result does not depend on the relaxation method, its
derivative with respect to F is the condensed tangent of the relaxed state, and the curve does
not depend on how finely the path is cut much more than the per-iteration one does."""

import numpy as np
import pytest

from micro_worker.dem.frame import build_frame
from micro_worker.dem.packing import generate_packing
from micro_worker.dem.relax import BoundaryParams, LinearCoulomb, RelaxParams, fd_tangent, relax
from micro_worker.dem.tangent import condense

from helpers import KN, KT, max_rel_diff, shear, stored_case


def _params(mu, update, **kw):
    return RelaxParams(
        contact=LinearCoulomb(kn=KN, kt=KT, mu=mu), tol=1e-9, stress_tol=1e-9,
        max_iter=300_000, spring_update=update, **kw,
    )  # fmt: skip


@pytest.fixture(scope="module")
def packings():
    """Packings this mode was not written on: 64 disks of seed 5, 64 ellipses of seed 7."""
    return {
        "disk": generate_packing(64, seed=5)[0],
        "ellipse": generate_packing(64, seed=7, aspect=1.5)[0],
    }


def _committed(state, params, frame=None, increments=3, dg=2e-4):
    res = relax(state, np.eye(2), params, frame=frame)
    for k in range(1, increments + 1):
        res = relax(res.state, shear(dg * k), params, frame=frame)
        assert res.converged, res.flags
    return res.state


@pytest.mark.parametrize(
    ("shape", "bc", "mu"),
    [("disk", "periodic", 0.5), ("ellipse", "periodic", 0.3), ("disk", "P", 0.5)],
)
def test_the_condensed_tangent_is_the_derivative_of_the_increment_map(packings, shape, bc, mu):
    """A(trial state) = ∂P/∂F of F ↦ relax(committed, F) at the trial F, with contacts sliding.

    Measured (64 disks, μ = 0.5, ΔF12 = 1e-3): 3e-5 per increment, against 11 % for the
    per-iteration springs, whose map slips more the further F goes (bench/bench_tangent.py).
    """
    params = _params(mu, "increment")
    if shape == "ellipse":
        # the common normal is warm-started from the committed one at every evaluation, which
        # leaves a residual floor near 2e-9 (measured): relax to 1e-8
        params = params.with_(tol=1e-8, stress_tol=1e-8)
    state, frame = packings[shape], None
    if bc != "periodic":
        state, frame = build_frame(state)
        params = params.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=100.0))
    committed = _committed(state, params, frame)
    trial = relax(committed, committed.F + np.array([[0.0, 1e-3], [0.0, 0.0]]), params, frame=frame)
    assert trial.converged, trial.flags
    cond = condense(trial.state, params, frame)
    assert cond.sliding > 0  # the increment slides contacts: the slip branch is exercised
    A_map = fd_tangent(committed, params, frame=frame, F=trial.state.F, step=1e-6)
    err = max_rel_diff(cond.A, A_map)
    assert err < 2e-3, err


def test_the_increment_map_does_not_depend_on_the_relaxation_method(packings):
    """FIRE and damped dynamics reach the same equilibrium per increment (measured 5e-10),
    unlike per-iteration springs, where each method's transient slips differently (1.3e-3)."""
    p_inc, p_path = _params(0.5, "increment"), _params(0.5, "path")
    gaps = {}
    for name, params in (("increment", p_inc), ("path", p_path)):
        committed = _committed(packings["disk"], params)
        F = shear(1.6e-3)
        fire = relax(committed, F, params)
        damped = relax(committed, F, params.with_(method="damped"))
        assert fire.converged and damped.converged
        gaps[name] = max_rel_diff(fire.P, damped.P)
    assert gaps["increment"] < 1e-7, gaps
    assert gaps["path"] > 100 * gaps["increment"], gaps


def test_the_increment_curve_hardly_depends_on_the_step():
    """σ12 at γ = 4e-3 with Δγ = 4e-4 and 1e-4: measured 3e-5 apart per increment and 1.1 %
    per iteration (64 disks, seed 5, μ = 0.5); the per-iteration curve approaches the
    per-increment one as Δγ shrinks (41.07, 41.35, 41.53 against 41.77)."""
    state = generate_packing(64, seed=5)[0]
    end = {}
    for update in ("path", "increment"):
        params = _params(0.5, update).with_(tol=1e-7, stress_tol=1e-7)
        for dg in (4e-4, 1e-4):
            res = relax(state, np.eye(2), params)
            for k in range(1, int(round(4e-3 / dg)) + 1):
                res = relax(res.state, shear(dg * k), params)
                assert res.converged, res.flags
            end[update, dg] = res.P[0, 1]
    inc_gap = abs(end["increment", 4e-4] / end["increment", 1e-4] - 1)
    path_gap = abs(end["path", 4e-4] / end["path", 1e-4] - 1)
    assert inc_gap < 2e-3, end
    assert path_gap > 3 * inc_gap, end
    # the per-iteration curve moves towards the per-increment one as the step shrinks
    assert abs(end["path", 1e-4] - end["increment", 1e-4]) < abs(
        end["path", 4e-4] - end["increment", 1e-4]
    ), end


def test_a_relaxation_without_progress_goes_on_per_iteration_or_is_flagged(packings):
    """The no-progress window: per increment the relaxation goes on from its iterate with
    per-iteration springs (``path_from``); per iteration it ends with ``no_progress`` and the
    fallback method relaxes from the committed state.  A window of 5 iterations forces both."""
    inc = _params(0.5, "increment").with_(tol=1e-4, stress_tol=1e-4)
    committed = _committed(packings["disk"], inc)
    F = shear(1.6e-3)
    plain = relax(committed, F, inc)
    assert plain.converged and plain.path_from == -1
    switched = relax(committed, F, inc.with_(stall_window=5))
    assert switched.converged and switched.path_from > 0
    assert switched.iterations > switched.path_from
    # switched at iteration 11, far from equilibrium, it is mostly a per-iteration relaxation:
    # measured 1.3e-2 from the increment's solution
    assert max_rel_diff(switched.P, plain.P) < 3e-2
    path = inc.with_(spring_update="path", stall_window=5)
    stalled = relax(committed, F, path)
    assert stalled.flags == ["no_progress"] and np.isnan(stalled.P).all()
    assert stalled.state is committed
    handed = relax(committed, F, path.with_(fallback="damped"))
    assert handed.method == "damped"  # its own window ends it too: flagged, not silent
    assert handed.converged or handed.flags == ["no_progress"]
    assert RelaxParams(spring_update="increment").stall_iterations() == 2000
    assert RelaxParams(spring_update="increment", method="damped").stall_iterations() == 2000
    assert RelaxParams().stall_iterations() == 0  # per-iteration springs dissipate


def test_spring_update_is_checked_and_round_trips():
    with pytest.raises(ValueError, match=r"spring_update: 'iteration' is not one of"):
        RelaxParams(spring_update="iteration")
    with pytest.raises(ValueError, match=r"stall_window"):
        RelaxParams(stall_window=-1)
    params = RelaxParams(spring_update="increment")
    assert RelaxParams.from_dict(params.to_dict()) == params
    # the default is not written: set-up files of earlier stores stay identical
    assert not {"spring_update", "stall_window"} & set(RelaxParams().to_dict())
    assert RelaxParams.from_dict(RelaxParams().to_dict()).spring_update == "path"


def test_the_per_increment_cycle_of_fire_goes_on_per_iteration_near_the_increment_solution():
    """Measured: FIRE hovers at 2e-4–2e-3 for 30 000 iterations per increment; after the switch
    to per-iteration springs at 2 305 it converges 49 iterations later, 0.15 % from the
    increment's solution (damped dynamics to 1e-8, 3 866 iterations), where per-iteration
    springs from the start are 2.8 % off."""
    state, F = stored_case("increment_cycle.h5")  # FIRE cycles there per increment
    params = RelaxParams(contact=LinearCoulomb(kn=1e5, kt=5e4, mu=0.5), spring_update="increment")
    budget = relax(state, F, params.with_(stall_window=0, max_iter=20_000))
    assert budget.flags == ["max_iterations"]
    assert budget.unbalanced > 2 * params.tol  # a cycle, not a slow approach
    switched = relax(state, F, params)
    assert switched.converged and 2000 < switched.path_from < switched.iterations < 4000
    exact = relax(
        state, F, params.with_(method="damped", tol=1e-8, stress_tol=1e-8, stall_window=0)
    )
    assert exact.converged and exact.path_from == -1
    path = relax(state, F, params.with_(spring_update="path"))
    assert path.converged
    assert max_rel_diff(switched.P, exact.P) < 5e-3 < max_rel_diff(path.P, exact.P)
    # the hand-over is reported per point by the batch (and so in result.json per step)
    from micro_worker.service.batch import TangentSettings, evaluate_points

    batch = evaluate_points([state, state], np.stack([F, state.F]), [params] * 2, None, False,
                            TangentSettings())  # fmt: skip
    np.testing.assert_array_equal(batch.path_springs, [True, False])


def test_the_lattice_modulus_holds_per_increment():
    """A perfect triangular lattice (not a generated packing) sheared per increment gives the
    analytic shear modulus μ = √3/4 (k_n + k_t) − ¾ p₀ (p₀ the pre-stress of the overlap), as
    per iteration, and its condensed tangent is that modulus too."""
    from helpers import triangular_lattice

    r, spacing = 1.0, 2.0 - 1e-3
    params = _params(0.5, "increment")
    state = relax(triangular_lattice(8, 8, r, spacing), np.eye(2), params).state
    p0 = np.sqrt(3) * KN * 1e-3 / spacing
    modulus = np.sqrt(3) / 4 * (KN + KT) - 0.75 * p0
    gamma = 1e-6  # far below slip: μ f_n / k_t ≈ 1.7e-3 of the spacing
    res = relax(state, shear(gamma), params)
    assert res.converged
    start = relax(state, np.eye(2), params)  # the relaxed lattice again: 0 iterations
    assert (res.P[0, 1] - start.P[0, 1]) / gamma == pytest.approx(modulus, rel=1e-3)
    assert condense(res.state, params).A[0, 1, 0, 1] == pytest.approx(modulus, rel=1e-4)
