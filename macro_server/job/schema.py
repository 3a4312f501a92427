"""The job model: one pydantic schema for the TOML job file and the REST body.

A job describes a two-scale (or single-scale, for checks) plane-strain simulation:
mesh, boundary conditions as functions of the load factor λ ∈ [0, 1], the material (a
granular RVE recipe or a neo-Hookean oracle), the macro solver and the output folder.
Every field is validated; :func:`load_job` turns a validation error into one message
per wrong field, naming it (dotted path) with the admissible values.

Units are those of the RVE: lengths in particle-radius units, stresses in k_n per unit
length (plane, unit thickness); tension positive.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictInt,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from macro_server.fe.bc import free_rigid_modes
from macro_server.fe.element_types import ELEMENT_NAMES, PATTERNS, element_type, fbar_types
from macro_server.fe.solvers import LINE_SEARCH_KINDS, LineSearch
from micro_worker.dem.constraints import BC_NAMES
from micro_worker.dem.contact.laws import LinearCoulomb
from micro_worker.dem.packing import DISTRIBUTIONS, SHAPES
from micro_worker.dem.relax.methods import METHODS
from micro_worker.dem.relax.params import (
    PRECONDITIONERS,
    SPRING_UPDATES,
    BoundaryParams,
    RelaxParams,
)
from micro_worker.limits import BATCH_TIMEOUT_RANGE, PRECON_SHIFT_RANGE
from micro_worker.service.batch import TANGENT_KINDS, TangentSettings

Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]


class JobError(ValueError):
    """A job file or body that cannot be run; the message names every wrong field."""


NAME_MAX = 200


def _describe_char(ch: str) -> str:
    return f"U+{ord(ch):04X}"


def check_name(name: str) -> str:
    """A job name: 1 to :data:`NAME_MAX` printable characters (``str.isprintable``: no
    control or format characters, no lone surrogates, no line or paragraph separators;
    spaces and any script are fine). The error names the first offending character by its
    code point, never by itself (a lone surrogate has no UTF-8)."""
    rule = f"a job name is 1 to {NAME_MAX} printable characters"
    if not name:
        raise ValueError(f"{rule}; this one is empty")
    if len(name) > NAME_MAX:
        raise ValueError(f"{rule}; this one has {len(name)}, at most {NAME_MAX} are allowed")
    for position, ch in enumerate(name):
        if not ch.isprintable():
            kind = "a lone surrogate" if 0xD800 <= ord(ch) <= 0xDFFF else "not printable"
            raise ValueError(
                f"{rule} (no control characters, no lone surrogates); character "
                f"{position} is {_describe_char(ch)} ({kind})"
            )
    return name


def printable(text, limit: int | None = None) -> str:
    """``text`` with every character that is not printable escaped (``\\ud800``,
    ``\\x07``) and cut to ``limit`` characters (``…`` appended): a string that is always safe
    to show and to encode as UTF-8 (names and messages of records written by an old
    version)."""
    text = str(text)
    if not text.isprintable():
        text = "".join(
            ch if ch.isprintable() else ch.encode("unicode_escape").decode("ascii") for ch in text
        )
    if limit is not None and len(text) > limit:
        text = text[:limit] + "…"
    return text


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RectangleMesh(_Model):
    """Structured rectangle [x0, x0 + width] × [y0, y0 + height] with named edge sets
    bottom, top, left, right and corner node sets bottom_left, … ."""

    type: Literal["rectangle"] = "rectangle"
    width: Positive = 1.0
    height: Positive = 1.0
    nx: Annotated[StrictInt, Field(ge=1, le=2000)] = 1
    ny: Annotated[StrictInt, Field(ge=1, le=2000)] = 1
    # the choices are the element registry's (macro_server.fe.element_types)
    element: Literal[ELEMENT_NAMES] = "quad4"
    # tri3 only: "diagonal" (two triangles per cell) or "crossed" (four, about the centre)
    pattern: Literal[PATTERNS] = "diagonal"
    origin: tuple[Finite, Finite] = (0.0, 0.0)
    # quad4 only: F-bar elements (the volume change of the element centre at every Gauss
    # point), which do not lock when the granular flow constrains the volume (shear bands)
    fbar: StrictBool = False

    @model_validator(mode="after")
    def _fbar_needs_quadrilaterals(self):
        if self.fbar and not element_type(self.element).fbar:
            admissible = " or ".join(repr(name) for name in fbar_types())
            raise ValueError(f"fbar = true applies to element = {admissible}, not {self.element!r}")
        return self


class GmshMesh(_Model):
    """A Gmsh .msh file (read by meshio); physical groups become named sets."""

    type: Literal["gmsh"]
    file: str
    fbar: StrictBool = False  # quad4 meshes only (see RectangleMesh)


class DisplacementBC(_Model):
    """u_component = value · λ on the nodes of ``set`` (value = 0: fixed)."""

    set: str
    component: Literal["x", "y"]
    value: Finite = 0.0


class PressureBC(_Model):
    """Pressure p on the edges of ``set`` (compression positive): p = value (ramp = false,
    e.g. a confining pressure held over the whole path) or value · λ (ramp = true); dead
    (reference normal) or follower (current normal)."""

    set: str
    value: Finite
    ramp: StrictBool = False
    follower: StrictBool = False


class BoundaryConditions(_Model):
    displacement: list[DisplacementBC] = Field(default_factory=list)
    pressure: list[PressureBC] = Field(default_factory=list)


class Imperfection(_Model):
    """A weaker zone: the RVEs of the listed elements get friction ``mu`` (and their own
    packing seed offset)."""

    elements: list[Annotated[StrictInt, Field(ge=0)]]
    mu: NonNegative


class RVEMaterialSpec(_Model):
    """Granular RVE recipe (micro_worker): packing, contact law, constraint, relaxation."""

    type: Literal["rve"] = "rve"
    shape: Literal[SHAPES] = SHAPES[0]
    particles: Annotated[StrictInt, Field(ge=16, le=100_000)] = 64
    aspect: Annotated[float, Field(ge=1.0, le=5.0)] = 1.5
    aspect_spread: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.0
    radius_min: Positive = 0.5
    radius_max: Positive = 0.7
    distribution: Literal[DISTRIBUTIONS] = DISTRIBUTIONS[0]
    kn: Positive = LinearCoulomb.kn
    kt: NonNegative | None = None
    mu: NonNegative = LinearCoulomb.mu
    bc: Literal[tuple(BC_NAMES)] = "periodic"
    eps_f: Annotated[float, Field(gt=0, le=1e8)] = BoundaryParams.eps_f_factor
    pressure: Positive = 100.0
    seed: Annotated[StrictInt, Field(ge=0)] = 0
    packing: Literal["shared", "per_point"] = "shared"
    method: Literal[tuple(METHODS)] = RelaxParams.method
    # a relaxation that fails for a solver reason (budget, stall, instability) is retried from
    # the committed state by this method; "auto": the other one; "none": no retry
    fallback_method: Literal[("auto", "none", *METHODS)] = "auto"
    tol: Annotated[float, Field(gt=0, lt=1)] = RelaxParams.tol
    max_iter: Annotated[StrictInt, Field(ge=1, le=10**9)] = 200_000
    # tangential springs per relaxation iteration ("path", slip as it happens) or per macro
    # increment ("increment": the backward-Euler return map, whose derivative is the condensed
    # tangent: macro Newton converges at its rate; docs/micro-model.md, "Spring update")
    spring_update: Literal[SPRING_UPDATES] = RelaxParams.spring_update
    # the fictitious mass FIRE / damped dynamics step with: "penalty" (unit mass plus the
    # boundary penalties) or "stiffness" (the factored stiffness of the contact network, the
    # penalties as fictitious mass), shifted by precon_shift δ (RelaxParams)
    preconditioner: Literal[PRECONDITIONERS] = RelaxParams.preconditioner
    precon_shift: Annotated[
        float,
        Field(ge=PRECON_SHIFT_RANGE[0], le=PRECON_SHIFT_RANGE[1], allow_inf_nan=False),
    ] = RelaxParams.precon_shift
    # the RVE tangent: static condensation of the relaxed state ("condensed": about one sparse
    # factorization per point) or central differences of four pairs of extra relaxations
    tangent: Literal[TANGENT_KINDS] = "condensed"
    # the FD tangent's step on F and relaxation tolerance (TangentSettings: defaults, ranges)
    tangent_step: Annotated[float, Field(gt=0, le=TangentSettings.max_step)] = TangentSettings.step
    tangent_tol: Annotated[float, Field(gt=0, lt=1)] = TangentSettings.tol
    # start every relaxation from the committed state's linearized response (accepted without
    # iterations when it meets the tolerance with no contact change or slip onset); off by
    # default: measured at 256 disks it halves the iterations but is rarely accepted
    # (docs/benchmarks.md), and it changes results within the RVE tolerance
    predictor: StrictBool = TangentSettings.predictor
    imperfections: list[Imperfection] = Field(default_factory=list)

    @model_validator(mode="after")
    def _radii(self):
        if self.radius_min > self.radius_max:
            raise ValueError(
                f"radius_min = {self.radius_min} must not exceed radius_max = {self.radius_max}"
            )
        if self.fallback_method == self.method:
            raise ValueError(
                f"fallback_method = {self.fallback_method!r} must differ from method "
                f"(one of 'auto', 'none', or the other method)"
            )
        return self


class NeoHookeSpec(_Model):
    """Compressible plane-strain neo-Hookean oracle: ψ = μ/2 (tr C − 2 − 2 ln J) + λ/2 (ln J)²."""

    type: Literal["neo_hooke"]
    mu: Positive
    lam: NonNegative


class SolverSpec(_Model):
    """Macro solver and load stepping.

    steps : nominal number of equal load steps from λ = 0 to 1.
    min_step : smallest Δλ a cut-back may reach (as a fraction of the nominal step).
    fallback : a step whose iteration does not converge (the material did not fail) is
        retried from the same committed state by dynamic relaxation before it is cut back
        (DR needs no tangent, so it passes post-peak steps where a stale tangent stalls);
        "modified_newton" (method = "newton" only): first by modified Newton with the step
        tangent and ``anderson`` mixing, then by dynamic relaxation, each for at most
        ``fallback_max_iter`` iterations.
    rtol : residual ‖R_free‖ <= rtol · force scale;  utol : ‖Δu‖ <= utol · ‖u‖.
        The defaults (1e-4) match the RVE's relaxation tolerance: an RVE stress is only as
        accurate as its relaxation, so a tighter macro residual is not reachable with the
        RVE material (tighten both for the neo-Hookean oracle).
    line_search : "auto" (the default: "secant" for newton, "none" for modified_newton),
        "none", "secant" or "backtracking" (macro_server.fe.solvers.LineSearch). Each trial
        is one material evaluation (for the RVE material: one relaxation of every RVE).
        A job file written before the line search (no line_search field) keeps its digest,
        so its checkpoint stays valid; resumed with method = "newton" it continues with the
        line search (the committed states are an equilibrium to the same criteria either
        way).
    line_search_max_trials : evaluations per correction at most, the full one's included.
    line_search_slack : accepted |Δu·R(u + ηΔu)| / |Δu·R(u)|.
    line_search_armijo : sufficient decrease of ‖R_free‖² (backtracking only).
    """

    method: Literal["newton", "modified_newton", "dynamic_relaxation"] = "newton"
    steps: Annotated[StrictInt, Field(ge=1, le=100_000)] = 10
    min_step: Annotated[float, Field(gt=0, le=1)] = 1.0 / 64
    rtol: Annotated[float, Field(gt=0, lt=1)] = 1e-4
    utol: Annotated[float, Field(gt=0, lt=1)] = 1e-4
    max_iter: Annotated[StrictInt, Field(ge=1, le=10**7)] = 30
    fallback: Literal["none", "dynamic_relaxation", "modified_newton"] = "none"
    fallback_max_iter: Annotated[StrictInt, Field(ge=1, le=10**7)] = 5000
    # modified Newton only: Anderson mixing depth of its iterates (0: plain modified Newton)
    anderson: Annotated[StrictInt, Field(ge=0, le=50)] = 0
    # Newton only: the material tangent of each Gauss point corrected by the secant of its last
    # two iterates ("broyden"; fe.solvers.SecantTangent); "auto": for RVE materials, whose
    # condensed tangent is not the derivative of the relaxation path the residual follows
    secant: Literal["auto", "none", "broyden"] = "auto"
    # modified Newton only: its fixed tangent is the initial elastic one ("initial") or that
    # of each step's converged start ("step": one material call with tangent per step)
    tangent: Literal["initial", "step"] = "initial"
    line_search: Literal["auto", "none", *LINE_SEARCH_KINDS] = "auto"
    line_search_max_trials: Annotated[StrictInt, Field(ge=1, le=20)] = LineSearch.max_trials
    line_search_slack: Annotated[float, Field(gt=0, lt=1)] = LineSearch.slack
    line_search_armijo: Annotated[float, Field(gt=0, lt=0.5)] = LineSearch.armijo

    @model_validator(mode="after")
    def _line_search_applies(self):
        if self.fallback == "modified_newton" and self.method != "newton":
            raise ValueError(
                f"fallback = 'modified_newton' applies to method = 'newton', not "
                f"{self.method!r} (use 'dynamic_relaxation' or 'none')"
            )
        if self.method == "dynamic_relaxation" and self.line_search not in ("auto", "none"):
            raise ValueError(
                f"line_search = {self.line_search!r} applies to method = 'newton' or "
                f"'modified_newton', not 'dynamic_relaxation' (use 'auto' or 'none')"
            )
        return self

    @property
    def resolved_line_search(self) -> str:
        """The line search that runs: "auto" is "secant" for Newton (measured:
        docs/benchmarks.md), "none" for modified Newton (its corrections are not Newton's,
        and its Anderson-mixed iterations are not monotone) and dynamic relaxation."""
        if self.line_search != "auto":
            return self.line_search
        return "secant" if self.method == "newton" else "none"


class OutputSpec(_Model):
    folder: str = "out"
    snapshot_point: Annotated[StrictInt, Field(ge=0)] = 0
    figures: StrictBool = True


def rectangle_set_points(mesh: RectangleMesh, name: str) -> list | None:
    """The points that stand for a named node set of a rectangle mesh in a rigid-motion
    check (an edge by its two end corners, a corner by itself); None: no such set."""
    x0, y0 = mesh.origin
    x1, y1 = x0 + mesh.width, y0 + mesh.height
    corners = {
        "bottom_left": (x0, y0),
        "bottom_right": (x1, y0),
        "top_left": (x0, y1),
        "top_right": (x1, y1),
    }
    edges = {
        "bottom": ("bottom_left", "bottom_right"),
        "top": ("top_left", "top_right"),
        "left": ("bottom_left", "top_left"),
        "right": ("bottom_right", "top_right"),
    }
    if name in corners:
        return [corners[name]]
    if name in edges:
        return [corners[c] for c in edges[name]]
    return None


class DispatchSpec(_Model):
    """How a distributed run sends its RVE batches to the micro workers (ignored in
    process).  Nothing here changes the numbers, so the table is left out of the job's
    digest: a checkpoint resumes whatever it says.

    batch_timeout : seconds a worker may take to answer one batch; then the batch is sent
        to another worker and the silent one quarantined (None: the dispatcher's, 600 s).
        A batch outstanding far longer than the others (``DispatchSettings.stuck_factor``
        times their median, at least ``stuck_floor_s``) is sent again before that anyway.
        ``fe2dem run --batch-timeout`` overrides it.
    """

    batch_timeout: (
        Annotated[
            float, Field(ge=BATCH_TIMEOUT_RANGE[0], le=BATCH_TIMEOUT_RANGE[1], allow_inf_nan=False)
        ]
        | None
    ) = None


class Job(_Model):
    """A whole job (the TOML file's top-level tables)."""

    name: Annotated[str, AfterValidator(check_name)] = "job"
    mesh: RectangleMesh | GmshMesh = Field(default_factory=RectangleMesh, discriminator="type")
    bc: BoundaryConditions = Field(default_factory=BoundaryConditions, validate_default=True)
    material: RVEMaterialSpec | NeoHookeSpec = Field(
        default_factory=RVEMaterialSpec, discriminator="type"
    )
    solver: SolverSpec = Field(default_factory=SolverSpec)
    output: OutputSpec = Field(default_factory=OutputSpec)
    dispatch: DispatchSpec = Field(default_factory=DispatchSpec)

    @field_validator("bc")
    @classmethod
    def _no_rigid_body_modes(cls, bc: BoundaryConditions, info: ValidationInfo):
        """A body whose displacement conditions leave a rigid-body motion free has a
        singular stiffness: the job cannot run (``{}`` was such a job: a default mesh and
        no condition at all). For a rectangle mesh the sets' positions are known here (the
        edges by their end corners; a rigid motion is affine); for a Gmsh mesh only the
        translations are checked here, the rotation once the mesh is read
        (``job.runner.build_problem``)."""
        mesh = info.data.get("mesh")
        if mesh is None:  # the mesh is wrong: that error is reported
            return bc
        fixed = {"x": [], "y": []}
        for k, cond in enumerate(bc.displacement):
            if mesh.type != "rectangle":
                fixed[cond.component].append((float(k), 0.0))  # positions unknown yet
                continue
            points = rectangle_set_points(mesh, cond.set)
            if points is None:
                return bc  # an unknown set: the runner names it with the mesh's sets
            fixed[cond.component].extend(points)
        free = free_rigid_modes(fixed["x"], fixed["y"])
        if mesh.type != "rectangle":
            free = [m for m in free if m != "rotation"]
        if free:
            what = (
                "there is no [[bc.displacement]]"
                if not bc.displacement
                else "the [[bc.displacement]] conditions leave the rigid-body "
                + " and ".join(free)
                + " free"
            )
            raise ValueError(
                f"bc.displacement: {what}; the stiffness is singular and the job cannot "
                "run. Prescribe u_x on at least one node set and u_y on at least one, so "
                "that no translation or rotation is free (e.g. set = 'bottom' with "
                "component = 'y' and set = 'bottom_left' with component = 'x')"
            )
        return bc

    @model_validator(mode="before")
    @classmethod
    def _default_types(cls, data):
        """``type`` may be omitted: a mesh table is a rectangle, a material table an RVE."""
        if isinstance(data, dict):
            data = dict(data)
            for key, default in (("mesh", "rectangle"), ("material", "rve")):
                if isinstance(data.get(key), dict) and "type" not in data[key]:
                    data[key] = {**data[key], "type": default}
        return data


SHOWN_MAX = 80  # characters of a wrong value shown in an error message


def shown_value(value) -> str:
    """`` = <repr>`` of a wrong value for an error message, cut to :data:`SHOWN_MAX`
    characters (a 1 MB string is not echoed back)."""
    text = repr(value)
    if len(text) > SHOWN_MAX:
        text = text[:SHOWN_MAX] + f"… ({len(text)} characters)"
    return f" = {printable(text)}"


def _format_errors(exc: ValidationError, source: str) -> str:
    lines = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "(top level)"
        value = err.get("input")
        shown = "" if isinstance(value, (dict, BaseModel)) else shown_value(value)
        lines.append(f"{source}: {where}{shown}: {err['msg']}")
    return "\n".join(lines)


def parse_job(data: dict, source: str = "job") -> Job:
    """Validate a job given as a mapping (a parsed TOML file or a REST body)."""
    try:
        return Job.model_validate(data)
    except ValidationError as exc:
        raise JobError(_format_errors(exc, source)) from None


def load_job(path) -> Job:
    """Read and validate a TOML job file (JobError names the wrong fields)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise JobError(f"{path}: cannot read the job file ({exc.strerror or exc})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise JobError(f"{path}: not valid TOML ({exc})") from None
    return parse_job(data, str(path))
