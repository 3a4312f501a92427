import numpy as np
import pytest

from micro_worker.dem.packing import generate_packing
from micro_worker.dem.relax import LinearCoulomb, RelaxParams
from micro_worker.dem.state import disk_state

KN = 1.0e5
KT = 5.0e4


@pytest.fixture(scope="session")
def packing64():
    """Jammed frictionless-compressed bidisperse packing of 64 disks (p = 100)."""
    state, report = generate_packing(64, 0.5, 0.7, pressure=100.0, seed=3, kn=KN)
    return state


@pytest.fixture(scope="session")
def packing256():
    state, report = generate_packing(256, 0.5, 0.7, pressure=100.0, seed=1, kn=KN)
    return state


@pytest.fixture
def frictional():
    return RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=0.5))


def shear(gamma):
    return np.array([[1.0, gamma], [0.0, 1.0]])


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
