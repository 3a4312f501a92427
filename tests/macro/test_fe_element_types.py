"""The element registry: every entry is a consistent isoparametric element, and a new element
type is one registry entry that the mesh, the kinematics and the XDMF output then accept."""

import numpy as np
import pytest

from macro_server.fe.assembly import internal_force
from macro_server.fe.element_types import ELEMENT_TYPES, Quad4, element_type
from macro_server.fe.elements import Kinematics, deformation_gradients
from macro_server.fe.material import NeoHooke
from macro_server.fe.mesh import MeshError, distort, rectangle
from macro_server.job.output import FieldWriter


def shoelace(xy):
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)


@pytest.mark.parametrize("name", sorted(ELEMENT_TYPES))
def test_every_registered_type_is_a_consistent_element(name):
    t = element_type(name)
    # N_a(ξ_b) = δ_ab, Σ_a N_a = 1, Σ_a ∂N_a/∂ξ = 0, ∂N/∂ξ the derivative of N
    assert np.allclose(t.shape_functions(t.nodes_xi), np.eye(t.n_nodes))
    rng = np.random.default_rng(3)
    xi = t.centre + 0.2 * rng.uniform(-1, 1, size=(6, 2))
    assert np.allclose(t.shape_functions(xi).sum(axis=1), 1.0)
    assert np.allclose(t.shape_derivatives(xi).sum(axis=1), 0.0)
    h = 1e-6
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        numeric = (t.shape_functions(xi + e) - t.shape_functions(xi - e)) / (2 * h)
        assert np.allclose(t.shape_derivatives(xi)[:, :, j], numeric, atol=1e-9)
    # the Gauss rule integrates 1 to the reference area and x linearly (its centroid)
    area = shoelace(t.nodes_xi)
    assert t.gauss_weights.sum() == pytest.approx(area)
    centroid = t.nodes_xi.mean(axis=0)  # of the linear elements registered here
    assert t.gauss_weights @ t.gauss_points / area == pytest.approx(centroid)
    assert t.n_gauss == len(t.gauss_points)
    assert t.patterns and t.xdmf_topology and t.meshio_cell


def test_unknown_kind_names_the_admissible_ones():
    with pytest.raises(ValueError, match=r"'hex8'.*\['quad4', 'tri3'\]"):
        element_type("hex8")
    with pytest.raises(MeshError, match=r"pattern 'crossed' does not apply to quad4"):
        rectangle(1.0, 1.0, 2, 2, "quad4", pattern="crossed")


def test_a_new_element_type_is_one_registry_entry(monkeypatch, tmp_path):
    """A bilinear quadrilateral with a 3×3 Gauss–Legendre rule, registered and nothing else:
    meshes, kinematics and the field writer take it, and as the rule is exact for the
    integrand of a homogeneous deformation it gives quad4's internal forces."""
    q = ELEMENT_TYPES["quad4"]
    a = np.sqrt(0.6)
    g1, w1 = np.array([-a, 0.0, a]), np.array([5.0, 8.0, 5.0]) / 9.0
    points = np.array([[x, y] for y in g1 for x in g1])
    weights = np.array([wx * wy for wy in w1 for wx in w1])
    new = Quad4(
        name="quad4_g9",
        n_nodes=4,
        nodes_xi=q.nodes_xi.copy(),
        gauss_points=points,
        gauss_weights=weights,
        centre=np.zeros(2),
        noun="quadrilateral",
        xdmf_topology="Quadrilateral",
        meshio_cell="quad",
        convex=True,
        fbar=True,
    )
    monkeypatch.setitem(ELEMENT_TYPES, new.name, new)

    base = distort(rectangle(2.0, 1.0, 3, 2, "quad4"), 0.2, seed=5)
    mesh = rectangle(2.0, 1.0, 3, 2, "quad4_g9")
    mesh = type(mesh)(base.nodes, base.elements, "quad4_g9", base.node_sets, base.edge_sets)
    kin, ref = Kinematics.from_mesh(mesh, fbar=True), Kinematics.from_mesh(base)
    assert kin.points_per_element == 9 and kin.dV.sum() == pytest.approx(2.0)

    H = np.array([[0.05, 0.02], [-0.01, -0.03]])
    u = (base.nodes @ H.T).ravel()  # a homogeneous deformation F = 1 + H
    F = deformation_gradients(kin, u)
    assert np.allclose(F, np.eye(2) + H)  # F-bar leaves a homogeneous F alone
    P_new = NeoHooke(1.0, 2.0).evaluate(F, None, need_tangent=False).P
    P_ref = NeoHooke(1.0, 2.0).evaluate(deformation_gradients(ref, u), None, False).P
    assert np.allclose(internal_force(kin, P_new, u), internal_force(ref, P_ref, u), atol=1e-12)

    n_gp = kin.n_points
    gauss = {"sigma": P_new, "dev_strain": np.zeros(n_gp), "vol_strain": np.zeros(n_gp)}
    FieldWriter(tmp_path, mesh).write_step(0, 1.0, u, gauss, kin.points_per_element)
    xdmf = (tmp_path / "fields.xdmf").read_text()
    assert 'TopologyType="Quadrilateral" NumberOfElements="6"' in xdmf
    assert 'Dimensions="6 4"' in xdmf
