"""Two-dimensional finite-element meshes of linear quadrilaterals and triangles.

A :class:`Mesh` holds the reference coordinates X of the nodes, the element
connectivity in counter-clockwise order (so that the isoparametric Jacobian
det J = det ∂X/∂ξ is positive) and named node and boundary-edge sets.

Boundary edges are stored as node pairs (a, b) ordered so that the body lies
on the left of the directed edge a → b; the outward normal of the edge is then

    N dS = (ΔY, −ΔX),     (ΔX, ΔY) = X_b − X_a,

which is what :mod:`macro_server.fe.bc` integrates pressures with.

Sources of meshes: :func:`rectangle` (structured, with the sides and corners
named), :func:`read_gmsh` (Gmsh ``.msh`` through meshio, physical groups as
named sets) and :func:`distort` (random interior perturbation for patch tests).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from macro_server.fe.element_types import (
    ELEMENT_TYPES,
    CellCorners,
    ElementType,
    by_meshio_cell,
    element_type,
)

NODES_PER_ELEMENT = {name: t.n_nodes for name, t in ELEMENT_TYPES.items()}
"""Nodes per element of every kind (derived from the element registry)."""
# meshio cell types of higher-order or other 2D elements, refused by name
_UNSUPPORTED_2D = {"quad8", "quad9", "triangle6", "triangle7", "polygon"}


class MeshError(ValueError):
    """A mesh that cannot be used: unreadable file, unsupported or inverted elements, bad sets."""


def _frozen_array(values, dtype, name: str, ndim: int) -> np.ndarray:
    array = np.array(values, dtype=dtype, copy=True)
    if array.ndim != ndim:
        raise MeshError(f"{name} must have {ndim} dimensions, got shape {array.shape}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Mesh:
    """A 2D mesh of one element kind.

    Attributes
    ----------
    nodes : ndarray, shape (n_nodes, 2)
        Reference coordinates X of the nodes.
    elements : ndarray of int, shape (n_elements, k)
        Node indices of each element, counter-clockwise; k = 4 (``"quad4"``) or 3 (``"tri3"``).
    kind : str
        ``"quad4"`` or ``"tri3"``.
    node_sets : dict[str, ndarray of int, shape (m,)]
        Named sets of node indices.
    edge_sets : dict[str, ndarray of int, shape (m, 2)]
        Named sets of boundary edges (a, b), body on the left of a → b, so the outward
        normal is (ΔY, −ΔX) / |ΔX|.
    element_sets : dict[str, ndarray of int, shape (m,)]
        Named sets of element indices (Gmsh surface groups).

    All arrays are read-only copies. Construction validates the kind, the index ranges,
    that every element has positive area (and, for quad4, a positive Jacobian at all
    four corners, i.e. is strictly convex) and that every edge of an edge set is an
    element edge traversed counter-clockwise (body on the left): otherwise
    :class:`MeshError`.
    """

    nodes: np.ndarray
    elements: np.ndarray
    kind: str
    node_sets: dict = field(default_factory=dict)
    edge_sets: dict = field(default_factory=dict)
    element_sets: dict = field(default_factory=dict)

    def __post_init__(self):
        try:
            etype = element_type(self.kind)
        except ValueError as exc:
            raise MeshError(str(exc)) from None
        nodes = _frozen_array(self.nodes, float, "nodes", 2)
        elements = _frozen_array(self.elements, np.int64, "elements", 2)
        if nodes.shape[1] != 2:
            raise MeshError(f"nodes must be (n_nodes, 2), got {nodes.shape}")
        if elements.shape[1] != etype.n_nodes:
            raise MeshError(
                f"{self.kind} elements need {etype.n_nodes} nodes, "
                f"got connectivity of shape {elements.shape}"
            )
        if elements.size and (elements.min() < 0 or elements.max() >= len(nodes)):
            raise MeshError("element connectivity refers to nodes that do not exist")
        node_sets = {
            name: _frozen_array(v, np.int64, f"node set {name!r}", 1)
            for name, v in self.node_sets.items()
        }
        edge_sets = {
            name: _frozen_array(np.reshape(v, (-1, 2)), np.int64, f"edge set {name!r}", 2)
            for name, v in self.edge_sets.items()
        }
        element_sets = {
            name: _frozen_array(v, np.int64, f"element set {name!r}", 1)
            for name, v in self.element_sets.items()
        }
        for label, sets, bound in (
            ("node", node_sets, len(nodes)),
            ("edge", edge_sets, len(nodes)),
            ("element", element_sets, len(elements)),
        ):
            for name, members in sets.items():
                if members.size and (members.min() < 0 or members.max() >= bound):
                    raise MeshError(f"{label} set {name!r} refers to indices out of range")
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "elements", elements)
        object.__setattr__(self, "node_sets", node_sets)
        object.__setattr__(self, "edge_sets", edge_sets)
        object.__setattr__(self, "element_sets", element_sets)
        _check_orientation(nodes, elements, etype)
        _check_edge_sets(edge_sets, elements, len(nodes))

    @property
    def element_type(self) -> ElementType:
        """The registry entry of :attr:`kind`."""
        return element_type(self.kind)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_elements(self) -> int:
        return len(self.elements)

    @property
    def n_dofs(self) -> int:
        """Two displacement components per node, numbered 2·node + component."""
        return 2 * len(self.nodes)

    def with_sets(self, node_sets: dict | None = None, edge_sets: dict | None = None) -> Mesh:
        """A copy with the given named sets added (or replaced)."""
        return dataclasses.replace(
            self,
            node_sets={**self.node_sets, **(node_sets or {})},
            edge_sets={**self.edge_sets, **(edge_sets or {})},
        )


def signed_areas(nodes: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """Shoelace areas A = ½ Σ_a (X_a Y_{a+1} − X_{a+1} Y_a) of the elements, shape (n_el,).

    Positive for counter-clockwise node order.
    """
    x = nodes[elements, 0]
    y = nodes[elements, 1]
    return 0.5 * np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)


def corner_jacobians(nodes: np.ndarray, elements: np.ndarray) -> np.ndarray:
    """Cross products (X_{a+1} − X_a) × (X_{a−1} − X_a) at every corner, shape (n_el, k).

    For a bilinear quadrilateral this is 4·det J at the corner node; all positive means
    the element is strictly convex and det J > 0 everywhere inside it.
    """
    corner = nodes[elements]
    forward = np.roll(corner, -1, axis=1) - corner
    backward = np.roll(corner, 1, axis=1) - corner
    return forward[..., 0] * backward[..., 1] - forward[..., 1] * backward[..., 0]


def _check_orientation(nodes: np.ndarray, elements: np.ndarray, etype: ElementType) -> None:
    if len(elements) == 0:
        raise MeshError("the mesh has no elements")
    areas = signed_areas(nodes, elements)
    # "zero" relative to the mesh's own scale, so units do not matter
    zero = 1e-12 * np.max(np.abs(areas))
    bad = np.flatnonzero(areas <= zero)
    if bad.size:
        raise MeshError(
            f"{bad.size} element(s) with zero or negative area (clockwise or "
            f"degenerate), first: element {bad[0]} with area {areas[bad[0]]:.3g}"
        )
    if etype.convex:
        corners = corner_jacobians(nodes, elements)
        bad = np.flatnonzero(np.any(corners <= zero, axis=1))
        if bad.size:
            raise MeshError(
                f"{bad.size} {etype.noun}(s) not strictly convex (det J <= 0 at a "
                f"corner), first: element {bad[0]}"
            )


def _check_edge_sets(edge_sets: dict, elements: np.ndarray, n_nodes: int) -> None:
    # a reversed edge would flip the sign of every pressure on it: refuse it here
    element_keys = directed_edges(elements) @ np.array([n_nodes, 1])
    for name, edges in edge_sets.items():
        wrong = np.flatnonzero(~np.isin(edges @ np.array([n_nodes, 1]), element_keys))
        if wrong.size:
            a, b = edges[wrong[0]]
            raise MeshError(
                f"edge set {name!r}: {wrong.size} edge(s) are not element edges with "
                f"the body on their left, first: ({a}, {b})"
            )


def directed_edges(elements: np.ndarray) -> np.ndarray:
    """All element edges (a, b) in counter-clockwise order, shape (n_el·k, 2)."""
    return np.stack([elements, np.roll(elements, -1, axis=1)], axis=-1).reshape(-1, 2)


def boundary_edges(mesh: Mesh) -> np.ndarray:
    """Edges that belong to one element only, body on the left, shape (m, 2)."""
    edges = directed_edges(mesh.elements)
    keys = np.sort(edges, axis=1) @ np.array([mesh.n_nodes, 1])
    unique, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return edges[counts[inverse] == 1]


def boundary_nodes(mesh: Mesh) -> np.ndarray:
    """Sorted indices of the nodes on the boundary."""
    return np.unique(boundary_edges(mesh))


def rectangle(
    width: float,
    height: float,
    nx: int,
    ny: int,
    kind: str = "quad4",
    origin: tuple[float, float] = (0.0, 0.0),
    pattern: str = "diagonal",
) -> Mesh:
    """Structured mesh of the rectangle [x0, x0 + width] × [y0, y0 + height].

    Node (i, j), i = 0..nx, j = 0..ny, has index j·(nx + 1) + i and coordinates
    (x0 + i·width/nx, y0 + j·height/ny); cell c = j·nx + i is split into elements by the
    element type (:meth:`~macro_server.fe.element_types.ElementType.tile`, ``pattern``
    one of its :attr:`~macro_server.fe.element_types.ElementType.patterns`): ``"tri3"``
    along the diagonal from its lower-left to its upper-right corner
    (``pattern="diagonal"``: elements 2c, 2c+1), or, with ``pattern="crossed"``, into four
    triangles about a node at its centre (index (nx+1)(ny+1) + c; elements 4c..4c+3) —
    the crossed pattern has no preferred diagonal, so a shear band is free to take either
    direction.

    Named sets: node and edge sets ``"bottom"``, ``"top"``, ``"left"``, ``"right"``
    (edges counter-clockwise around the rectangle, so the body is on the left) and the
    corner node sets ``"bottom_left"``, ``"bottom_right"``, ``"top_left"``, ``"top_right"``.
    """
    if nx < 1 or ny < 1:
        raise MeshError(f"rectangle needs nx, ny >= 1, got {nx}, {ny}")
    if not (width > 0 and height > 0):
        raise MeshError(f"rectangle needs positive width and height, got {width}, {height}")
    try:
        etype = element_type(kind)
    except ValueError as exc:
        raise MeshError(str(exc)) from None
    if pattern not in etype.patterns:
        raise MeshError(
            f"pattern {pattern!r} does not apply to {kind} elements; expected one of "
            f"{list(etype.patterns)}"
        )
    i, j = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1))
    nodes = np.column_stack(
        [origin[0] + i.ravel() * (width / nx), origin[1] + j.ravel() * (height / ny)]
    )
    index = np.arange((nx + 1) * (ny + 1)).reshape(ny + 1, nx + 1)
    corners = CellCorners(
        lower_left=index[:-1, :-1].ravel(),
        lower_right=index[:-1, 1:].ravel(),
        upper_right=index[1:, 1:].ravel(),
        upper_left=index[1:, :-1].ravel(),
    )
    tiling = etype.tile(nodes, corners, pattern)
    nodes, elements = tiling.nodes, tiling.elements
    bottom, top = index[0, :], index[-1, :]
    left, right = index[:, 0], index[:, -1]
    node_sets = {
        "bottom": bottom,
        "top": top,
        "left": left,
        "right": right,
        "bottom_left": index[:1, 0],
        "bottom_right": index[:1, -1],
        "top_left": index[-1:, 0],
        "top_right": index[-1:, -1],
    }
    # counter-clockwise traversal: bottom left→right, right up, top right→left, left down
    edge_sets = {
        "bottom": np.column_stack([bottom[:-1], bottom[1:]]),
        "right": np.column_stack([right[:-1], right[1:]]),
        "top": np.column_stack([top[1:], top[:-1]]),
        "left": np.column_stack([left[1:], left[:-1]]),
    }
    return Mesh(nodes, elements, kind, node_sets, edge_sets)


def distort(mesh: Mesh, amplitude: float, seed: int) -> Mesh:
    """Move every interior node by a random offset of at most ``amplitude``·h_min per axis.

    h_min is the shortest element edge of the mesh, so the amplitude is a fraction
    (≲ 0.3 keeps structured meshes valid). Boundary nodes stay, so the named sets keep
    their geometry. Raises :class:`MeshError` (from validation) if the perturbation
    inverts or folds an element: lower the amplitude or change the seed.
    """
    edges = directed_edges(mesh.elements)
    h_min = np.min(np.linalg.norm(mesh.nodes[edges[:, 1]] - mesh.nodes[edges[:, 0]], axis=1))
    interior = np.setdiff1d(np.arange(mesh.n_nodes), boundary_nodes(mesh))
    rng = np.random.default_rng(seed)
    nodes = mesh.nodes.copy()
    nodes[interior] += amplitude * h_min * rng.uniform(-1.0, 1.0, size=(interior.size, 2))
    return dataclasses.replace(mesh, nodes=nodes)


# ------------------------------------------------------------------ Gmsh input
def read_gmsh(path) -> Mesh:
    """Read a 2D Gmsh mesh (formats 2.2 and 4.1, ASCII or binary) through meshio.

    * Elements: linear quadrilaterals or linear triangles, not both (a mixed mesh is
      refused); z coordinates are dropped, and must be constant.
    * Orientation: clockwise elements (e.g. from a mirrored geometry) are **fixed** by
      reversing their node order; degenerate (zero-area) and non-convex quadrilaterals
      are refused.
    * Physical groups become named sets: line groups → edge sets (oriented with the body
      on the left, which Gmsh does not guarantee) and node sets of their nodes; point
      groups → node sets; surface groups → element sets. Every physical group used by an
      element must have a name (``$PhysicalNames``), else :class:`MeshError`.
    * Nodes not used by any 2D element (geometry points) are dropped and the rest
      renumbered, so every node carries stiffness.

    Raises
    ------
    MeshError
        Naming the file and the problem.
    """
    import meshio  # a heavy import only needed here

    path = Path(path)
    try:
        raw = meshio.read(path, file_format="gmsh")
    except Exception as exc:  # meshio raises many kinds (ReadError, ValueError, IndexError...)
        raise MeshError(
            f"{path}: cannot read as a Gmsh mesh ({type(exc).__name__}: {exc})"
        ) from exc
    try:
        return _mesh_from_meshio(raw)
    except MeshError as exc:
        raise MeshError(f"{path}: {exc}") from exc


def _mesh_from_meshio(raw) -> Mesh:
    points = np.asarray(raw.points, dtype=float)
    if points.ndim != 2 or points.shape[1] < 2:
        raise MeshError(f"points of unexpected shape {points.shape}")
    if points.shape[1] == 3 and np.ptp(points[:, 2]) > 1e-12 * max(np.ptp(points[:, :2]), 1.0):
        raise MeshError("the mesh is not planar (z varies); only 2D meshes are supported")
    physical = raw.cell_data.get("gmsh:physical")
    names = {
        (int(tag_dim[1]), int(tag_dim[0])): name
        for name, tag_dim in raw.field_data.items()
        if len(tag_dim) >= 2
    }

    surface_blocks, line_blocks, point_blocks = [], [], []
    for index, block in enumerate(raw.cells):
        tags = None if physical is None else np.asarray(physical[index], dtype=np.int64)
        if by_meshio_cell(block.type) is not None:
            surface_blocks.append((block.type, np.asarray(block.data), tags))
        elif block.type == "line":
            line_blocks.append((np.asarray(block.data), tags))
        elif block.type == "vertex":
            point_blocks.append((np.asarray(block.data).ravel(), tags))
        elif block.type in _UNSUPPORTED_2D:
            raise MeshError(
                f"element type {block.type!r} is not supported (only linear "
                f"{' and '.join(t.meshio_cell for t in ELEMENT_TYPES.values())})"
            )
        # other blocks (e.g. 3D elements, higher-order lines) carry no 2D meaning: refuse
        else:
            raise MeshError(f"cell type {block.type!r} is not supported in a 2D mesh")
    if not surface_blocks:
        nouns = " or ".join(t.noun for t in ELEMENT_TYPES.values())
        raise MeshError(f"no {nouns} elements")
    kinds = {block_type for block_type, _, _ in surface_blocks}
    if len(kinds) > 1:
        raise MeshError(
            f"mixed element kinds {sorted(kinds)}: use one kind (all "
            f"{' or all '.join(t.noun + 's' for t in ELEMENT_TYPES.values())})"
        )
    kind = by_meshio_cell(kinds.pop()).name

    elements = np.concatenate([data for _, data, _ in surface_blocks]).astype(np.int64)
    used = np.unique(elements)
    renumber = np.full(len(points), -1, dtype=np.int64)
    renumber[used] = np.arange(used.size)
    nodes = points[used, :2]
    elements = renumber[elements]
    # fix clockwise elements by reversing their node order (keeps the first node)
    clockwise = signed_areas(nodes, elements) < 0
    elements[clockwise] = np.roll(elements[clockwise][:, ::-1], 1, axis=1)

    def group_name(dim: int, tag: int) -> str:
        if (dim, tag) not in names:
            raise MeshError(
                f"physical group {tag} of dimension {dim} has no name in $PhysicalNames"
            )
        return names[(dim, tag)]

    def mapped(old: np.ndarray, what: str) -> np.ndarray:
        new = renumber[old]
        if np.any(new < 0):
            raise MeshError(f"{what} refers to nodes not used by any 2D element")
        return new

    element_sets: dict[str, list] = {}
    offset = 0
    for _, data, tags in surface_blocks:
        if tags is not None:
            for tag in np.unique(tags[tags > 0]):
                element_sets.setdefault(group_name(2, int(tag)), []).append(
                    offset + np.flatnonzero(tags == tag)
                )
        offset += len(data)

    edge_lists: dict[str, list] = {}
    for data, tags in line_blocks:
        if tags is None:
            continue
        for tag in np.unique(tags[tags > 0]):
            name = group_name(1, int(tag))
            edge_lists.setdefault(name, []).append(
                mapped(data[tags == tag], f"line group {name!r}")
            )
    node_lists: dict[str, list] = {}
    for data, tags in point_blocks:
        if tags is None:
            continue
        for tag in np.unique(tags[tags > 0]):
            name = group_name(0, int(tag))
            node_lists.setdefault(name, []).append(
                mapped(data[tags == tag], f"point group {name!r}")
            )

    edge_sets = {
        name: _orient_edges(np.concatenate(parts), elements, len(nodes), name)
        for name, parts in edge_lists.items()
    }
    node_sets = {name: np.unique(np.concatenate(parts)) for name, parts in node_lists.items()}
    for name, edges in edge_sets.items():
        nodes_of_edges = np.unique(edges)
        node_sets[name] = (
            np.union1d(node_sets[name], nodes_of_edges) if name in node_sets else nodes_of_edges
        )
    return Mesh(
        nodes,
        elements,
        kind,
        node_sets,
        edge_sets,
        {name: np.concatenate(parts) for name, parts in element_sets.items()},
    )


def _orient_edges(edges: np.ndarray, elements: np.ndarray, n_nodes: int, name: str) -> np.ndarray:
    """Flip the edges whose counter-clockwise element edge runs the other way.

    An edge shared by two elements (an interior line) keeps the orientation it was given.
    """
    element_keys = directed_edges(elements) @ np.array([n_nodes, 1])
    forward = np.isin(edges @ np.array([n_nodes, 1]), element_keys)
    backward = np.isin(edges[:, ::-1] @ np.array([n_nodes, 1]), element_keys)
    missing = np.flatnonzero(~forward & ~backward)
    if missing.size:
        a, b = edges[missing[0]]
        raise MeshError(
            f"line group {name!r}: {missing.size} segment(s) are not element edges, "
            f"first: nodes ({a}, {b}) after renumbering"
        )
    flip = backward & ~forward
    oriented = edges.copy()
    oriented[flip] = oriented[flip][:, ::-1]
    return oriented
