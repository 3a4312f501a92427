"""``fe2dem rve shear|compress|biaxial|bounds|size-study``: single-RVE (micro-scale) runs.

This module parses and checks the options, builds the contact law, the loading path and
the packing from them, calls :mod:`services.studies`, writes the JSON and the figures
(:mod:`services.plots`) and prints. A ``--packing`` file is settled at F = I in its periodic
cell before anything else (:func:`micro_worker.dem.packing.settle_packing`: the contact list
of every constraint, D, P and S included, comes from that periodic equilibrium); one that
cannot carry load is refused (exit status 2). ``shear``, ``compress`` and ``biaxial`` run in
the periodic cell or, with ``--bc D|P|S``, on the boundary frame cut from the packing (penalty
``--eps-f``); under mixed control (``compress``, ``biaxial``, ``shear --constant-pressure``) the
controlled stress on a frame is its support-force stress. Exit status 1: the packing could not
be generated or settled, no frame could be built or a relaxation failed (the results written
so far are kept), or, under mixed control (``compress``, ``biaxial``, ``shear
--constant-pressure`` and ``shear --path`` of a file with stress columns), the stress targets
could not be met or the sample collapsed.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from micro_worker.dem.constraints import BC_NAMES
from micro_worker.dem.contact.laws import LinearCoulomb
from micro_worker.dem.mixed import MEASURES
from micro_worker.dem.packing import DISTRIBUTIONS, SHAPES
from micro_worker.dem.relax.methods import METHODS
from micro_worker.dem.relax.params import (
    PRECONDITIONERS,
    SPRING_UPDATES,
    BoundaryParams,
    RelaxParams,
)
from micro_worker.limits import PRECON_SHIFT_RANGE
from services.cli.options import CliError, float_in, int_at_least, nonneg_float, positive_float


def _stderr(line: str) -> None:
    print(line, file=sys.stderr)


def add_parsers(sub) -> None:
    """Add ``rve`` and its sub-commands to the ``fe2dem`` sub-parsers ``sub``."""
    rve = sub.add_parser("rve", help="single-RVE (micro-scale) runs")
    rve_sub = rve.add_subparsers(dest="rve_command", required=True)
    shear = rve_sub.add_parser(
        "shear",
        help="quasi-static simple shear F = [[1, γ], [0, 1]]",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _add_rve_options(shear, shear=True)
    shear.set_defaults(handler=rve_shear)
    compress = rve_sub.add_parser(
        "compress",
        help="isotropic compression to a pressure (stress control; periodic cell or D/P/S)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _add_rve_options(compress, shear=False, compress=True)
    compress.set_defaults(handler=rve_compress, gamma=0.0)
    biaxial = rve_sub.add_parser(
        "biaxial",
        help="drained biaxial compression: F22 shrinks, sigma11 = -p held (mixed control)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _add_rve_options(biaxial, shear=False, biaxial=True)
    biaxial.set_defaults(handler=rve_biaxial, gamma=0.0)
    bounds = rve_sub.add_parser(
        "bounds",
        help="simple shear of one packing under D, P, S and the periodic cell",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _add_rve_options(bounds, shear=False)
    bounds.set_defaults(handler=rve_bounds)
    size = rve_sub.add_parser(
        "size-study",
        help="scatter of the homogenized stress over seeds against RVE size",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _add_size_options(size)
    size.set_defaults(handler=rve_size_study)


def _add_rve_options(cmd, shear: bool, compress: bool = False, biaxial: bool = False):
    """The options of ``rve shear`` (``shear=True``), ``rve bounds``, ``rve compress``
    (``compress=True``: the generation pressure is ``--initial-pressure``, ``--pressure`` the
    target) and ``rve biaxial`` (``biaxial=True``: ``--pressure`` the generation and the
    confining pressure); shear, compress and biaxial take ``--bc`` (the periodic cell or the
    D, P, S frame) and ``--eps-f``, bounds ``--eps-f`` and ``--eps-study``."""
    mixed = compress or biaxial
    g = cmd.add_argument_group("packing")
    g.add_argument(
        "--packing",
        type=Path,
        help="CSV packing (x,y,radius or x,y,a,b,angle; micro_worker.dem.packing."
        "load_packing_csv); overrides generation. It is first relaxed frictionlessly at "
        "F = I in its periodic cell (how far it moved is printed)",
    )
    g.add_argument("--particles", type=int_at_least("--particles", 2), default=256)
    g.add_argument("--shape", choices=SHAPES, default=SHAPES[0])
    g.add_argument(
        "--aspect",
        type=positive_float("--aspect"),
        default=1.5,
        help="ellipses: aspect ratio a/b (>= 1)",
    )
    g.add_argument(
        "--aspect-spread",
        type=nonneg_float("--aspect-spread"),
        default=0.0,
        help="ellipses: aspect ratios drawn uniformly in aspect (1 ± spread)",
    )
    g.add_argument("--radius-min", type=positive_float("--radius-min"), default=0.5)
    g.add_argument("--radius-max", type=positive_float("--radius-max"), default=0.7)
    g.add_argument("--distribution", choices=DISTRIBUTIONS, default=DISTRIBUTIONS[0])
    g.add_argument("--seed", type=int_at_least("--seed", 0), default=0)
    g.add_argument(
        "--generation-friction",
        type=nonneg_float("--generation-friction"),
        default=0.0,
        help="friction coefficient during the packing's isotropic compression: 0 gives the "
        "dense frictionless state, > 0 a looser one (e.g. the run's --mu)",
    )
    g.add_argument(
        "--initial-pressure" if compress else "--pressure",
        dest="pressure",
        type=positive_float("--initial-pressure" if compress else "--pressure"),
        default=100.0,
        help="confining pressure of the generated packing (force/length)"
        + ("; with --constant-pressure also the pressure held during the shear" if shear else "")
        + ("; also the confining pressure sigma11 = -p held" if biaxial else ""),
    )
    g = cmd.add_argument_group("model")
    if shear or mixed:
        g.add_argument(
            "--bc",
            choices=BC_NAMES,
            default="periodic",
            help="boundary constraint: periodic = deforming periodic cell h = F H; on "
            "the boundary frame D = linear displacements, P = periodic, "
            "S = uniform traction (under stress control the frame's support-force stress "
            "is controlled)",
        )
        g.add_argument(
            "--eps-f",
            type=positive_float("--eps-f"),
            default=BoundaryParams.eps_f_factor,
            help="frame penalty ε_f in units of k_n (D, P, S)",
        )
    else:
        g.add_argument(
            "--eps-f",
            type=positive_float("--eps-f"),
            default=100.0,
            help="frame penalty ε_f in units of k_n for the main curves",
        )
        g.add_argument(
            "--eps-study",
            default="10,1000",
            help="further ε_f/k_n values (comma-separated, '' for none) whose curves "
            "show the penalty's effect",
        )
    g.add_argument("--kn", type=positive_float("--kn"), default=LinearCoulomb.kn)
    g.add_argument("--kt", type=nonneg_float("--kt"), default=None, help="default kn/2")
    g.add_argument("--mu", type=nonneg_float("--mu"), default=LinearCoulomb.mu)
    g = cmd.add_argument_group("loading")
    if compress:
        g.add_argument(
            "--pressure",
            dest="target_pressure",
            type=positive_float("--pressure"),
            required=True,
            help="pressure to compress to: sigma11 = sigma22 = -p_k, sigma12 = 0, p_k from the "
            "packing's pressure to this one in --steps equal increments",
        )
        g.add_argument("--steps", type=int_at_least("--steps", 1), default=10)
    elif biaxial:
        g.add_argument(
            "--strain",
            type=positive_float("--strain"),
            default=0.05,
            help="axial compressive strain: F22 = 1 - k strain / steps, F12 = 0",
        )
        g.add_argument("--steps", type=int_at_least("--steps", 1), default=50)
    else:
        g.add_argument("--gamma", type=float, default=0.1)
        g.add_argument("--steps", type=int_at_least("--steps", 1), default=500)
    if shear:
        g.add_argument(
            "--path",
            type=Path,
            help="file of F's (F11 F12 F21 F22 per line) instead of shear; a header line "
            "naming F or the stress per pair 11, 12, 22 ('# F11 F12 sigma22', P for Piola) "
            "makes it a mixed path, followed under mixed control",
        )
        g.add_argument(
            "--constant-pressure",
            action="store_true",
            help="hold sigma11 = sigma22 = -p (p = --pressure) while F12 grows: "
            "constant-pressure simple shear (mixed control; periodic cell or --bc D/P/S)",
        )
    if shear or mixed:
        g.add_argument(
            "--measure",
            choices=MEASURES,
            default=argparse.SUPPRESS if shear else MEASURES[0],  # shear: absent unless given
            help="the prescribed stress: Cauchy sigma or first Piola-Kirchhoff P"
            + (" (with --constant-pressure; default cauchy)" if shear else ""),
        )
        g.add_argument(
            "--stress-tol",
            type=positive_float("--stress-tol"),
            default=1e-3,
            help="mixed control: relative error allowed on the stress-controlled components "
            "(of the largest stress for a zero target)",
        )
        g.add_argument(
            "--max-outer",
            type=int_at_least("--max-outer", 1),
            default=20,
            help="mixed control: outer (Newton) iterations per increment attempt",
        )
    g = cmd.add_argument_group("relaxation")
    g.add_argument("--method", choices=list(METHODS), default=RelaxParams.method)
    g.add_argument(
        "--spring-update",
        choices=list(SPRING_UPDATES),
        default=RelaxParams.spring_update,
        help="tangential springs follow the relaxation's path (default) or each increment "
        "(backward Euler)",
    )
    _add_precon_options(g)
    g.add_argument(
        "--tol",
        type=positive_float("--tol"),
        default=RelaxParams.tol,
        help="unbalanced-force ratio to reach",
    )
    g.add_argument("--max-iter", type=int_at_least("--max-iter", 1), default=100_000)
    g.add_argument(
        "--cutbacks",
        type=int_at_least("--cutbacks", 0),
        default=4,
        help="halve a failing increment up to this many times (default 4)",
    )
    g = cmd.add_argument_group("output")
    if shear or mixed:
        g.add_argument("--json", type=Path, help="write the response as JSON")
        g.add_argument(
            "--plot",
            type=Path,
            help="write a figure (PNG): "
            + ("the stresses against F12; under mixed control " if shear else "")
            + "q/p and eps_v against the path, peak and critical state marked",
        )
        g.add_argument("--save-state", type=Path, help="write the final RVE state (HDF5)")
    else:
        g.add_argument(
            "--out", type=Path, required=True, help="folder for bounds.json and bounds.png"
        )
    g.add_argument("--quiet", action="store_true")


def _add_precon_options(g) -> None:
    """``--preconditioner`` and ``--precon-shift`` (RelaxParams.preconditioner, precon_shift)."""
    g.add_argument(
        "--preconditioner",
        choices=list(PRECONDITIONERS),
        default=RelaxParams.preconditioner,
        help="fictitious mass the relaxation steps with: the penalty mass or the "
        "factored stiffness of the contact network, penalties as fictitious mass",
    )
    g.add_argument(
        "--precon-shift",
        type=float_in("--precon-shift", *PRECON_SHIFT_RANGE),
        default=RelaxParams.precon_shift,
        help="shift δ of the stiffness preconditioner, in [{:g}, {:g}]".format(*PRECON_SHIFT_RANGE),
    )


def _add_size_options(size):
    """The options of ``rve size-study``."""
    size.add_argument("--sizes", default="64,128,256,512", help="particle counts, comma-separated")
    size.add_argument(
        "--seeds", type=int_at_least("--seeds", 1), default=4, help="packings per size"
    )
    size.add_argument("--bcs", default=",".join(BC_NAMES), help="constraints, comma-separated")
    size.add_argument("--shape", choices=SHAPES, default=SHAPES[0])
    size.add_argument("--aspect", type=positive_float("--aspect"), default=1.5)
    size.add_argument("--gamma", type=positive_float("--gamma"), default=0.002)
    size.add_argument("--steps", type=int_at_least("--steps", 1), default=10)
    size.add_argument(
        "--eps-f", type=positive_float("--eps-f"), default=BoundaryParams.eps_f_factor
    )
    size.add_argument("--kn", type=positive_float("--kn"), default=LinearCoulomb.kn)
    size.add_argument("--mu", type=nonneg_float("--mu"), default=LinearCoulomb.mu)
    size.add_argument("--pressure", type=positive_float("--pressure"), default=100.0)
    size.add_argument("--tol", type=positive_float("--tol"), default=RelaxParams.tol)
    size.add_argument(
        "--cutbacks",
        type=int_at_least("--cutbacks", 0),
        default=4,
        help="halve a failing increment up to this many times (default 4)",
    )
    size.add_argument(
        "--max-iter",
        type=int_at_least("--max-iter", 1),
        default=300_000,
        help="relaxation iterations allowed per increment",
    )
    _add_precon_options(size)
    size.add_argument("--out", type=Path, required=True, help="folder for size.json and size.png")
    size.add_argument("--quiet", action="store_true")


def _setup(args, path=None):
    """Contact parameters, load path and the packing of an rve command (CliError on bad input;
    RuntimeError when the packing generation cannot reach its target); ``path``: what the
    caller read of ``--path`` already (its deformation gradients, or a mixed path's
    control), returned as the load path instead of reading the file again."""
    from micro_worker.dem.loading import PathFormatError, simple_shear_path
    from micro_worker.dem.mixed import load_path
    from micro_worker.dem.packing import (
        PackingFormatError,
        generate_packing,
        load_packing_csv,
        settle_packing,
    )
    from micro_worker.dem.relax import LinearCoulomb, RelaxParams

    if args.radius_min > args.radius_max:
        raise CliError(
            f"--radius-min ({args.radius_min}) must not exceed --radius-max ({args.radius_max})"
        )
    if args.tol >= 1:
        raise CliError(f"--tol must be in (0, 1), got {args.tol}")
    if args.shape == "ellipse" and args.aspect < 1:
        raise CliError(f"--aspect must be >= 1, got {args.aspect}")
    if args.aspect_spread >= 1:
        raise CliError(f"--aspect-spread must be in [0, 1), got {args.aspect_spread}")
    try:
        params = RelaxParams(
            contact=LinearCoulomb.from_spec(kn=args.kn, kt=args.kt, mu=args.mu),
            method=args.method,
            tol=args.tol,
            max_iter=args.max_iter,
            spring_update=args.spring_update,
            preconditioner=args.preconditioner,
            precon_shift=args.precon_shift,
        )
        if args.packing and args.generation_friction > 0:
            raise CliError(
                "--generation-friction applies to generated packings, not to --packing "
                f"{args.packing} (a file's packing is settled frictionlessly)"
            )
        path_file = getattr(args, "path", None)
        if path is None:
            path = load_path(path_file) if path_file else simple_shear_path(args.gamma, args.steps)
        if args.packing:
            # a file's packing has no contact list and is generally not in equilibrium under
            # fe2dem's contact law: settle it at F = I, as generated packings are left
            state, settled = settle_packing(
                load_packing_csv(args.packing), kn=args.kn, source=str(args.packing)
            )
            origin = f"{args.packing} {settled.stats()}\n  {settled.movement()}"
        else:
            ellipse = args.shape == "ellipse"
            state, report = generate_packing(
                args.particles,
                args.radius_min,
                args.radius_max,
                pressure=args.pressure,
                seed=args.seed,
                kn=args.kn,
                distribution=args.distribution,
                aspect=args.aspect if ellipse else 1.0,
                aspect_spread=args.aspect_spread if ellipse else 0.0,
                friction=args.generation_friction,
            )
            shape = f"ellipses a/b={args.aspect:g}" if ellipse else "disks"
            origin = (
                f"generated N={report.n_particles} {shape} phi={report.packing_fraction:.4f} "
                f"Z={report.coordination:.3f} rattlers={report.rattlers} p={report.pressure:.4g}"
            )
    except (PackingFormatError, PathFormatError, ValueError) as exc:
        raise CliError(str(exc)) from None
    return params, path, state, origin


def rve_shear(args) -> int:
    """``fe2dem rve shear``."""
    if hasattr(args, "measure") and not args.constant_pressure:
        raise CliError(
            "--measure applies to --constant-pressure (a --path file names its stress: "
            "sigma or P columns)"
        )
    from micro_worker.dem.mixed import MixedControl

    loaded = None  # the --path file, read once: a mixed path, or one of F's
    if args.path and not args.constant_pressure:
        loaded = _read_path(args.path)
        if isinstance(loaded, MixedControl):
            return _mixed_command(args, "path", loaded)
    if args.constant_pressure:
        if args.path:
            raise CliError("--constant-pressure shears along F12: it takes no --path")
        return _mixed_command(args, "shear")
    from micro_worker.dem.frame import FrameError
    from micro_worker.files import write_json
    from services.plots import plot_shear
    from services.studies import run_constraint, summary

    try:
        params, path, state, origin = _setup(args, loaded)
    except RuntimeError as exc:  # packing generation could not reach the target
        print(f"fe2dem: {exc}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"packing: {origin}", file=sys.stderr)
    log = None if args.quiet else _stderr
    try:
        data, result = run_constraint(state, path, params, args.bc, args.eps_f, args.cutbacks, log)
    except FrameError as exc:
        print(f"fe2dem: {exc}", file=sys.stderr)
        return 1
    if args.json:
        write_json(args.json, data)
    if args.save_state and result.final_state is not None:
        import h5py

        from micro_worker.dem.state import save_state
        from micro_worker.files import atomic_path

        with atomic_path(args.save_state) as tmp, h5py.File(tmp, "w") as fh:
            save_state(fh.create_group("rve"), result.final_state)
    if args.plot and result.sigma:
        plot_shear(data, args.plot)
    if not args.quiet:
        print(summary(data))
    if result.status != "done":
        print(f"fe2dem: relaxation failed: {result.message}", file=sys.stderr)
        return 1
    return 0


def _read_path(path):
    """A ``--path`` file: its :class:`~micro_worker.dem.mixed.MixedControl` when its header
    names a stress column, else its deformation gradients (CliError when it cannot be
    read)."""
    from micro_worker.dem.loading import PathFormatError
    from micro_worker.dem.mixed import load_path

    try:
        return load_path(path)
    except (PathFormatError, ValueError) as exc:
        raise CliError(str(exc)) from None


def rve_compress(args) -> int:
    """``fe2dem rve compress``."""
    return _mixed_command(args, "compress")


def rve_biaxial(args) -> int:
    """``fe2dem rve biaxial``."""
    if args.strain >= 1:
        raise CliError(f"--strain must be < 1, got {args.strain}")
    return _mixed_command(args, "biaxial")


def _mixed_command(args, kind: str, control=None) -> int:
    """``rve compress`` (``kind`` "compress"), ``rve biaxial`` ("biaxial"), ``rve shear
    --constant-pressure`` ("shear") and ``rve shear --path`` of a mixed path file ("path", its
    ``control``): a mixed stress/strain path (:mod:`micro_worker.dem.mixed`) of the periodic
    cell or, ``--bc D|P|S``, of the boundary frame."""
    from micro_worker.dem.frame import FrameError
    from micro_worker.dem.mixed import (
        MixedParams,
        biaxial_compression,
        isotropic_compression,
        pressure_shear,
    )
    from micro_worker.files import write_json
    from services.plots import plot_mixed
    from services.studies import mixed_summary, run_mixed_control

    try:  # a mixed --path file is read already (control): not again for a path of F's
        params, _, state, origin = _setup(args, control)
    except RuntimeError as exc:
        print(f"fe2dem: {exc}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"packing: {origin}", file=sys.stderr)
    mixed = MixedParams(rtol=args.stress_tol, max_outer=args.max_outer, max_cutbacks=args.cutbacks)
    measure = getattr(args, "measure", "cauchy")
    if kind == "path":
        pass
    elif kind == "compress":
        import numpy as np

        from micro_worker.dem.relax import relax

        # the packing's own pressure (in its periodic cell, also for a frame, which starts from
        # that equilibrium): where the ramp starts
        start = relax(state, state.F, params)
        if not start.converged:
            print(f"fe2dem: the packing did not relax: {', '.join(start.flags)}", file=sys.stderr)
            return 1
        p0 = float(-0.5 * np.trace(start.sigma))
        control = isotropic_compression(args.target_pressure, args.steps, p0, measure)
    elif kind == "biaxial":
        control = biaxial_compression(args.pressure, args.strain, args.steps, measure)
    else:
        control = pressure_shear(args.pressure, args.gamma, args.steps, measure)
    try:
        data, result = run_mixed_control(
            state, control, params, mixed, None if args.quiet else _stderr, args.bc, args.eps_f
        )
    except FrameError as exc:
        print(f"fe2dem: {exc}", file=sys.stderr)
        return 1
    data["command"] = {"shear": "shear --constant-pressure", "path": "shear --path"}.get(kind, kind)
    if args.json:
        write_json(args.json, data)
    if args.save_state and result.final_state is not None:
        import h5py

        from micro_worker.dem.state import save_state
        from micro_worker.files import atomic_path

        with atomic_path(args.save_state) as tmp, h5py.File(tmp, "w") as fh:
            save_state(fh.create_group("rve"), result.final_state)
    if args.plot and result.sigma:
        plot_mixed(data, args.plot)
    if not args.quiet:
        print(mixed_summary(data))
    if result.status != "done":
        print(f"fe2dem: mixed control {result.status}: {result.message}", file=sys.stderr)
        return 1
    return 0


def rve_bounds(args) -> int:
    """``fe2dem rve bounds``."""
    from micro_worker.dem.frame import FrameError
    from micro_worker.files import write_json
    from services.plots import plot_bounds
    from services.studies import bounds_study

    try:
        study = [float(v) for v in args.eps_study.split(",") if v.strip()]
    except ValueError:
        raise CliError(
            f"--eps-study must be comma-separated numbers, got {args.eps_study!r}"
        ) from None
    if any(not (v > 0 and math.isfinite(v)) for v in study):
        raise CliError(f"--eps-study values must be > 0, got {args.eps_study!r}")
    try:
        params, path, state, origin = _setup(args)
    except RuntimeError as exc:
        print(f"fe2dem: {exc}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"packing: {origin}", file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        runs = bounds_study(
            state,
            path,
            params,
            args.eps_f,
            study,
            args.cutbacks,
            log=None if args.quiet else _stderr,
        )
    except FrameError as exc:
        print(f"fe2dem: {exc}", file=sys.stderr)
        return 1
    failed = [k for k, d in runs.items() if d["status"] != "done"]
    write_json(args.out / "bounds.json", runs)
    plot_bounds(runs, args.out / "bounds.png", origin)
    if not args.quiet:
        print(f"wrote {args.out / 'bounds.json'} and {args.out / 'bounds.png'}")
    if failed:
        for k in failed:
            print(f"fe2dem: {k} failed: {runs[k]['message']}", file=sys.stderr)
        return 1
    return 0


def rve_size_study(args) -> int:
    """``fe2dem rve size-study``."""
    from micro_worker.files import write_json
    from services.plots import plot_size
    from services.studies import BOUNDARY_CONDITIONS, size_study

    try:
        sizes = [int(v) for v in args.sizes.split(",") if v.strip()]
    except ValueError:
        raise CliError(f"--sizes must be comma-separated integers, got {args.sizes!r}") from None
    if not sizes or min(sizes) < 16:
        raise CliError(f"--sizes: need particle counts >= 16, got {args.sizes!r}")
    bcs = [b.strip() for b in args.bcs.split(",") if b.strip()]
    bad = [b for b in bcs if b not in BOUNDARY_CONDITIONS]
    if bad or not bcs:
        raise CliError(f"--bcs: {bad or bcs} not in {list(BOUNDARY_CONDITIONS)}")
    rows, summary = size_study(
        sizes,
        args.seeds,
        bcs,
        shape=args.shape,
        aspect=args.aspect,
        gamma=args.gamma,
        steps=args.steps,
        eps_f=args.eps_f,
        kn=args.kn,
        mu=args.mu,
        pressure=args.pressure,
        tol=args.tol,
        cutbacks=args.cutbacks,
        max_iter=args.max_iter,
        preconditioner=args.preconditioner,
        precon_shift=args.precon_shift,
        log=None if args.quiet else _stderr,
    )
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(
        args.out / "size.json",
        {"runs": rows, "summary": summary, "gamma": args.gamma, "shape": args.shape},
    )
    plot_size(rows, summary, bcs, sizes, args.out / "size.png")
    if not args.quiet:
        print(f"wrote {args.out / 'size.json'} and {args.out / 'size.png'}")
    return 1 if any(r.get("status") != "done" for r in rows) else 0
