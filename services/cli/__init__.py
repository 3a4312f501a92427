"""The ``fe2dem`` command line.

fe2dem rve shear|bounds|size-study   single-RVE runs
fe2dem run JOB.toml [--workers N]     a two-scale job (router + N workers on loopback)
fe2dem router --listen tcp/127.0.0.1:7447
fe2dem worker --connect tcp/127.0.0.1:7447 --store DIR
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


def _add_rve_options(cmd, shear: bool):
    g = cmd.add_argument_group("packing")
    if shear:
        g.add_argument(
            "--packing", type=Path, help="CSV packing (x,y,radius); overrides generation"
        )
    g.add_argument("--particles", type=_count("--particles", 2), default=256)
    g.add_argument("--shape", choices=["disk", "ellipse"], default="disk")
    g.add_argument(
        "--aspect",
        type=_positive("--aspect"),
        default=1.5,
        help="ellipses: aspect ratio a/b (>= 1)",
    )
    g.add_argument(
        "--aspect-spread",
        type=_nonneg("--aspect-spread"),
        default=0.0,
        help="ellipses: aspect ratios drawn uniformly in aspect (1 ± spread)",
    )
    g.add_argument("--radius-min", type=_positive("--radius-min"), default=0.5)
    g.add_argument("--radius-max", type=_positive("--radius-max"), default=0.7)
    g.add_argument("--distribution", choices=["bidisperse", "uniform"], default="bidisperse")
    g.add_argument("--seed", type=_count("--seed", 0), default=0)
    g.add_argument(
        "--pressure",
        type=_positive("--pressure"),
        default=100.0,
        help="confining pressure of the generated packing (force/length)",
    )
    g = cmd.add_argument_group("model")
    if shear:
        g.add_argument(
            "--bc",
            choices=["periodic", "D", "P", "S"],
            default="periodic",
            help="boundary constraint: periodic = deforming periodic cell h = F H; on "
            "the boundary frame D = linear displacements, P = periodic, "
            "S = uniform traction",
        )
        g.add_argument(
            "--eps-f",
            type=_positive("--eps-f"),
            default=100.0,
            help="frame penalty ε_f in units of k_n (D, P, S)",
        )
    else:
        g.add_argument(
            "--eps-f",
            type=_positive("--eps-f"),
            default=100.0,
            help="frame penalty ε_f in units of k_n for the main curves",
        )
        g.add_argument(
            "--eps-study",
            default="10,1000",
            help="further ε_f/k_n values (comma-separated, '' for none) whose curves "
            "show the penalty's effect",
        )
    g.add_argument("--kn", type=_positive("--kn"), default=1.0e5)
    g.add_argument("--kt", type=_nonneg("--kt"), default=None, help="default kn/2")
    g.add_argument("--mu", type=_nonneg("--mu"), default=0.5)
    g = cmd.add_argument_group("loading")
    g.add_argument("--gamma", type=float, default=0.1)
    g.add_argument("--steps", type=_count("--steps", 1), default=500)
    if shear:
        g.add_argument(
            "--path", type=Path, help="file of F's (F11 F12 F21 F22 per line) instead of shear"
        )
    g = cmd.add_argument_group("relaxation")
    g.add_argument("--method", choices=["fire", "damped"], default="fire")
    g.add_argument(
        "--tol", type=_positive("--tol"), default=1e-4, help="unbalanced-force ratio to reach"
    )
    g.add_argument("--max-iter", type=_count("--max-iter", 1), default=100_000)
    g.add_argument(
        "--cutbacks",
        type=_count("--cutbacks", 0),
        default=4,
        help="halve a failing increment up to this many times (default 4)",
    )
    g = cmd.add_argument_group("output")
    if shear:
        g.add_argument("--json", type=Path, help="write the response as JSON")
        g.add_argument("--plot", type=Path, help="write a stress-strain plot (PNG)")
        g.add_argument("--save-state", type=Path, help="write the final RVE state (HDF5)")
    else:
        g.add_argument(
            "--out", type=Path, required=True, help="folder for bounds.json and bounds.png"
        )
    g.add_argument("--quiet", action="store_true")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fe2dem", description="Two-scale FE x DEM for granular media"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    rve = sub.add_parser("rve", help="single-RVE (micro-scale) runs")
    rve_sub = rve.add_subparsers(dest="rve_command", required=True)
    shear = rve_sub.add_parser(
        "shear",
        help="quasi-static simple shear F = [[1, γ], [0, 1]]",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _add_rve_options(shear, shear=True)
    bounds = rve_sub.add_parser(
        "bounds",
        help="simple shear of one packing under D, P, S and the periodic cell",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _add_rve_options(bounds, shear=False)
    run = sub.add_parser(
        "run",
        help="run a two-scale job file (TOML) on this machine",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    run.add_argument("job", type=Path, help="job file (TOML, see examples/)")
    run.add_argument(
        "--out", type=Path, default=None, help="output folder (default: the job's output.folder)"
    )
    run.add_argument(
        "--workers",
        type=_count("--workers", 0),
        default=1,
        help="RVE worker processes: a zenoh router in this process and N workers "
        "on loopback (0: the RVEs are relaxed in this process)",
    )
    run.add_argument(
        "--local",
        action="store_true",
        help="a plain process pool of --workers instead of zenoh workers",
    )
    run.add_argument(
        "--connect",
        action="append",
        default=[],
        help="use the workers of a running deployment through this zenoh "
        "endpoint (with --store: their store root, containing --out)",
    )
    run.add_argument(
        "--store", type=Path, default=None, help="the workers' store root (with --connect)"
    )
    run.add_argument("--namespace", default="fe2dem", help="key namespace (with --connect)")
    run.add_argument(
        "--keep-steps",
        type=_count("--keep-steps", 2),
        default=None,
        help="committed RVE steps the store keeps (default: all; step 0 always)",
    )
    run.add_argument(
        "--resume",
        action="store_true",
        help="continue from the last converged step in the output folder",
    )
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_service_parsers(sub)
    size = rve_sub.add_parser(
        "size-study",
        help="scatter of the homogenized stress over seeds against RVE size",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    size.add_argument("--sizes", default="64,128,256,512", help="particle counts, comma-separated")
    size.add_argument("--seeds", type=_count("--seeds", 1), default=4, help="packings per size")
    size.add_argument("--bcs", default="periodic,D,P,S", help="constraints, comma-separated")
    size.add_argument("--shape", choices=["disk", "ellipse"], default="disk")
    size.add_argument("--aspect", type=_positive("--aspect"), default=1.5)
    size.add_argument("--gamma", type=_positive("--gamma"), default=0.002)
    size.add_argument("--steps", type=_count("--steps", 1), default=10)
    size.add_argument("--eps-f", type=_positive("--eps-f"), default=100.0)
    size.add_argument("--kn", type=_positive("--kn"), default=1.0e5)
    size.add_argument("--mu", type=_nonneg("--mu"), default=0.5)
    size.add_argument("--pressure", type=_positive("--pressure"), default=100.0)
    size.add_argument("--tol", type=_positive("--tol"), default=1e-4)
    size.add_argument(
        "--cutbacks",
        type=_count("--cutbacks", 0),
        default=4,
        help="halve a failing increment up to this many times (default 4)",
    )
    size.add_argument(
        "--max-iter",
        type=_count("--max-iter", 1),
        default=300_000,
        help="relaxation iterations allowed per increment",
    )
    size.add_argument("--out", type=Path, required=True, help="folder for size.json and size.png")
    size.add_argument("--quiet", action="store_true")
    return parser


def _zenoh_args(cmd, connect: bool, listen: bool):
    if connect:
        cmd.add_argument(
            "--connect",
            action="append",
            default=[],
            help="zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447",
        )
    if listen:
        cmd.add_argument(
            "--listen", action="append", default=[], help="zenoh endpoint to listen on (repeatable)"
        )
    cmd.add_argument("--zenoh-config", default=None, help="a zenoh JSON5 configuration file")
    cmd.add_argument("--namespace", default="fe2dem", help="key namespace of the deployment")
    cmd.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def _add_service_parsers(sub):
    router = sub.add_parser(
        "router",
        help="a zenoh router for workers, servers and the API",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _zenoh_args(router, connect=False, listen=True)
    worker = sub.add_parser(
        "worker",
        help="a micro worker serving RVE relaxations over zenoh",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _zenoh_args(worker, connect=True, listen=True)
    worker.add_argument(
        "--store",
        type=Path,
        required=True,
        help="store root (shared filesystem) holding the jobs' RVE states",
    )
    worker.add_argument("--id", default=None, help="worker id (default: <host>-<pid>)")
    worker.add_argument(
        "--cache-states",
        type=_count("--cache-states", 0),
        default=4096,
        help="committed RVE states kept in memory",
    )
    worker.add_argument(
        "--hold-states",
        type=_count("--hold-states", 0),
        default=4096,
        help="trial RVE states held in memory until the server accepts a step "
        "(0: write every batch's at once)",
    )
    worker.add_argument(
        "--heartbeat-file",
        type=Path,
        default=None,
        help="touched by the serving loop between batches (container health checks)",
    )
    worker.add_argument(
        "--parent-pid",
        type=int,
        default=None,
        help="leave when this process is gone (workers started by fe2dem run)",
    )
    from services.api.cli_entry import _add_api_parser

    _add_api_parser(sub)


def _zenoh_settings(args, mode):
    from micro_worker.service.transport import ZenohSettings

    try:
        return ZenohSettings(
            mode=mode,
            connect=tuple(getattr(args, "connect", []) or ()),
            listen=tuple(getattr(args, "listen", []) or ()),
            config_file=args.zenoh_config,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _logging(args):
    import logging

    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )


def _router(args) -> int:
    from micro_worker.service.keys import Keys
    from services.cluster import run_router, stop_on_signals

    _logging(args)
    Keys(args.namespace)
    if not args.listen and not args.zenoh_config:
        raise CliError("--listen: give at least one endpoint, e.g. tcp/127.0.0.1:7447")
    run_router(
        _zenoh_settings(args, "router"),
        stop_on_signals(),
        on_ready=lambda: print(f"router listening on {', '.join(args.listen)}", flush=True),
    )
    return 0


def _worker(args) -> int:
    from micro_worker.service.keys import Keys
    from micro_worker.service.worker import serve
    from services.cluster import stop_on_signals

    _logging(args)
    try:
        keys = Keys(args.namespace)
        if args.id is not None:
            keys.worker_solve(args.id)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if not args.store.is_dir():
        raise CliError(f"--store: {args.store} is not a folder")
    if not args.connect and not args.listen and not args.zenoh_config:
        raise CliError("--connect: give the router's endpoint, e.g. tcp/127.0.0.1:7447")
    served = serve(
        _zenoh_settings(args, "peer"),
        args.store,
        keys,
        worker_id=args.id,
        stop=stop_on_signals(),
        cache_states=args.cache_states,
        hold_states=args.hold_states,
        heartbeat=args.heartbeat_file,
        parent_pid=args.parent_pid,
        on_ready=lambda wid: print(f"worker {wid} ready", flush=True),
    )
    print(f"worker served {served} batches", flush=True)
    return 0


def _setup(args):
    """Contact parameters, load path and the packing of an rve command (CliError on bad input)."""
    from micro_worker.dem.loading import PathFormatError, load_path_file, simple_shear_path
    from micro_worker.dem.packing import PackingFormatError, generate_packing, load_packing_csv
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
        )
        path_file = getattr(args, "path", None)
        path = load_path_file(path_file) if path_file else simple_shear_path(args.gamma, args.steps)
        if getattr(args, "packing", None):
            state = load_packing_csv(args.packing)
            origin = str(args.packing)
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
            )
            shape = f"ellipses a/b={args.aspect:g}" if ellipse else "disks"
            origin = (
                f"generated N={report.n_particles} {shape} phi={report.packing_fraction:.4f} "
                f"Z={report.coordination:.3f} rattlers={report.rattlers} p={report.pressure:.4g}"
            )
    except (PackingFormatError, PathFormatError, ValueError) as exc:
        raise CliError(str(exc)) from None
    return params, path, state, origin


def _run_constraint(state, path, params, bc, eps_f, quiet, cutbacks=0):
    """Run ``path`` under constraint ``bc``; returns (rve-shear JSON dict, PathResult)."""
    from micro_worker.dem.frame import build_frame
    from micro_worker.dem.loading import run_path
    from micro_worker.dem.relax import BoundaryParams

    params = params.with_(boundary=BoundaryParams(bc=bc, eps_f_factor=eps_f))
    frame = None
    frame_info = None
    if bc != "periodic":
        state, frame = build_frame(state)
        total = len(set(frame.copy_of[frame.ties[:, 0]].tolist()))
        frame_info = {"copies": int(frame.n_copies), "frame_particles": total}
        extra = ""
        if bc == "S":
            tied = frame.periodic_ties(params.boundary.s_support_contacts)
            weak = len(set(frame.copy_of[frame.ties[tied, 0]].tolist()))
            frame_info["traction_particles"] = total - weak
            extra = f", {total - weak} of {total} frame particles carry the traction"
        if not quiet:
            print(
                f"{bc}: frame of {len(frame.frame)} copies ({frame.n_copies} in all{extra}), "
                f"eps_f = {eps_f:g} k_n",
                file=sys.stderr,
            )
    result = run_path(state, path, params, frame=frame, max_cutbacks=cutbacks)
    data = result.to_json()
    data["bc"] = bc
    data["eps_f"] = eps_f if bc != "periodic" else None
    data["frame"] = frame_info
    return data, result


def _summary(data) -> str:
    import numpy as np

    its = np.array(data["iterations"][1:]) if len(data["iterations"]) > 1 else np.zeros(1)
    last = data["sigma"][-1] if data["sigma"] else [[math.nan] * 2] * 2
    return (
        f"{data['status']}: {len(data['sigma']) - 1} increments, final gamma "
        f"{data['gamma'][-1] if data['gamma'] else 0:.4g}, sigma12 {last[0][1]:.6g}, "
        f"sigma22 {last[1][1]:.6g}, mean iterations {its.mean():.1f}, wall {data['wall_s']:.2f} s"
    )


def _rve_shear(args) -> int:
    from micro_worker.dem.frame import FrameError

    try:
        params, path, state, origin = _setup(args)
    except RuntimeError as exc:  # packing generation could not reach the target
        print(f"fe2dem: {exc}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"packing: {origin}", file=sys.stderr)
    try:
        data, result = _run_constraint(
            state, path, params, args.bc, args.eps_f, args.quiet, args.cutbacks
        )
    except FrameError as exc:
        print(f"fe2dem: {exc}", file=sys.stderr)
        return 1
    if args.json:
        args.json.write_text(json.dumps(data))
    if args.save_state and result.final_state is not None:
        import h5py

        from micro_worker.dem.state import save_state

        with h5py.File(args.save_state, "w") as fh:
            save_state(fh.create_group("rve"), result.final_state)
    if args.plot and result.sigma:
        _plot_shear(data, args.plot)
    if not args.quiet:
        print(_summary(data))
    if result.status != "done":
        print(f"fe2dem: relaxation failed: {result.message}", file=sys.stderr)
        return 1
    return 0


def _rve_bounds(args) -> int:
    from micro_worker.dem.frame import FrameError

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
    runs = {}
    failed = []
    try:
        for bc in ("periodic", "D", "P", "S"):
            runs[bc], _ = _run_constraint(
                state, path, params, bc, args.eps_f, args.quiet, args.cutbacks
            )
            if not args.quiet:
                print(f"{bc}: {_summary(runs[bc])}", file=sys.stderr)
        for eps in study:
            for bc in ("D", "P", "S"):
                key = f"{bc}@eps_f={eps:g}"
                runs[key], _ = _run_constraint(state, path, params, bc, eps, True, args.cutbacks)
    except FrameError as exc:
        print(f"fe2dem: {exc}", file=sys.stderr)
        return 1
    failed = [k for k, d in runs.items() if d["status"] != "done"]
    (args.out / "bounds.json").write_text(json.dumps(runs))
    _plot_bounds(runs, args.out / "bounds.png", origin)
    if not args.quiet:
        print(f"wrote {args.out / 'bounds.json'} and {args.out / 'bounds.png'}")
    if failed:
        for k in failed:
            print(f"fe2dem: {k} failed: {runs[k]['message']}", file=sys.stderr)
        return 1
    return 0


def _rve_size_study(args) -> int:
    import time

    import numpy as np

    from micro_worker.dem.loading import simple_shear_path
    from micro_worker.dem.packing import generate_packing
    from micro_worker.dem.relax import LinearCoulomb, RelaxParams

    try:
        sizes = [int(v) for v in args.sizes.split(",") if v.strip()]
    except ValueError:
        raise CliError(f"--sizes must be comma-separated integers, got {args.sizes!r}") from None
    if not sizes or min(sizes) < 16:
        raise CliError(f"--sizes: need particle counts >= 16, got {args.sizes!r}")
    bcs = [b.strip() for b in args.bcs.split(",") if b.strip()]
    bad = [b for b in bcs if b not in ("periodic", "D", "P", "S")]
    if bad or not bcs:
        raise CliError(f"--bcs: {bad or bcs} not in ['periodic', 'D', 'P', 'S']")
    params = RelaxParams(
        contact=LinearCoulomb.from_spec(kn=args.kn, mu=args.mu),
        tol=args.tol,
        max_iter=args.max_iter,
    )
    path = simple_shear_path(args.gamma, args.steps)
    rows = []
    for n in sizes:
        for seed in range(args.seeds):
            try:
                state, report = generate_packing(
                    n,
                    0.5,
                    0.7,
                    pressure=args.pressure,
                    seed=seed,
                    kn=args.kn,
                    aspect=args.aspect if args.shape == "ellipse" else 1.0,
                )
            except RuntimeError as exc:
                rows.append({"n": n, "seed": seed, "error": str(exc)})
                continue
            for bc in bcs:
                t0 = time.process_time()
                data, result = _run_constraint(
                    state, path, params, bc, args.eps_f, True, args.cutbacks
                )
                row = {
                    "n": n,
                    "seed": seed,
                    "bc": bc,
                    "status": data["status"],
                    "cpu_s": time.process_time() - t0,
                    "message": data["message"],
                }
                if data["status"] == "done":
                    sigma = np.array(data["sigma"])
                    row.update(
                        {
                            "shear_modulus": float((sigma[-1, 0, 1] - sigma[0, 0, 1]) / args.gamma),
                            "sigma12": float(sigma[-1, 0, 1]),
                            "pressure": float(-0.5 * np.trace(sigma[-1])),
                        }
                    )
                rows.append(row)
                if not args.quiet:
                    print(
                        f"N={n} seed={seed} {bc}: {data['status']} "
                        f"G={row.get('shear_modulus', float('nan')):.4g} cpu {row['cpu_s']:.2f} s",
                        file=sys.stderr,
                    )
    summary = {}
    for bc in bcs:
        for n in sizes:
            g = [
                r["shear_modulus"]
                for r in rows
                if r.get("bc") == bc and r["n"] == n and r.get("status") == "done"
            ]
            cost = [r["cpu_s"] for r in rows if r.get("bc") == bc and r["n"] == n]
            if g:
                summary[f"{bc}/{n}"] = {
                    "mean": float(np.mean(g)),
                    "std": float(np.std(g)),
                    "samples": len(g),
                    "mean_cpu_s": float(np.mean(cost)),
                }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "size.json").write_text(
        json.dumps({"runs": rows, "summary": summary, "gamma": args.gamma, "shape": args.shape})
    )
    _plot_size(rows, summary, bcs, sizes, args.out / "size.png")
    if not args.quiet:
        print(f"wrote {args.out / 'size.json'} and {args.out / 'size.png'}")
    return 1 if any(r.get("status") != "done" for r in rows) else 0


def _plot_size(rows, summary, bcs, sizes, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"D": "C3", "P": "C0", "S": "C2", "periodic": "k"}
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    for k, bc in enumerate(bcs):
        shift = 1 + 0.04 * (k - len(bcs) / 2)
        pts = [r for r in rows if r.get("bc") == bc and r.get("status") == "done"]
        ax.scatter(
            [r["n"] * shift for r in pts],
            [r["shear_modulus"] for r in pts],
            s=12,
            color=colors[bc],
            alpha=0.6,
        )
        ns = [n for n in sizes if f"{bc}/{n}" in summary]
        ax.errorbar(
            [n * shift for n in ns],
            [summary[f"{bc}/{n}"]["mean"] for n in ns],
            [summary[f"{bc}/{n}"]["std"] for n in ns],
            color=colors[bc],
            capsize=3,
            label=bc,
        )
        bx.loglog(
            ns, [summary[f"{bc}/{n}"]["mean_cpu_s"] for n in ns], "o-", color=colors[bc], label=bc
        )
    ax.set_xscale("log")
    ax.set_xlabel("particles N")
    ax.set_ylabel("secant shear modulus Δσ12/γ")
    ax.set_title("scatter over seeds (mean ± std)")
    ax.legend(fontsize=8)
    bx.set_xlabel("particles N")
    bx.set_ylabel("CPU s per path")
    bx.set_title("cost")
    bx.legend(fontsize=8)
    for a in (ax, bx):
        a.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def _plot_bounds(runs, out: Path, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    colors = {"D": "C3", "P": "C0", "S": "C2", "periodic": "k"}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for key, data in runs.items():
        if not data["sigma"]:
            continue
        bc = key.split("@")[0]
        main = "@" not in key
        gamma = np.array(data["gamma"])
        sigma = np.array(data["sigma"])
        style = dict(
            color=colors[bc],
            lw=1.6 if main else 0.8,
            ls="-" if main else "--",
            alpha=1.0 if main else 0.7,
        )
        if bc == "periodic":
            style.update(ls=":", lw=1.4)
        label = (
            key
            if not main
            else (f"{bc} (ε_f = {data['eps_f']:g} k_n)" if data["eps_f"] else "periodic cell")
        )
        axes[0].plot(gamma, sigma[:, 0, 1], label=label, **style)
        axes[1].plot(gamma, -sigma[:, 1, 1], **style)
    axes[0].set_ylabel(r"$\sigma_{12}$")
    axes[1].set_ylabel(r"$-\sigma_{22}$")
    for ax in axes:
        ax.set_xlabel(r"$F_{12}$")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"Bounds D ≥ P ≥ S: {title}", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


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


def _sigterm_as_interrupt():
    """SIGTERM stops a run like Ctrl-C: the step in hand is abandoned, the committed ones
    stay resumable, and the worker processes and zenoh sessions are closed."""
    import signal

    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not cut the teardown
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def _run_job(args) -> int:
    from macro_server.fe.mesh import MeshError
    from macro_server.job import JobFailed, run_job
    from macro_server.job.schema import JobError, load_job

    try:
        job = load_job(args.job)
    except JobError as exc:
        raise CliError(str(exc)) from None
    out = args.out if args.out is not None else args.job.parent / job.output.folder
    _sigterm_as_interrupt()
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(
            total=1.0,
            unit="λ",
            bar_format="{l_bar}{bar}| λ {n:.3f}/1 [{elapsed}<{remaining}{postfix}]",
            file=sys.stderr,
        )

    def on_progress(p):
        if bar is None:
            return
        bar.n = p.load
        bar.set_postfix_str(
            f"{p.phase} step {p.step} it {p.iteration} "
            f"res {p.residual:.2e} gp {p.points_done}/{p.points_total}",
            refresh=False,
        )
        bar.refresh()

    try:
        result = _run_with_services(args, job, out, on_progress, run_job)
    except (JobFailed, MeshError) as exc:
        if bar is not None:
            bar.close()
        print(f"fe2dem: {exc}", file=sys.stderr)
        return 1
    if bar is not None:
        bar.close()
    print(
        f"{result['status']}: {result['message']} ({len(result['steps']) - 1} steps, "
        f"{result['gauss_points']} Gauss points); wrote {out / 'result.json'}"
    )
    return 0 if result["status"] == "done" else 1


def _run_with_services(args, job, out, on_progress, run_job):
    """In this process (--workers 0), a process pool (--local), the workers of a running
    deployment (--connect), or an embedded router + N workers (the default)."""
    common = dict(resume=args.resume, base=args.job.parent, on_progress=on_progress)
    if job.material.type != "rve" or (args.workers == 0 and not args.connect) or args.local:
        return run_job(job, out, workers=args.workers, **common)
    if args.connect:
        from macro_server.distributed.dispatch import Dispatcher
        from micro_worker.service.keys import Keys
        from micro_worker.service.transport import ZenohSettings, open_session

        if args.store is None:
            raise CliError("--store: the workers' store root is needed with --connect")
        try:
            settings, keys = (
                ZenohSettings(mode="client", connect=tuple(args.connect)),
                Keys(args.namespace),
            )
        except ValueError as exc:
            raise CliError(str(exc)) from None
        with open_session(settings) as session:
            dispatcher = Dispatcher(session, keys)
            try:
                return _run_published(
                    run_job,
                    job,
                    out,
                    session,
                    keys,
                    dispatcher,
                    args.store,
                    common,
                    args.keep_steps,
                )
            finally:
                dispatcher.close()
    from services.cluster import LocalDeployment

    out.mkdir(parents=True, exist_ok=True)
    with LocalDeployment(args.workers, out.resolve().parent) as d:
        return _run_published(
            run_job, job, out, d.session, d.keys, d.dispatcher, d.root, common, args.keep_steps
        )


def _run_published(run_job, job, out, session, keys, dispatcher, root, common, keep_steps=None):
    """run_job on remote workers, its progress also published on zenoh."""
    from macro_server.distributed.progress import ProgressPublisher
    from macro_server.job import JobFailed, RemoteContext
    from micro_worker.service.wire import WireError

    try:
        job_path = out.resolve().relative_to(Path(root).resolve()).as_posix()
        publisher = ProgressPublisher(session, keys, job_path, dispatcher)
    except (ValueError, WireError) as exc:
        raise JobFailed(
            f"--out {out}: must be a folder inside the store root {root} with a plain name ({exc})"
        ) from None
    show = common["on_progress"]

    def on_progress(p):
        publisher(p)
        show(p)

    try:
        return run_job(
            job,
            out,
            remote=RemoteContext(dispatcher, root, keep_steps=keep_steps),
            **{**common, "on_progress": on_progress},
        )
    finally:
        publisher.close()


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "rve" and args.rve_command == "shear":
            return _rve_shear(args)
        if args.command == "rve" and args.rve_command == "bounds":
            return _rve_bounds(args)
        if args.command == "rve" and args.rve_command == "size-study":
            return _rve_size_study(args)
        if args.command == "run":
            return _run_job(args)
        if args.command == "router":
            return _router(args)
        if args.command == "worker":
            return _worker(args)
        if args.command == "api":
            from services.api.cli_entry import run_api

            return run_api(args)
    except CliError as exc:
        parser.exit(2, f"fe2dem: error: {exc}\n")
    parser.error("unknown command")
    return 2


if __name__ == "__main__":
    sys.exit(main())
