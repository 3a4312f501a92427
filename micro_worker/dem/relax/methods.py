"""The relaxation methods' table: names, kernel codes and the dispatch to their step functions.

A method is one module of this package with a ``control(params, r_min)`` named tuple and the
njit functions ``init(control)``, ``cap(state, control, dt_limit)`` and ``step(...)`` over
:class:`~micro_worker.dem.relax.integrator.Integrator` (see :mod:`.fire`, :mod:`.damped`).
Adding one means that module plus, here, its entry in ``METHODS`` and a branch in each of the
three dispatchers; the loop (:mod:`.loop`) and the driver do not change.
"""

from __future__ import annotations

from numba import njit

from micro_worker.dem.relax import damped, fire
from micro_worker.status import Status

METHOD_FIRE = 0
METHOD_DAMPED = 1

METHODS = {"fire": METHOD_FIRE, "damped": METHOD_DAMPED}
"""Method names accepted by ``RelaxParams.method`` and their kernel codes."""

_FIRE_STALLED = int(Status.FIRE_STALLED)


@njit(cache=True, nogil=True, error_model="numpy")
def method_init(method, fire_ctl, damped_ctl):
    """The method's initial :class:`Integrator`."""
    if method == METHOD_FIRE:
        return fire.init(fire_ctl)
    return damped.init(damped_ctl)


@njit(cache=True, nogil=True, error_model="numpy")
def method_cap(method, s, fire_ctl, damped_ctl, dt_limit):
    """Let the method cap its steps at the stable step ``dt_limit``."""
    if method == METHOD_FIRE:
        return fire.cap(s, fire_ctl, dt_limit)
    return damped.cap(s, damped_ctl, dt_limit)


@njit(cache=True, nogil=True, error_model="numpy")
def method_step(
    method, s, fire_ctl, damped_ctl, it, power, ff, vv, force, gen, x, theta, radii, inv_r,
    x_build, motion, cons, mass,
):  # fmt: skip
    """One step of the method: (new state, failure flag or 0, disp2, step2_max).

    it : steps taken (this one included); power, ff, vv : f·v, |f|², |v|² of the forces
    ``force``, ``gen`` (generalized couples m/r); disp2 : the largest squared displacement
    since the pair list was built; step2_max : the largest squared move of this step.
    """
    if method == METHOD_FIRE:
        s, stalled, disp2, step2_max = fire.step(
            s, fire_ctl, it, power, ff, vv, force, gen, x, theta, radii, inv_r, x_build,
            motion, cons, mass,
        )  # fmt: skip
        return s, _FIRE_STALLED if stalled else 0, disp2, step2_max
    s, disp2, step2_max = damped.step(
        s, damped_ctl, force, gen, x, theta, inv_r, x_build, motion, cons, mass
    )
    return s, 0, disp2, step2_max
