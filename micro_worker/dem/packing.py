"""Dense periodic disk packings: generation by isotropic compression, CSV input.

Generation follows the standard protocol (e.g. O'Hern et al., PRE 68 (2003)
011306; Agnolin & Roux, PRE 76 (2007) 061302): random centres in a dilute
periodic cell, then isotropic compression with energy minimization at each
stage until the pressure reaches the target.  Frictionless compression (the
default) gives the densest random state; friction is then switched on by the
contact law of the run that uses the packing (the springs start at zero).
Compression with a friction coefficient μ_g > 0 (``friction``) jams the
grains at a lower packing fraction, the looser the larger μ_g (the usual way
to prepare loose samples, Agnolin & Roux 2007 for spheres; measured values for
these disks in docs/micro-model.md, "Packing generation"); the packing
keeps the tangential forces it was compressed with.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from micro_worker.dem.relax import LinearCoulomb, RelaxParams, relax
from micro_worker.dem.state import (
    RVEState,
    disk_state,
    ellipse_state,
    pair_rattlers,
    rattler_mask,
    rattler_threshold,
)


class PackingFormatError(ValueError):
    """A packing file cannot be read; the message names the line and the field."""


@dataclass(frozen=True)
class PackingReport:
    """Statistics of a packing (a frictionless packing's rattlers: fewer than 3 contacts).

    packing_fraction : φ = Σ π r² / |v|
    pressure : p = −tr σ / 2
    coordination : mean contacts per particle over non-rattlers (Z)
    mean_contacts : 2 N_c / N over all particles
    rattlers : number of rattlers (iteratively removed, threshold ``min_contacts``)
    """

    n_particles: int
    packing_fraction: float
    pressure: float
    coordination: float
    mean_contacts: float
    rattlers: int
    n_contacts: int


def packing_report(state: RVEState, sigma: np.ndarray, min_contacts: int = 3) -> PackingReport:
    coordination, mean_contacts, rattlers = contact_numbers(
        state.contact_pairs, state.n_particles, min_contacts
    )
    return PackingReport(
        n_particles=state.n_particles,
        packing_fraction=state.packing_fraction,
        pressure=float(-0.5 * np.trace(sigma)),
        coordination=coordination,
        mean_contacts=mean_contacts,
        rattlers=rattlers,
        n_contacts=int(len(state.contact_pairs)),
    )


def contact_numbers(pairs: np.ndarray, n: int, min_contacts: int = 3) -> tuple[float, float, int]:
    """(Z over the non-rattlers, 2 N_c / N over all ``n`` particles, the number of rattlers) of
    the contact list ``pairs`` (K, 2) (:class:`PackingReport`)."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    rattler = pair_rattlers(pairs, n, min_contacts)
    keep = ~(rattler[pairs[:, 0]] | rattler[pairs[:, 1]])
    n_active = int((~rattler).sum())
    coordination = float(2 * keep.sum() / n_active) if n_active else 0.0
    return coordination, float(2 * len(pairs) / n), int(rattler.sum())


SHAPES = ("disk", "ellipse")
"""Particle shapes of a generated packing (an ellipse packing has ``aspect`` >= 1)."""

DISTRIBUTIONS = ("bidisperse", "uniform")
"""Radius distributions of :func:`sample_radii`."""


def sample_radii(n: int, radius_min: float, radius_max: float, rng, distribution="bidisperse"):
    """Radii: "bidisperse" (half r_min, half r_max, shuffled) or "uniform" in [r_min, r_max]."""
    if n < 2:
        raise ValueError(f"particles = {n}: need at least 2")
    if not (0 < radius_min <= radius_max):
        raise ValueError(
            f"radius range [{radius_min}, {radius_max}]: need 0 < radius_min <= radius_max"
        )
    if distribution == "bidisperse":
        radii = np.where(np.arange(n) < n // 2, radius_min, radius_max).astype(float)
        rng.shuffle(radii)
        return radii
    if distribution == "uniform":
        return rng.uniform(radius_min, radius_max, n)
    raise ValueError(f"distribution: {distribution!r} is not one of {list(DISTRIBUTIONS)}")


def frictionless_params(kn: float, tol: float, max_iter: int, force_tol: float) -> RelaxParams:
    """The relaxation of a packing's isotropic compression and of a file's settling: no
    friction (k_t = μ = 0), any overlap admitted while it is being removed, no divergence
    test, the stress to 1e-3; ``force_tol`` the absolute alternative to ``tol``."""
    return RelaxParams(
        contact=LinearCoulomb(kn=kn, kt=0.0, mu=0.0),
        tol=tol,
        stress_tol=1e-3,
        overlap_limit=math.inf,
        diverge_factor=1e12,
        max_iter=max_iter,
        force_tol=force_tol,
    )


def generate_packing(
    n: int = 256,
    radius_min: float = 0.5,
    radius_max: float = 0.7,
    pressure: float = 100.0,
    seed: int = 0,
    kn: float = LinearCoulomb.kn,
    distribution: str = "bidisperse",
    radii=None,
    pressure_rtol: float = 0.02,
    tol: float = 1e-6,
    max_stages: int = 200,
    aspect: float = 1.0,
    aspect_spread: float = 0.0,
    friction: float = 0.0,
):
    """Isotropic compression of random disks or ellipses to a target pressure, frictionless
    (dense) or with a friction coefficient (looser).

    Parameters
    ----------
    n, radius_min, radius_max, distribution : particle count and radius distribution
        (``radii`` overrides them with an explicit list).  For ellipses the radius is
        the equivalent radius √(ab): a = r √α, b = r / √α for the aspect ratio α.
    aspect, aspect_spread : aspect ratio α = a/b >= 1 of ellipses (1: disks), drawn
        uniformly from α (1 ± spread) and clipped at 1; orientations uniform.
    pressure : target p = −tr σ / 2 (force per length), reached within ``pressure_rtol``.
    seed : random seed (the result is a deterministic function of the inputs).
    kn : normal stiffness used during compression (k_t = μ = 0 unless ``friction``).
    friction : friction coefficient μ_g >= 0 during compression (k_t = k_n / 2).  0: the dense
        frictionless state; > 0: a looser state jammed with friction, which keeps its
        tangential forces (the run's contact law caps them at its own μ).

    Returns
    -------
    state : RVEState with F = I, H the compressed cell; zero springs when frictionless.
    report : PackingReport (rattlers: fewer than 3 contacts, 2 with friction).
    """
    if not (pressure > 0 and math.isfinite(pressure)):
        raise ValueError(f"pressure = {pressure!r}: must be > 0")
    rng = np.random.default_rng(seed)
    radii = (
        np.asarray(radii, float)
        if radii is not None
        else sample_radii(n, radius_min, radius_max, rng, distribution)
    )
    n = len(radii)
    if not (aspect >= 1.0 and math.isfinite(aspect)):
        raise ValueError(f"aspect = {aspect!r}: must be >= 1")
    if not (0.0 <= aspect_spread < 1.0):
        raise ValueError(f"aspect_spread = {aspect_spread!r}: must be in [0, 1)")
    area = np.pi * np.sum(radii**2)
    phi0 = 0.5
    side = math.sqrt(area / phi0)
    positions = rng.uniform(0.0, side, (n, 2))
    if aspect == 1.0 and aspect_spread == 0.0:
        state = disk_state(positions, radii, np.eye(2) * side)
    else:
        ratio = np.maximum(1.0, aspect * rng.uniform(1 - aspect_spread, 1 + aspect_spread, n))
        angles = rng.uniform(-np.pi, np.pi, n)
        state = ellipse_state(
            positions, radii * np.sqrt(ratio), radii / np.sqrt(ratio), angles, np.eye(2) * side
        )
    if not (friction >= 0.0 and math.isfinite(friction)):
        raise ValueError(f"friction = {friction!r}: must be finite and >= 0")
    params = frictionless_params(kn, tol, 200_000, tol * pressure * float(np.mean(radii)))
    if friction > 0.0:
        params = params.with_(contact=LinearCoulomb(kn=kn, kt=0.5 * kn, mu=friction))

    def relaxed_at(state, phi):
        s = math.sqrt(state.packing_fraction / phi)
        res = relax(state, state.F * s, params)
        if not res.converged:
            raise RuntimeError(
                f"packing generation: relaxation failed at φ = {phi:.4f} ({', '.join(res.flags)})"
            )
        return res.state, res.sigma

    def pressure_of(sigma):
        return -0.5 * float(np.trace(sigma))

    def bracket(low, dphi):
        """Stage 1: compress from ``low`` in steps of Δφ until the pressure exceeds the
        target; returns the bracket (low, high)."""
        for _ in range(max_stages):
            phi = low[0] + dphi
            state, sigma = relaxed_at(low[2], phi)
            if pressure_of(sigma) >= pressure:
                return low, (phi, pressure_of(sigma), state, sigma)
            low = (phi, pressure_of(sigma), state, sigma)
        raise RuntimeError(
            f"packing generation: pressure {pressure} not reached by φ = {low[0]:.3f}"
        )

    def secant(low, high):
        """Stage 2: secant (bisection while unjammed) between the bracket ends.  Trials
        decompress the lowest state found above the target: compression can jump across the
        target at a rearrangement, the decompression branch of a frictionless jammed state
        is continuous down to its unjamming point.  With friction it is not (sliding
        contacts let go at once), and a jammed state below the target is compressed
        instead.  (best, high): best None when the pressure jumps across the target at
        high's φ."""
        best = high
        for _ in range(max_stages):
            if abs(best[1] - pressure) <= pressure_rtol * pressure:
                return best, high
            width = high[0] - low[0]
            if width < 1e-12:
                return None, high
            if low[1] > 0:
                phi = low[0] + (pressure - low[1]) * width / (high[1] - low[1])
                phi = min(max(phi, low[0] + 0.05 * width), high[0] - 0.05 * width)
            else:
                phi = 0.5 * (low[0] + high[0])
            start = low[2] if friction > 0.0 and low[1] > 0 else high[2]
            state, sigma = relaxed_at(start, phi)
            trial = (phi, pressure_of(sigma), state, sigma)
            if trial[1] < pressure:
                low = trial
            else:
                high = trial
            best = trial
        raise RuntimeError(
            f"packing generation: pressure {pressure} not reached within "
            f"{pressure_rtol:.0%} in {max_stages} stages"
        )

    state, sigma = relaxed_at(state, phi0)
    low = (phi0, pressure_of(sigma), state, sigma)
    # a frictional packing can jam above the target at once (its jamming is abrupt in a small
    # cell): then the compression is repeated from the last state below the target in ten
    # times smaller steps, so that it overshoots less
    best = None
    for dphi in (0.02, 0.002, 0.0002) if friction > 0.0 else (0.02,):
        low, high = bracket(low, dphi)
        best, high = secant(low, high)
        if best is not None:
            break
    if best is None:
        raise RuntimeError(
            f"packing generation: pressure jumps across the target {pressure} "
            f"at φ = {high[0]:.6f}; try another seed or pressure"
        )
    state, sigma = best[2], best[3]
    # make the compressed cell the reference: H ← F H, F ← I (the positions and the contact
    # forces are those of the compressed cell, so a frictional packing keeps its springs)
    springs = state.contact_spring if friction > 0.0 else np.zeros_like(state.contact_spring)
    final = state.replace(H=state.F @ state.H, F=np.eye(2), contact_spring=springs)
    return final, packing_report(final, sigma, rattler_threshold(friction))


# ------------------------------------------------- packings from elsewhere
class PackingNotJammedError(ValueError):
    """A packing cannot carry load: :func:`settle_packing` found it unjammed."""


UNJAMMED_PRESSURE = 1e-6
"""Below this p / (k_n r̄) (the overlap it implies, in mean radii) a settled packing is
unjammed: its contact forces are at the relaxation's force floor (p / (k_n r̄) ~ 1e-9);
jammed RVEs are run at 1e-4 to 1e-2."""


@dataclass(frozen=True)
class SettleReport:
    """What :func:`settle_packing` did to a packing.

    packing : statistics of the settled packing (:class:`PackingReport`).
    max_displacement, rms_displacement : how far the centres moved, in mean radii.
    max_rotation : largest change of orientation (rad; ellipses — disks keep theirs).
    iterations : relaxation iterations.
    """

    packing: PackingReport
    max_displacement: float
    rms_displacement: float
    max_rotation: float
    iterations: int

    def stats(self) -> str:
        """The settled packing: N, φ, Z, rattlers, p."""
        r = self.packing
        return (
            f"N={r.n_particles} phi={r.packing_fraction:.4f} Z={r.coordination:.3f} "
            f"rattlers={r.rattlers} p={r.pressure:.4g}"
        )

    def movement(self) -> str:
        """How far the settling moved the particles."""
        turned = f", max rotation {self.max_rotation:.3g} rad" if self.max_rotation > 0 else ""
        return (
            f"settled at F = I in its periodic cell: centres moved max "
            f"{self.max_displacement:.3g}, rms {self.rms_displacement:.3g} mean radii{turned} "
            f"({self.iterations} iterations)"
        )

    def describe(self) -> str:
        """One line: :meth:`stats`, then :meth:`movement`."""
        return f"{self.stats()}, {self.movement()}"


def settle_packing(
    state: RVEState,
    kn: float = LinearCoulomb.kn,
    source: str = "packing",
    tol: float = 1e-6,
    max_iter: int = 200_000,
) -> tuple[RVEState, SettleReport]:
    """Bring a packing that fe2dem did not generate (a CSV file) to periodic equilibrium at
    F = I, as :func:`generate_packing` leaves its packings.

    A state read from a file has no contact list, and its overlaps are generally not in
    equilibrium under fe2dem's contact law.  This relaxes it frictionlessly (normal
    stiffness ``kn``, k_t = μ = 0, unbalanced ratio ``tol``) in its periodic cell at F = I
    (the cell is kept), records the touching pairs and their normals, and zeroes the
    springs: friction is switched on by the run's contact law, as for a generated packing.
    A packing in equilibrium (a perfect lattice) does not move.

    Returns the settled state and a :class:`SettleReport` (how far it moved).  Raises
    :class:`PackingNotJammedError` (naming ``source``) when the settled packing is unjammed —
    no particle keeps two contacts, or its pressure p / (k_n r̄) is below
    :data:`UNJAMMED_PRESSURE`: it is too loose to carry load; RuntimeError when the
    relaxation fails.
    """
    if not np.allclose(state.F, np.eye(2)):
        raise ValueError(f"{source}: settle_packing needs a packing at F = I")
    radius = float(np.mean(state.radii))
    # an unjammed packing has no contact forces: converged when the mean net force is below
    # that of an overlap of 1e-3 mean radii, times tol
    params = frictionless_params(kn, tol, max_iter, tol * kn * 1e-3 * radius)
    res = relax(state, np.eye(2), params)
    if not res.converged:
        raise RuntimeError(
            f"{source}: relaxing the packing at F = I in the periodic cell failed "
            f"({', '.join(res.flags)} after {res.iterations} iterations)"
        )
    settled = res.state.replace(contact_spring=np.zeros_like(res.state.contact_spring))
    H = np.asarray(state.H)
    frac = np.linalg.solve(H, (settled.positions - state.positions).T).T
    moved = np.linalg.norm((frac - np.round(frac)) @ H.T, axis=1) / radius
    turned = np.abs(np.asarray(settled.rotations) - np.asarray(state.rotations))
    turned = np.where(np.asarray(state.is_disk), 0.0, turned)
    report = SettleReport(
        packing=packing_report(settled, res.sigma),
        max_displacement=float(moved.max()),
        rms_displacement=float(np.sqrt(np.mean(moved**2))),
        max_rotation=float(turned.max()),
        iterations=int(res.iterations),
    )
    # jammed: some particles keep two contacts and the overlaps carry a pressure well above
    # the relaxation's force floor (an unjammed packing ends with p / (k_n r̄) ~ 1e-9)
    relative_pressure = report.packing.pressure / (kn * radius)
    if rattler_mask(settled, min_contacts=2).all() or relative_pressure < UNJAMMED_PRESSURE:
        raise PackingNotJammedError(
            f"{source}: the packing cannot carry load: relaxed at F = I in its periodic "
            f"cell it keeps {report.packing.n_contacts} contacts among {settled.n_particles} "
            f"particles and a pressure p = {report.packing.pressure:.3g} "
            f"(p / (k_n r_mean) = {relative_pressure:.2g}, below {UNJAMMED_PRESSURE:g}) at "
            f"packing fraction {settled.packing_fraction:.4f}: it is too loose for an RVE "
            "(unjammed); write a jammed packing (a smaller cell or larger particles)"
        )
    return settled, report


# ----------------------------------------------------------------- CSV I/O
_L_RE = re.compile(r"(?<![A-Za-z_])L\s*=\s*([^\s,;]+)")
_CELL_RE = re.compile(r"^#\s*cell\s+(\S+)\s+(\S+)\s*$")


def _float(text, what, line):
    try:
        value = float(text)
    except ValueError:
        raise PackingFormatError(f"line {line}: {what} = {text!r} is not a number") from None
    if not math.isfinite(value):
        raise PackingFormatError(f"line {line}: {what} = {text!r} must be finite")
    return value


def load_packing_csv(path, density: float = 1.0) -> RVEState:
    """Read a packing of disks or ellipses.

    Format: a first comment line giving the square cell side ``# ... L=<side> ...``
    or the rectangle ``# cell LX LY``; then the header ``x,y,radius`` (disks) or
    ``x,y,a,b,angle`` (ellipses: semi-axes a >= b, angle of the major axis in rad); then
    one particle per line.  Positions are wrapped into the cell.

    The state has F = I and no contact list (nothing is relaxed here): settle it with
    :func:`settle_packing` before cutting a frame or comparing it with a generated packing.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise PackingFormatError(f"{path}: cannot read packing file ({exc})") from None
    if not lines or not lines[0].startswith("#"):
        raise PackingFormatError(
            f"{path}: line 1 must be a comment giving the cell, "
            "'# ... L=<side> ...' or '# cell LX LY'"
        )
    first = lines[0].strip()
    match = _CELL_RE.match(first)
    if match:
        lx, ly = (_float(g, name, 1) for g, name in zip(match.groups(), ("LX", "LY")))
    else:
        match = _L_RE.search(first)
        if not match:
            raise PackingFormatError(
                f"{path}: line 1 gives no cell size ('L=<side>' or '# cell LX LY')"
            )
        lx = ly = _float(match.group(1), "L", 1)
    if lx <= 0 or ly <= 0:
        raise PackingFormatError(f"{path}: line 1: cell size must be > 0, got {lx}, {ly}")
    body = [
        (k + 1, ln.strip())
        for k, ln in enumerate(lines)
        if k > 0 and ln.strip() and not ln.lstrip().startswith("#")
    ]
    headers = {("x", "y", "radius"): "disk", ("x", "y", "a", "b", "angle"): "ellipse"}
    header = tuple(c.strip() for c in body[0][1].split(",")) if body else ()
    if header not in headers:
        raise PackingFormatError(
            f"{path}: expected the header 'x,y,radius' (disks) or "
            "'x,y,a,b,angle' (ellipses) after the cell line"
        )
    rows = []
    for line, text in body[1:]:
        cols = text.split(",")
        if len(cols) != len(header):
            raise PackingFormatError(
                f"{path}: line {line}: expected {len(header)} columns "
                f"{','.join(header)}, got {len(cols)}"
            )
        values = [_float(c, name, line) for c, name in zip(cols, header)]
        for name, value in zip(header, values):
            if name in ("radius", "a", "b") and value <= 0:
                raise PackingFormatError(f"{path}: line {line}: {name} = {value} must be > 0")
        if headers[header] == "ellipse" and values[3] > values[2]:
            raise PackingFormatError(
                f"{path}: line {line}: b = {values[3]} must not exceed a = {values[2]}"
            )
        rows.append(values)
    if len(rows) < 2:
        raise PackingFormatError(f"{path}: need at least 2 particles, found {len(rows)}")
    data = np.array(rows)
    if 4 * data[:, 2].max() >= min(lx, ly):
        raise PackingFormatError(
            f"{path}: cell {lx} x {ly} is too small for radius "
            f"{data[:, 2].max()} (need side > 4 r_max)"
        )
    H = np.diag([lx, ly])
    positions = np.mod(data[:, :2], [lx, ly])
    if headers[header] == "disk":
        return disk_state(positions, data[:, 2], H, density=density)
    return ellipse_state(positions, data[:, 2], data[:, 3], data[:, 4], H, density=density)


def save_packing_csv(path, state: RVEState) -> None:
    """Write a packing with F = I and a rectangular cell in the format read above
    (atomically: :func:`micro_worker.files.atomic_path`)."""
    from micro_worker.files import atomic_path

    H = state.cell
    if abs(H[0, 1]) > 0 or abs(H[1, 0]) > 0:
        raise ValueError("save_packing_csv: only rectangular cells can be written")
    with atomic_path(path) as tmp, open(tmp, "w") as fh:
        fh.write(f"# cell {float(H[0, 0])!r} {float(H[1, 1])!r}\n")
        if np.all(state.is_disk):
            fh.write("x,y,radius\n")
            for (x, y), r in zip(state.positions.tolist(), state.radii.tolist()):
                fh.write(f"{x!r},{y!r},{r!r}\n")
        else:
            fh.write("x,y,a,b,angle\n")
            for (x, y), a, b, t in zip(
                state.positions.tolist(),
                state.radii.tolist(),
                state.semi_minor.tolist(),
                state.rotations.tolist(),
            ):
                fh.write(f"{x!r},{y!r},{a!r},{b!r},{t!r}\n")
