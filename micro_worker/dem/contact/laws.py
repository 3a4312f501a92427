"""Contact laws: the registry, one record per law (the one place a law's knowledge lives).

A record is a frozen dataclass deriving from :class:`ContactLaw`; its init fields are the
law's parameters (their defaults are the law's defaults) and its class attributes give

* ``code``: the integer the numba kernels dispatch on, ``name``: its name in files and jobs;
* ``bounds``: the admissible range of every parameter (checked on construction, the error
  names the field and the range);
* :meth:`~ContactLaw.array`: the float array the kernels read (the parameters in order);
* :meth:`~ContactLaw.stiffness`: (k_n, k_t) of the stiffest branch, from which the
  contact time t_c = π √(m_eff / k_eff) (m_eff = ½ for unit masses, k_eff = max(k_n, 2 k_t))
  follows; the kernels' Gershgorin bound (:func:`law_stiffness`) uses the same pair;
* :meth:`~ContactLaw.sticking` (the elastic branch for the linearization, μ → ∞),
  :meth:`~ContactLaw.normal_force_probe` (a variant whose capped tangential force is f_n)
  and :meth:`~ContactLaw.slip_limit` (the Coulomb cap), used by
  :mod:`micro_worker.dem.linearize`;
* :meth:`~ContactLaw.to_dict` / :func:`law_from_dict` (the store's JSON) and
  :func:`law_from_array` (code and kernel array back to a record).

The kernels (:mod:`micro_worker.dem.contact.kernel`) select a law by its integer ``code`` and
read its parameters from the float array, as LAMMPS GRANULAR's sub-models do.

Adding a law
------------
1. here: a record (a ``ContactLaw`` dataclass with a new ``code`` and ``name``), its entry
   in :data:`LAWS`, and its branch ``if law == CODE`` in :func:`law_force` (f_n, f_t from
   δ, Δu_t and the committed spring), :func:`law_tangent` (its consistent derivatives, for
   the condensed tangent) and :func:`law_stiffness` (the stiffness bound), the only three
   dispatch points numba needs (at the end of this file);
2. in :mod:`macro_server.job.schema` (``RVEMaterialSpec``) and the CLI: the job fields
   that select it.

JSON: :meth:`ContactLaw.to_dict` gives the parameters, plus ``"law": name`` for every law
but :data:`DEFAULT_LAW` (the only law of store format 1, whose dicts carry no name: the
files written so far stay byte-identical, and a dict without ``"law"`` is that law).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numba import njit

from micro_worker.dem.checks import check_range

LAW_LINEAR_COULOMB = 0
"""Linear normal spring, incremental tangential spring, Coulomb cap: params [k_n, k_t, μ]."""


class ContactLaw:
    """Base of the law records (see the module docstring); subclasses are frozen dataclasses.

    ``bounds``: {parameter: (low, high, low_open)}, checked by :func:`check_range`.
    """

    code: ClassVar[int]
    name: ClassVar[str]
    bounds: ClassVar[dict]

    def __post_init__(self):
        for name in self.param_names():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ValueError(f"{self.name}.{name} = {value!r} is not a real number")
            low, high, low_open = self.bounds[name]
            check_range(f"{self.name}.{name}", value, low, high, low_open=low_open)

    @classmethod
    def param_names(cls) -> tuple[str, ...]:
        """The parameters, in the order of :meth:`array`."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.init)

    def array(self) -> np.ndarray:
        """The float array the kernels read."""
        return np.array([getattr(self, name) for name in self.param_names()], dtype=np.float64)

    def to_dict(self) -> dict:
        """The parameters by name (and ``"law"`` unless this is :data:`DEFAULT_LAW`)."""
        data = {name: getattr(self, name) for name in self.param_names()}
        if type(self) is not DEFAULT_LAW:
            data["law"] = self.name
        return data

    def stiffness(self) -> tuple[float, float]:
        """(k_n, k_t) of the stiffest branch (sticking), for the stable step and t_c."""
        raise NotImplementedError

    def contact_time(self) -> float:
        """t_c = π √(m_eff / k_eff) of a binary contact between unit masses."""
        kn, kt = self.stiffness()
        return math.pi * math.sqrt(0.5 / max(kn, 2.0 * kt))

    def sticking(self) -> ContactLaw:
        """The law on its sticking branch (no slip: the elastic tangent)."""
        raise NotImplementedError

    def normal_force_probe(self) -> ContactLaw:
        """A variant whose tangential force, capped from a huge committed spring, is f_n."""
        raise NotImplementedError

    def slip_limit(self, fn):
        """The largest |f_t| at normal force ``fn`` (inf: the law never slides)."""
        raise NotImplementedError


@dataclass(frozen=True)
class LinearCoulomb(ContactLaw):
    """Linear spring contact with Coulomb friction (per unit thickness).

    kn : normal stiffness k_n > 0;  kt : tangential stiffness k_t >= 0;
    mu : friction coefficient μ >= 0 (inf: no slip).
    """

    name: ClassVar[str] = "linear_coulomb"
    bounds: ClassVar[dict] = {
        "kn": (0.0, math.inf, True),
        "kt": (0.0, math.inf, False),
        "mu": (0.0, math.inf, False),
    }

    kn: float = 1.0e5
    kt: float = 5.0e4
    mu: float = 0.5
    # a field, not a ClassVar, so that dataclasses.asdict(RelaxParams) includes the code
    code: int = field(default=LAW_LINEAR_COULOMB, init=False)

    @classmethod
    def from_spec(cls, kn: float = 1.0e5, kt: float | None = None, mu: float = 0.5):
        """The law of a job or command line: k_t defaults to k_n / 2."""
        return cls(kn=kn, kt=kn / 2 if kt is None else kt, mu=mu)

    def stiffness(self) -> tuple[float, float]:
        return self.kn, self.kt

    def sticking(self) -> LinearCoulomb:
        return dataclasses.replace(self, mu=math.inf)

    def normal_force_probe(self) -> LinearCoulomb:
        return dataclasses.replace(self, mu=1.0)

    def slip_limit(self, fn):
        return self.mu * fn


LAWS: dict[str, type[ContactLaw]] = {LinearCoulomb.name: LinearCoulomb}
"""The registry: every law by name."""

LAWS_BY_CODE: dict[int, type[ContactLaw]] = {law.code: law for law in LAWS.values()}

DEFAULT_LAW = LinearCoulomb


def law_class(name: str) -> type[ContactLaw]:
    """The record of the law ``name`` (ValueError naming the known laws)."""
    try:
        return LAWS[name]
    except (KeyError, TypeError):
        raise ValueError(f"contact law {name!r} is not one of {sorted(LAWS)}") from None


def law_from_dict(data: dict) -> ContactLaw:
    """The law of a :meth:`ContactLaw.to_dict` dict (no ``"law"``: :data:`DEFAULT_LAW`)."""
    if not isinstance(data, dict):
        raise ValueError(f"contact law: expected a dict of parameters, got {data!r}")
    data = dict(data)
    cls = law_class(data.pop("law", DEFAULT_LAW.name))
    unknown = sorted(set(data) - set(cls.param_names()))
    if unknown:
        raise ValueError(
            f"contact law {cls.name}: unknown parameter(s) {unknown}; "
            f"its parameters are {list(cls.param_names())}"
        )
    return cls(**data)


def law_from_array(code: int, params) -> ContactLaw:
    """The law of a kernel code and parameter array (the inverse of :meth:`ContactLaw.array`)."""
    try:
        cls = LAWS_BY_CODE[int(code)]
    except KeyError:
        raise ValueError(
            f"contact law code {code!r} is not one of {sorted(LAWS_BY_CODE)}"
        ) from None
    values = [float(v) for v in np.asarray(params, dtype=np.float64).ravel()]
    names = cls.param_names()
    if len(values) != len(names):
        raise ValueError(
            f"contact law {cls.name}: {len(values)} parameters given, expected {list(names)}"
        )
    return cls(**dict(zip(names, values, strict=True)))


# ---------------------------------------------------------------- the laws in the kernels
# numba dispatches on the law code inside compiled code: these three functions are the only
# dispatch points, and they live here so that a law is one file (inlined into the kernel:
# as calls they cost it ~15 %, bench/bench_kernel.py)
@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def law_force(law, params, delta, du_t, spring):
    """(f_n, f_t) of the law ``law`` at overlap δ > 0, tangential increment Δu_t and the
    committed spring f_t⁰ (zero forces for an unknown code).

    ``LAW_LINEAR_COULOMB`` (params [k_n, k_t, μ]): f_n = k_n δ, f_t = f_t⁰ − k_t Δu_t
    clipped to |f_t| <= μ f_n.
    """
    if law == LAW_LINEAR_COULOMB:
        fn = params[0] * delta
        ft = spring - params[1] * du_t
        cap = params[2] * fn
        if ft > cap:
            ft = cap
        elif ft < -cap:
            ft = -cap
        return fn, ft
    return 0.0, 0.0


BRANCH_AUTO = 0
"""The contact slides when its trial force is at the Coulomb limit (:func:`law_tangent`)."""
BRANCH_STICK = 1
"""The contact sticks (μ = ∞: the elastic branch)."""
BRANCH_SLIDE = 2
"""The contact slides (its tangential force follows the normal one)."""


@njit(cache=True, nogil=True, error_model="numpy", inline="always")
def law_tangent(law, params, delta, du_t, spring, slip_tol, branch):
    """The consistent stiffness of :func:`law_force` at (δ, Δu_t, f_t⁰): the derivatives
    (∂f_n/∂δ, ∂f_n/∂Δu_t, ∂f_t/∂δ, ∂f_t/∂Δu_t) and whether the contact slides.

    ``branch``: :data:`BRANCH_AUTO` — the branch of the trial force: a contact slides when
    |f_t⁰ − k_t Δu_t| >= μ f_n (1 − slip_tol), then its tangential force follows the normal
    one; :data:`BRANCH_STICK` — the elastic branch (μ = ∞); :data:`BRANCH_SLIDE` — the slip
    branch with the sign of the trial force.

    ``LAW_LINEAR_COULOMB``: sticking (k_n, 0, 0, −k_t); sliding (k_n, 0, s μ k_n, 0) with
    s = sgn(f_t), the non-symmetric slip tangent (Wriggers, Computational Contact
    Mechanics, 2nd ed., §5.2: the return map of Coulomb's law).
    """
    dfn_ddelta = 0.0
    dfn_du = 0.0
    dft_ddelta = 0.0
    dft_du = 0.0
    slides = False
    if law == LAW_LINEAR_COULOMB:
        kn = params[0]
        dfn_ddelta = kn
        ft = spring - params[1] * du_t
        cap = params[2] * kn * delta
        if branch == BRANCH_SLIDE or (branch == BRANCH_AUTO and abs(ft) >= cap * (1.0 - slip_tol)):
            slides = True
            dft_ddelta = params[2] * kn if ft >= 0.0 else -params[2] * kn
        else:
            dft_du = -params[1]
    return dfn_ddelta, dfn_du, dft_ddelta, dft_du, slides


@njit(cache=True, nogil=True, error_model="numpy")
def law_stiffness(law, params):
    """(k_n, k_t) of the law's stiffest (sticking) branch, for :func:`stiffness_rows`
    (as ``ContactLaw.stiffness`` of the record)."""
    if law == LAW_LINEAR_COULOMB:
        return params[0], params[1]
    return 0.0, 0.0
