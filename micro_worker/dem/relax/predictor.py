"""The linearized predictor of a relaxation: start from the committed state's tangent response.

The committed (relaxed) state c of a Gauss point has the condensed linearization
(:func:`micro_worker.dem.tangent.condense`): per unit increment of F_kL the increment
``dq_dF`` of the fluctuations w and scaled rotations ψ = r θ of every particle.  For
ΔF = F_new − F_c the predicted configuration is

    periodic cell:  x = F_new F_c⁻¹ x_c + Δw,     frame:  x = x_c + Δw,
    θ = θ_c + Δψ / r,                              (Δw, Δψ) = dq_dF · ΔF

(the condensation's kinematics, :mod:`micro_worker.dem.linearize`: w about the affine map in
the cell, absolute centres on a frame; its rotations are total, so the affine rotation of
``RelaxParams.affine_rotation`` is not added on top).  The residual of the relaxation at this
configuration is that of the committed state plus the nonlinear part of the increment, which
the relaxation (:func:`micro_worker.dem.relax.relax` with ``predictor=``) then corrects.

A prediction is accepted without a relaxation iteration only when, at one force evaluation
from the committed history, the relaxation's own convergence test holds (unbalanced-force
ratio < ``tol`` or mean |net force| < ``force_tol``), no contact opened or closed, and no
contact that was below its Coulomb cap reached it (slip onset: the sticking linearization
does not hold past it).  The accepted state's contact history is the kernel's update for
that configuration (the same pass that tested the residual).

Reference: the predictor–corrector of nonlinear FE (Wriggers, Nonlinear Finite Element
Methods, 2008, §5.1: the tangent predictor of a load step); its use in FE² to skip converged
RVEs: Miehe, CMAME 192 (2003) 559–591 (the condensed tangent as the linearized response).
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict

import numpy as np

from micro_worker.dem.constraints import BC_CODES, BC_PERIODIC
from micro_worker.dem.contact.kernel import contact_forces_shaped
from micro_worker.dem.linearize import normal_forces
from micro_worker.dem.neighbors import minimum_images
from micro_worker.dem.state import RVEState
from micro_worker.dem.tangent import Condensation, condense

SLIP_TOL = 1e-6
"""Relative tolerance of the Coulomb cap in the slip-onset test (that of :func:`condense`)."""


def predicted_start(
    state: RVEState, F_new: np.ndarray, cond: Condensation, periodic: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Centres and rotations x, θ of the predictor (module docstring) for ``F_new``."""
    F_new = np.asarray(F_new, dtype=np.float64)
    dF = (F_new - np.asarray(state.F)).ravel()  # component 2k + L = COMPONENTS order
    dq = cond.dq_dF @ dF  # (n, 3)
    x0 = np.asarray(state.positions)
    if periodic:
        x = x0 @ (F_new @ np.linalg.inv(state.F)).T + dq[:, :2]
    else:
        x = x0 + dq[:, :2]
    theta = np.asarray(state.rotations) + dq[:, 2] / np.asarray(state.radii)
    return np.ascontiguousarray(x), np.ascontiguousarray(theta)


def contacts_changed(committed: RVEState, trial: RVEState) -> bool:
    """Whether the touching pairs of ``trial`` differ from those of ``committed``."""
    a, b = committed.contact_pairs, trial.contact_pairs
    if a.shape != b.shape:
        return True
    n = committed.n_particles
    return not np.array_equal(np.sort(a[:, 0] * n + a[:, 1]), np.sort(b[:, 0] * n + b[:, 1]))


def _at_cap(state, x, theta, shift, law):
    """Per committed contact: the kernel's trial |f_t| from the committed history at (x, θ)
    is at the Coulomb cap μ f_n (within :data:`SLIP_TOL`)."""
    m = len(state.contact_pairs)
    n = state.n_particles
    pi = np.ascontiguousarray(state.contact_pairs[:, 0])
    pj = np.ascontiguousarray(state.contact_pairs[:, 1])
    theta_prev = np.asarray(state.rotations)
    radii, semi_minor = np.asarray(state.radii), np.asarray(state.semi_minor)
    normal = np.array(state.contact_normal, dtype=np.float64)
    offset = np.array(state.contact_offset, dtype=np.float64)
    touching = np.ones(m, np.bool_)
    trial_ft = np.array(state.contact_spring, dtype=np.float64)
    contact_forces_shaped(
        x, theta, theta_prev, radii, semi_minor, pi, pj, shift, trial_ft, normal.copy(),
        offset.copy(), touching.copy(), law.code, law.sticking().array(), np.zeros((n, 2)),
        np.zeros(n), np.zeros((2, 2)), np.ones(m),
    )  # fmt: skip
    fn = normal_forces(
        x, theta, theta_prev, radii, semi_minor, pi, pj, shift, normal, offset, touching,
        law.code, law.normal_force_probe().array(),
    )  # fmt: skip
    return (fn > 0.0) & (np.abs(trial_ft) >= law.slip_limit(fn) * (1.0 - SLIP_TOL))


def slip_onsets(state: RVEState, x: np.ndarray, theta: np.ndarray, F_new, params) -> int:
    """Contacts of ``state`` below the Coulomb cap there and at it at (x, θ) under ``F_new``.

    Both tests use the kernel (:func:`contact_forces_shaped`) from the committed history:
    the sticking variant of the law for the trial tangential force, its normal-force probe
    for the cap μ f_n.  Images through the new cell F_new H in the periodic cell.
    """
    law = params.contact
    if not math.isfinite(law.slip_limit(1.0)) or len(state.contact_pairs) == 0:
        return 0
    pi, pj = state.contact_pairs[:, 0], state.contact_pairs[:, 1]
    if BC_CODES[params.boundary.bc] == BC_PERIODIC:
        images = minimum_images(state.positions, state.cell, pi, pj)
        shift0 = np.ascontiguousarray(images @ state.cell.T)
        shift = np.ascontiguousarray(images @ (np.asarray(F_new) @ state.H).T)
    else:
        shift0 = shift = np.zeros((len(pi), 2))
    x0 = np.ascontiguousarray(state.positions)
    before = _at_cap(state, x0, np.asarray(state.rotations), shift0, law)
    after = _at_cap(state, x, theta, shift, law)
    return int(np.sum(after & ~before))


# ------------------------------------------------------------------ condensation cache
def _digest(h, obj) -> None:
    if isinstance(obj, np.ndarray):
        h.update(str((obj.dtype.str, obj.shape)).encode())
        h.update(np.ascontiguousarray(obj).tobytes())
    elif obj is None or isinstance(obj, (bool, int, float, str)):
        h.update(repr(obj).encode())
    elif hasattr(obj, "__dataclass_fields__"):
        h.update(type(obj).__name__.encode())
        for name in obj.__dataclass_fields__:
            _digest(h, getattr(obj, name))
    else:
        raise TypeError(f"condensation key: cannot digest a {type(obj).__name__}")


def condensation_key(state: RVEState, params, frame=None) -> bytes:
    """A digest of everything :func:`condense` reads: the state's arrays, the contact law,
    the boundary constraint and the frame (so equal keys mean equal condensations)."""
    h = hashlib.blake2b(digest_size=20)
    _digest(h, state)
    _digest(h, params.contact.array())
    _digest(h, params.boundary)
    h.update(repr(params.skin).encode())
    _digest(h, frame)
    return h.digest()


class CondensationCache:
    """Condensations of relaxed states by content (:func:`condensation_key`), least recently
    used first out beyond ``max_bytes`` (of their ``dq_dF``: 25 kB at 256 disks).

    :func:`condense` is a deterministic function of what the key digests, so a hit returns
    bit for bit what a recomputation would: results never depend on hits.  The trial state
    whose condensed tangent a batch computed is the committed state of the next step once
    that step is accepted, so its predictor then costs nothing; within a step every
    iteration starts from the same committed state.
    """

    def __init__(self, max_bytes: int = 256 << 20):
        self.max_bytes = int(max_bytes)
        self.bytes = 0
        self._items: OrderedDict[bytes, Condensation] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def clear(self) -> None:
        self._items.clear()
        self.bytes = 0

    def get(self, state: RVEState, params, frame=None) -> Condensation:
        """The condensation of ``state`` (computed on a miss)."""
        key = condensation_key(state, params, frame)
        found = self._items.get(key)
        if found is not None:
            self.hits += 1
            self._items.move_to_end(key)
            return found
        self.misses += 1
        cond = condense(state, params, frame)
        self._items[key] = cond
        self.bytes += cond.dq_dF.nbytes
        while self.bytes > self.max_bytes and len(self._items) > 1:
            self.bytes -= self._items.popitem(last=False)[1].dq_dF.nbytes
        return cond


CONDENSATIONS = CondensationCache()
"""The process's cache (the in-process material, each pool process and each worker)."""
