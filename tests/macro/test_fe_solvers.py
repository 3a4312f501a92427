"""Nonlinear solvers, load stepping and boundary conditions: physics that each test can fail."""

import dataclasses
import re
from functools import partial

import numpy as np
import pytest
from scipy.optimize import brentq

from macro_server.fe.bc import BodyForce, Dirichlet, Pressure, pressure_forces
from macro_server.fe.elements import deformation_gradients, shape_derivatives, shape_functions
from macro_server.fe.material import MaterialResponse, NeoHooke
from macro_server.fe.mesh import boundary_nodes, distort, rectangle
from macro_server.fe.problem import Problem, evaluate
from macro_server.fe.solvers import (
    Tolerances,
    dynamic_relaxation,
    initial_state,
    modified_newton,
    newton,
    reference_tangent,
    solve_path,
)

MATERIAL = NeoHooke(mu=1.0, lam=2.0)


def sheared_block(kind="quad4", n=8, shear=0.2, compression=0.15):
    """Unit block, bottom clamped, top moved by (shear, −compression)·λ."""
    mesh = rectangle(1.0, 1.0, n, n, kind)
    return Problem(
        mesh,
        MATERIAL,
        (
            Dirichlet("bottom", 0),
            Dirichlet("bottom", 1),
            Dirichlet("top", 0, shear),
            Dirichlet("top", 1, -compression),
        ),
    )


def convergence_orders(result, problem, floor=1e-13):
    """log e_{k+1} / log e_k of the relative residuals e_k = ‖R_k‖ / ‖reactions‖ after the
    first correction, leaving out those at round-off (e < floor)."""
    scale = np.linalg.norm(result.residual[problem.fixed_dofs])
    e = np.array(result.residual_history[1:]) / scale
    e = e[e > floor]
    return e, np.log(e[1:]) / np.log(e[:-1])


# ------------------------------------------------------------------ Newton and friends
def test_newton_converges_quadratically_on_compression_and_shear():
    """8×8 quad4 block, 20 % shear and 15 % compression in one step. Measured: 5 Newton
    iterations, relative residuals 1.7e-1, 5.0e-3, 1.0e-5, 1.7e-11 (then round-off),
    orders 3.0, 2.17, 2.16 (e_{k+1} ≈ 0.17–0.4 e_k²)."""
    problem = sheared_block()
    result = newton(problem, initial_state(problem), 1.0, tol=Tolerances(rtol=1e-10))
    assert result.converged, result.message
    errors, orders = convergence_orders(result, problem)
    assert errors[-1] < 1e-10 and len(orders) >= 2
    assert 1.8 <= orders[-1] <= 3.0 and 1.8 <= orders[-2] <= 3.5
    assert errors[-1] <= 10 * errors[-2] ** 2 and errors[-2] <= 10 * errors[-3] ** 2


def test_newton_converges_quadratically_with_follower_pressure():
    """tri3 strip 4×1 clamped on the left, follower pressure on top (bending with rotation):
    quadratic only if the non-symmetric load stiffness is in the tangent. Measured: 6
    iterations, relative residuals 1.3, 1.2e-2, 1.7e-3, 5.1e-7, 3.1e-12, orders 2.27, 1.83
    (e_{k+1} ≈ 0.18 e_k² then 12 e_k²: the constant, not the order, keeps the last ratio below
    2). With the load stiffness left out of the tangent (checked by hand) the orders are
    1.43, 1.31, 1.27, 1.14 and it takes 7 iterations."""
    mesh = rectangle(4.0, 1.0, 16, 4, "tri3")
    problem = Problem(
        mesh,
        MATERIAL,
        (Dirichlet("left", 0), Dirichlet("left", 1)),
        (Pressure("top", 0.004, follower=True),),
    )
    result = newton(problem, initial_state(problem), 1.0, tol=Tolerances(rtol=1e-10))
    assert result.converged, result.message
    assert np.abs(result.u).max() > 0.2  # a large deflection, not linear
    errors, orders = convergence_orders(result, problem)
    assert errors[-1] < 1e-10
    assert orders[-1] >= 1.7 and orders[-2] >= 1.7
    assert errors[-1] <= 100 * errors[-2] ** 2 and errors[-2] <= 100 * errors[-3] ** 2


def test_modified_newton_and_dynamic_relaxation_reach_the_newton_solution():
    """Block with 10 % shear and 8 % compression in 4 load steps. Measured iterations per
    step: Newton 4, 4, 4, 4 (16 in all, 20 material calls); modified Newton with the initial
    tangent 7, 9, 12, 16 (44; linear convergence, slower as the block stiffens); dynamic
    relaxation 187, 174, 179, 191 time steps (731; ~210 material calls per step with the
    kinetic-damping resets). Agreement with Newton: 4e-11 and 3e-10 relative."""
    problem = sheared_block(shear=0.1, compression=0.08)
    loads = [0.25, 0.5, 0.75, 1.0]
    paths = {
        "newton": solve_path(problem, partial(newton, tol=Tolerances(rtol=1e-10)), loads),
        "modified_newton": solve_path(
            problem,
            partial(
                modified_newton, reference=reference_tangent(problem), tol=Tolerances(rtol=1e-9)
            ),
            loads,
        ),
        "dynamic_relaxation": solve_path(
            problem, partial(dynamic_relaxation, tol=Tolerances(rtol=1e-9)), loads
        ),
    }
    iterations = {}
    for name, path in paths.items():
        assert path.completed and not path.rejected, (name, path.message)
        iterations[name] = sum(record.result.iterations for record in path.records)
    u_newton = paths["newton"].final.u
    for name in ("modified_newton", "dynamic_relaxation"):
        error = np.abs(paths[name].final.u - u_newton).max() / np.abs(u_newton).max()
        assert error < 1e-7, name
    assert iterations["newton"] <= 20
    assert iterations["modified_newton"] > 1.5 * iterations["newton"]
    assert iterations["dynamic_relaxation"] > 5 * iterations["modified_newton"]
    assert "‖Δu‖" in paths["newton"].records[-1].result.criteria
    dr = paths["dynamic_relaxation"].records[-1].result
    assert "force only" in dr.criteria and dr.material_evaluations > dr.iterations


# ------------------------------------------------------------------ mesh convergence
AMPLITUDE = 0.1


def exact_displacement(X):
    x, y = X[:, 0], X[:, 1]
    return AMPLITUDE * np.column_stack(
        [
            np.sin(np.pi * x) * np.cos(0.5 * np.pi * y) + x * y,
            np.sin(0.5 * np.pi * (x + y)) - 0.5 * x * x,
        ]
    )


def exact_deformation_gradient(X):
    x, y = X[:, 0], X[:, 1]
    grad = np.empty((len(X), 2, 2))
    grad[:, 0, 0] = np.pi * np.cos(np.pi * x) * np.cos(0.5 * np.pi * y) + y
    grad[:, 0, 1] = -0.5 * np.pi * np.sin(np.pi * x) * np.sin(0.5 * np.pi * y) + x
    grad[:, 1, 0] = 0.5 * np.pi * np.cos(0.5 * np.pi * (x + y)) - x
    grad[:, 1, 1] = 0.5 * np.pi * np.cos(0.5 * np.pi * (x + y))
    return np.eye(2) + AMPLITUDE * grad


def manufactured_body_force(X, lam, h=1e-5):
    """b = −Div P(F_exact(X)), the divergence by central differences in X (error ~1e-10)."""
    divergence = np.zeros((len(X), 2))
    for J in range(2):
        step = np.zeros(2)
        step[J] = h
        P_plus = MATERIAL.evaluate(exact_deformation_gradient(X + step), None).P
        P_minus = MATERIAL.evaluate(exact_deformation_gradient(X - step), None).P
        divergence += (P_plus[:, :, J] - P_minus[:, :, J]) / (2 * h)
    return -divergence


def l2_error(mesh, u):
    """‖u_h − u_exact‖_L2 with a 4×4 Gauss rule (collapsed onto triangles for tri3)."""
    g, w = np.polynomial.legendre.leggauss(4)
    xi = np.array([[a, b] for a in g for b in g])
    weights = np.outer(w, w).ravel()
    if mesh.kind == "tri3":  # Duffy map of [−1, 1]² onto the unit triangle
        s, t = (xi[:, 0] + 1) / 2, (xi[:, 1] + 1) / 2
        xi, weights = np.column_stack([s * (1 - t), t]), weights * (1 - t) / 8
    N = shape_functions(mesh.kind, xi)
    X = mesh.nodes[mesh.elements]
    det_J = np.linalg.det(np.einsum("eai,gaj->egij", X, shape_derivatives(mesh.kind, xi)))
    points = np.einsum("ga,eai->egi", N, X).reshape(-1, 2)
    u_h = np.einsum("ga,eai->egi", N, u.reshape(-1, 2)[mesh.elements]).reshape(-1, 2)
    return np.sqrt(
        np.sum((det_J * weights).ravel() * np.sum((u_h - exact_displacement(points)) ** 2, axis=1))
    )


@pytest.mark.parametrize("kind", ["quad4", "tri3"])
def test_mesh_convergence_of_manufactured_solution(kind):
    """Manufactured finite-strain solution (|∇u| up to 0.35) with its body force and exact
    Dirichlet data on all edges, meshes 4, 8, 16, 32. Measured L2 rates: quad4 1.994,
    1.999, 2.000; tri3 1.975, 1.991, 1.997."""
    errors = []
    for n in (4, 8, 16, 32):
        mesh = rectangle(1.0, 1.0, n, n, kind)
        boundary = boundary_nodes(mesh)
        mesh = mesh.with_sets(node_sets={"boundary": boundary})
        u_boundary = exact_displacement(mesh.nodes[boundary])
        problem = Problem(
            mesh,
            MATERIAL,
            (
                Dirichlet("boundary", 0, u_boundary[:, 0]),
                Dirichlet("boundary", 1, u_boundary[:, 1]),
            ),
            body_forces=(BodyForce(manufactured_body_force),),
        )
        result = newton(problem, initial_state(problem), 1.0, tol=Tolerances(rtol=1e-10))
        assert result.converged, result.message
        errors.append(l2_error(mesh, result.u))
    rates = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(rates >= 1.7), rates
    assert rates[-1] == pytest.approx(2.0, abs=0.1)


# ------------------------------------------------------------------ reactions and pressures
@pytest.mark.parametrize("kind", ["quad4", "tri3"])
def test_reaction_of_uniaxial_stretch_is_P11_times_height(kind):
    """Stretch 1.3 along x, lateral faces free: homogeneous F = diag(1.3, s) with P22(s) = 0,
    so the reaction on "right" is ∫ P·N dS = (P11·H, 0) and on "left" its negative."""
    width, height, stretch = 2.0, 1.5, 1.3
    mesh = distort(rectangle(width, height, 4, 3, kind), 0.25, seed=5)
    problem = Problem(
        mesh,
        MATERIAL,
        (
            Dirichlet("left", 0),
            Dirichlet("bottom_left", 1),
            Dirichlet("right", 0, (stretch - 1.0) * width),
        ),
    )
    path = solve_path(problem, partial(newton, tol=Tolerances(rtol=1e-12)), [0.5, 1.0])
    assert path.completed, path.message
    mu, lam = MATERIAL.mu, MATERIAL.lam

    def P22(s):
        return mu * (s - 1.0 / s) + lam * np.log(stretch * s) / s

    s = brentq(P22, 0.5, 1.0)
    P11 = mu * (stretch - 1.0 / stretch) + lam * np.log(stretch * s) / stretch
    reactions = path.records[-1].reactions
    assert np.allclose(reactions["right"], [P11 * height, 0.0], atol=1e-10)
    assert np.allclose(reactions["left"], [-P11 * height, 0.0], atol=1e-10)
    assert abs(reactions["bottom_left"][1]) < 1e-10  # its y support carries nothing
    u = path.final.u.reshape(-1, 2)
    assert np.allclose(u[mesh.node_sets["top_left"], 1], (s - 1.0) * height, atol=1e-10)


def test_dead_pressure_stays_put_and_follower_pressure_rotates_with_the_edge():
    """A rigid rotation by 90° imposed through Dirichlet data on every node: the follower
    load on "right" turns with the edge, the dead one does not; P = 0 (rigid), so the
    residual is −f_ext."""
    mesh = rectangle(2.0, 1.0, 4, 2, "quad4")
    mesh = mesh.with_sets(node_sets={"all": np.arange(mesh.n_nodes)})
    angle = np.pi / 2
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    rotation_u = mesh.nodes @ (R - np.eye(2)).T
    p, height = 0.3, 1.0
    for follower in (False, True):
        problem = Problem(
            mesh,
            MATERIAL,
            (Dirichlet("all", 0, rotation_u[:, 0]), Dirichlet("all", 1, rotation_u[:, 1])),
            (Pressure("right", p, follower=follower),),
        )
        f_reference = pressure_forces(mesh, problem.pressures, np.zeros(mesh.n_dofs), 1.0)[0]
        result = newton(problem, initial_state(problem), 1.0)
        assert result.converged, result.message
        ev = evaluate(problem, result.u, 1.0, None)
        f_rotated = ev.f_ext.reshape(-1, 2)
        expected = f_reference.reshape(-1, 2) @ R.T if follower else f_reference.reshape(-1, 2)
        assert np.allclose(f_rotated, expected, atol=1e-13)
        total = f_rotated.sum(axis=0)
        assert np.allclose(total, (R if follower else np.eye(2)) @ [-p * height, 0.0])
        assert np.allclose(ev.residual, -ev.f_ext, atol=1e-12)
    assert not np.allclose(f_reference.reshape(-1, 2) @ R.T, f_reference.reshape(-1, 2))


# ------------------------------------------------------------------ cut-back and states
class IncrementLimited:
    """neo-Hooke whose Gauss points fail (status 1) when F moves by more than ``limit``
    (max norm) from the committed F in one step — a stand-in for an RVE that cannot relax
    a big increment. State per point: committed F and the number of commits."""

    name = "increment-limited"
    dtype = np.dtype([("F", float, (2, 2)), ("commits", np.int64)])

    def __init__(self, limit):
        self.limit = limit
        self.seen_commits = []  # committed count seen by every evaluation

    def initial_states(self, n_points):
        states = np.zeros(n_points, dtype=self.dtype)
        states["F"] = np.eye(2)
        return states

    def evaluate(self, F, committed_states, need_tangent=True):
        self.seen_commits.append(committed_states["commits"].copy())
        base = MATERIAL.evaluate(F, None, need_tangent)
        change = np.abs(F - committed_states["F"]).max(axis=(1, 2))
        status = np.where(change > self.limit, 1, base.status)
        trial = committed_states.copy()  # never write into the committed array
        trial["F"] = F
        trial["commits"] += 1
        return MaterialResponse(base.P, base.A, trial, status)


def test_cut_back_halves_failing_steps_and_commits_only_accepted_ones():
    """ΔF limited to 0.12 per step, 40 % shear in one nominal step. Measured attempts
    (λ_from → λ_to): 0→1 ✗, 0→0.5 ✗, 0→0.25 ✓, 0.25→0.75 ✗ (grown back), 0.25→0.5 ✓,
    0.5→1 ✗, 0.5→0.75 ✓, 0.75→1 ✓: 4 accepted, 4 rejected, 4 Newton iterations each."""
    material = IncrementLimited(limit=0.12)
    problem = Problem(
        rectangle(1.0, 1.0, 4, 4, "quad4"),
        material,
        (
            Dirichlet("bottom", 0),
            Dirichlet("bottom", 1),
            Dirichlet("top", 0, 0.4),
            Dirichlet("top", 1, -0.1),
        ),
    )
    attempts = []
    path = solve_path(
        problem, partial(newton, tol=Tolerances(rtol=1e-10)), [1.0], on_step=attempts.append
    )
    assert path.completed, path.message
    assert path.final.lam == 1.0 and len(attempts) == len(path.records)
    accepted, rejected = path.accepted, path.rejected
    assert len(rejected) >= 2 and len(accepted) >= 4
    assert rejected[0].lam_to == 1.0 and rejected[1].lam_to == 0.5  # halving
    assert all("material status nonzero" in r.result.message for r in rejected)
    # after a successful cut step the step doubles (here it is tried and may be cut again)
    steps = [(r.lam_to - r.lam_from, r.accepted) for r in path.records]
    assert any(
        size_next == pytest.approx(2 * size)
        for (size, ok), (size_next, _) in zip(steps, steps[1:])
        if ok and size < 1.0
    )
    # commits: every point was committed once per accepted step, never by a rejected one
    assert np.all(path.final.material_states["commits"] == len(accepted))
    for index, state in enumerate(path.states):  # committed arrays never mutated
        assert np.all(state.material_states["commits"] == index)
    counts_seen = sorted({int(c.max()) for c in material.seen_commits})
    assert counts_seen == list(range(len(accepted)))  # the last commit is never evaluated
    for c in material.seen_commits:
        assert c.min() == c.max()
    # path-independent elastic response: the same solution as one direct Newton step
    direct = newton(
        Problem(problem.mesh, MATERIAL, problem.dirichlet),
        initial_state(problem),
        1.0,
        tol=Tolerances(rtol=1e-10),
    )
    assert np.allclose(path.final.u, direct.u, atol=1e-8)


def test_cut_back_reports_failure_at_the_floor_and_keeps_committed_states():
    material = IncrementLimited(limit=0.12)
    problem = Problem(
        rectangle(1.0, 1.0, 4, 4, "quad4"),
        material,
        (Dirichlet("bottom", 0), Dirichlet("bottom", 1), Dirichlet("top", 0, 0.4)),
    )
    path = solve_path(problem, newton, [1.0], dlam_min=0.3)
    assert not path.completed
    assert re.match(
        r"step from λ=0 to λ=0\.3 failed at Δλ = floor = 0\.3: material status "
        r"nonzero",
        path.message,
    ), path.message
    assert [r.lam_to for r in path.records] == [1.0, 0.5, 0.3]
    # the record says which attempt was the floor's (the runner's message takes it from here)
    assert [r.at_floor for r in path.records] == [False, False, True]
    assert len(path.states) == 1 and np.all(path.final.material_states["commits"] == 0)
    assert np.allclose(path.final.material_states["F"], np.eye(2))


def test_cut_back_also_handles_solver_non_convergence():
    """Newton limited to 4 iterations cannot take the 20 %/15 % block in one step (it needs
    5): measured 0→1 ✗, 0→0.5 ✓, 0.5→1 ✓."""
    problem = sheared_block()
    iterations = []
    path = solve_path(
        problem,
        partial(newton, max_iter=4),
        [1.0],
        on_iteration=lambda info: iterations.append(info.iteration),
    )
    assert path.completed, path.message
    assert path.rejected and "not converged in 4 iterations" in path.rejected[0].result.message
    assert len(iterations) == sum(r.result.material_evaluations for r in path.records)
    direct = newton(problem, initial_state(problem), 1.0)
    assert np.allclose(path.final.u, direct.u, atol=1e-7)


def test_boundary_condition_mistakes_are_refused_with_a_reason():
    mesh = rectangle(1.0, 1.0, 2, 2)
    with pytest.raises(ValueError, match="3 nodes"):
        Problem(mesh, MATERIAL, (Dirichlet("left", 0, np.zeros(2)),))
    with pytest.raises(ValueError, match="conflicting Dirichlet"):
        Problem(mesh, MATERIAL, (Dirichlet("left", 0, 0.1), Dirichlet("bottom", 0, 0.0)))
    with pytest.raises(KeyError, match="no node set 'middle'"):
        Problem(mesh, MATERIAL, (Dirichlet("middle", 0),))
    with pytest.raises(KeyError, match="no edge set 'front'"):
        Problem(mesh, MATERIAL, (), (Pressure("front", 1.0),))
    with pytest.raises(ValueError, match="component"):
        Dirichlet("left", 2)


def test_anderson_mixing_recovers_a_soft_response_that_modified_newton_creeps_through():
    """Modified Newton with a tangent ten times too stiff (as after the peak, when the RVEs
    have softened): its iteration contracts only by ~0.9 per step. Anderson mixing of depth
    5 reaches the same Newton solution in a fraction of the iterations, with no extra
    material call per iteration. Measured: 224 iterations plain, 72 / 24 / 15 with depth
    3 / 5 / 10."""
    problem = sheared_block(shear=0.1, compression=0.08)
    stiff = Problem(problem.mesh, NeoHooke(mu=10.0, lam=20.0), problem.dirichlet)
    reference = reference_tangent(stiff)
    tol = Tolerances(rtol=1e-9)
    exact = newton(problem, initial_state(problem), 1.0, tol=Tolerances(rtol=1e-11))
    results = {
        m: modified_newton(
            problem,
            initial_state(problem),
            1.0,
            reference=reference,
            tol=tol,
            max_iter=600,
            anderson=m,
        )
        for m in (0, 5)
    }
    for m, result in results.items():
        assert result.converged, (m, result.message)
        error = np.abs(result.u - exact.u).max() / np.abs(exact.u).max()
        assert error < 1e-7, m
        assert result.material_evaluations == result.iterations + 1
    plain, mixed = results[0].iterations, results[5].iterations
    assert plain > 100 and mixed * 4 < plain, (plain, mixed)
    with pytest.raises(ValueError, match="anderson"):
        modified_newton(problem, initial_state(problem), 1.0, reference=reference, anderson=-1)


def test_modified_newton_with_the_step_tangent_follows_the_stiffening_and_falls_back():
    """tangent = "step": the fixed tangent is the one of each step's converged start. On
    the block path of the test above (which stiffens: the initial tangent needs 7, 9, 12,
    16 iterations) it needs fewer in the later steps (measured 7, 7, 7, 7) and reaches the
    Newton solution. A start whose tangent is singular falls back to the initial tangent, and
    the step's message says so."""
    problem = sheared_block(shear=0.1, compression=0.08)
    loads = [0.25, 0.5, 0.75, 1.0]
    tol = Tolerances(rtol=1e-9)
    exact = solve_path(problem, partial(newton, tol=Tolerances(rtol=1e-10)), loads).final.u
    per_step = {}
    for tangent in ("initial", "step"):
        path = solve_path(
            problem,
            partial(
                modified_newton, reference=reference_tangent(problem), tol=tol, tangent=tangent
            ),
            loads,
        )
        assert path.completed and not path.rejected, path.message
        assert np.abs(path.final.u - exact).max() < 1e-7 * np.abs(exact).max()
        per_step[tangent] = [r.result.iterations for r in path.records]
    assert per_step["step"][0] == per_step["initial"][0]  # the same tangent in step 1
    assert sum(per_step["step"][1:]) < 0.8 * sum(per_step["initial"][1:]), per_step

    class ZeroTangentAwayFromReference(NeoHooke):
        def evaluate(self, F, committed_states=None, need_tangent=True):
            response = super().evaluate(F, committed_states, need_tangent)
            if need_tangent and not np.allclose(F, np.eye(2)):
                return dataclasses.replace(response, A=np.zeros_like(response.A))
            return response

    odd = Problem(
        problem.mesh, ZeroTangentAwayFromReference(MATERIAL.mu, MATERIAL.lam), problem.dirichlet
    )
    path = solve_path(
        odd,
        partial(modified_newton, reference=reference_tangent(odd), tol=tol, tangent="step"),
        loads,
    )
    assert path.completed and np.abs(path.final.u - exact).max() < 1e-7 * np.abs(exact).max()
    assert (
        "(initial tangent, after the step tangent: step tangent singular"
        in path.records[-1].result.message
    )
    # tangents 1/1000 and 0.3 × the true one: the iteration diverges (×2.3 per correction
    # for 0.3) and is abandoned at 10 × its best residual, long before max_iter, and the
    # step is done again with the initial tangent
    for factor, reason, most in ((1e-3, "diverging", 60), (0.3, "diverging", 40)):

        class SoftTangentAwayFromReference(NeoHooke):
            def evaluate(self, F, committed_states=None, need_tangent=True, factor=factor):
                response = super().evaluate(F, committed_states, need_tangent)
                if need_tangent and not np.allclose(F, np.eye(2)):
                    return dataclasses.replace(response, A=factor * response.A)
                return response

        soft = Problem(
            problem.mesh, SoftTangentAwayFromReference(MATERIAL.mu, MATERIAL.lam), problem.dirichlet
        )
        path = solve_path(
            soft,
            partial(
                modified_newton,
                reference=reference_tangent(soft),
                tol=tol,
                tangent="step",
                max_iter=200,
            ),
            loads,
        )
        assert path.completed and np.abs(path.final.u - exact).max() < 1e-7 * np.abs(exact).max()
        retried = [r.result for r in path.records[1:]]
        assert all(
            f"(initial tangent, after the step tangent: {reason}" in r.message
            and r.iterations < most
            for r in retried
        ), [r.message for r in retried]
    with pytest.raises(ValueError, match="tangent"):
        modified_newton(problem, initial_state(problem), 1.0, tangent="secant")


def test_an_iterate_that_inverts_elements_is_cut_back_without_calling_the_material():
    """Shear 2 and compression 0.5 of a unit block in one step: Newton's first iterate
    inverts Gauss points. The evaluation flags them (status, message) without calling the
    material — an RVE cannot be deformed by det F <= 0 and would raise — and the step is
    cut back and completes."""
    from macro_server.fe.material import STATUS_NONPOSITIVE_JACOBIAN, inverted_points

    class RefusesInverted(NeoHooke):
        def evaluate(self, F, committed_states=None, need_tangent=True):
            if inverted_points(F).any():
                raise ValueError("called with an inverted F")
            return super().evaluate(F, committed_states, need_tangent)

    mesh = rectangle(1.0, 1.0, 4, 4, "quad4")
    problem = Problem(
        mesh,
        RefusesInverted(1.0, 2.0),
        (
            Dirichlet("bottom", 0),
            Dirichlet("bottom", 1),
            Dirichlet("top", 0, 2.0),
            Dirichlet("top", 1, -0.5),
        ),
    )
    path = solve_path(problem, partial(newton, tol=Tolerances(rtol=1e-8)), [1.0])
    assert path.completed, path.message
    assert path.rejected and "inverted deformation" in path.rejected[0].result.message
    assert path.rejected[0].result.material_failed
    u = np.zeros(problem.n_dofs)
    u[problem.fixed_dofs] = problem.fixed_values(1.0)  # the boundary jump alone
    ev = evaluate(problem, u, 1.0, None)
    assert not ev.response.ok and np.all(np.isnan(ev.residual[problem.free_dofs]))
    assert np.all(
        ev.response.status[inverted_points(deformation_gradients(problem.kinematics, u))]
        == STATUS_NONPOSITIVE_JACOBIAN
    )
