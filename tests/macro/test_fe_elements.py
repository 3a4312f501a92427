"""Elements, assembly and materials: shape functions, kinematics, tangents, patch tests."""

from dataclasses import dataclass

import numpy as np
import pytest

from macro_server.fe.assembly import internal_force, tangent_stiffness
from macro_server.fe.bc import Dirichlet, Pressure
from macro_server.fe.elements import (
    Kinematics,
    deformation_gradients,
    gauss_rule,
    interpolate,
    shape_derivatives,
    shape_functions,
)
from macro_server.fe.material import (
    STATUS_NONPOSITIVE_JACOBIAN,
    Material,
    MaterialResponse,
    NeoHooke,
)
from macro_server.fe.mesh import boundary_nodes, distort, rectangle
from macro_server.fe.problem import Problem, evaluate
from macro_server.fe.solvers import Tolerances, initial_state, newton

KINDS = ["quad4", "tri3"]
NODE_XI = {
    "quad4": np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float),
    "tri3": np.array([[0, 0], [1, 0], [0, 1]], float),
}
F_PATCH = np.array([[1.1, 0.2], [-0.05, 0.95]])


@dataclass(frozen=True)
class StVenantKirchhoff:
    """S = λ tr E 1 + 2 μ E, P = F S; A_iJkL = δ_ik S_JL + F_iM C_MJNL F_kN."""

    mu: float
    lam: float
    name: str = "St.Venant-Kirchhoff"

    def initial_states(self, n_points):
        return None

    def evaluate(self, F, committed_states=None, need_tangent=True):
        eye = np.eye(2)
        E = 0.5 * (np.einsum("gkI,gkJ->gIJ", F, F) - eye)
        S = self.lam * np.trace(E, axis1=1, axis2=2)[:, None, None] * eye + 2 * self.mu * E
        C = self.lam * np.einsum("IJ,KL->IJKL", eye, eye) + self.mu * (
            np.einsum("IK,JL->IJKL", eye, eye) + np.einsum("IL,JK->IJKL", eye, eye)
        )
        A = (
            (np.einsum("ik,gJL->giJkL", eye, S) + np.einsum("giM,MJNL,gkN->giJkL", F, C, F))
            if need_tangent
            else None
        )
        return MaterialResponse(F @ S, A, None, np.zeros(len(F), dtype=int))


def random_F(rng, n, spread=0.2):
    return np.eye(2) + spread * rng.uniform(-1, 1, size=(n, 2, 2))


# ------------------------------------------------------------------ shape functions
@pytest.mark.parametrize("kind", KINDS)
def test_shape_functions_interpolate_and_differentiate(kind):
    xi, weights = gauss_rule(kind)
    assert weights.sum() == pytest.approx({"quad4": 4.0, "tri3": 0.5}[kind])
    assert np.allclose(shape_functions(kind, NODE_XI[kind]), np.eye(len(NODE_XI[kind])))
    points = np.random.default_rng(0).uniform(0.05, 0.45, size=(5, 2))
    assert np.allclose(shape_functions(kind, points).sum(axis=1), 1.0)
    h = 1e-6
    for j in range(2):
        step = np.zeros(2)
        step[j] = h
        numeric = (shape_functions(kind, points + step) - shape_functions(kind, points - step)) / (
            2 * h
        )
        assert np.allclose(shape_derivatives(kind, points)[:, :, j], numeric, atol=1e-9)


@pytest.mark.parametrize("kind", KINDS)
def test_kinematics_reproduce_geometry_and_linear_fields(kind):
    mesh = distort(rectangle(2.0, 1.0, 4, 3, kind), 0.25, seed=1)
    kin = Kinematics.from_mesh(mesh)
    n_gp = {"quad4": 4, "tri3": 1}[kind]
    assert kin.grad_N.shape == (mesh.n_elements, n_gp, mesh.elements.shape[1], 2)
    assert kin.dV.shape == (mesh.n_elements, n_gp) and kin.points.shape == (kin.n_points, 2)
    assert kin.dV.sum() == pytest.approx(2.0)
    # Σ_a ∇N_a = 0 and Σ_a X_a ⊗ ∇N_a = 1 at every point: linear fields are exact
    assert np.allclose(kin.grad_N.sum(axis=2), 0.0)
    X = mesh.nodes[mesh.elements]
    assert np.allclose(np.einsum("eai,egaJ->egiJ", X, kin.grad_N), np.eye(2))
    assert np.allclose(interpolate(kin, mesh.nodes), kin.points)
    u = mesh.nodes @ (F_PATCH - np.eye(2)).T
    assert np.allclose(deformation_gradients(kin, u.ravel()), F_PATCH, atol=1e-14)
    # element-major numbering: rows e·n_gp … e·n_gp + n_gp − 1 are element e's points, whose
    # mean is X(ξ = centre) = the mean of the element's nodes (symmetric rules, linear maps)
    assert np.allclose(kin.points.reshape(-1, n_gp, 2).mean(axis=1), X.mean(axis=1))


@pytest.mark.parametrize("kind", KINDS)
def test_constant_stress_gives_boundary_tractions_only(kind):
    """f_a = ∫ P ∇N_a dV = ∮ N_a P N dS for constant P: interior nodes get nothing, the
    total vanishes, and a side gets P·N times its length."""
    mesh = distort(rectangle(2.0, 1.0, 4, 3, kind), 0.25, seed=2)
    kin = Kinematics.from_mesh(mesh)
    P = np.array([[2.0, 0.5], [-0.3, 1.0]])
    f = internal_force(kin, np.broadcast_to(P, (kin.n_points, 2, 2)), np.zeros(kin.n_dofs)).reshape(
        -1, 2
    )
    interior = np.setdiff1d(np.arange(mesh.n_nodes), boundary_nodes(mesh))
    assert np.allclose(f[interior], 0.0, atol=1e-13)
    assert np.allclose(f.sum(axis=0), 0.0, atol=1e-13)
    right_interior = mesh.node_sets["right"][1:-1]
    assert np.allclose(f[right_interior].sum(axis=0), P @ [1.0, 0.0] * (1.0 - 1.0 / 3.0))


# ------------------------------------------------------------------ material
@pytest.mark.parametrize(
    "material", [NeoHooke(0.8, 1.7), StVenantKirchhoff(0.8, 1.7)], ids=lambda m: m.name
)
def test_material_tangent_is_derivative_of_stress(material):
    assert isinstance(material, Material)
    F = random_F(np.random.default_rng(4), 6)
    response = material.evaluate(F, None)
    h = 1e-6
    for k in range(2):
        for L in range(2):
            dF = np.zeros((2, 2))
            dF[k, L] = h
            numeric = (material.evaluate(F + dF, None).P - material.evaluate(F - dF, None).P) / (
                2 * h
            )
            assert np.allclose(response.A[:, :, :, k, L], numeric, rtol=1e-7, atol=1e-8)


def test_neo_hooke_stress_is_derivative_of_energy_and_linear_at_small_strain():
    mu, lam = 0.8, 1.7
    material = NeoHooke(mu, lam)

    def energy(F):
        J = np.linalg.det(F)
        return (
            0.5 * mu * (np.einsum("gij,gij->g", F, F) - 2 - 2 * np.log(J))
            + 0.5 * lam * np.log(J) ** 2
        )

    F = random_F(np.random.default_rng(5), 6)
    h = 1e-6
    for k in range(2):
        for L in range(2):
            dF = np.zeros((2, 2))
            dF[k, L] = h
            numeric = (energy(F + dF) - energy(F - dF)) / (2 * h)
            assert np.allclose(material.evaluate(F, None).P[:, k, L], numeric, atol=1e-8)
    eps = 1e-7 * np.array([[1.0, 0.4], [0.4, -0.6]])
    sigma_linear = lam * np.trace(eps) * np.eye(2) + 2 * mu * eps
    assert np.allclose(
        material.evaluate((np.eye(2) + eps)[None], None).P[0], sigma_linear, rtol=1e-6, atol=1e-20
    )


def test_neo_hooke_flags_inverted_points_without_raising():
    F = np.array([np.eye(2), [[1.0, 0.0], [0.0, -0.1]], [[0.0, 1.0], [1.0, 0.0]]])
    response = NeoHooke(1.0, 1.0).evaluate(F, None)
    assert list(response.status) == [0, STATUS_NONPOSITIVE_JACOBIAN, STATUS_NONPOSITIVE_JACOBIAN]
    assert np.allclose(response.P[0], 0.0) and np.all(np.isnan(response.P[1:]))
    assert np.all(np.isnan(response.A[1:])) and np.all(np.isfinite(response.A[0]))
    assert not response.ok and "2 of 3" in response.failure_summary()


# ------------------------------------------------------------------ consistent tangent
@pytest.mark.parametrize("kind", KINDS + ["quad4-fbar"])
def test_initial_stiffness_has_only_the_three_rigid_body_modes(kind):
    """At F = 1 the stiffness is symmetric, positive semi-definite, annihilates the two
    translations and the infinitesimal rotation, and has no other zero-energy (hourglass)
    mode: 2×2 Gauss integration of quad4 is full, and F-bar keeps it so."""
    base, _, variant = kind.partition("-")
    mesh = distort(rectangle(1.0, 1.0, 3, 3, base), 0.2, seed=4)
    kin = Kinematics.from_mesh(mesh, fbar=variant == "fbar")
    A = NeoHooke(1.0, 2.0).evaluate(np.tile(np.eye(2), (kin.n_points, 1, 1)), None).A
    K = tangent_stiffness(kin, A, np.zeros(kin.n_dofs), np.zeros((kin.n_points, 2, 2))).toarray()
    assert K.shape == (mesh.n_dofs, mesh.n_dofs) and np.allclose(K, K.T)
    X = mesh.nodes
    rigid = [
        np.tile([1.0, 0.0], mesh.n_nodes),
        np.tile([0.0, 1.0], mesh.n_nodes),
        np.column_stack([-X[:, 1], X[:, 0]]).ravel(),
    ]
    for mode in rigid:
        assert np.abs(K @ mode).max() < 1e-12
    eigenvalues = np.linalg.eigvalsh(K)
    assert eigenvalues[0] > -1e-12 and np.count_nonzero(eigenvalues < 1e-10 * eigenvalues[-1]) == 3


@pytest.mark.parametrize("kind", KINDS + ["quad4-fbar"])
@pytest.mark.parametrize("follower", [False, True])
def test_tangent_matches_central_differences_of_residual(kind, follower):
    """K = ∂(f_int − f_ext)/∂u, including the non-symmetric follower-load stiffness and
    the F-bar curvature term (which keeps K symmetric: F-bar's equations derive from
    the potential Σ W(F̄) dV)."""
    base, _, variant = kind.partition("-")
    mesh = distort(rectangle(1.5, 1.0, 3, 2, base), 0.2, seed=7)
    problem = Problem(
        mesh,
        NeoHooke(1.0, 2.5),
        (Dirichlet("left", 0), Dirichlet("left", 1)),
        (Pressure("right", 0.4, follower=follower), Pressure("top", -0.2, follower)),
        fbar=variant == "fbar",
    )
    rng = np.random.default_rng(8)
    u = 0.08 * rng.uniform(-1, 1, problem.n_dofs)
    lam = 1.0
    K = evaluate(problem, u, lam, None).tangent.toarray()
    h = 1e-6
    numeric = np.empty_like(K)
    for dof in range(problem.n_dofs):
        step = np.zeros(problem.n_dofs)
        step[dof] = h
        numeric[:, dof] = (
            evaluate(problem, u + step, lam, None, need_tangent=False).residual
            - evaluate(problem, u - step, lam, None, need_tangent=False).residual
        ) / (2 * h)
    assert np.abs(K - numeric).max() <= 1e-7 * np.abs(K).max()
    assert np.allclose(K, K.T) != follower  # the follower load breaks symmetry


# ------------------------------------------------------------------ patch test
@pytest.mark.parametrize("kind", KINDS + ["tri3-crossed", "quad4-fbar"])
@pytest.mark.parametrize(
    "material", [NeoHooke(1.0, 3.0), StVenantKirchhoff(1.0, 3.0)], ids=lambda m: m.name
)
def test_patch_test_reproduces_homogeneous_deformation(kind, material):
    """u = (F − 1) X on the boundary of a distorted mesh gives F and P exactly everywhere."""
    base, _, variant = kind.partition("-")
    pattern = "crossed" if variant == "crossed" else "diagonal"
    mesh = distort(rectangle(1.0, 1.0, 5, 4, base, pattern=pattern), 0.3, seed=11)
    boundary = boundary_nodes(mesh)
    mesh = mesh.with_sets(node_sets={"boundary": boundary})
    exact = mesh.nodes @ (F_PATCH - np.eye(2)).T  # (n_nodes, 2)
    problem = Problem(
        mesh,
        material,
        (
            Dirichlet("boundary", 0, exact[boundary, 0]),
            Dirichlet("boundary", 1, exact[boundary, 1]),
        ),
        fbar=variant == "fbar",
    )
    result = newton(
        problem, initial_state(problem), 1.0, tol=Tolerances(rtol=1e-13, atol=1e-14, utol=1e-13)
    )
    assert result.converged, result.message
    interior = np.setdiff1d(np.arange(mesh.n_nodes), boundary)
    assert interior.size > 0
    u = result.u.reshape(-1, 2)
    assert np.abs(u[interior] - exact[interior]).max() < 1e-10
    F = deformation_gradients(problem.kinematics, result.u)
    assert np.abs(F - F_PATCH).max() < 1e-10
    P_exact = material.evaluate(F_PATCH[None], None).P[0]
    P = material.evaluate(F, None).P
    assert np.abs(P - P_exact).max() < 1e-10


# ------------------------------------------------------------------ F-bar
def test_fbar_gradient_has_the_centre_volume_change_and_is_objective():
    """det F̄ = det F₀ at every point of an element, F̄ keeps F's isochoric part
    (F̄ ∝ F), F̄ = F for a homogeneous field, and F̄(Q F) = Q F̄(F) for a rotation Q."""
    mesh = distort(rectangle(1.0, 1.0, 3, 2, "quad4"), 0.25, seed=3)
    kin = Kinematics.from_mesh(mesh, fbar=True)
    plain = Kinematics.from_mesh(mesh)
    u = 0.1 * np.random.default_rng(12).uniform(-1, 1, kin.n_dofs)
    F_bar = deformation_gradients(kin, u).reshape(kin.n_elements, 4, 2, 2)
    F = deformation_gradients(plain, u).reshape(kin.n_elements, 4, 2, 2)
    # F₀ = ∂x/∂ξ (∂X/∂ξ)⁻¹ at ξ = 0, from the nodal positions directly
    dN0 = shape_derivatives("quad4", np.zeros((1, 2)))[0]  # (4, 2)
    X_el = mesh.nodes[mesh.elements]
    x_el = X_el + u.reshape(-1, 2)[mesh.elements]
    J0 = np.linalg.det(np.einsum("eai,aj->eij", x_el, dN0)) / np.linalg.det(
        np.einsum("eai,aj->eij", X_el, dN0)
    )
    assert np.allclose(np.linalg.det(F_bar), J0[:, None], rtol=1e-12)
    ratio = F_bar / F
    assert np.allclose(ratio, ratio[..., :1, :1], rtol=1e-12)
    assert not np.allclose(F_bar, F)
    homogeneous = (mesh.nodes @ (F_PATCH - np.eye(2)).T).ravel()
    assert np.allclose(deformation_gradients(kin, homogeneous), F_PATCH, atol=1e-13)
    angle = 0.7
    Q = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    x = mesh.nodes + u.reshape(-1, 2)
    u_rotated = (x @ Q.T - mesh.nodes).ravel()
    assert np.allclose(
        deformation_gradients(kin, u_rotated).reshape(F_bar.shape), Q @ F_bar, atol=1e-12
    )


def test_fbar_removes_volumetric_locking_of_a_nearly_incompressible_cantilever():
    """Cantilever (length 10, depth 1, clamped left) under a small uniform load q on top,
    neo-Hookean with λ/μ = 10⁴ (ν → ½). Euler–Bernoulli, plane strain:
    δ = q L⁴ / (8 E' I), E' = E / (1 − ν²) = 4 μ, I = 1/12 → δ = 0.0375. On 10 × 2
    elements the fully integrated quad4 locks (δ < 2 % of it); F-bar does not."""
    mu, q, length = 1.0, 1e-5, 10.0
    expected = q * length**4 / (8 * 4 * mu / 12)
    tip = {}
    for fbar in (False, True):
        mesh = rectangle(length, 1.0, 10, 2, "quad4")
        problem = Problem(
            mesh,
            NeoHooke(mu, 1e4 * mu),
            (Dirichlet("left", 0), Dirichlet("left", 1)),
            (Pressure("top", q),),
            fbar=fbar,
        )
        result = newton(
            problem, initial_state(problem), 1.0, tol=Tolerances(rtol=1e-8, atol=1e-12, utol=1e-8)
        )
        assert result.converged, result.message
        tip[fbar] = -result.u.reshape(-1, 2)[mesh.node_sets["right"], 1].mean()
    assert tip[False] < 0.02 * expected
    assert abs(tip[True] - expected) < 0.12 * expected
