"""``fe2dem run JOB.toml``: a two-scale job on this machine or on a running deployment.

Where the RVEs are relaxed follows from the options: in this process (``--workers 0`` or a
material other than ``rve``), a plain process pool (``--local``), the workers of a running
deployment (``--connect`` with ``--store``) or, by default, a router in this process and
``--workers`` worker processes on loopback (:class:`services.cluster.LocalDeployment`).
The job itself is :func:`macro_server.job.run_job`; this module shows its progress (tqdm
on stderr), publishes it on zenoh when the workers are remote, and prints the outcome.
Exit status 0: done; 1: the job failed or stopped; 2: bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from micro_worker.limits import BATCH_TIMEOUT_RANGE
from services.cli.options import CliError, float_in, int_at_least


def add_parsers(sub) -> None:
    """Add ``run`` to the ``fe2dem`` sub-parsers ``sub``."""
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
        type=int_at_least("--workers", 0),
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
        type=int_at_least("--keep-steps", 2),
        default=None,
        help="committed RVE steps the store keeps (default: all; step 0 always)",
    )
    run.add_argument(
        "--batch-timeout",
        type=float_in("--batch-timeout", *BATCH_TIMEOUT_RANGE),
        default=None,
        metavar="S",
        help="seconds a worker may take to answer one batch of RVEs before the batch goes "
        "to another worker (default: the job's dispatch.batch_timeout, else 600)",
    )
    run.add_argument(
        "--resume",
        action="store_true",
        help="continue from the last converged step in the output folder",
    )
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.set_defaults(handler=run_job_command)


def _sigterm_as_interrupt():
    """SIGTERM stops a run like Ctrl-C: the step in hand is abandoned, the committed ones
    stay resumable, and the worker processes and zenoh sessions are closed."""
    import signal

    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not cut the teardown
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def run_job_command(args) -> int:
    """``fe2dem run``."""
    from macro_server.fe.mesh import MeshError
    from macro_server.job import JobFailed, run_job
    from macro_server.job.runner import file_error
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
    except (JobFailed, MeshError, OSError) as exc:  # OSError: the output folder (set-up)
        if bar is not None:
            bar.close()
        print(f"fe2dem: {file_error(exc) if isinstance(exc, OSError) else exc}", file=sys.stderr)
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
                    args.batch_timeout,
                )
            finally:
                dispatcher.close()
    from services.cluster import LocalDeployment

    out.mkdir(parents=True, exist_ok=True)
    with LocalDeployment(args.workers, out.resolve().parent) as d:
        return _run_published(
            run_job,
            job,
            out,
            d.session,
            d.keys,
            d.dispatcher,
            d.root,
            common,
            args.keep_steps,
            args.batch_timeout,
        )


def _run_published(
    run_job, job, out, session, keys, dispatcher, root, common, keep_steps=None, batch_timeout=None
):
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
            remote=RemoteContext(
                dispatcher, root, keep_steps=keep_steps, batch_timeout_s=batch_timeout
            ),
            **{**common, "on_progress": on_progress},
        )
    finally:
        publisher.close()
