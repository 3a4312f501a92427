"""Meshes: structured rectangles, validation, distortion and Gmsh input."""

import meshio
import numpy as np
import pytest

from macro_server.fe.mesh import (
    Mesh,
    MeshError,
    boundary_edges,
    boundary_nodes,
    distort,
    read_gmsh,
    rectangle,
    signed_areas,
)

from helpers import two_quads_meshio

SIDES = {"bottom": (0.0, -1.0), "right": (1.0, 0.0), "top": (0.0, 1.0), "left": (-1.0, 0.0)}


def outward_normals(mesh, edges):
    delta = mesh.nodes[edges[:, 1]] - mesh.nodes[edges[:, 0]]
    normal = np.column_stack([delta[:, 1], -delta[:, 0]])
    return normal / np.linalg.norm(normal, axis=1, keepdims=True)


@pytest.mark.parametrize(
    "kind, pattern, per_cell",
    [("quad4", "diagonal", 1), ("tri3", "diagonal", 2), ("tri3", "crossed", 4)],
)
def test_rectangle_geometry_and_sets(kind, pattern, per_cell):
    mesh = rectangle(3.0, 2.0, 6, 4, kind=kind, origin=(1.0, -1.0), pattern=pattern)
    centres = 6 * 4 if pattern == "crossed" else 0
    assert mesh.n_nodes == 7 * 5 + centres and mesh.n_elements == 6 * 4 * per_cell
    # the elements of cell c = j·nx + i lie in that cell (imperfections name cells this way)
    centroid = mesh.nodes[mesh.elements].mean(axis=1)
    cell = np.repeat(np.arange(24), per_cell)
    np.testing.assert_array_equal(np.floor((centroid[:, 0] - 1.0) / 0.5), cell % 6)
    np.testing.assert_array_equal(np.floor((centroid[:, 1] + 1.0) / 0.5), cell // 6)
    areas = signed_areas(mesh.nodes, mesh.elements)
    assert np.all(areas > 0) and areas.sum() == pytest.approx(6.0)
    x, y = mesh.nodes[:, 0], mesh.nodes[:, 1]
    side_coordinate = {"bottom": (y, -1.0), "top": (y, 1.0), "left": (x, 1.0), "right": (x, 4.0)}
    for side, (coordinate, value) in side_coordinate.items():
        nodes = mesh.node_sets[side]
        assert np.allclose(coordinate[nodes], value)
        assert np.count_nonzero(np.isclose(coordinate, value)) == nodes.size
        assert np.allclose(outward_normals(mesh, mesh.edge_sets[side]), SIDES[side])
        assert set(np.unique(mesh.edge_sets[side])) == set(nodes)
    corners = {
        "bottom_left": (1, -1),
        "bottom_right": (4, -1),
        "top_left": (1, 1),
        "top_right": (4, 1),
    }
    for name, point in corners.items():
        assert mesh.node_sets[name].size == 1
        assert np.allclose(mesh.nodes[mesh.node_sets[name][0]], point)
    # the four sides are exactly the topological boundary, oriented the same way
    sides = np.concatenate([mesh.edge_sets[s] for s in SIDES])
    assert {tuple(e) for e in sides} == {tuple(e) for e in boundary_edges(mesh)}


def test_validation_refuses_bad_elements():
    nodes = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [2, 0]], float)
    with pytest.raises(MeshError, match="negative area"):
        Mesh(nodes, [[0, 3, 2, 1]], "quad4")  # clockwise
    with pytest.raises(MeshError, match="zero or negative area"):
        Mesh(nodes, [[0, 1, 4]], "tri3")  # collinear
    with pytest.raises(MeshError, match="not strictly convex"):
        dart = np.array([[0, 0], [2, 0], [0.5, 0.5], [0, 2]], float)
        Mesh(dart, [[0, 1, 2, 3]], "quad4")
    with pytest.raises(MeshError, match="kind"):
        Mesh(nodes, [[0, 1, 2]], "quad8")
    with pytest.raises(MeshError, match="body on their left"):
        Mesh(nodes, [[0, 1, 2, 3]], "quad4", edge_sets={"bottom": [[1, 0]]})
    with pytest.raises(MeshError, match="out of range"):
        Mesh(nodes, [[0, 1, 2, 3]], "quad4", node_sets={"x": [7]})


def test_arrays_are_read_only_copies():
    source = np.array([[0, 0], [1, 0], [0, 1]], float)
    mesh = Mesh(source, [[0, 1, 2]], "tri3")
    source[0, 0] = 5.0
    assert mesh.nodes[0, 0] == 0.0
    with pytest.raises(ValueError):
        mesh.nodes[0, 0] = 1.0


@pytest.mark.parametrize("kind", ["quad4", "tri3"])
def test_distort_moves_only_interior_nodes(kind):
    mesh = rectangle(1.0, 1.0, 5, 5, kind)
    moved = distort(mesh, 0.25, seed=3)
    boundary = boundary_nodes(mesh)
    interior = np.setdiff1d(np.arange(mesh.n_nodes), boundary)
    assert np.array_equal(moved.nodes[boundary], mesh.nodes[boundary])
    shift = np.abs(moved.nodes[interior] - mesh.nodes[interior])
    assert np.all(shift.max(axis=1) > 0) and shift.max() <= 0.25 * 0.2 + 1e-15
    assert signed_areas(moved.nodes, moved.elements).sum() == pytest.approx(1.0)
    with pytest.raises(MeshError):
        distort(mesh, 2.0, seed=3)


# ------------------------------------------------------------------ Gmsh


def test_read_gmsh22_sets_orientation_and_renumbering(tmp_path):
    path = tmp_path / "two.msh"
    meshio.write(path, two_quads_meshio(), file_format="gmsh22", binary=False)
    mesh = read_gmsh(path)
    assert mesh.kind == "quad4" and mesh.n_nodes == 6  # stray point dropped
    assert np.all(signed_areas(mesh.nodes, mesh.elements) > 0)  # clockwise quad fixed
    for side in ("bottom", "top", "right"):
        assert np.allclose(outward_normals(mesh, mesh.edge_sets[side]), SIDES[side])
    assert np.allclose(mesh.nodes[mesh.node_sets["top"]][:, 1], 1.0)
    assert mesh.node_sets["top"].size == 3 and mesh.node_sets["right"].size == 2
    assert np.allclose(mesh.nodes[mesh.node_sets["anchor"]], [[0, 1]])
    assert np.array_equal(mesh.element_sets["body"], [0, 1])


def test_read_gmsh41_written_by_hand(tmp_path):
    path = tmp_path / "v41.msh"
    path.write_text("""$MeshFormat
4.1 0 8
$EndMeshFormat
$PhysicalNames
3
1 1 "bottom"
1 2 "top"
2 3 "body"
$EndPhysicalNames
$Entities
0 2 1 0
1 0 0 0 2 0 0 1 1 0
2 0 1 0 2 1 0 1 2 0
1 0 0 0 2 1 0 1 3 2 1 2
$EndEntities
$Nodes
1 6 1 6
2 1 0 6
1
2
3
4
5
6
0 0 0
1 0 0
2 0 0
0 1 0
1 1 0
2 1 0
$EndNodes
$Elements
3 8 1 8
1 1 1 2
1 1 2
2 2 3
1 2 1 2
3 6 5
4 5 4
2 1 2 4
5 1 2 4
6 2 5 4
7 2 3 5
8 3 6 5
$EndElements
""")
    mesh = read_gmsh(path)
    assert mesh.kind == "tri3" and mesh.n_elements == 4
    assert np.allclose(outward_normals(mesh, mesh.edge_sets["top"]), SIDES["top"])
    assert np.allclose(outward_normals(mesh, mesh.edge_sets["bottom"]), SIDES["bottom"])
    assert sorted(mesh.node_sets) == ["bottom", "top"]


def test_read_gmsh_errors_name_the_file_and_problem(tmp_path):
    corrupt = tmp_path / "corrupt.msh"
    corrupt.write_text("$MeshFormat\n4.1 0 8\n$EndMeshFormat\n$Nodes\n1 2 garbage\n")
    with pytest.raises(MeshError, match="corrupt.msh"):
        read_gmsh(corrupt)
    with pytest.raises(MeshError, match="missing.msh"):
        read_gmsh(tmp_path / "missing.msh")

    mixed = two_quads_meshio()
    mixed.cells.append(meshio.CellBlock("triangle", np.array([[0, 1, 3]])))
    for key in ("gmsh:physical", "gmsh:geometrical"):
        mixed.cell_data[key].append(np.array([10]))
    meshio.write(tmp_path / "mixed.msh", mixed, file_format="gmsh22", binary=False)
    with pytest.raises(MeshError, match=r"mixed.msh: mixed element kinds"):
        read_gmsh(tmp_path / "mixed.msh")

    unnamed = two_quads_meshio()
    del unnamed.field_data["top"]
    meshio.write(tmp_path / "unnamed.msh", unnamed, file_format="gmsh22", binary=False)
    with pytest.raises(MeshError, match="physical group 2 of dimension 1 has no name"):
        read_gmsh(tmp_path / "unnamed.msh")
