"""Contact laws: one record per law (code, parameters, names, defaults, bounds).

The kernels (:mod:`micro_worker.dem.contact.kernel`) select a law by its integer ``code`` and
read its parameters from a float array, as LAMMPS GRANULAR's sub-models do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from micro_worker.dem.checks import check_range

LAW_LINEAR_COULOMB = 0
"""Linear normal spring, incremental tangential spring, Coulomb cap: params [k_n, k_t, μ]."""

LAW_NAMES = {LAW_LINEAR_COULOMB: "linear_coulomb"}
LAW_PARAM_NAMES = {LAW_LINEAR_COULOMB: ("kn", "kt", "mu")}


def law_array(law: int, params: dict) -> np.ndarray:
    """Pack a law's named parameters into the float array the kernels read."""
    names = LAW_PARAM_NAMES[law]
    return np.array([float(params[name]) for name in names], dtype=np.float64)


@dataclass(frozen=True)
class LinearCoulomb:
    """Linear spring contact with Coulomb friction (per unit thickness).

    kn : normal stiffness k_n > 0;  kt : tangential stiffness k_t >= 0;
    mu : friction coefficient μ >= 0.
    """

    kn: float = 1.0e5
    kt: float = 5.0e4
    mu: float = 0.5
    code: int = field(default=LAW_LINEAR_COULOMB, init=False)

    def __post_init__(self):
        check_range("kn", self.kn, 0.0, math.inf, low_open=True)
        check_range("kt", self.kt, 0.0, math.inf)
        check_range("mu", self.mu, 0.0, math.inf)

    def array(self) -> np.ndarray:
        return np.array([self.kn, self.kt, self.mu], dtype=np.float64)

    def contact_time(self) -> float:
        """t_c = π √(m_eff / k_eff) of a binary contact between unit masses."""
        return math.pi * math.sqrt(0.5 / max(self.kn, 2.0 * self.kt))
