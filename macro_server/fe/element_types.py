"""Element types: every property that differs between element kinds, in one registry.

An element type is the reference element of an isoparametric family: its node count, its
Gauss rule, its shape functions N_a(ξ) and their reference gradients ∂N_a/∂ξ, the reference
point of its centre, how a structured rectangle cell is split into such elements, and the
names other formats give it (XDMF topology, meshio cell type). The mesh, the kinematics,
the job schema and the output look a kind up here (:func:`element_type`) and never compare
kind names themselves.

Adding an element type (say a 6-node triangle) is one subclass of :class:`ElementType` and
one entry of :data:`ELEMENT_TYPES`; the mesh readers, ``Kinematics``, the XDMF writer and
the job schema's ``mesh.element`` then accept it.

The registry imports numpy only, so :mod:`macro_server.job.schema` (and the REST service
that validates job bodies) can use it without the FE core.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class ElementType:
    """One element kind.

    Attributes
    ----------
    name : str
        The kind as job files, meshes and HDF5 files spell it (``Mesh.kind``).
    n_nodes : int
        Nodes per element, counter-clockwise.
    nodes_xi : ndarray, shape (n_nodes, 2)
        Reference coordinates of the nodes (N_a(ξ_b) = δ_ab).
    gauss_points : ndarray, shape (n_gp, 2)
        Reference coordinates ξ of the Gauss points (read-only).
    gauss_weights : ndarray, shape (n_gp,)
        Their weights; they sum to the reference element's area.
    centre : ndarray, shape (2,)
        ξ of the element centre, where F-bar takes the volume change F₀.
    noun : str
        Name of the element in messages (``"quadrilateral"``).
    xdmf_topology : str
        XDMF ``TopologyType`` (ParaView).
    meshio_cell : str
        meshio's cell type (what :func:`macro_server.fe.mesh.read_gmsh` reads).
    convex : bool
        The element must be strictly convex (every corner Jacobian positive): needed where
        det J varies inside the element (bilinear maps); a positive area suffices otherwise.
    fbar : bool
        F-bar kinematics apply (an element whose F varies between its Gauss points).
    patterns : tuple of str
        Ways :func:`macro_server.fe.mesh.rectangle` may split a cell (the first is the default).
    """

    name: str
    n_nodes: int
    nodes_xi: np.ndarray
    gauss_points: np.ndarray
    gauss_weights: np.ndarray
    centre: np.ndarray
    noun: str
    xdmf_topology: str
    meshio_cell: str
    convex: bool = False
    fbar: bool = False
    patterns: tuple[str, ...] = ("diagonal",)

    def __post_init__(self):
        for array in (self.nodes_xi, self.gauss_points, self.gauss_weights, self.centre):
            array.setflags(write=False)

    @property
    def n_gauss(self) -> int:
        """Gauss points per element."""
        return len(self.gauss_weights)

    def shape_functions(self, xi: np.ndarray) -> np.ndarray:
        """N_a(ξ) at reference points ``xi`` (n_pts, 2): shape (n_pts, n_nodes)."""
        raise NotImplementedError

    def shape_derivatives(self, xi: np.ndarray) -> np.ndarray:
        """∂N_a/∂ξ_j at reference points ``xi`` (n_pts, 2): shape (n_pts, n_nodes, 2)."""
        raise NotImplementedError

    def elements_per_cell(self, pattern: str) -> int:
        """Elements :meth:`tile` splits one rectangle cell into with ``pattern`` (so a
        structured nx × ny rectangle has nx·ny times as many), counted by tiling a unit cell."""
        corners = CellCorners(*(np.array([k]) for k in range(4)))
        unit = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        return len(self.tile(unit, corners, pattern).elements)

    def tile(self, nodes: np.ndarray, corners: CellCorners, pattern: str) -> Tiling:
        """Split the rectangle cells with the given corner nodes into elements.

        ``pattern`` is one of :attr:`patterns` (the caller checks it). Returns the nodes
        (``nodes`` plus any the split adds) and the connectivity, counter-clockwise, the
        elements of cell c consecutive.
        """
        raise NotImplementedError


@dataclass(frozen=True)
class CellCorners:
    """Node indices of the corners of every cell of a structured grid, each shape (n_cells,)."""

    lower_left: np.ndarray
    lower_right: np.ndarray
    upper_right: np.ndarray
    upper_left: np.ndarray


@dataclass(frozen=True)
class Tiling:
    """Nodes (n_nodes, 2) and connectivity (n_el, k) of a tiled grid."""

    nodes: np.ndarray
    elements: np.ndarray


_QUAD_NODES_XI = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


class Quad4(ElementType):
    """Bilinear quadrilateral, N_a = ¼ (1 + ξ ξ_a)(1 + η η_a) on [−1, 1]².

    2×2 Gauss–Legendre points ξ, η = ±1/√3, weights 1 (exact for the bilinear stiffness
    of an undistorted element), numbered counter-clockwise like the nodes so that point g
    sits nearest node g.
    """

    def shape_functions(self, xi):
        xi = np.atleast_2d(np.asarray(xi, dtype=float))
        return 0.25 * (
            (1.0 + xi[:, None, 0] * _QUAD_NODES_XI[None, :, 0])
            * (1.0 + xi[:, None, 1] * _QUAD_NODES_XI[None, :, 1])
        )

    def shape_derivatives(self, xi):
        xi = np.atleast_2d(np.asarray(xi, dtype=float))
        sx, sy = _QUAD_NODES_XI[None, :, 0], _QUAD_NODES_XI[None, :, 1]
        d_xi = 0.25 * sx * (1.0 + xi[:, None, 1] * sy)
        d_eta = 0.25 * sy * (1.0 + xi[:, None, 0] * sx)
        return np.stack([d_xi, d_eta], axis=-1)

    def tile(self, nodes, corners, pattern):
        c = corners
        return Tiling(
            nodes, np.column_stack([c.lower_left, c.lower_right, c.upper_right, c.upper_left])
        )


class Tri3(ElementType):
    """Linear triangle, N = (1 − ξ − η, ξ, η) on the unit triangle; one Gauss point at the
    centroid (1/3, 1/3), weight ½ (F is constant per element).

    Rectangle cells: ``"diagonal"`` splits a cell along its lower-left → upper-right
    diagonal (elements 2c, 2c+1); ``"crossed"`` into four triangles about a node added at
    its centre (index n_nodes + c; elements 4c..4c+3), a pattern with no preferred diagonal.
    """

    def shape_functions(self, xi):
        xi = np.atleast_2d(np.asarray(xi, dtype=float))
        return np.column_stack([1.0 - xi[:, 0] - xi[:, 1], xi[:, 0], xi[:, 1]])

    def shape_derivatives(self, xi):
        xi = np.atleast_2d(np.asarray(xi, dtype=float))
        return np.broadcast_to(
            np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]]), (len(xi), 3, 2)
        ).copy()

    def tile(self, nodes, corners, pattern):
        c = corners
        if pattern == "crossed":
            centre = len(nodes) + np.arange(len(c.lower_left))
            nodes = np.vstack(
                [
                    nodes,
                    0.25
                    * (
                        nodes[c.lower_left]
                        + nodes[c.lower_right]
                        + nodes[c.upper_right]
                        + nodes[c.upper_left]
                    ),
                ]
            )
            elements = np.stack(
                [
                    np.column_stack([c.lower_left, c.lower_right, centre]),
                    np.column_stack([c.lower_right, c.upper_right, centre]),
                    np.column_stack([c.upper_right, c.upper_left, centre]),
                    np.column_stack([c.upper_left, c.lower_left, centre]),
                ],
                axis=1,
            ).reshape(-1, 3)
            return Tiling(nodes, elements)
        # each cell's two triangles, kept together so element 2c, 2c+1 belong to cell c
        lower = np.column_stack([c.lower_left, c.lower_right, c.upper_right])
        upper = np.column_stack([c.lower_left, c.upper_right, c.upper_left])
        return Tiling(nodes, np.stack([lower, upper], axis=1).reshape(-1, 3))


_G = 1.0 / np.sqrt(3.0)

QUAD4 = Quad4(
    name="quad4",
    n_nodes=4,
    nodes_xi=_QUAD_NODES_XI.copy(),
    gauss_points=np.array([[-_G, -_G], [_G, -_G], [_G, _G], [-_G, _G]]),
    gauss_weights=np.ones(4),
    centre=np.zeros(2),
    noun="quadrilateral",
    xdmf_topology="Quadrilateral",
    meshio_cell="quad",
    convex=True,
    fbar=True,
)

TRI3 = Tri3(
    name="tri3",
    n_nodes=3,
    nodes_xi=np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
    gauss_points=np.array([[1.0 / 3.0, 1.0 / 3.0]]),
    gauss_weights=np.array([0.5]),
    centre=np.full(2, 1.0 / 3.0),
    noun="triangle",
    xdmf_topology="Triangle",
    meshio_cell="triangle",
    patterns=("diagonal", "crossed"),
)

ELEMENT_TYPES: dict[str, ElementType] = {t.name: t for t in (QUAD4, TRI3)}
"""Every element type by name; the order is that of the job schema's choices."""

ELEMENT_NAMES: tuple[str, ...] = tuple(ELEMENT_TYPES)
"""The names, in registry order (the job schema's ``mesh.element`` choices)."""
PATTERNS: tuple[str, ...] = tuple(
    dict.fromkeys(p for t in ELEMENT_TYPES.values() for p in t.patterns)
)
"""Every rectangle pattern of some element type (the job schema's ``mesh.pattern``)."""


def element_type(name: str) -> ElementType:
    """The registered element type ``name``; ValueError naming the admissible ones."""
    try:
        return ELEMENT_TYPES[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown element kind {name!r}; expected one of {sorted(ELEMENT_TYPES)}"
        ) from None


def fbar_types() -> list[str]:
    """Names of the element types F-bar applies to."""
    return [t.name for t in ELEMENT_TYPES.values() if t.fbar]


def by_meshio_cell(cell: str) -> ElementType | None:
    """The element type meshio calls ``cell`` (None if there is none)."""
    for t in ELEMENT_TYPES.values():
        if t.meshio_cell == cell:
            return t
    return None
