"""Shared set-up of the benchmark scripts (not a benchmark itself)."""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "docs" / "figures"
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

KN = 1.0e5
KT = KN / 2
MU = 0.5
DGAMMA = 2e-4


def single_thread():
    """Pin numba (and BLAS) to one thread; call before numba is imported."""
    for var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"


def packing(n: int, seed: int = 0):
    """Jammed bidisperse packing (radii 0.5/0.7, p = 100, k_n = 1e5, seed 0)."""
    from micro_worker.dem.packing import generate_packing

    return generate_packing(n, 0.5, 0.7, pressure=100.0, seed=seed, kn=KN)


def params(**kw):
    """RelaxParams with the benchmark contact law (k_t = k_n/2, mu = 0.5)."""
    from micro_worker.dem.relax import LinearCoulomb, RelaxParams

    return RelaxParams(contact=LinearCoulomb(kn=KN, kt=KT, mu=MU), **kw)


def shear(gamma: float):
    """F of simple shear by γ."""
    import numpy as np

    return np.array([[1.0, gamma], [0.0, 1.0]])


def shear_F(k: int):
    """F of k shear increments of DGAMMA."""
    return shear(k * DGAMMA)


def machine():
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
    }


def _clean(value):
    """JSON-safe copy: numpy scalars to Python, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if hasattr(value, "item") and not hasattr(value, "__len__"):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def emit(result: dict) -> None:
    """Print the one JSON object of a benchmark (NaN/inf as null)."""
    json.dump(_clean(result), sys.stdout, indent=1, allow_nan=False)
    sys.stdout.write("\n")


def figure_path(name: str, quick: bool = False) -> Path:
    """docs/figures/NAME; quick (smoke) runs write to the temp dir instead, so
    they never replace a documented figure."""
    folder = Path(tempfile.gettempdir()) / "fe2dem-bench" if quick else FIGURES
    folder.mkdir(parents=True, exist_ok=True)
    return folder / name
