"""The ``fe2dem`` command line.

    fe2dem rve shear [options]     quasi-static simple shear (or a path of F's) of one RVE
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


class CliError(Exception):
    """A user error: printed as ``fe2dem: error: ...`` with exit status 2."""


def _positive(name):
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"{name} must be > 0 and finite, got {text}")
        return value
    return parse


def _nonneg(name):
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not (value >= 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"{name} must be >= 0 and finite, got {text}")
        return value
    return parse


def _count(name, low):
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{name} must be >= {low}, got {value}")
        return value
    return parse


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fe2dem", description="Two-scale FE x DEM for granular media")
    sub = parser.add_subparsers(dest="command", required=True)
    rve = sub.add_parser("rve", help="single-RVE (micro-scale) runs")
    rve_sub = rve.add_subparsers(dest="rve_command", required=True)
    shear = rve_sub.add_parser("shear", help="quasi-static simple shear F = [[1, γ], [0, 1]]",
                               formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    g = shear.add_argument_group("packing")
    g.add_argument("--packing", type=Path, help="CSV packing (x,y,radius); overrides generation")
    g.add_argument("--particles", type=_count("--particles", 2), default=256)
    g.add_argument("--radius-min", type=_positive("--radius-min"), default=0.5)
    g.add_argument("--radius-max", type=_positive("--radius-max"), default=0.7)
    g.add_argument("--distribution", choices=["bidisperse", "uniform"], default="bidisperse")
    g.add_argument("--seed", type=_count("--seed", 0), default=0)
    g.add_argument("--pressure", type=_positive("--pressure"), default=100.0,
                   help="confining pressure of the generated packing (force/length)")
    g = shear.add_argument_group("model")
    g.add_argument("--bc", choices=["periodic", "D", "P", "S"], default="periodic",
                   help="boundary constraint: periodic = deforming periodic cell h = F H; on the "
                        "boundary frame D = linear displacements, P = periodic, S = uniform traction")
    g.add_argument("--eps-f", type=_positive("--eps-f"), default=100.0,
                   help="frame penalty ε_f in units of k_n (D, P, S)")
    g.add_argument("--kn", type=_positive("--kn"), default=1.0e5)
    g.add_argument("--kt", type=_nonneg("--kt"), default=None, help="default kn/2")
    g.add_argument("--mu", type=_nonneg("--mu"), default=0.5)
    g = shear.add_argument_group("loading")
    g.add_argument("--gamma", type=float, default=0.1)
    g.add_argument("--steps", type=_count("--steps", 1), default=500)
    g.add_argument("--path", type=Path, help="file of F's (F11 F12 F21 F22 per line) instead of shear")
    g = shear.add_argument_group("relaxation")
    g.add_argument("--method", choices=["fire", "damped"], default="fire")
    g.add_argument("--tol", type=_positive("--tol"), default=1e-4,
                   help="unbalanced-force ratio to reach")
    g.add_argument("--max-iter", type=_count("--max-iter", 1), default=100_000)
    g = shear.add_argument_group("output")
    g.add_argument("--json", type=Path, help="write the response as JSON")
    g.add_argument("--plot", type=Path, help="write a stress-strain plot (PNG)")
    g.add_argument("--save-state", type=Path, help="write the final RVE state (HDF5)")
    g.add_argument("--quiet", action="store_true")
    return parser


def _rve_shear(args) -> int:
    import numpy as np

    from micro_worker.loading import PathFormatError, load_path_file, run_path, simple_shear_path
    from micro_worker.packing import PackingFormatError, generate_packing, load_packing_csv
    from micro_worker.frame import BC_CODES, FrameError, build_frame
    from micro_worker.relax import BoundaryParams, LinearCoulomb, RelaxParams

    if args.radius_min > args.radius_max:
        raise CliError(f"--radius-min ({args.radius_min}) must not exceed --radius-max ({args.radius_max})")
    if args.tol >= 1:
        raise CliError(f"--tol must be in (0, 1), got {args.tol}")
    kt = args.kn / 2 if args.kt is None else args.kt
    try:
        params = RelaxParams(contact=LinearCoulomb(kn=args.kn, kt=kt, mu=args.mu),
                             method=args.method, tol=args.tol, max_iter=args.max_iter,
                             boundary=BoundaryParams(bc=args.bc, eps_f_factor=args.eps_f))
        path = load_path_file(args.path) if args.path else simple_shear_path(args.gamma, args.steps)
        if args.packing:
            state = load_packing_csv(args.packing)
            origin = str(args.packing)
        else:
            state, report = generate_packing(args.particles, args.radius_min, args.radius_max,
                                             pressure=args.pressure, seed=args.seed, kn=args.kn,
                                             distribution=args.distribution)
            origin = (f"generated N={report.n_particles} phi={report.packing_fraction:.4f} "
                      f"Z={report.coordination:.3f} rattlers={report.rattlers} p={report.pressure:.4g}")
    except (PackingFormatError, PathFormatError, ValueError) as exc:
        raise CliError(str(exc)) from None
    except RuntimeError as exc:  # packing generation could not reach the target
        print(f"fe2dem: {exc}", file=sys.stderr)
        return 1
    frame = None
    if args.bc != "periodic":
        try:
            state, frame = build_frame(state)
        except FrameError as exc:
            print(f"fe2dem: {exc}", file=sys.stderr)
            return 1
        origin += (f"; frame: {len(frame.frame)} frame copies of {frame.n_copies}, "
                   f"{int(frame.held(BC_CODES[args.bc]).sum())} held")
    if not args.quiet:
        print(f"packing: {origin}", file=sys.stderr)
    result = run_path(state, path, params, frame=frame)
    data = result.to_json()
    data["bc"] = args.bc
    if args.json:
        args.json.write_text(json.dumps(data))
    if args.save_state and result.final_state is not None:
        import h5py

        from micro_worker.state import save_state
        with h5py.File(args.save_state, "w") as fh:
            save_state(fh.create_group("rve"), result.final_state)
    if args.plot and result.sigma:
        _plot_shear(data, args.plot)
    its = np.array(data["iterations"][1:]) if len(data["iterations"]) > 1 else np.zeros(1)
    if not args.quiet:
        last = data["sigma"][-1] if data["sigma"] else [[math.nan] * 2] * 2
        print(f"{data['status']}: {len(data['sigma']) - 1} increments, final gamma "
              f"{data['gamma'][-1] if data['gamma'] else 0:.4g}, sigma12 {last[0][1]:.6g}, "
              f"sigma22 {last[1][1]:.6g}, mean iterations {its.mean():.1f}, wall {data['wall_s']:.2f} s")
    if result.status != "done":
        print(f"fe2dem: relaxation failed: {result.message}", file=sys.stderr)
        return 1
    return 0


def _plot_shear(data, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    gamma = np.array(data["gamma"])
    sigma = np.array(data["sigma"])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(gamma, sigma[:, 0, 1], label=r"$\sigma_{12}$")
    ax.plot(gamma, -sigma[:, 1, 1], label=r"$-\sigma_{22}$")
    ax.plot(gamma, -sigma[:, 0, 0], label=r"$-\sigma_{11}$", lw=0.8)
    ax.set_xlabel(r"$\gamma = F_{12}$")
    ax.set_ylabel("stress (force/length)")
    ax.set_title(f"RVE simple shear ({data.get('bc', 'periodic')})")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "rve" and args.rve_command == "shear":
            return _rve_shear(args)
    except CliError as exc:
        parser.exit(2, f"fe2dem: error: {exc}\n")
    parser.error("unknown command")
    return 2


if __name__ == "__main__":
    sys.exit(main())
