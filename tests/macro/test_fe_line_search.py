"""The line search of the Newton-type solvers: past a peak, on the neo-Hookean oracle, its
counts and its reported failures; the job's solver.line_search fields."""

from functools import partial

import numpy as np
import pytest

from macro_server.fe import solvers
from macro_server.fe.bc import Dirichlet, Pressure
from macro_server.fe.elements import deformation_gradients
from macro_server.fe.material import NeoHooke, SofteningElastic
from macro_server.fe.mesh import rectangle
from macro_server.fe.problem import Problem
from macro_server.fe.solvers import (
    LineSearch,
    Tolerances,
    initial_state,
    modified_newton,
    newton,
    reference_tangent,
    solve_path,
)
from macro_server.job.runner import build_line_search, job_digest
from macro_server.job.schema import JobError, SolverSpec, parse_job

TIGHT = Tolerances(rtol=1e-8, utol=1e-8)


class Counting:
    """A material that counts its calls (and passes them on)."""

    def __init__(self, inner):
        self.inner = inner
        self.name = inner.name
        self.calls = 0

    def initial_states(self, n_points):
        return self.inner.initial_states(n_points)

    def evaluate(self, F, committed_states, need_tangent=True):
        self.calls += 1
        return self.inner.evaluate(F, committed_states, need_tangent)


def softening_block(n=4, top=-0.3, material=None):
    """n × n quad4 unit block of :class:`SofteningElastic` (μ = 1, λ = 0.5, w₀ = 0.01: peak
    at 5.7 % uniaxial strain), the element at the left edge of row n/2 weaker (w₀ = 0.005),
    bottom on rollers with the left corner pinned, the top moved by ``top``·λ: 30 %
    compression is five times the peak strain."""
    w0 = np.full(4 * n * n, 0.01)
    weak = n * (n // 2)
    w0[4 * weak : 4 * weak + 4] = 0.005
    material = material or SofteningElastic(1.0, 0.5, tuple(w0))
    return Problem(
        rectangle(1.0, 1.0, n, n),
        material,
        (Dirichlet("bottom", 1), Dirichlet("bottom_left", 0), Dirichlet("top", 1, top)),
    )


NEO_HOOKE = NeoHooke(mu=1.0, lam=2.0)


def sheared_block(material=NEO_HOOKE):
    """The quadratic-rate block of test_fe_solvers: 8×8, 20 % shear, 15 % compression."""
    return Problem(
        rectangle(1.0, 1.0, 8, 8),
        material,
        (
            Dirichlet("bottom", 0),
            Dirichlet("bottom", 1),
            Dirichlet("top", 0, 0.2),
            Dirichlet("top", 1, -0.15),
        ),
    )


def cantilever():
    """tri3 strip 4×1 clamped on the left, follower pressure on top (test_fe_solvers): the
    first full Newton correction overshoots, s(1) = −1.3 s(0) (measured)."""
    return Problem(
        rectangle(4.0, 1.0, 16, 4, "tri3"),
        NeoHooke(mu=1.0, lam=2.0),
        (Dirichlet("left", 0), Dirichlet("left", 1)),
        (Pressure("top", 0.004, follower=True),),
    )


def path(problem, line_search, steps=10):
    solver = partial(newton, tol=TIGHT, max_iter=25, line_search=line_search)
    return solve_path(problem, solver, np.linspace(0.0, 1.0, steps + 1)[1:], dlam_min=1e-3)


# ------------------------------------------------------------------ the softening oracle
def test_softening_material_tangent_is_exact_and_stress_peaks():
    material = SofteningElastic(1.0, 0.5, (0.01, 0.02, 0.005))
    rng = np.random.default_rng(3)
    F = np.eye(2) + 0.1 * rng.standard_normal((3, 2, 2))
    response = material.evaluate(F)
    h, numeric = 1e-6, np.zeros((3, 2, 2, 2, 2))
    for k in range(2):
        for L in range(2):
            dF = np.zeros((2, 2))
            dF[k, L] = h
            plus, minus = material.evaluate(F + dF).P, material.evaluate(F - dF).P
            numeric[:, :, :, k, L] = (plus - minus) / (2 * h)
    assert np.abs(numeric - response.A).max() < 1e-8 * np.abs(response.A).max()
    # uniaxial strain: the peak of M ε / (1 + M ε²/(2 w₀)) at ε = √(2 w₀/M), M = λ + 2μ
    eps = np.linspace(0.0, 0.5, 2001)
    F = np.tile(np.eye(2), (eps.size, 1, 1))
    F[:, 0, 0] += eps
    stress = SofteningElastic(1.0, 0.5, 0.01).evaluate(F, need_tangent=False).P[:, 0, 0]
    assert eps[np.argmax(stress)] == pytest.approx(np.sqrt(2 * 0.01 / 2.5), abs=1e-3)
    assert stress[-1] < 0.4 * stress.max()  # 1/ε softening


def test_plain_newton_fails_past_the_peak_and_newton_with_the_line_search_passes():
    """30 % compression in 10 steps (measured): plain Newton throws iterates that invert
    elements at every step size from λ ≈ 0.845 on and stops at the floor (Δλ = 1e-3) after
    14 rejected attempts; with the secant line search every step converges (2 rejected
    attempts, 131 evaluations of which 19 trials), the top reaction past its peak."""
    plain = path(softening_block(), None)
    assert not plain.completed
    assert "inverted deformation" in plain.message and "floor" in plain.message

    searched = path(softening_block(), LineSearch())
    assert searched.completed, searched.message
    assert len(searched.rejected) <= 4
    assert sum(r.result.line_search_evaluations for r in searched.records) > 0
    assert any(  # it stepped back from at least one correction
        r.result.line_search_evaluations > 0 for r in searched.accepted
    )
    # a softening response: the top reaction peaks and falls by more than a quarter
    force = np.array([-r.reactions["top"][1] for r in searched.accepted])
    assert force.argmax() < force.size - 1 and force[-1] < 0.75 * force.max()
    # the backtracking on ‖R‖² passes as well on this case, with more trials (measured 82)
    backtracked = path(softening_block(), LineSearch(kind="backtracking"))
    assert backtracked.completed, backtracked.message
    assert sum(r.result.material_evaluations for r in backtracked.records) > sum(
        r.result.material_evaluations for r in searched.records
    )


def test_line_search_steps_back_from_an_iterate_that_inverts_elements():
    """The step λ = 0.8 → 0.9 of the line-search path: from the same start plain Newton's
    first corrections invert Gauss points (16 of 64, measured); with the line search the
    step converges, a correction shortened (13 evaluations, 3 of them trials)."""
    searched = path(softening_block(), LineSearch())
    index = next(k for k, r in enumerate(searched.accepted) if r.lam_to == pytest.approx(0.9))
    start, lam = searched.states[index], searched.accepted[index].lam_to
    assert start.lam == pytest.approx(0.8)
    plain = newton(softening_block(), start, lam, tol=TIGHT, line_search=None)
    assert not plain.converged and plain.material_failed
    assert plain.message.startswith("inverted deformation")
    info = []
    result = newton(softening_block(), start, lam, info.append, tol=TIGHT, line_search=LineSearch())
    assert result.converged, result.message
    assert any(i.step_length < 1.0 for i in info)
    assert result.line_search_evaluations == sum(i.line_search_evaluations for i in info) > 0


# ------------------------------------------------------------------ full steps where Newton is fine
@pytest.mark.parametrize("kind", ["secant", "backtracking"])
def test_line_search_takes_full_steps_and_keeps_the_quadratic_rate_on_neo_hooke(kind):
    """The same iterates as plain Newton: η = 1 every time, no extra evaluation, and the
    orders of test_fe_solvers (3.0, 2.17, 2.16)."""
    counted = Counting(NeoHooke(mu=1.0, lam=2.0))
    problem = sheared_block(counted)
    plain = newton(
        problem, initial_state(problem), 1.0, tol=Tolerances(rtol=1e-10), line_search=None
    )
    calls_plain = counted.calls
    info = []
    searched = newton(
        problem,
        initial_state(problem),
        1.0,
        info.append,
        tol=Tolerances(rtol=1e-10),
        line_search=LineSearch(kind=kind),
    )
    assert searched.converged and plain.converged
    assert counted.calls - calls_plain == calls_plain == searched.material_evaluations
    assert searched.line_search_evaluations == 0 and searched.line_search_failures == 0
    assert all(i.step_length == 1.0 and i.line_search_evaluations == 0 for i in info)
    assert searched.residual_history == plain.residual_history
    scale = np.linalg.norm(searched.residual[problem.fixed_dofs])
    e = np.array(searched.residual_history[1:]) / scale
    e = e[e > 1e-13]
    orders = np.log(e[1:]) / np.log(e[:-1])
    assert np.all(orders[1:] >= 1.8), orders


# ------------------------------------------------------------------ counts and states
def test_evaluations_are_counted_and_only_the_accepted_trial_states_are_returned(monkeypatch):
    """Every evaluation of the problem is counted, the material's calls among them (an
    iterate that inverts a point is answered by fe.problem.evaluate without the material)."""
    evaluations = []
    original = solvers.evaluate
    monkeypatch.setattr(
        solvers, "evaluate", lambda *a, **k: evaluations.append(1) or original(*a, **k)
    )
    w0 = np.full(64, 0.01)
    w0[32:36] = 0.005
    counted = Counting(SofteningElastic(1.0, 0.5, tuple(w0)))
    problem = softening_block(material=counted)
    records = []
    result = solve_path(
        problem,
        partial(newton, tol=TIGHT, line_search=LineSearch()),
        np.linspace(0.0, 1.0, 11)[1:],
        dlam_min=1e-3,
        on_step=records.append,
    )
    assert result.completed, result.message
    assert len(evaluations) == sum(r.result.material_evaluations for r in records)
    assert 0 < counted.calls <= len(evaluations)
    for r in records:
        res = r.result
        if not r.accepted:  # a failed line search's trials made no iterate
            assert res.material_evaluations >= res.iterations + 1 + res.line_search_evaluations
            continue
        # Newton-type: one evaluation per iterate, plus the line search's trials
        assert res.material_evaluations == len(res.residual_history) + res.line_search_evaluations
        assert res.material_evaluations == res.iterations + 1 + res.line_search_evaluations
    assert sum(r.result.line_search_evaluations for r in records) > 0
    # the committed states are those of the accepted iterate, not of a rejected trial
    for state in result.states[1:]:
        F = deformation_gradients(problem.kinematics, state.u)
        expected = counted.inner.evaluate(F, None, need_tangent=False).trial_states
        assert np.allclose(state.material_states, expected, rtol=1e-12, atol=0)


def test_iteration_info_counts_the_evaluations_of_the_step():
    problem = cantilever()
    info = []
    result = newton(problem, initial_state(problem), 1.0, info.append, tol=TIGHT)
    assert result.converged, result.message
    assert info[-1].material_evaluations == result.material_evaluations
    steps = [i.material_evaluations for i in info]
    assert steps == sorted(steps) and steps[0] == 1
    assert [i.line_search_evaluations for i in info[1:]] == list(np.diff(steps) - 1)


# ------------------------------------------------------------------ failures are reported
def test_a_line_search_without_a_good_trial_fails_the_step_with_a_message():
    """One trial only, and the full first correction of the cantilever overshoots
    (|s(1)| = 1.3 |s(0)|): the step fails, saying why; the cut-back would take it."""
    problem = cantilever()
    result = newton(
        problem, initial_state(problem), 1.0, tol=TIGHT, line_search=LineSearch(max_trials=1)
    )
    assert not result.converged and not result.material_failed
    assert result.message.startswith("line search: none of 1 trials (η = 1) reduced |Δu·R_free|")


def test_a_line_search_that_takes_its_best_trial_says_so():
    """Two trials and a slack no trial can meet: the second (regula falsi, |s| ≈ 0.44 |s(0)|)
    is taken as the best, flagged in the iteration info and counted in the result."""
    problem = cantilever()
    info = []
    result = newton(
        problem,
        initial_state(problem),
        1.0,
        info.append,
        tol=TIGHT,
        line_search=LineSearch(max_trials=2, slack=1e-3),
    )
    assert result.line_search_failures >= 1
    flagged = [i for i in info if i.line_search_failed]
    assert len(flagged) == result.line_search_failures
    assert 0.0 < flagged[0].step_length < 1.0 and flagged[0].line_search_evaluations == 1


def test_modified_newton_accepts_a_line_search():
    problem = sheared_block()
    reference = reference_tangent(problem)
    tol = Tolerances(rtol=1e-8, utol=1e-8)
    exact = newton(problem, initial_state(problem), 1.0, tol=tol)
    searched = modified_newton(
        problem,
        initial_state(problem),
        1.0,
        tol=tol,
        reference=reference,
        max_iter=500,
        line_search=LineSearch(),
    )
    assert searched.converged, searched.message
    assert np.allclose(searched.u, exact.u, atol=1e-6)
    assert (
        searched.material_evaluations == searched.iterations + 1 + searched.line_search_evaluations
    )


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"kind": "wolfe"}, "line search kind = 'wolfe'; admissible ('backtracking', 'secant')"),
        ({"max_trials": 0}, "line search max_trials = 0 is outside [1, 20]"),
        ({"slack": 1.0}, "line search slack = 1.0 is outside (0, 1)"),
        ({"armijo": 0.5}, "line search armijo = 0.5 is outside (0, 0.5)"),
        ({"shrink_min": 0.6}, "shrink_min = 0.6 must not exceed shrink_max = 0.5"),
    ],
)
def test_bad_line_search_settings_are_refused(kwargs, words):
    with pytest.raises(ValueError) as err:
        LineSearch(**kwargs)
    assert words in str(err.value)


# ------------------------------------------------------------------ the job's fields
@pytest.mark.parametrize(
    "solver, field, words",
    [
        (
            {"line_search_max_trials": 0},
            "solver.line_search_max_trials",
            "greater than or equal to 1",
        ),
        (
            {"line_search_max_trials": 21},
            "solver.line_search_max_trials",
            "less than or equal to 20",
        ),
        ({"line_search_slack": 1.0}, "solver.line_search_slack", "less than 1"),
        ({"line_search_slack": 0.0}, "solver.line_search_slack", "greater than 0"),
        ({"line_search_armijo": 0.5}, "solver.line_search_armijo", "less than 0.5"),
        (
            {"line_search": "wolfe"},
            "solver.line_search",
            "'auto', 'none', 'backtracking' or 'secant'",
        ),
        (
            {"method": "dynamic_relaxation", "line_search": "secant"},
            "solver",
            "line_search = 'secant' applies to method = 'newton' or 'modified_newton'",
        ),
    ],
)
def test_bad_line_search_fields_are_named_with_their_range(solver, field, words):
    with pytest.raises(JobError) as err:
        parse_job({"solver": solver}, "job.toml")
    assert f"job.toml: {field}" in str(err.value) and words in str(err.value)


def test_line_search_defaults_per_method_and_old_digests_unchanged():
    """ "auto" is the secant search for Newton and none for the other methods; the digests of
    unchanged example job files are those computed by the code before the line search (main
    at 77ffed7), so their checkpoints stay valid."""
    assert SolverSpec().resolved_line_search == "secant"
    assert build_line_search(SolverSpec()) == LineSearch()
    for method in ("modified_newton", "dynamic_relaxation"):
        spec = SolverSpec(method=method)
        assert spec.resolved_line_search == "none" and build_line_search(spec) is None
    spec = SolverSpec(
        method="modified_newton", line_search="backtracking", line_search_max_trials=3
    )
    assert build_line_search(spec) == LineSearch(kind="backtracking", max_trials=3)
    spec = SolverSpec(line_search="none")
    assert build_line_search(spec) is None

    import tomllib
    from pathlib import Path

    examples = Path(__file__).resolve().parents[2] / "examples"
    # an example file the later changes left as it was (the others now state their solver)
    before = {"one_element_shear.toml": "bbfc52c859006957"}
    for name, digest in before.items():
        job = parse_job(tomllib.loads((examples / name).read_text()))
        assert job_digest(job) == digest, name
    # stating the default explicitly keeps the digest; another choice changes it
    bc = {"displacement": [{"set": "bottom", "component": c} for c in "xy"]}
    base = {"bc": bc, "solver": {"method": "newton"}}
    same = {
        "bc": bc,
        "solver": {"method": "newton", "line_search": "auto", "line_search_slack": 0.8},
    }
    other = {"bc": bc, "solver": {"method": "newton", "line_search": "none"}}
    assert job_digest(parse_job(base)) == job_digest(parse_job(same))
    assert job_digest(parse_job(base)) != job_digest(parse_job(other))


def test_result_json_reports_the_evaluations_of_each_step(tmp_path):
    """A neo-Hookean Newton job: every step's evaluations are its iterations + 1 (η = 1
    throughout, no trial), and the keys are in result.json."""
    from macro_server.job import run_job

    job = parse_job(
        {
            "mesh": {"nx": 2, "ny": 2},
            "material": {"type": "neo_hooke", "mu": 1.0, "lam": 2.0},
            "bc": {
                "displacement": [
                    {"set": "bottom", "component": "x"},
                    {"set": "bottom", "component": "y"},
                    {"set": "top", "component": "x", "value": 0.3},
                ]
            },
            "solver": {"steps": 3, "rtol": 1e-8, "utol": 1e-8},
            "output": {"figures": False},
        }
    )
    result = run_job(job, tmp_path / "out")
    assert result["status"] == "done", result["message"]
    for step in result["steps"][1:]:
        assert step["line_search_evaluations"] == 0
        assert step["material_evaluations"] == step["iterations"] + 1
