"""Immutable RVE state and its exact HDF5 (de)serialization.

The state is everything a relaxation needs to continue a load path: particle
geometry and kinematics, the periodic cell, the current deformation gradient
and the contact history (one tangential spring per touching pair).  It holds
no solver settings; those live in :class:`micro_worker.dem.relax.RelaxParams`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

FORMAT_VERSION = 2
"""Version of the HDF5 layout written by :func:`save_state` (1: disks only; still read)."""

_ARRAY_FIELDS = {
    # name: (dtype, trailing shape, per-particle or per-contact)
    "positions": (np.float64, (2,), "particle"),
    "rotations": (np.float64, (), "particle"),
    "radii": (np.float64, (), "particle"),
    "masses": (np.float64, (), "particle"),
    "inertias": (np.float64, (), "particle"),
    "contact_pairs": (np.int64, (2,), "contact"),
    "contact_spring": (np.float64, (), "contact"),
    "contact_normal": (np.float64, (2,), "contact"),
    "semi_minor": (np.float64, (), "particle"),
    "contact_offset": (np.float64, (), "contact"),
}
_ADDED_IN_V2 = ("semi_minor", "contact_offset")


class StateFormatError(ValueError):
    """An HDF5 group or an array set does not describe a valid :class:`RVEState`."""


def _frozen(array, dtype):
    out = np.array(array, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class RVEState:
    """State of a periodic 2D particle aggregate (per unit thickness).

    Attributes
    ----------
    positions : (n, 2) float
        Current particle centres x_i, wrapped into the current cell h = F H.
    rotations : (n,) float
        Particle rotations θ_i (rad, counter-clockwise positive).
    radii : (n,) float
        Disk radii r_i; for ellipses the semi-major axes a_i (bounding radii).
    semi_minor : (n,) float
        Semi-minor axes b_i <= a_i (equal to ``radii`` for disks, the default).
        An ellipse's major axis makes the angle ``rotations[i]`` with x.
    masses, inertias : (n,) float
        Physical mass and polar moment of inertia per unit thickness
        (ρ π r², ½ m r²).  The relaxation uses fictitious ones instead.
    H : (2, 2) float
        Reference cell matrix; its columns are the cell vectors L_1, L_2.
    F : (2, 2) float
        Current deformation gradient; the current cell is h = F H.
    contact_pairs : (m, 2) int
        Touching pairs (i, j) with i < j, sorted lexicographically.
    contact_spring : (m,) float
        Tangential spring force f_t of each touching pair along t = ẑ × n.
    contact_normal : (m, 2) float
        Unit normal n (from i to j) at which the spring was last updated;
        the next increment measures the rotation of the contact from it.
    contact_offset : (m,) float
        Tangential component d·t of the branch vector at that update (0 for disks,
        whose branch vector is along n).

    All arrays are read-only copies, so a state can be shared freely.
    """

    positions: np.ndarray
    rotations: np.ndarray
    radii: np.ndarray
    masses: np.ndarray
    inertias: np.ndarray
    H: np.ndarray
    F: np.ndarray
    contact_pairs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    contact_spring: np.ndarray = field(default_factory=lambda: np.zeros(0))
    contact_normal: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    semi_minor: np.ndarray | None = None
    contact_offset: np.ndarray | None = None

    def __post_init__(self):
        if self.semi_minor is None:
            object.__setattr__(self, "semi_minor", np.asarray(self.radii, dtype=np.float64))
        if self.contact_offset is None:
            object.__setattr__(self, "contact_offset", np.zeros(np.shape(self.contact_spring)[0]))
        for name, (dtype, _, _) in _ARRAY_FIELDS.items():
            object.__setattr__(self, name, _frozen(getattr(self, name), dtype))
        for name in ("H", "F"):
            object.__setattr__(self, name, _frozen(getattr(self, name), np.float64))
        _validate(self)

    # ------------------------------------------------------------------ derived
    @property
    def n_particles(self) -> int:
        return self.radii.shape[0]

    @property
    def cell(self) -> np.ndarray:
        """Current cell matrix h = F H (columns are the current cell vectors)."""
        return self.F @ self.H

    @property
    def reference_volume(self) -> float:
        """|V| = det H (area per unit thickness)."""
        return float(np.linalg.det(self.H))

    @property
    def volume(self) -> float:
        """|v| = det(F) |V|."""
        return float(np.linalg.det(self.F) * np.linalg.det(self.H))

    @property
    def is_disk(self) -> np.ndarray:
        """(n,) bool: particles that are disks (b = a)."""
        return self.semi_minor == self.radii

    @property
    def packing_fraction(self) -> float:
        return float(np.pi * np.sum(self.radii * self.semi_minor) / self.volume)

    def replace(self, **changes) -> RVEState:
        """Return a copy with some fields replaced (the original is unchanged)."""
        values = {name: getattr(self, name) for name in (*_ARRAY_FIELDS, "H", "F")}
        values.update(changes)
        return RVEState(**values)

    def equals(self, other: RVEState) -> bool:
        """Bitwise equality of every field."""
        return all(
            np.array_equal(getattr(self, name), getattr(other, name))
            and getattr(self, name).dtype == getattr(other, name).dtype
            for name in (*_ARRAY_FIELDS, "H", "F")
        )


def ellipse_state(positions, semi_major, semi_minor, angles, H, density=1.0) -> RVEState:
    """Contact-free ellipses (a, b, orientation angle): m = ρπab, I = m (a² + b²)/4."""
    a = np.asarray(semi_major, dtype=np.float64)
    b = np.asarray(semi_minor, dtype=np.float64)
    masses = density * np.pi * a * b
    return RVEState(
        positions=np.asarray(positions, dtype=np.float64),
        rotations=np.asarray(angles, dtype=np.float64),
        radii=a,
        masses=masses,
        inertias=0.25 * masses * (a * a + b * b),
        H=np.asarray(H, dtype=np.float64),
        F=np.eye(2),
        semi_minor=b,
    )


def disk_state(positions, radii, H, density=1.0, F=None, rotations=None) -> RVEState:
    """Build a contact-free state of disks with physical masses m = ρπr², I = ½mr²."""
    radii = np.asarray(radii, dtype=np.float64)
    masses = density * np.pi * radii**2
    n = radii.shape[0]
    return RVEState(
        positions=np.asarray(positions, dtype=np.float64),
        rotations=np.zeros(n) if rotations is None else rotations,
        radii=radii,
        masses=masses,
        inertias=0.5 * masses * radii**2,
        H=np.asarray(H, dtype=np.float64),
        F=np.eye(2) if F is None else F,
    )


def _validate(state: RVEState) -> None:
    n = state.positions.shape[0] if state.positions.ndim == 2 else -1
    m = state.contact_pairs.shape[0] if state.contact_pairs.ndim == 2 else -1
    for name, (_, trailing, kind) in _ARRAY_FIELDS.items():
        arr = getattr(state, name)
        count = n if kind == "particle" else m
        expected = (count,) + trailing
        if arr.shape != expected:
            source = "positions" if kind == "particle" else "contact_pairs"
            raise StateFormatError(
                f"{name}: shape {arr.shape}, expected {expected} ({count} {kind}s from {source!r})"
            )
    for name in ("H", "F"):
        if getattr(state, name).shape != (2, 2):
            raise StateFormatError(f"{name}: shape {getattr(state, name).shape}, expected (2, 2)")
    if n < 1:
        raise StateFormatError("radii: at least one particle is required")
    for name in (
        "positions",
        "rotations",
        "radii",
        "masses",
        "inertias",
        "H",
        "F",
        "contact_spring",
        "contact_normal",
        "semi_minor",
        "contact_offset",
    ):
        if not np.all(np.isfinite(getattr(state, name))):
            raise StateFormatError(f"{name}: contains NaN or infinite values")
    if np.any(state.radii <= 0):
        raise StateFormatError("radii: must be > 0")
    if np.any(state.semi_minor <= 0) or np.any(state.semi_minor > state.radii):
        raise StateFormatError("semi_minor: must satisfy 0 < b <= a (radii)")
    if np.any(state.masses <= 0) or np.any(state.inertias <= 0):
        raise StateFormatError("masses, inertias: must be > 0")
    if np.linalg.det(state.H) <= 0:
        raise StateFormatError("H: det(H) must be > 0 (right-handed, non-degenerate cell)")
    if np.linalg.det(state.F) <= 0:
        raise StateFormatError("F: det(F) must be > 0")
    if m:
        pairs = state.contact_pairs
        if pairs.min() < 0 or pairs.max() >= n or np.any(pairs[:, 0] >= pairs[:, 1]):
            raise StateFormatError(f"contact_pairs: need 0 <= i < j < {n}")
        keys = pairs[:, 0] * n + pairs[:, 1]
        if np.any(np.diff(keys) <= 0):
            raise StateFormatError("contact_pairs: must be sorted and unique")


# ---------------------------------------------------------------------- HDF5
def save_state(group, state: RVEState) -> None:
    """Write ``state`` into an (empty) h5py group; reading it back is bitwise exact.

    Layout: one dataset per field (names as in :class:`RVEState`) and the
    attributes ``format = "fe2dem.RVEState"`` and ``format_version``.
    """
    group.attrs["format"] = "fe2dem.RVEState"
    group.attrs["format_version"] = FORMAT_VERSION
    for name in (*_ARRAY_FIELDS, "H", "F"):
        if name in group:
            del group[name]
        group.create_dataset(name, data=getattr(state, name))


def _in_file(read):
    """Prefix a StateFormatError of ``read(group, ...)`` with the HDF5 file's name."""

    @functools.wraps(read)
    def wrapper(group, *args, **kwargs):
        try:
            return read(group, *args, **kwargs)
        except StateFormatError as exc:
            filename = getattr(getattr(group, "file", None), "filename", None)
            if filename is None or str(exc).startswith(filename):
                raise
            raise StateFormatError(f"{filename}: {exc}") from None

    return wrapper


@_in_file
def load_state(group) -> RVEState:
    """Read a state written by :func:`save_state`.

    Raises
    ------
    StateFormatError
        If the group is missing a dataset or attribute, has another format
        version, or holds arrays of the wrong shape, dtype or values.
    """
    if group is None:
        raise StateFormatError("RVE state group is missing")
    fmt = group.attrs.get("format")
    if isinstance(fmt, bytes):
        fmt = fmt.decode()
    if fmt != "fe2dem.RVEState":
        raise StateFormatError(
            f"group {group.name!r}: attribute 'format' is {fmt!r}, expected 'fe2dem.RVEState'"
        )
    version = group.attrs.get("format_version")
    if version not in (1, FORMAT_VERSION):
        raise StateFormatError(
            f"group {group.name!r}: format_version {version!r}, "
            f"this code reads versions 1 and {FORMAT_VERSION}"
        )
    values = {}
    for name in (*_ARRAY_FIELDS, "H", "F"):
        if version == 1 and name in _ADDED_IN_V2:
            continue  # disks: the defaults (b = a, zero offsets)
        if name not in group:
            raise StateFormatError(f"group {group.name!r}: dataset {name!r} is missing")
        data = group[name][()]
        expected = _ARRAY_FIELDS[name][0] if name in _ARRAY_FIELDS else np.float64
        if np.asarray(data).dtype != expected:
            raise StateFormatError(
                f"dataset {name!r}: dtype {np.asarray(data).dtype}, expected {np.dtype(expected)}"
            )
        values[name] = data
    return RVEState(**values)


PACKED_FORMAT_VERSION = 2
_PER_STATE_DTYPE = np.dtype(
    [
        ("n_particles", np.int64),
        ("n_contacts", np.int64),
        ("H", np.float64, (2, 2)),
        ("F", np.float64, (2, 2)),
    ]
)


def _table_dtype(per: str) -> np.dtype:
    return np.dtype(
        [
            (name, dtype, trailing)
            for name, (dtype, trailing, kind) in _ARRAY_FIELDS.items()
            if kind == per
        ]
    )


_TABLE_DTYPES = {"particle": _table_dtype("particle"), "contact": _table_dtype("contact")}


def save_states(group, states) -> None:
    """Write several states into an (empty) h5py group as three compound tables.

    ``particles`` and ``contacts`` hold the per-particle and per-contact fields of the k
    states one after another (one column per field); ``rves`` holds per state its particle
    and contact counts (state i owns the rows after those of states 0 … i − 1) and its H
    and F (2 × 2). Three datasets whatever k is: HDF5's cost is per dataset (about 0.2 ms
    each here), so a batch of states costs about what one state costs, and a dozen
    separate arrays would cost four times as much. Reading back is bitwise exact.
    """
    states = list(states)
    group.attrs["format"] = "fe2dem.RVEStates"
    group.attrs["format_version"] = PACKED_FORMAT_VERSION
    group.attrs["count"] = len(states)
    per_state = np.zeros(len(states), _PER_STATE_DTYPE)
    per_state["n_particles"] = [s.n_particles for s in states]
    per_state["n_contacts"] = [s.contact_pairs.shape[0] for s in states]
    for name in ("H", "F"):
        per_state[name] = np.array([getattr(s, name) for s in states]).reshape(-1, 2, 2)
    group.create_dataset("rves", data=per_state)
    for per, counts in (
        ("particle", per_state["n_particles"]),
        ("contact", per_state["n_contacts"]),
    ):
        table = np.zeros(int(counts.sum()), _TABLE_DTYPES[per])
        for name in table.dtype.names:
            if states:
                table[name] = np.concatenate([getattr(s, name) for s in states])
        group.create_dataset(f"{per}s", data=table)


def _packed_v1_columns(group):
    """Version 1 (one dataset per field, offsets stored): (count, offsets, columns, H, F)."""
    count = int(group.attrs["count"])
    offsets = {k: np.array(group[f"{k}_offsets"]) for k in ("particle", "contact")}
    columns = {name: group[name] for name in _ARRAY_FIELDS}
    for name, (dtype, _, per) in _ARRAY_FIELDS.items():
        if columns[name].dtype != dtype or columns[name].shape[0] != offsets[per][-1]:
            raise StateFormatError(
                f"group {group.name!r}: dataset {name!r} does not match "
                f"the offsets or has dtype {columns[name].dtype}"
            )
    return count, offsets, columns, group["H"], group["F"]


def _packed_v2_columns(group):
    """Version 2 (three compound tables): (count, offsets, columns, H, F)."""
    count = int(group.attrs["count"])
    per_state = group["rves"][()]
    tables = {per: group[f"{per}s"][()] for per in _TABLE_DTYPES}
    for name, data in (("rves", per_state), *((f"{p}s", t) for p, t in tables.items())):
        expected = _PER_STATE_DTYPE if name == "rves" else _TABLE_DTYPES[name[:-1]]
        if data.dtype.names != expected.names or any(
            data.dtype[field] != expected[field] for field in expected.names
        ):
            raise StateFormatError(
                f"group {group.name!r}: table {name!r} has columns "
                f"{data.dtype}, expected {expected}"
            )
    if per_state.shape != (count,):
        raise StateFormatError(
            f"group {group.name!r}: table 'rves' has {per_state.shape[0]} rows for {count} states"
        )
    offsets = {}
    for per, key in (("particle", "n_particles"), ("contact", "n_contacts")):
        offsets[per] = np.concatenate([[0], np.cumsum(per_state[key])])
        if np.any(per_state[key] < 0) or offsets[per][-1] != tables[per].shape[0]:
            raise StateFormatError(
                f"group {group.name!r}: the {per} counts of 'rves' do not "
                f"match the {tables[per].shape[0]} rows of '{per}s'"
            )
    columns = {name: tables[per][name] for name, (_, _, per) in _ARRAY_FIELDS.items()}
    return count, offsets, columns, per_state["H"], per_state["F"]


@_in_file
def load_states(group, indices=None) -> list[RVEState]:
    """Read the states ``indices`` (default: all) written by :func:`save_states`
    (format version 2, or version 1: one dataset per field).

    Raises StateFormatError for another format, a missing dataset or column, inconsistent
    counts or an index out of range.
    """
    fmt = group.attrs.get("format")
    if isinstance(fmt, bytes):
        fmt = fmt.decode()
    version = group.attrs.get("format_version")
    if isinstance(version, np.integer):
        version = int(version)
    if fmt != "fe2dem.RVEStates" or version not in (1, PACKED_FORMAT_VERSION):
        raise StateFormatError(
            f"group {group.name!r}: not an fe2dem.RVEStates group of "
            f"version 1 or {PACKED_FORMAT_VERSION} (format {fmt!r}, "
            f"version {version!r})"
        )
    try:
        reader = _packed_v1_columns if version == 1 else _packed_v2_columns
        count, offsets, columns, H, F = reader(group)
    except KeyError as exc:
        raise StateFormatError(f"group {group.name!r}: {exc}") from None
    for kind, off in offsets.items():
        if off.shape != (count + 1,) or off[0] != 0 or np.any(np.diff(off) < 0):
            raise StateFormatError(f"group {group.name!r}: malformed {kind}_offsets")
    if H.shape != (count, 2, 2) or F.shape != (count, 2, 2):
        raise StateFormatError(f"group {group.name!r}: H and F must be ({count}, 2, 2)")
    indices = list(range(count) if indices is None else indices)
    for i in indices:
        if not 0 <= i < count:
            raise StateFormatError(f"group {group.name!r}: state {i} of {count} requested")
    if version == 1:
        # a few states out of many: read only their rows; otherwise everything at once
        if len(indices) * 4 >= count:
            columns = {name: d[()] for name, d in columns.items()}
            H, F = H[()], F[()]
    out = []
    for i in indices:
        values = {}
        for name, (_, _, per) in _ARRAY_FIELDS.items():
            a, b = offsets[per][i], offsets[per][i + 1]
            values[name] = columns[name][a:b]
        out.append(RVEState(H=H[i], F=F[i], **values))
    return out


def rattler_threshold(friction: float) -> int:
    """The fewest contacts that hold a disk in 2D: d + 1 = 3 without friction, 2 with (a
    frictional contact also carries a tangential force)."""
    return 3 if friction == 0.0 else 2


def rattler_mask(state: RVEState, min_contacts: int = 3) -> np.ndarray:
    """True for rattlers: particles left with < ``min_contacts`` contacts after
    iteratively discarding the contacts of rattlers (d + 1 = 3 in 2D, frictionless)."""
    return pair_rattlers(state.contact_pairs, state.n_particles, min_contacts)


def pair_rattlers(pairs: np.ndarray, n: int, min_contacts: int = 3) -> np.ndarray:
    """:func:`rattler_mask` of a contact list ``pairs`` (K, 2) over ``n`` particles."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    alive = np.ones(len(pairs), bool)
    rattler = np.zeros(n, bool)
    while True:
        counts = np.bincount(pairs[alive].ravel(), minlength=n)
        new = (~rattler) & (counts < min_contacts)
        if not new.any():
            return rattler
        rattler |= new
        alive &= ~(rattler[pairs[:, 0]] | rattler[pairs[:, 1]])
