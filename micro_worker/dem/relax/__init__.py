"""Relaxation of an RVE to static equilibrium under a deformation gradient.

``relax(state, F, params)`` (:mod:`.driver`) is the entry point; the settings are in
:mod:`.params`, the methods' table in :mod:`.methods`.
"""

from micro_worker.dem.constraints import BC_NAMES
from micro_worker.dem.contact.laws import LinearCoulomb
from micro_worker.dem.relax.driver import (
    RelaxResult,
    fd_tangent,
    loop_control,
    polar_angle,
    relax,
    wrap_positions,
)
from micro_worker.dem.relax.loop import (
    CELL_TOO_SMALL,
    CONTACT_NOT_CONVERGED,
    FIRE_STALLED,
    HISTORY_LOST,
    MAX_ITER,
    NOT_FINITE,
    OK,
    OVERLAP,
    PENALTY_UNSTABLE,
    UNSTABLE,
)
from micro_worker.dem.relax.methods import METHOD_DAMPED, METHOD_FIRE, METHODS
from micro_worker.dem.relax.params import BoundaryParams, DampedParams, FireParams, RelaxParams
from micro_worker.status import RETRYABLE, STATUS_NAMES, describe_status

__all__ = [
    "BC_NAMES",
    "CELL_TOO_SMALL",
    "CONTACT_NOT_CONVERGED",
    "FIRE_STALLED",
    "HISTORY_LOST",
    "MAX_ITER",
    "METHODS",
    "METHOD_DAMPED",
    "METHOD_FIRE",
    "NOT_FINITE",
    "OK",
    "OVERLAP",
    "PENALTY_UNSTABLE",
    "RETRYABLE",
    "STATUS_NAMES",
    "UNSTABLE",
    "BoundaryParams",
    "DampedParams",
    "FireParams",
    "LinearCoulomb",
    "RelaxParams",
    "RelaxResult",
    "describe_status",
    "fd_tangent",
    "loop_control",
    "fd_tangent",
    "loop_control",
    "polar_angle",
    "relax",
    "wrap_positions",
]
