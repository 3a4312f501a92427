"""The relaxation methods' table: names, kernel codes, constants and the dispatch to their steps.

A method is one module of this package (see :mod:`.fire`, :mod:`.damped`) with its constants
(a frozen dataclass), ``time_step(params)``, ``control(params, r_min)`` (a named tuple for the
kernel) and the njit functions ``init(control)``, ``cap(state, control, dt_limit)`` and
``step(...)`` over :class:`~micro_worker.dem.relax.integrator.Integrator`. Adding one means
that module, its rows in the tables below and a branch in each dispatcher, and a field of its
constants on :class:`~micro_worker.dem.relax.params.RelaxParams`; the loop (:mod:`.loop`)
and the driver do not change.
"""

from __future__ import annotations

from typing import NamedTuple

from numba import njit

import micro_worker.dem.relax.damped as damped
import micro_worker.dem.relax.fire as fire

METHOD_FIRE = 0
METHOD_DAMPED = 1

METHODS = {"fire": METHOD_FIRE, "damped": METHOD_DAMPED}
"""Method names accepted by ``RelaxParams.method`` and their kernel codes."""

METHOD_MODULES = {"fire": fire, "damped": damped}
"""The module of each method."""

METHOD_PARAMS = {"fire": fire.FireParams, "damped": damped.DampedParams}
"""The constants of each method: ``RelaxParams`` has a field of that name and type."""


class MethodControls(NamedTuple):
    """Every method's kernel constants (one argument of the loop, whatever the method)."""

    fire: fire.FireControl
    damped: damped.DampedControl


def controls(params, r_min: float) -> MethodControls:
    """The kernel constants of every method for ``params`` (RelaxParams)."""
    return MethodControls(*(METHOD_MODULES[name].control(params, r_min) for name in METHODS))


def time_step(params) -> float:
    """The step of ``params.method`` (Δt_max of FIRE, the fixed Δt of damped dynamics)."""
    return METHOD_MODULES[params.method].time_step(params)


def other_methods(method: str) -> list[str]:
    """The methods a failed relaxation of ``method`` can be retried with, in table order."""
    return [name for name in METHODS if name != method]


@njit(cache=True, nogil=True, error_model="numpy")
def method_init(method, ctl):
    """The method's initial :class:`Integrator` (``ctl``: :class:`MethodControls`)."""
    if method == METHOD_FIRE:
        return fire.init(ctl.fire)
    return damped.init(ctl.damped)


@njit(cache=True, nogil=True, error_model="numpy")
def method_cap(method, s, ctl, dt_limit):
    """Let the method cap its steps at the stable step ``dt_limit``."""
    if method == METHOD_FIRE:
        return fire.cap(s, ctl.fire, dt_limit)
    return damped.cap(s, ctl.damped, dt_limit)


@njit(cache=True, nogil=True, error_model="numpy")
def method_step(
    method, s, ctl, it, power, ff, vv, force, gen, x, theta, radii, inv_r, x_build, motion,
    cons, mass,
):  # fmt: skip
    """One step of the method: a :class:`~micro_worker.dem.relax.integrator.StepOutcome`.

    it : steps taken (this one included); power, ff, vv : f·v, |f|², |v|² of the forces
    ``force``, ``gen`` (generalized couples m/r); disp2 : the largest squared displacement
    since the pair list was built; step2_max : the largest squared move of this step.
    """
    if method == METHOD_FIRE:
        return fire.step(
            s, ctl.fire, it, power, ff, vv, force, gen, x, theta, radii, inv_r, x_build,
            motion, cons, mass,
        )  # fmt: skip
    return damped.step(s, ctl.damped, force, gen, x, theta, inv_r, x_build, motion, cons, mass)
