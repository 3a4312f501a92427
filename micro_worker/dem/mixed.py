"""Mixed stress/strain control of the RVE: per component, F or the Cauchy stress σ.

The cell is deformed by an upper-triangular F = [[F11, F12], [0, F22]]: F21 = 0 fixes the
rotation (every F is such a triangle times a rotation, its QR decomposition, and the response is
objective), so the three independent components of F are paired with the three independent
components of the symmetric σ: F11 ↔ σ11, F12 ↔ σ12, F22 ↔ σ22.  A :class:`MixedControl` says
per pair which one is prescribed and its value at every increment.

One increment from the committed state c solves, for the stress-controlled components u_s of F
(the F-controlled ones u_f set to their targets),

    R(u_s) = σ_s(relax(c, F(u_s, u_f))) − σ̂_s = 0,

by an outer quasi-Newton iteration on u_s, the cell being the extra unknowns of the
equilibrium (the "cell filter" of atomistic codes).  Every evaluation relaxes the *committed*
state, so :func:`~micro_worker.dem.relax.relax` stays a pure function and the iteration maps u_s
to σ without memory of its iterates.  The Jacobian starts as D = ∂σ/∂F of the condensed tangent
A = ∂P/∂F (:func:`~micro_worker.dem.tangent.condense`) of the committed state, converted by
:func:`cauchy_tangent`, and is corrected by Broyden's update after every outer iteration
(``MixedParams.jacobian = "broyden"``; "newton" condenses at every iterate instead).  Under
``RelaxParams.spring_update = "increment"`` the condensed tangent is the exact derivative of the
relaxation map; under ``"path"`` an approximation (too stiff in shear), so the step is
safeguarded: a step is at most ``max_step`` in any component (a trust region); a Newton step
within it that does not reduce the scaled residual, or whose relaxation fails, is halved
(``max_backtracks``); a step at the bound is taken as it is (far from the target the strain has
to move); and the start is the linear prediction from the committed state's tangent.

Boundary frames: with a frame (:func:`~micro_worker.dem.frame.build_frame`,
``params.boundary.bc`` D, P or S) the unknowns are the same stress-controlled components u_s of
F, and F(u_s, u_f) is the deformation the frame's constraint prescribes (D: x_q = F X_q on the
frame copies, P: the jumps [[x]] = F [[X]] between a frame particle's copies, S:
Σ_q x_q ⊗ A_q = |V| F), every relaxation and condensation of the iteration taking the frame.
The controlled stress is the frame's: σ = sym Σ_q f_q ⊗ x_q / |v| of the penalty support
forces (equal to the weighted Love–Weber sum at equilibrium), and A its condensed tangent with
the penalties' stiffness.  The periodic cell is the same code with no frame (its results
unchanged).  On a frame a packing pulled apart does not relax to a stress-free state (its ties
and penalties keep forces where the contacts are gone): a relaxation that diverges with the
contacts opening counts as a collapse (``MixedParams.apart``).  The coordination number and
2 N_c / N are reported over the packing's particles, each contact once however many pairs of
copies realize it (:meth:`~micro_worker.dem.frame.Frame.particle_contacts`): a frame copy
realizes only part of its particle's contacts, and Z over the copies would count it as a
rattler.

Convergence: |σ_i − σ̂_i| ≤ ``rtol`` · max(|σ̂_i|, s_ref) for every stress-controlled i, with
s_ref the stress scale of the increment (the largest stress-controlled |σ̂|, or the largest
committed |σ| component when every target is zero), so that a zero target (σ12 = 0 under
pressure) is met to rtol of the pressure.

Re-anchoring: near a rearrangement the map u_s ↦ σ_s from the committed state jumps (an
avalanche of slips and contact changes sets in beyond some u_s), and no u_s in between meets
the target; the iteration stalls at the jump.  An attempt that fails so commits one of its
converged iterates as an anchor (the F-controlled components already at their targets) and
restarts the outer iteration from it with its own condensed tangent: where the iterates
rearranged (moved non-affinely by more than :data:`REARRANGED` mean radii), the best of those
past the jump, since from there on the response is smooth again; else the best iterate.  So
a stress-controlled sample falls through its avalanche as a servo-controlled one does: the
stress drops, and the cell is re-compressed to the target from the rearranged state.
Seen on 400 disks in drained biaxial compression (bench/bench_mixed_jump.py; docs/micro-model.md
"Re-anchoring at a jump").  The increment's recorded state meets ``rtol``; only the anchors,
at most ``max_anchors`` per increment, are off the target, by at most ``anchor_tol``
(``MixedResult.anchors``, ``anchor_error``).  After an anchor the rest of the increment is
rebased on it: its cut-backs interpolate from the anchor, so the F-controlled components
only move forwards.

Failure and collapse: an increment whose outer iteration fails (after its re-anchorings) is
halved (the targets interpolated from the committed values) down to 2^-``max_cutbacks`` of
it.  At the floor the
run stops with ``status = "collapse"`` when an attempt of the increment found the target out
of reach of the sample — the stress-controlled strain ran away (more than ``max_strain``
from the committed values within the increment, or an inadmissible F), the stress-controlled
block of D is singular (the cell carries no stress increment in those directions: a
cohesionless packing pulled apart), a relaxation diverged with the contacts opening (on a
frame: the packing came apart), or the iteration stopped (``max_outer``, no decrease) where
that block is not positive definite (a limit point: the target lies beyond the peak) — and
``"failed"`` otherwise (relaxations failed, or the iteration did not converge on a stable
branch).
The number of relaxations is bounded: at most max_outer · (1 + max_backtracks) per attempt and
max_cutbacks + 1 failed attempts.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from micro_worker.dem.loading import (
    STRESS_COLUMNS,
    PathFormatError,
    PathTable,
    path_from_table,
    read_path_table,
)
from micro_worker.dem.packing import contact_numbers
from micro_worker.dem.relax import RelaxParams, describe_status, relax
from micro_worker.dem.state import RVEState, rattler_threshold
from micro_worker.dem.tangent import condense
from micro_worker.limits import overstretched
from micro_worker.status import Status

COMPONENTS = ("11", "12", "22")
"""The controlled pairs, in the order of :attr:`MixedControl.targets`' columns."""

INDEX = ((0, 0), (0, 1), (1, 1))
"""(i, j) of each pair of :data:`COMPONENTS` in F and σ."""

MODES = ("F", "sigma")
"""Per pair: the component of F, or of the stress (tension positive), is prescribed."""

MEASURES = ("cauchy", "piola")
"""MixedControl.measure: the prescribed stress is the Cauchy stress σ or the first
Piola–Kirchhoff stress P = J σ F⁻ᵀ (its components P11, P12, P22)."""


@dataclass(frozen=True, eq=False)
class MixedControl:
    """A mixed load path: ``modes[c]`` ("F" or "sigma") for each pair c of
    :data:`COMPONENTS` (11, 12, 22) and ``targets[k, c]`` its value at increment k + 1
    (F_c, or σ_c); F21 = 0 throughout.  Increment 0 is the initial state (not prescribed).
    ``measure``: "cauchy" (σ, the default) or "piola" (P11, P12, P22 of P = J σ F⁻ᵀ)."""

    modes: tuple
    targets: np.ndarray
    measure: str = "cauchy"

    def __post_init__(self):
        modes = tuple(self.modes)
        if len(modes) != 3 or any(m not in MODES for m in modes):
            raise ValueError(f"modes: expected 3 of {list(MODES)} (11, 12, 22), got {modes!r}")
        targets = np.array(self.targets, dtype=np.float64)
        if targets.ndim != 2 or targets.shape[1] != 3 or targets.shape[0] < 1:
            raise ValueError(f"targets: expected shape (steps >= 1, 3), got {targets.shape}")
        if not np.all(np.isfinite(targets)):
            raise ValueError("targets: must be finite")
        for c, m in enumerate(modes):
            if m == "F" and c != 1 and np.any(targets[:, c] <= 0):
                raise ValueError(f"targets: F{COMPONENTS[c]} must be > 0")
        if self.measure not in MEASURES:
            raise ValueError(f"measure: {self.measure!r} is not one of {list(MEASURES)}")
        targets.setflags(write=False)
        object.__setattr__(self, "modes", modes)
        object.__setattr__(self, "targets", targets)

    @property
    def steps(self) -> int:
        return int(self.targets.shape[0])

    @property
    def stress_controlled(self) -> np.ndarray:
        return np.array([m == "sigma" for m in self.modes])


def isotropic_compression(
    pressure: float, steps: int, p0: float, measure: str = "cauchy"
) -> MixedControl:
    """σ11 = σ22 = −p_k, σ12 = 0, with p_k from ``p0`` (the initial pressure) to ``pressure``
    linearly over ``steps`` increments (P instead of σ under ``measure = "piola"``)."""
    p = np.linspace(p0, pressure, steps + 1)[1:]
    return MixedControl(("sigma",) * 3, np.stack([-p, np.zeros(steps), -p], axis=1), measure)


def pressure_shear(
    pressure: float, gamma: float, steps: int, measure: str = "cauchy"
) -> MixedControl:
    """Constant-pressure simple shear: F12 = γ_k = k γ / steps, σ11 = σ22 = −``pressure``
    (P11 = P22 under ``measure = "piola"``)."""
    g = np.linspace(0.0, gamma, steps + 1)[1:]
    p = np.full(steps, -float(pressure))
    return MixedControl(("sigma", "F", "sigma"), np.stack([p, g, p], axis=1), measure)


def biaxial_compression(
    pressure: float, strain: float, steps: int, measure: str = "cauchy"
) -> MixedControl:
    """Drained biaxial compression: F22 = 1 − k ε / steps, σ11 = −``pressure`` (the confining
    stress; P11 under ``measure = "piola"``), F12 = 0."""
    e = np.linspace(0.0, strain, steps + 1)[1:]
    p = np.full(steps, -float(pressure))
    return MixedControl(
        ("sigma", "F", "F"), np.stack([p, np.zeros(steps), 1.0 - e], axis=1), measure
    )


def load_mixed_path(path) -> MixedControl:
    """Read a mixed load path: a header line naming one column per pair 11, 12, 22 — F, or
    the stress: ``sigma`` (Cauchy) or ``P`` (first Piola–Kirchhoff, then ``measure =
    "piola"``), one measure per file — then one row of values per increment, e.g.::

        # F11 F12 sigma22
        1.0  0.001  -100
        1.0  0.002  -100

    (:func:`~micro_worker.dem.loading.read_path_table` for the syntax and the header rule).
    Row k is increment k; the initial state (increment 0) is the packing's and has no row.
    Refused with a :class:`~micro_worker.dem.loading.PathFormatError` naming the file, the
    line and the column: no header, an F21 column (F21 = 0 under mixed control), σ and P
    columns in one file, a pair without or with two columns, F11 or F22 ≤ 0, and everything
    ``read_path_table`` refuses."""
    return control_from_table(read_path_table(path))


def load_path(path):
    """A path file of either kind: the deformation gradients (an array, as
    :func:`~micro_worker.dem.loading.load_path_file`) when its columns are all F's, else the
    :class:`MixedControl` of :func:`load_mixed_path`."""
    table = read_path_table(path)
    if any(n in STRESS_COLUMNS for n in table.columns):
        return control_from_table(table)
    return path_from_table(table)


def control_from_table(table: PathTable) -> MixedControl:
    """The :class:`MixedControl` of a path file's table (:func:`load_mixed_path`)."""
    names = table.names
    if names is None:
        raise PathFormatError(
            f"{table.source}: no header line naming the columns (e.g. '# F11 F12 sigma22'); "
            "a file without one is a path of F11 F12 F21 F22"
        )
    where = table.where(table.header_line)
    if "F21" in names:
        raise PathFormatError(
            f"{table.where(table.header_line, names.index('F21'))}: under mixed control "
            "F21 = 0 (it fixes the rotation): leave the column out"
        )
    kinds = sorted({n[:-2] for n in names if n in STRESS_COLUMNS})
    if len(kinds) > 1:
        raise PathFormatError(
            f"{where}: sigma and P columns in one file; name the stress of every "
            "stress-controlled pair in one measure (sigma: Cauchy, P: first Piola-Kirchhoff)"
        )
    order = []
    for pair in COMPONENTS:
        col = [c for c, n in enumerate(names) if n[-2:] == pair]
        if not col:
            raise PathFormatError(
                f"{where}: no column for the pair {pair} (F{pair}, sigma{pair} or P{pair}); "
                "a mixed path names one per pair 11, 12, 22"
            )
        order.append(col[0])
    modes = tuple("F" if names[c].startswith("F") else "sigma" for c in order)
    targets = np.array([[values[c] for c in order] for _, values in table.rows])
    for j, c in enumerate(order):
        if modes[j] == "F" and COMPONENTS[j] != "12":
            bad = np.flatnonzero(targets[:, j] <= 0)
            if bad.size:
                k = table.rows[int(bad[0])][0]
                raise PathFormatError(f"{table.where(k, c)}: {names[c]} must be > 0")
    return MixedControl(modes, targets, "piola" if kinds == ["P"] else "cauchy")


_DIVERGED = int(Status.UNSTABLE | Status.NOT_FINITE)
"""Relaxation failures that, with contacts lost, mean the packing came apart."""

JACOBIANS = ("broyden", "newton")
"""MixedParams.jacobian: the outer iteration's Jacobian."""


@dataclass(frozen=True)
class MixedParams:
    """Settings of the outer iteration (module docstring).

    rtol : relative stress tolerance of the stress-controlled components.
    max_outer : outer (Newton) iterations per attempt.
    max_backtracks : halvings of a step whose relaxation fails or whose residual grows.
    max_step : largest change of a stress-controlled component of F per outer iteration.
    max_strain : largest change of a stress-controlled component of F within one increment;
        beyond it the strain has run away (collapse).
    max_cutbacks : halvings of a failing increment.
    max_anchors : re-anchorings per increment (module docstring; 0: none).
    anchor_tol : largest stress error (as ``rtol``) of an iterate that is committed as an
        anchor (the stress drop of an avalanche a sample is let fall through).
    singular : a stress-controlled block of D whose smallest singular value is below this
        fraction of the initial state's is singular (collapse).
    apart : a relaxation that diverges (unstable or not finite) with fewer than this fraction
        of the committed state's contacts left means the packing came apart (collapse): on a
        boundary frame a packing pulled apart does not relax to the stress-free state the
        periodic cell reaches (the ties and penalties keep forces where the contacts are gone,
        and the unbalanced-force ratio, normalized by the vanishing mean contact force,
        diverges).
    jacobian : "broyden" (default): the condensed tangent of the committed state, corrected by
        Broyden's update after every outer iteration (the per-iteration springs' tangent is
        too stiff in shear, docs/micro-model.md "Spring update"); "newton": the condensed
        tangent at every iterate (exact per increment, one condensation per iteration).
    """

    rtol: float = 1e-3
    max_outer: int = 20
    max_backtracks: int = 4
    max_step: float = 0.02
    max_strain: float = 0.1
    max_cutbacks: int = 3
    max_anchors: int = 4
    anchor_tol: float = 0.75
    singular: float = 1e-6
    jacobian: str = "broyden"
    apart: float = 0.9

    def __post_init__(self):
        if self.jacobian not in JACOBIANS:
            raise ValueError(f"jacobian: {self.jacobian!r} is not one of {list(JACOBIANS)}")
        if not 0.0 <= self.apart <= 1.0:
            raise ValueError(f"apart = {self.apart}: must be in [0, 1]")
        for name in ("rtol", "max_step", "max_strain", "singular", "anchor_tol"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} = {v}: must be finite and > 0")
        for name in ("max_outer", "max_backtracks", "max_cutbacks", "max_anchors"):
            if getattr(self, name) < (1 if name == "max_outer" else 0):
                raise ValueError(f"{name} = {getattr(self, name)}: out of range")


def cauchy_tangent(A: np.ndarray, P: np.ndarray, F: np.ndarray) -> np.ndarray:
    """∂σ_ij/∂F_kL of σ = J⁻¹ P Fᵀ from A = ∂P/∂F:
    −σ_ij F⁻¹_Lk + J⁻¹ (Σ_M A_iMkL F_jM + P_iL δ_jk), symmetrized in (i, j)."""
    F = np.asarray(F, dtype=np.float64)
    J = float(np.linalg.det(F))
    Finv = np.linalg.inv(F)
    sigma = P @ F.T / J
    D = -np.einsum("ij,lk->ijkl", sigma, Finv)
    D += np.einsum("imkl,jm->ijkl", A, F) / J
    D += np.einsum("il,jk->ijkl", P, np.eye(2)) / J
    return 0.5 * (D + D.transpose(1, 0, 2, 3))


def _components(M: np.ndarray) -> np.ndarray:
    return np.array([M[i, j] for i, j in INDEX])


def _matrix(u: np.ndarray) -> np.ndarray:
    return np.array([[u[0], u[1]], [0.0, u[2]]])


def _jacobian(D: np.ndarray) -> np.ndarray:
    """(3, 3) ∂σ_c/∂u_d over the pairs of :data:`COMPONENTS`."""
    return np.array([[D[i, j, k, L] for k, L in INDEX] for i, j in INDEX])


@dataclass
class MixedResult:
    """Response along a :class:`MixedControl`; index 0 is the initial state.

    Per increment: F, σ, P, ``stress_error`` (the largest |σ_i − σ̂_i| / max(|σ̂_i|, s_ref)
    over the stress-controlled components, of P under ``measure = "piola"``; 0 at index 0),
    ``outer`` (outer iterations, all attempts), ``iterations`` (relaxation iterations, all
    attempts), ``relaxations``, ``substeps``, ``anchors`` (re-anchorings, module docstring)
    and ``anchor_error`` (the largest stress error of an anchor, 0 without), ``contacts``
    (touching pairs of the relaxation; on a frame pairs of copies), ``coordination`` (Z over
    non-rattlers: particles left with fewer than 2 contacts with friction, 3 without, removed
    iteratively), ``mean_contacts`` 2 N_c / N (both over the packing's particles, also on a
    frame), ``volumetric_strain`` det F − 1, p = −tr σ / 2, q = √((σ11 − σ22)²/4 + σ12²) and
    q/p.
    """

    F: list = field(default_factory=list)
    sigma: list = field(default_factory=list)
    P: list = field(default_factory=list)
    stress_error: list = field(default_factory=list)
    outer: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    relaxations: list = field(default_factory=list)
    substeps: list = field(default_factory=list)
    anchors: list = field(default_factory=list)
    anchor_error: list = field(default_factory=list)
    contacts: list = field(default_factory=list)
    coordination: list = field(default_factory=list)
    mean_contacts: list = field(default_factory=list)
    volumetric_strain: list = field(default_factory=list)
    p: list = field(default_factory=list)
    q: list = field(default_factory=list)
    q_over_p: list = field(default_factory=list)
    modes: tuple = ()
    measure: str = "cauchy"
    cutbacks: int = 0
    status: str = "done"
    message: str = ""
    wall_s: float = 0.0
    final_state: RVEState | None = None

    def to_json(self) -> dict:
        out = {k: getattr(self, k) for k in _JSON_FIELDS}
        out["modes"] = dict(zip(COMPONENTS, self.modes, strict=True))
        out["measure"] = self.measure
        return out

    def record(
        self,
        res,
        error,
        outer,
        iterations,
        relaxations,
        substeps,
        min_contacts=3,
        frame=None,
        anchors=(0, 0.0),
    ):
        sigma = res.sigma
        p = float(-0.5 * np.trace(sigma))
        q = float(math.hypot(0.5 * (sigma[0, 0] - sigma[1, 1]), sigma[0, 1]))
        self.F.append(res.state.F.tolist())
        self.sigma.append(sigma.tolist())
        self.P.append(res.P.tolist())
        self.stress_error.append(float(error))
        self.outer.append(int(outer))
        self.iterations.append(int(iterations))
        self.relaxations.append(int(relaxations))
        self.substeps.append(int(substeps))
        self.anchors.append(int(anchors[0]))
        self.anchor_error.append(float(anchors[1]))
        self.contacts.append(int(res.n_contacts))
        if frame is None:
            pairs, n = res.state.contact_pairs, res.state.n_particles
        else:  # over the packing's particles, not the copies (a frame copy has part of them)
            pairs, n = frame.particle_contacts(res.state.contact_pairs), frame.n_particles
        coordination, mean_contacts, _ = contact_numbers(pairs, n, min_contacts)
        self.coordination.append(coordination)
        self.mean_contacts.append(mean_contacts)
        self.volumetric_strain.append(float(np.linalg.det(res.state.F) - 1.0))
        self.p.append(p)
        self.q.append(q)
        self.q_over_p.append(q / p if p > 0 else math.nan)


_JSON_FIELDS = (
    "F", "sigma", "P", "stress_error", "outer", "iterations", "relaxations", "substeps",
    "anchors", "anchor_error", "contacts", "coordination", "mean_contacts", "volumetric_strain",
    "p", "q", "q_over_p",
    "cutbacks", "status", "message", "wall_s",
)  # fmt: skip


@dataclass
class _Committed:
    """The committed state, its relaxation result, and D = ∂σ/∂F there as (3, 3)."""

    res: object
    jac: np.ndarray


@dataclass
class _Attempt:
    ok: bool
    reason: str = ""
    committed: _Committed | None = None
    error: float = math.inf
    outer: int = 0
    iterations: int = 0
    relaxations: int = 0
    seen: list = field(default_factory=list)  # (result, error) of every converged relaxation


def _stress(res, measure) -> np.ndarray:
    """The controlled stress components (11, 12, 22) of a relaxation result."""
    return _components(res.P if measure == "piola" else res.sigma)


def _tangent(res, params, measure, frame) -> np.ndarray:
    """(3, 3) ∂σ/∂u (∂P/∂u for "piola") at a relaxed result; NaN when the condensation fails
    (then singular)."""
    try:
        c = condense(res.state, params, frame)
    except (RuntimeError, ValueError, np.linalg.LinAlgError):
        return np.full((3, 3), np.nan)
    if measure == "piola":
        return _jacobian(c.A)
    return _jacobian(cauchy_tangent(c.A, res.P, res.state.F))


def _solve_block(jac, s, rhs, floor):
    """Solve the stress-controlled block; None when it is singular (below ``floor``)."""
    block = jac[np.ix_(s, s)]
    if not np.all(np.isfinite(block)):
        return None
    smallest = np.linalg.svd(block, compute_uv=False)[-1]
    if not smallest > floor:
        return None
    return np.linalg.solve(block, rhs)


def _attempt(start: _Committed, target, modes_s, params, mp, s_floor, measure, frame) -> _Attempt:
    """The outer iteration of one (sub-)increment from ``start`` to ``target`` (3,)."""
    s = modes_s
    f = ~s
    state = start.res.state
    u_c = _components(state.F)
    sig_c = _stress(start.res, measure)
    scale = float(np.max(np.abs(target[s])))
    if scale == 0.0:  # every target zero: the stress scale is the committed state's
        scale = float(np.max(np.abs(sig_c)))
    denom = np.maximum(np.abs(target[s]), scale)
    out = _Attempt(ok=False)

    def error_of(sig):
        return float(np.max(np.abs(sig[s] - target[s]) / denom))

    u = u_c.copy()
    u[f] = target[f]
    rhs = (target[s] - sig_c[s]) - start.jac[np.ix_(s, f)] @ (target[f] - u_c[f])
    du = _solve_block(start.jac, s, rhs, s_floor)
    if du is None:
        out.reason = "the stress-controlled block of the tangent is singular"
        return out
    prev_u, prev_err = u.copy(), math.inf
    jac = start.jac.copy()
    base_u, base_sig = u_c.copy(), sig_c.copy()  # the last point of the secant update

    def clipped(step):
        big = float(np.max(np.abs(step)))
        return (step * (mp.max_step / big), True) if big > mp.max_step else (step, False)

    step, limited = clipped(du)
    u[s] = u[s] + step
    for it in range(1, mp.max_outer + 1):
        out.outer = it
        accepted = None
        for _ in range(mp.max_backtracks + 1):
            if float(np.max(np.abs(u[s] - u_c[s]))) > mp.max_strain:
                out.reason = (
                    f"the stress-controlled strain ran away (|ΔF| > {mp.max_strain:g} "
                    "within the increment)"
                )
                return out
            F = _matrix(u)
            if overstretched(F)[0] or not np.linalg.det(F) > 0:
                out.reason = f"the stress-controlled components reached an inadmissible F = {F}"
                return out
            res = relax(state, F, params, frame)
            out.relaxations += 1
            out.iterations += res.iterations
            if res.converged:
                err = error_of(_stress(res, measure))
                out.seen.append((res, err))
                # a step at the trust-region bound is taken as it is: far from the target
                # (or on a plateau of the stress) the strain has to move, and the bound on the
                # increment's strain ends a run-away
                if err < prev_err or err <= mp.rtol or limited:
                    accepted = (res, err)
                    break
            elif res.status & _DIVERGED and res.n_contacts < mp.apart * start.res.n_contacts:
                # the step pulled the packing apart: no backtracking within the attempt (each
                # failed relaxation runs to max_iter); the cut-backs approach the collapse
                out.reason = (
                    f"the packing came apart: the relaxation at (F11, F12, F22) = "
                    f"({', '.join(f'{v:.6g}' for v in u)}) failed "
                    f"({', '.join(res.flags)}) with {res.n_contacts} of the committed state's "
                    f"{start.res.n_contacts} contacts left"
                )
                return out
            u[s] = prev_u[s] + 0.5 * (u[s] - prev_u[s])  # backtrack
            limited = False
        if accepted is None:
            out.reason = (
                f"outer iteration {it}: no step along the Newton direction reduced the stress "
                f"error (last relaxation: {', '.join(res.flags) or 'converged'})"
                + _limit_point(jac, s)
            )
            return out
        res, err = accepted
        out.error = err
        sig = _stress(res, measure)
        if err <= mp.rtol:
            out.ok = True
            out.committed = _Committed(res, _tangent(res, params, measure, frame))
            return out
        if mp.jacobian == "newton":
            jac = _tangent(res, params, measure, frame)
        else:  # Broyden's update of the stress-controlled rows: J Δu = Δσ on the last step
            du_all = u - base_u
            jac[s] += np.outer(sig[s] - base_sig[s] - jac[s] @ du_all, du_all) / (du_all @ du_all)
        base_u, base_sig = u.copy(), sig
        prev_u, prev_err = u.copy(), err
        du = _solve_block(jac, s, target[s] - sig[s], s_floor)
        if du is None:
            out.reason = (
                f"the stress-controlled block of the tangent is singular at stress error {err:.3g}"
            )
            return out
        step, limited = clipped(du)
        u[s] = u[s] + step
    out.reason = (
        f"{mp.max_outer} outer iterations left a stress error of {out.error:.3g}"
        + _limit_point(jac, s)
    )
    return out


def _limit_point(jac, s) -> str:
    """A note when the stress-controlled stiffness is not positive definite: the stress cannot
    grow further along the controlled directions (a limit point), so the target is beyond it."""
    block = jac[np.ix_(s, s)]
    if not np.all(np.isfinite(block)):
        return ""
    lowest = float(np.linalg.eigvalsh(0.5 * (block + block.T))[0])
    if lowest > 0:
        return ""
    return (
        f"; the stress-controlled stiffness lost positive definiteness ({lowest:.3g}): limit point"
    )


COLLAPSE_REASONS = ("ran away", "inadmissible", "singular", "limit point", "came apart")
"""Failures of the outer iteration that mean the target is out of the sample's reach."""


def _is_collapse(reason: str) -> bool:
    return any(r in reason for r in COLLAPSE_REASONS)


NOT_ANCHORED = ("ran away", "inadmissible", "came apart", "singular")
"""Failures that no anchor can help: the strain left the increment's bounds, the packing lost
its contacts, the stress-controlled stiffness vanished.  A "limit point" is anchored: the
secant Jacobian across a jump of the response turns indefinite without one (module
docstring), and a real limit point is reported once the anchors are spent."""

REARRANGED = 0.01
"""An iterate whose rms non-affine displacement from the attempt's start exceeds this many mean
radii has rearranged (:func:`_anchor`)."""


def _nonaffine(start: RVEState, state: RVEState) -> float:
    """rms |x − F F₀⁻¹ x₀| over the particles, through the periodic image."""
    s0 = np.linalg.solve(start.cell, np.asarray(start.positions).T).T
    s1 = np.linalg.solve(state.cell, np.asarray(state.positions).T).T
    ds = s1 - s0
    ds -= np.round(ds)
    return float(np.sqrt(np.mean(np.sum((ds @ state.cell.T) ** 2, axis=1))))


def _anchor(att: _Attempt, start: RVEState, mp: MixedParams):
    """The iterate of a failed attempt to commit as an anchor (module docstring), or None.

    Where the iterates rearranged (some moved non-affinely by more than :data:`REARRANGED`
    mean radii from the start), the best of those that moved at least half as far as the
    farthest: past the jump, where the response is smooth again (the best iterate overall
    sits on the near side of the jump, and anchoring there would only creep towards it).
    Otherwise the best iterate.  None when the failure is one of :data:`NOT_ANCHORED` or the
    choice is more than ``anchor_tol`` off."""
    if not att.seen or any(r in att.reason for r in NOT_ANCHORED):
        return None
    moved = np.array([_nonaffine(start, res.state) for res, _ in att.seen])
    candidates = att.seen
    if moved.max() > REARRANGED * float(np.mean(start.radii)):
        candidates = [c for c, m in zip(att.seen, moved, strict=True) if m >= 0.5 * moved.max()]
    res, err = min(candidates, key=lambda c: c[1])
    return (res, err) if err <= mp.anchor_tol else None


def run_mixed(
    state: RVEState,
    control: MixedControl,
    params: RelaxParams,
    mixed: MixedParams | None = None,
    on_step=None,
    frame=None,
) -> MixedResult:
    """Follow ``control`` from ``state`` (a periodic packing at rest, F21 = 0, or with ``frame``
    the framed aggregate of :func:`~micro_worker.dem.frame.build_frame` under
    ``params.boundary.bc`` D, P or S) by the outer iteration of the module docstring;
    ``on_step(k, out)`` after every increment (``out`` the :class:`MixedResult` so far, its last
    entry increment k).  ValueError when ``frame`` and ``params.boundary.bc`` disagree.

    Stops at the first increment that cannot be followed even at 2^-max_cutbacks of it:
    ``status`` "collapse" (the target is out of reach) or "failed", with a message."""
    t0 = time.perf_counter()
    mp = mixed or MixedParams()
    if state.F[1, 0] != 0.0:
        raise ValueError(f"state.F = {state.F.tolist()}: mixed control needs F21 = 0")
    out = MixedResult(modes=control.modes, measure=control.measure)
    if (frame is None) != (params.boundary.bc == "periodic"):
        raise ValueError(
            f"boundary.bc = {params.boundary.bc!r} needs "
            + ("a frame (micro_worker.dem.frame.build_frame)" if frame is None else "no frame")
        )
    first = relax(state, state.F, params, frame)
    if not first.converged:
        out.status = "failed"
        out.message = f"the initial state did not relax: {', '.join(first.flags)}"
        out.wall_s = time.perf_counter() - t0
        return out
    measure = control.measure
    committed = _Committed(first, _tangent(first, params, measure, frame))
    s = control.stress_controlled
    block = committed.jac[np.ix_(s, s)]
    if not np.all(np.isfinite(block)):
        out.status = "failed"
        out.message = "the condensed tangent of the initial state could not be computed"
        out.wall_s = time.perf_counter() - t0
        return out
    s_floor = mp.singular * (np.linalg.svd(block, compute_uv=False)[-1] if s.any() else 1.0)
    min_contacts = rattler_threshold(getattr(params.contact, "mu", 1.0))
    out.record(first, 0.0, 0, first.iterations, 1, 1, min_contacts, frame)
    recorded = committed  # the last recorded increment (an anchor or a sub-step is not)
    if on_step is not None:
        on_step(0, out)
    for k in range(control.steps):
        target = control.targets[k]
        v0 = np.where(s, _stress(committed.res, measure), _components(committed.res.state.F))
        pending = [(0.0, 1.0, 0)]
        outer = iterations = relaxations = substeps = anchors = 0
        anchor_error = 0.0
        failure = None
        collapse_reason = ""
        while pending:
            a, b, depth = pending.pop()
            sub = v0 + b * (target - v0)
            if s.any():
                att = _attempt(committed, sub, s, params, mp, s_floor, measure, frame)
            else:  # nothing stress-controlled: one relaxation
                att = _strain_only(committed, sub, params, measure, frame)
            outer += att.outer
            iterations += att.iterations
            relaxations += att.relaxations
            anchor = None
            if not att.ok and anchors < mp.max_anchors:
                anchor = _anchor(att, committed.res.state, mp)
            if anchor is not None:
                jac = _tangent(anchor[0], params, measure, frame)
                if not np.all(np.isfinite(jac[np.ix_(s, s)])):
                    anchor = None  # no tangent to restart from: not an anchor
            if anchor is not None:
                committed = _Committed(anchor[0], jac)
                anchors += 1
                anchor_error = max(anchor_error, anchor[1])
                # the rest of the increment from the anchor: its F-controlled components are
                # already at this sub-target, so the path is rebased there and goes on only
                # forwards (a cut-back towards the old start would unload and reload)
                v0 = np.where(s, _stress(anchor[0], measure), _components(anchor[0].state.F))
                pending = [(0.0, 1.0, depth)]
                continue
            if not att.ok and not collapse_reason and _is_collapse(att.reason):
                collapse_reason = att.reason
            if att.ok:
                committed = att.committed
                substeps += 1
                error = att.error
                continue
            if depth >= mp.max_cutbacks:
                failure = att
                break
            out.cutbacks += 1
            mid = 0.5 * (a + b)
            pending.append((mid, b, depth + 1))
            pending.append((a, mid, depth + 1))
        if failure is not None:
            stress_name = "P" if measure == "piola" else "sigma"
            collapse = bool(collapse_reason)
            reason = failure.reason
            if collapse and collapse_reason != reason:
                reason = f"{collapse_reason} (at the floor: {reason})"
            out.status = "collapse" if collapse else "failed"
            targets = ", ".join(
                f"{stress_name if m == 'sigma' else 'F'}{c} = {t:.6g}"
                for c, m, t in zip(COMPONENTS, control.modes, target, strict=True)
            )
            reached = _stress(recorded.res, measure)
            out.message = (
                f"increment {k + 1} ({targets}) "
                + ("cannot be followed: the sample collapses" if collapse else "failed")
                + f": {reason}, after {mp.max_cutbacks} cut-backs (floor "
                f"2^-{mp.max_cutbacks} of the increment); last committed {stress_name} = "
                f"({', '.join(f'{v:.6g}' for v in reached)}) (11, 12, 22)"
            )
            break
        out.record(
            committed.res, error, outer, iterations, relaxations, substeps, min_contacts, frame,
            (anchors, anchor_error),
        )  # fmt: skip
        recorded = committed
        if on_step is not None:
            on_step(k + 1, out)
    out.wall_s = time.perf_counter() - t0
    out.final_state = recorded.res.state
    return out


def _strain_only(start: _Committed, target, params, measure, frame) -> _Attempt:
    res = relax(start.res.state, _matrix(target), params, frame)
    if not res.converged:
        return _Attempt(
            ok=False, reason=f"relaxation failed: {', '.join(describe_status(res.status))}",
            outer=1, iterations=res.iterations, relaxations=1,
        )  # fmt: skip
    return _Attempt(
        ok=True, committed=_Committed(res, _tangent(res, params, measure, frame)), error=0.0,
        outer=1, iterations=res.iterations, relaxations=1,
    )  # fmt: skip
