"""Settings of a relaxation: the method's constants, the boundary constraint, tolerances."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field

from micro_worker.dem.checks import check_range
from micro_worker.dem.constraints import BC_NAMES
from micro_worker.dem.contact.laws import LinearCoulomb, law_from_dict
from micro_worker.dem.relax.damped import DampedParams
from micro_worker.dem.relax.fire import FireParams
from micro_worker.dem.relax.methods import METHOD_PARAMS, METHODS, other_methods, time_step
from micro_worker.limits import PRECON_SHIFT_RANGE

SPRING_UPDATES = ("path", "increment")
"""RelaxParams.spring_update: per relaxation iteration, or per increment (backward Euler)."""

PRECONDITIONERS = ("auto", "penalty", "stiffness")
"""RelaxParams.preconditioner: the fictitious mass the methods step with ("auto": "stiffness"
on a boundary frame, "penalty" in the periodic cell)."""


@dataclass(frozen=True)
class BoundaryParams:
    """Boundary constraint of the RVE and its penalty factors.

    bc : "periodic" (deforming periodic cell h = F H, exact) or "D", "P", "S" on a
        boundary frame (micro_worker.dem.frame).
    eps_f_factor : ε_f = eps_f_factor · k_n (constraint error ~ f/ε_f).
    eps_c_factor : ε_c = eps_c_factor · ε_f · r̄² (couples).
    mass_scaling : precondition with the mass M = I + K_pen / c so that the stable
        step does not depend on ε_f.
    s_preload : S prescribes uniform *increments* of traction on top of the boundary
        forces of the packing's periodic equilibrium (D, P and S then start from the
        same equilibrium state).  False: the total form Σ x⊗A = |V|F alone, under
        which a jammed frictional packing's boundary layer loses its pre-stress.
    s_support_contacts : under S a frame particle carries the uniform traction only if
        each of its copies realizes at least this many contacts; otherwise its copies
        stay periodic (tied as under P).  A copy held on one or two contacts by a dead
        traction rolls or slides off them and is driven through the aggregate (no
        equilibrium).  At least 2: a copy on fewer than two contacts is always kept periodic.
    """

    bc: str = "periodic"
    eps_f_factor: float = 100.0
    eps_c_factor: float = 1.0
    mass_scaling: bool = True
    s_preload: bool = True
    s_support_contacts: int = 3

    def __post_init__(self):
        if self.bc not in BC_NAMES:
            raise ValueError(f"boundary.bc: {self.bc!r} is not one of {BC_NAMES}")
        check_range("boundary.eps_f_factor", self.eps_f_factor, 0.0, 1e12, low_open=True)
        check_range("boundary.eps_c_factor", self.eps_c_factor, 0.0, 1e12)
        check_range("boundary.s_support_contacts", self.s_support_contacts, 2, 100)


@dataclass(frozen=True, eq=False)
class RelaxParams:
    """Settings of one relaxation.

    tol : unbalanced-force ratio to reach (default 1e-4).
    stress_tol : relative stress change allowed over ``check_interval`` iterations.
    overlap_limit : largest admissible δ / min(r_i, r_j).
    skin : Verlet skin as a fraction of the smallest radius.
    diverge_factor : residual growth (over the start of the increment) taken as divergence.
    affine_rotation : add the polar rotation of ΔF to the particle rotations.
    force_tol : absolute alternative to ``tol``: mean |net force| below it also
        converges (0 = off; used for unjammed states whose contact forces vanish).
    fallback : method that retries, from the same input state, a relaxation whose
        ``method`` failed for a solver reason (:data:`RETRYABLE`: iteration budget,
        FIRE stall, instability) — None: no retry.  With Coulomb friction FIRE is not a
        descent on an energy and can settle into a stick–slip cycle near unjamming,
        where damped dynamics still converges (docs/micro-model.md, "Relaxation").
    spring_update : how the tangential springs follow the relaxation — "path": updated at
        every iteration from the actual displacements, slip kept as it happens (as LAMMPS
        and YADE do); "increment": from the committed spring over the whole increment,
        f_t = clip(f_t⁰ − k_t Δu_t(x − x⁰)), the backward-Euler return map (Simo & Hughes,
        Computational Inelasticity, 1998, §1.4), whose derivative is the condensed tangent
        (:mod:`micro_worker.dem.tangent`): macro Newton then converges at its rate.  The two
        maps agree as the increment shrinks (docs/micro-model.md, "Spring update").
    stall_window : the no-progress window: when the smallest residual of a relaxation has not
        halved within this many iterations, a relaxation under ``spring_update = "increment"``
        goes on from where it is with the springs updated per iteration (once: per increment
        nothing dissipates, and FIRE or damped dynamics can cycle between stick and slip
        states; ``RelaxResult.path_from`` says when; the window then closes), one under
        "path" ends with ``no_progress`` (retried by ``fallback``).  None: 2000 per
        increment, off per iteration; 0: off.
    preconditioner : the fictitious mass M the method steps with (M a = f) — "penalty" (the
        default): M = I + K_pen / c on a frame (``boundary.mass_scaling``), unit masses in the
        periodic cell; "auto": "stiffness" on a boundary frame, "penalty" in the periodic cell,
        where unit masses cost less; "stiffness": M = (K_net + K_pen) / c + δ I, the factored
        stiffness of the contact network at the start (normal and sticking tangential springs)
        and of the penalties, so that M⁻¹K ≈ I on every mode the contacts carry and the frames'
        soft modes relax as fast as the stiff ones (:mod:`micro_worker.dem.relax.precondition`).
        Where friction makes the equilibrium depend on the relaxation's path (springs per
        iteration, large slip), its path, and so its answer, differs from the penalty mass's
        (docs/micro-model.md, "The stiffness preconditioner").
    precon_shift : δ of the "stiffness" preconditioner: the floor of M, relative to its
        contact part, that keeps it positive definite on rattlers and rigid modes.
    """

    contact: LinearCoulomb = field(default_factory=LinearCoulomb)
    method: str = "fire"
    tol: float = 1e-4
    stress_tol: float = 1e-4
    max_iter: int = 100_000
    check_interval: int = 10
    overlap_limit: float = 0.2
    skin: float = 0.2
    diverge_factor: float = 1e4
    affine_rotation: bool = True
    force_tol: float = 0.0
    fallback: str | None = None
    spring_update: str = "path"
    stall_window: int | None = None
    preconditioner: str = "penalty"
    precon_shift: float = 3e-2
    fire: FireParams = field(default_factory=FireParams)
    damped: DampedParams = field(default_factory=DampedParams)
    boundary: BoundaryParams = field(default_factory=BoundaryParams)

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method: {self.method!r} is not one of {sorted(METHODS)}")
        if self.fallback is not None and (
            self.fallback not in METHODS or self.fallback == self.method
        ):
            others = sorted(other_methods(self.method))
            raise ValueError(f"fallback: {self.fallback!r} is not one of {[None] + others}")
        if self.spring_update not in SPRING_UPDATES:
            raise ValueError(
                f"spring_update: {self.spring_update!r} is not one of {list(SPRING_UPDATES)}"
            )
        if self.preconditioner not in PRECONDITIONERS:
            raise ValueError(
                f"preconditioner: {self.preconditioner!r} is not one of {list(PRECONDITIONERS)}"
            )
        check_range("precon_shift", self.precon_shift, *PRECON_SHIFT_RANGE)
        if self.stall_window is not None:
            check_range("stall_window", self.stall_window, 0, 10**9)
        check_range("tol", self.tol, 0.0, 1.0, low_open=True)
        check_range("stress_tol", self.stress_tol, 0.0, 1.0, low_open=True)
        check_range("max_iter", self.max_iter, 1, 10**9)
        check_range("check_interval", self.check_interval, 1, 10**6)
        check_range("overlap_limit", self.overlap_limit, 0.0, math.inf, low_open=True)
        check_range("skin", self.skin, 0.0, 10.0, low_open=True)

    def with_(self, **changes) -> RelaxParams:
        values = {f: getattr(self, f) for f in self.__dataclass_fields__}
        values.update(changes)
        return RelaxParams(**values)

    def stall_iterations(self) -> int:
        """The no-progress window in force (0: off), see ``stall_window``."""
        if self.stall_window is not None:
            return int(self.stall_window)
        return 2000 if self.spring_update == "increment" else 0

    def time_step(self) -> float:
        """The method's largest (FIRE) or fixed (damped) step in units of the unit mass."""
        return time_step(self)

    def __eq__(self, other):
        """Settings are equal when they relax alike: field by field, with the preconditioner
        in force ("auto" on a frame equals "stiffness"; a store's settings read back then
        equal the job's)."""
        if not isinstance(other, RelaxParams):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    def __hash__(self):
        return hash(json.dumps(self.to_dict(), sort_keys=True))

    def effective_preconditioner(self) -> str:
        """The preconditioner in force: "auto" resolved by ``boundary.bc`` (and
        ``boundary.mass_scaling`` off: no mass, the penalty form's identity)."""
        if self.preconditioner != "auto":
            return self.preconditioner
        if self.boundary.bc == "periodic" or not self.boundary.mass_scaling:
            return "penalty"
        return "stiffness"

    def to_dict(self) -> dict:
        """Plain data (JSON-able): every field, the contact law by its registry's dict.

        The preconditioner is written as the one in force (:meth:`effective_preconditioner`),
        so that a store says what its relaxations did; "penalty", what a store written before
        the field meant, is left out with the other fields' defaults.
        """
        data = dataclasses.asdict(self)
        data["contact"] = self.contact.to_dict()
        data["preconditioner"] = self.effective_preconditioner()
        for name, default in (
            ("spring_update", "path"), ("stall_window", None), ("preconditioner", "penalty"),
            ("precon_shift", self.__dataclass_fields__["precon_shift"].default),
        ):  # fmt: skip
            if data[name] == default:
                # defaults are left out: stores written before these fields stay identical
                del data[name]
        return data

    @classmethod
    def from_dict(cls, data: dict) -> RelaxParams:
        """The inverse of :meth:`to_dict` (errors name the field)."""
        data = dict(data)
        data.setdefault("preconditioner", "penalty")  # a store written before the field
        nested = {name: kind(**data.pop(name)) for name, kind in METHOD_PARAMS.items()}
        return cls(
            contact=law_from_dict(data.pop("contact")),
            boundary=BoundaryParams(**data.pop("boundary")),
            **nested,
            **data,
        )
