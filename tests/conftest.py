"""Fixtures only; the shared builders are in helpers.py."""

import pytest

from micro_worker.dem.packing import generate_packing
from micro_worker.dem.relax import LinearCoulomb, RelaxParams

from helpers import KN, KT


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
