"""Quasi-static load paths of a single RVE: a sequence of deformation gradients."""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from micro_worker.dem.relax import RelaxParams, describe_status, relax
from micro_worker.dem.state import RVEState


class PathFormatError(ValueError):
    """A load-path file cannot be read."""


def simple_shear_path(gamma: float, steps: int) -> np.ndarray:
    """F_k = [[1, γ_k], [0, 1]], γ_k = k γ / steps, k = 0..steps (index 0: unloaded)."""
    if steps < 1:
        raise ValueError(f"steps = {steps}: must be >= 1")
    if not np.isfinite(gamma):
        raise ValueError(f"gamma = {gamma}: must be finite")
    path = np.repeat(np.eye(2)[None], steps + 1, axis=0)
    path[:, 0, 1] = np.linspace(0.0, gamma, steps + 1)
    return path


F_COLUMNS = ("F11", "F12", "F21", "F22")
"""The columns of a path file without a header line, in this order."""

STRESS_COLUMNS = ("sigma11", "sigma12", "sigma22", "P11", "P12", "P22")
"""Stress columns a path file's header may name (a mixed path, :mod:`micro_worker.dem.mixed`):
the Cauchy stress σ or the first Piola–Kirchhoff stress P, tension positive."""

PATH_COLUMNS = F_COLUMNS + STRESS_COLUMNS
"""Every column name a path file's header may use."""
_NAME = re.compile(r"^[A-Za-z]+[0-9]{2}$")


@dataclass(frozen=True)
class PathTable:
    """The rows of a path file: ``names`` (the header's column names, None without a header:
    then :data:`F_COLUMNS`), ``header_line`` (its line number, 0 without one) and ``rows``, a
    list of (line number, values)."""

    source: str
    names: tuple | None
    header_line: int
    rows: list

    @property
    def columns(self) -> tuple:
        return self.names if self.names is not None else F_COLUMNS

    def where(self, line: int, col: int | None = None) -> str:
        """``"FILE: line L"`` (and ``", column C (NAME)"``) for an error message."""
        out = f"{self.source}: line {line}"
        if col is not None:
            out += f", column {col + 1} ({self.columns[col]})"
        return out


def _tokens(text: str) -> list:
    return text.replace(",", " ").split()


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def read_path_table(path) -> PathTable:
    """Read a path file into a :class:`PathTable`: values comma or blank separated, ``#``
    starts a comment. The header line is the first line before any row that names the columns:
    an uncommented line none of whose tokens is a number, or a comment line
    (``# F11 F12 sigma22``) whose every token looks like a column name (letters and two
    digits) and one of which is in :data:`PATH_COLUMNS` (other comments are skipped). Its
    names must be :data:`PATH_COLUMNS`, each once; every row must have one value per column
    (4 without a header) and the values must be finite numbers. PathFormatError names the
    file, the line and the column."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise PathFormatError(f"{path}: cannot read path file ({exc})") from None
    table = PathTable(str(path), None, 0, [])
    names = None
    for k, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        comment = stripped.startswith("#")
        body = stripped.lstrip("#") if comment else stripped
        cols = _tokens(body.split("#", 1)[0])
        if not cols:
            continue
        if names is None and not table.rows:
            # a comment is the header when its tokens all look like column names and one is
            # (so that `# F11 F12 sgma22` is refused naming the typo, `# run01` is a comment)
            if (
                comment
                and all(_NAME.match(c) for c in cols)
                and any(c in PATH_COLUMNS for c in cols)
            ):
                names = cols
            elif not comment and not any(_is_number(c) for c in cols):
                names = cols
            if names is not None:
                table = PathTable(str(path), _check_names(path, k, names), k, [])
                continue
        if comment:
            continue
        expected = table.columns
        if len(cols) != len(expected):
            raise PathFormatError(
                f"{table.where(k)}: expected {len(expected)} values {' '.join(expected)}"
                + (f" (the header of line {table.header_line})" if table.names else "")
                + f", got {len(cols)}"
            )
        values = []
        for c, token in enumerate(cols):
            try:
                v = float(token)
            except ValueError:
                raise PathFormatError(f"{table.where(k, c)}: {token!r} is not a number") from None
            if not math.isfinite(v):
                raise PathFormatError(f"{table.where(k, c)}: {token!r} is not finite")
            values.append(v)
        table.rows.append((k, values))
    if not table.rows:
        raise PathFormatError(f"{path}: no rows of values found")
    return table


def _check_names(path, line, names) -> tuple:
    seen = {}
    for c, name in enumerate(names):
        if name not in PATH_COLUMNS:
            raise PathFormatError(
                f"{path}: line {line}, column {c + 1}: unknown column name {name!r}; "
                f"admissible: {' '.join(PATH_COLUMNS)}"
            )
        pair = name[-2:]
        if pair in seen:
            raise PathFormatError(
                f"{path}: line {line}, column {c + 1}: component {pair} named twice "
                f"({seen[pair]} and {name})"
            )
        seen[pair] = name
    return tuple(names)


def load_path_file(path) -> np.ndarray:
    """Read a path of deformation gradients: one ``F11 F12 F21 F22`` per line
    (comma or blank separated, ``#`` comments); F = I is prepended when the first
    line is not the identity.

    A header line (:func:`read_path_table`) may name the four F columns in another order,
    or only F11 F12 F22 (then F21 = 0); a header naming a stress column is a mixed path
    (:func:`micro_worker.dem.mixed.load_mixed_path`) and refused here."""
    return path_from_table(read_path_table(path))


def path_from_table(table: PathTable) -> np.ndarray:
    """The deformation gradients of a :class:`PathTable` without stress columns."""
    names = table.columns
    stress = [n for n in names if n in STRESS_COLUMNS]
    if stress:
        raise PathFormatError(
            f"{table.where(table.header_line)}: the header names stress columns "
            f"({' '.join(stress)}): a mixed path (micro_worker.dem.mixed.load_mixed_path)"
        )
    missing = [n for n in ("F11", "F12", "F22") if n not in names]
    if missing:
        raise PathFormatError(
            f"{table.where(table.header_line)}: no column {' '.join(missing)}; a path of "
            f"deformation gradients names {' '.join(F_COLUMNS)} (F21 may be left out: 0)"
        )
    rows = []
    for k, values in table.rows:
        comp = dict(zip(names, values, strict=True))
        F = np.array([[comp["F11"], comp["F12"]], [comp.get("F21", 0.0), comp["F22"]]])
        if np.linalg.det(F) <= 0:
            raise PathFormatError(f"{table.where(k)}: F must be finite with det(F) > 0")
        rows.append(F)
    if not np.allclose(rows[0], np.eye(2)):
        rows.insert(0, np.eye(2))
    return np.array(rows)


@dataclass
class PathResult:
    """Response along a path; index 0 is the initial (unloaded) state.

    ``iterations[k]`` sums the iterations of all attempts of increment k (failed
    attempts included); ``substeps[k]`` is the number of sub-increments it was
    finally relaxed in (1: no cut-back) and ``cutbacks`` the total count of failed
    attempts that were halved.
    """

    F: list = field(default_factory=list)
    sigma: list = field(default_factory=list)
    P: list = field(default_factory=list)
    contacts: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    unbalanced: list = field(default_factory=list)
    sigma_contacts: list = field(default_factory=list)
    constraint_violation: list = field(default_factory=list)
    substeps: list = field(default_factory=list)
    cutbacks: int = 0
    status: str = "done"
    message: str = ""
    wall_s: float = 0.0
    final_state: RVEState | None = None

    def to_json(self) -> dict:
        return {
            "gamma": [float(F[0][1]) for F in self.F],
            "F": self.F,
            "sigma": self.sigma,
            "P": self.P,
            "contacts": self.contacts,
            "iterations": self.iterations,
            "unbalanced": self.unbalanced,
            "sigma_contacts": self.sigma_contacts,
            "constraint_violation": self.constraint_violation,
            "substeps": self.substeps,
            "cutbacks": self.cutbacks,
            "status": self.status,
            "message": self.message,
            "wall_s": self.wall_s,
        }


def relax_increment(
    state: RVEState, F: np.ndarray, params: RelaxParams, frame=None, max_cutbacks: int = 0
):
    """Relax from ``state`` (at F₀ = state.F) to ``F``, halving the step on failure.

    A failed relaxation (any status flag) of the sub-increment F_a → F_b is retried
    as F_a → ½(F_a + F_b) → F_b, down to 2^-max_cutbacks of the increment; the
    sub-increments are interpolated linearly in F (det F > 0 stays true on the
    segment for the paths used here and is checked by ``relax``).

    Returns (result, iterations, fractions, cutbacks): the last sub-increment's
    :class:`RelaxResult` (a failure if the floor was reached), the iterations of
    all attempts, the end points s of the sub-increments relaxed (F₀ + s (F − F₀),
    the last is 1 on success) and the number of halvings.
    """
    F0 = np.asarray(state.F, dtype=np.float64)
    F = np.asarray(F, dtype=np.float64)
    # stack of (fraction start, fraction end, depth) still to relax, in order
    pending = [(0.0, 1.0, 0)]
    current = state
    iterations = 0
    fractions = []
    cutbacks = 0
    res = None
    while pending:
        a, b, depth = pending.pop()
        target = F0 + b * (F - F0)
        res = relax(current, target, params, frame=frame)
        iterations += res.iterations
        if res.converged:
            current = res.state
            fractions.append(b)
            continue
        if depth >= max_cutbacks:
            break
        cutbacks += 1
        mid = 0.5 * (a + b)
        pending.append((mid, b, depth + 1))
        pending.append((a, mid, depth + 1))
    return res, iterations, fractions, cutbacks


def run_path(
    state: RVEState,
    path: np.ndarray,
    params: RelaxParams,
    on_step=None,
    frame=None,
    max_cutbacks: int = 0,
) -> PathResult:
    """Relax ``state`` along ``path`` (path[0] must be ``state.F``).

    ``frame``: the boundary frame of a framed aggregate (``params.boundary.bc``
    D, P or S); None for the periodic cell.  ``max_cutbacks``: an increment whose
    relaxation fails is halved, recursively, up to this many times
    (:func:`relax_increment`); 0 = no cut-back.

    The first entry relaxes the initial state at path[0] (it is normally
    already in equilibrium).  Stops at the first increment that fails even at the
    smallest sub-increment and reports it in ``status``/``message``; the results
    up to it are kept.
    """
    t0 = time.perf_counter()
    out = PathResult()
    current = state
    for k, F in enumerate(path):
        res, iterations, fractions, cutbacks = relax_increment(
            current, F, params, frame=frame, max_cutbacks=max_cutbacks
        )
        out.cutbacks += cutbacks
        if not res.converged:
            out.status = "failed"
            out.message = (
                f"increment {k} (F = {F.tolist()}) did not converge: "
                f"{', '.join(describe_status(res.status))} after {res.iterations} "
                f"iterations, unbalanced ratio {res.unbalanced:.3g}"
                + (
                    f", after {cutbacks} cut-backs (floor 2^-{max_cutbacks} of the increment)"
                    if max_cutbacks
                    else ""
                )
            )
            break
        current = res.state
        out.F.append(F.tolist())
        out.sigma.append(res.sigma.tolist())
        out.P.append(res.P.tolist())
        out.contacts.append(res.n_contacts)
        out.iterations.append(iterations)
        out.unbalanced.append(res.unbalanced)
        out.sigma_contacts.append(res.sigma_contacts.tolist())
        out.constraint_violation.append(res.constraint_violation)
        out.substeps.append(len(fractions))
        if on_step is not None:
            on_step(k, res)
    out.wall_s = time.perf_counter() - t0
    out.final_state = current
    return out
