"""The secant correction of the material tangent (fe.solvers.SecantTangent)."""

from types import SimpleNamespace

import numpy as np

from macro_server.fe.solvers import SecantTangent


def _response(P, A):
    return SimpleNamespace(P=P, A=A)


def test_the_corrected_tangent_satisfies_the_secant_and_keeps_the_rest():
    rng = np.random.default_rng(3)
    n = 5
    A = rng.normal(size=(n, 2, 2, 2, 2))
    F0 = np.eye(2) + 0.01 * rng.normal(size=(n, 2, 2))
    F1 = F0 + 1e-3 * rng.normal(size=(n, 2, 2))
    P0, P1 = rng.normal(size=(n, 2, 2)), rng.normal(size=(n, 2, 2))
    update = SecantTangent()
    first = update(F0, _response(P0, A))
    np.testing.assert_array_equal(first, A)  # nothing to correct with one iterate
    F1[2] = F0[2]  # a point that did not move keeps its tangent
    corrected = update(F1, _response(P1, A)).reshape(n, 4, 4)
    df = (F1 - F0).reshape(n, 4)
    dp = (P1 - P0).reshape(n, 4)
    for g in (0, 1, 3, 4):
        np.testing.assert_allclose(corrected[g] @ df[g], dp[g], rtol=1e-10, atol=1e-12)
        # directions orthogonal to the secant are those of the material's tangent
        v = rng.normal(size=4)
        v -= (v @ df[g]) / (df[g] @ df[g]) * df[g]
        np.testing.assert_allclose(corrected[g] @ v, A.reshape(n, 4, 4)[g] @ v, rtol=1e-10)
    np.testing.assert_array_equal(corrected[2], A.reshape(n, 4, 4)[2])
    assert update.corrected == 4


def test_an_exact_tangent_keeps_a_superlinear_rate():
    """Newton on the neo-Hookean oracle (8×8 quad4, 20 % shear, 15 % compression in one step)
    with the secant correction: the correction of an exact tangent is O(|Δf|), so the rate
    stays superlinear (orders above 1.4) and the count within one of plain Newton (5)."""
    from test_fe_solvers import convergence_orders, sheared_block

    from macro_server.fe.solvers import Tolerances, initial_state, newton

    problem = sheared_block()
    plain = newton(problem, initial_state(problem), 1.0, tol=Tolerances(rtol=1e-10))
    with_secant = newton(
        problem, initial_state(problem), 1.0, tol=Tolerances(rtol=1e-10), secant=True
    )
    assert plain.converged and with_secant.converged
    assert with_secant.iterations <= plain.iterations + 1
    errors, orders = convergence_orders(with_secant, problem)
    assert errors[-1] < 1e-9 and np.all(orders[1:] > 1.4), orders  # measured 1.7–2.3
    np.testing.assert_allclose(with_secant.u, plain.u, rtol=0, atol=1e-8)
