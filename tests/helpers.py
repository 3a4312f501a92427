"""Shared builders of the tests (imported as ``from helpers import ...``; tests/ is on
pytest's ``pythonpath``). Fixtures live in conftest.py; no test imports another test file."""

import meshio
import numpy as np

from micro_worker.dem.state import disk_state

KN = 1.0e5
KT = 5.0e4


def shear(gamma):
    return np.array([[1.0, gamma], [0.0, 1.0]])


def max_rel_diff(A, B):
    """max |A − B| / max |B|."""
    return float(np.max(np.abs(A - B)) / np.max(np.abs(B)))


def stored_case(name):
    """A committed RVE state and a deformation gradient kept in tests/micro/data/NAME (its
    ``description`` attribute says where they are from)."""
    from pathlib import Path

    import h5py

    from micro_worker.dem.state import load_state

    with h5py.File(Path(__file__).parent / "micro" / "data" / name, "r") as fh:
        return load_state(fh["state"]), np.array(fh.attrs["F"])


def triangular_lattice(nx, ny, radius, spacing, offset=(0.1, 0.1)):
    """Triangular lattice of equal disks; ny must be even for periodicity."""
    assert ny % 2 == 0
    pos = [
        ((i + 0.5 * (j % 2)) * spacing, j * spacing * np.sqrt(3) / 2)
        for j in range(ny)
        for i in range(nx)
    ]
    H = np.diag([nx * spacing, ny * spacing * np.sqrt(3) / 2])
    return disk_state(np.array(pos) + np.array(offset), np.full(nx * ny, radius), H)


LATTICE_R = 1.0
LATTICE_SPACING = 2 * LATTICE_R - 1e-3
LATTICE_P0 = np.sqrt(3) * KN * (2 * LATTICE_R - LATTICE_SPACING) / LATTICE_SPACING
LATTICE_G = np.sqrt(3) / 4 * (KN + KT) - 0.75 * LATTICE_P0
"""The frame tests' triangular lattice: disks of radius 1 at the spacing 2 − 1e-3, its pressure
p₀ = √3 k_n δ / a and its exact shear modulus G = √3/4 (k_n + k_t) − 3/4 p₀ (periodic)."""


def sticking_params():
    """Linear springs that never slide (μ = 1e9), relaxed to 1e-8: the lattice's settings."""
    from micro_worker.dem.relax import LinearCoulomb, RelaxParams

    return RelaxParams(
        contact=LinearCoulomb(kn=KN, kt=KT, mu=1e9), tol=1e-8, stress_tol=1e-8, max_iter=300_000
    )


def framed_lattice(params):
    """The 8 × 8 lattice relaxed at F = I under ``params`` and its frame: (state, framed, frame)."""
    from micro_worker.dem.frame import build_frame
    from micro_worker.dem.relax import relax

    lattice = triangular_lattice(8, 8, LATTICE_R, LATTICE_SPACING, offset=(0.3, 0.2))
    state = relax(lattice, np.eye(2), params).state
    framed, frame = build_frame(state)
    return state, framed, frame


def penalty_by_differences(cons, x0, theta0, radii, volume):
    """K_pen = −∂r/∂q of the support forces of the constraint ``cons`` at (x0, θ0), F = I, by
    central differences (the forces are linear in q: exact but for round-off), the S preload
    left out; q = (x, y, ψ = r θ) per particle."""
    from micro_worker.dem.constraints import support_forces

    n = x0.shape[0]
    quiet = cons._replace(preload_force=np.zeros((n, 2)), preload_couple=np.zeros(n))

    def support(q):
        q = q.reshape(n, 3)
        force = np.zeros((n, 2))
        torque = np.zeros(n)
        support_forces(
            quiet, x0 + q[:, :2], theta0 + q[:, 2] / radii, np.eye(2), volume, force, torque,
            np.zeros((n, 2)),
        )  # fmt: skip
        return np.column_stack([force, torque / radii]).ravel()

    step = 1e-2
    K = np.empty((3 * n, 3 * n))
    e = np.zeros(3 * n)
    for b in range(3 * n):
        e[b] = step
        plus = support(e)
        e[b] = -step
        minus = support(e)
        e[b] = 0.0
        K[:, b] = -(plus - minus) / (2 * step)
    return K


def assert_mass_is(M, cons, mass, radii, seed, norm_rel):
    """The kernels' ``apply_inverse_mass`` and ``mass_norm2`` of ``mass`` are those of the dense
    M: M (M⁻¹ f) = f to 1e-8 of |f|, and vᵀ M v to ``norm_rel``, for random f and v."""
    import pytest

    from micro_worker.dem.constraints import apply_inverse_mass, mass_norm2

    n = radii.shape[0]
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(n, 3))
    acc = np.zeros((n, 2))
    acc_r = np.zeros(n)
    apply_inverse_mass(cons, mass, np.ascontiguousarray(f[:, :2]), f[:, 2].copy(), acc, acc_r)
    got = np.column_stack([acc, acc_r]).ravel()
    np.testing.assert_allclose(M @ got, f.ravel(), atol=1e-8 * np.abs(f).max())
    v = rng.normal(size=(n, 3))
    vmv = mass_norm2(cons, mass, np.ascontiguousarray(v[:, :2]), v[:, 2].copy(), radii)
    assert vmv == pytest.approx(v.ravel() @ M @ v.ravel(), rel=norm_rel)


def write_csv(path, header, rows, cell):
    """A packing file as another program writes it: the cell comment line ``cell``, the
    ``header`` and one line of ``rows`` per particle (plain text, not fe2dem's writer)."""
    lines = [cell, header] + [",".join(repr(float(v)) for v in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def lattice_csv(path, nx, ny, radius, spacing, offset=(0.1, 0.1)):
    """The CSV of the perfect triangular lattice of :func:`triangular_lattice` (no contacts
    recorded: as a file from another program); returns the path."""
    pos = np.array(
        [
            ((i + 0.5 * (j % 2)) * spacing, j * spacing * np.sqrt(3) / 2)
            for j in range(ny)
            for i in range(nx)
        ]
    ) + np.array(offset)
    cell = f"# cell {float(nx * spacing)!r} {float(ny * spacing * np.sqrt(3) / 2)!r}"
    rows = [(x, y, radius) for x, y in pos]
    return write_csv(path, "x,y,radius", rows, cell)


def job_toml(steps=3, name="fe2", method="newton", material=""):
    """2×1 elements, 8 Gauss points of 64-disk RVEs; element 1 weaker: the points differ.
    ``material``: further lines of the [material] table."""
    return f"""
name = "{name}"
[mesh]
width = 2.0
height = 1.0
nx = 2
ny = 1
[[bc.displacement]]
set = "bottom"
component = "y"
[[bc.displacement]]
set = "bottom_left"
component = "x"
[[bc.displacement]]
set = "top"
component = "y"
value = -0.004
[[bc.pressure]]
set = "left"
value = 100.0
[[bc.pressure]]
set = "right"
value = 100.0
[material]
type = "rve"
particles = 64
pressure = 100.0
mu = 0.5
seed = 0
imperfections = [{{ elements = [1], mu = 0.3 }}]
{material}
[solver]
method = "{method}"
steps = {steps}
rtol = 1e-3
utol = 1e-3
[output]
figures = false
"""


def two_quads_meshio():
    """Two unit quads side by side; the second is clockwise, the top line runs left to right
    (body on its right) — both must be fixed by read_gmsh."""
    points = np.array(
        [[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0], [5, 5, 0]], float
    )  # node 6: a stray geometry point
    cells = [
        ("quad", np.array([[0, 1, 4, 3], [1, 4, 5, 2]])),
        ("line", np.array([[0, 1], [1, 2], [3, 4], [4, 5], [2, 5]])),
        ("vertex", np.array([[3]])),
    ]
    cell_data = {
        "gmsh:physical": [np.array([10, 10]), np.array([1, 1, 2, 2, 3]), np.array([4])],
        "gmsh:geometrical": [np.array([1, 1]), np.array([1, 1, 2, 2, 3]), np.array([1])],
    }
    field_data = {
        "body": np.array([10, 2]),
        "bottom": np.array([1, 1]),
        "top": np.array([2, 1]),
        "right": np.array([3, 1]),
        "anchor": np.array([4, 0]),
    }
    return meshio.Mesh(points, cells, cell_data=cell_data, field_data=field_data)


# ------------------------------------------------------------------ ports
# the ones LocalDeployment binds its router with (imported lazily: services.cluster imports
# zenoh, which a test of the FE core alone need not have)
def port_in_use(exc) -> bool:
    """:func:`services.cluster.port_in_use`."""
    from services.cluster import port_in_use

    return port_in_use(exc)


def with_free_port(start, attempts=5):
    """:func:`services.cluster.with_free_port`: ``(port, start(port))`` on a free port."""
    from services.cluster import with_free_port

    return with_free_port(start, attempts)


def bound_socket():
    """A listening loopback TCP socket on a port of the kernel's choosing (no race: it is
    handed to the server as it is)."""
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    sock.listen(128)
    return sock


def open_router():
    """A zenoh router in this process on a free loopback port: (endpoint, session)."""
    from services.cluster import open_local_router

    return open_local_router()


def set_setup_mu(path, mu):
    """Rewrite the friction of every parameter set in an RVE store's set-up file, in place
    by h5py (an alteration the store's checksum must catch)."""
    import json

    import h5py

    with h5py.File(path, "r+") as fh:
        groups = [json.loads(g) for g in json.loads(fh.attrs["params"])]
        for g in groups:
            g["contact"]["mu"] = mu
        fh.attrs["params"] = json.dumps([json.dumps(g) for g in groups])


class ThreadedApi:
    """uvicorn serving ``fe2dem api``'s application with the service's own configuration
    (``services.api.serve.uvicorn_config``) in a thread of this process, on ``sock`` (a
    bound socket: no window for another process to take the port)."""

    def __init__(self, app, settings, sock):
        import threading

        import uvicorn

        from services.api.serve import uvicorn_config

        config = uvicorn_config(app, settings)
        config.log_level = "warning"
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(
            target=self.server.run, kwargs={"sockets": [sock]}, daemon=True
        )

    def start(self, timeout=30.0):
        import time

        self.thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            assert self.thread.is_alive() and time.monotonic() < deadline, "no start"
            time.sleep(0.01)

    def stop(self, timeout=30.0):
        self.server.should_exit = True
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "uvicorn did not stop"
