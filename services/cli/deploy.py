"""``fe2dem router`` and ``fe2dem worker``: the long-running processes of a deployment.

The processes themselves are :func:`services.cluster.run_router` and
:func:`micro_worker.service.worker.serve`; this module checks the options, builds their
zenoh settings and keys, and runs them until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from services.cli.options import CliError, add_log_level, int_at_least, setup_logging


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
    add_log_level(cmd)


def add_parsers(sub) -> None:
    """Add ``router`` and ``worker`` to the ``fe2dem`` sub-parsers ``sub``."""
    router = sub.add_parser(
        "router",
        help="a zenoh router for workers, servers and the API",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _zenoh_args(router, connect=False, listen=True)
    router.add_argument(
        "--users-file",
        default=None,
        help="the users admitted (lines user:password; sessions present FE2DEM_ZENOH_USER and "
        "FE2DEM_ZENOH_PASSWORD); required to listen beyond loopback",
    )
    router.set_defaults(handler=run_router)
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
        type=int_at_least("--cache-states", 0),
        default=4096,
        help="committed RVE states kept in memory",
    )
    worker.add_argument(
        "--hold-states",
        type=int_at_least("--hold-states", 0),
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
    worker.set_defaults(handler=run_worker)


def _zenoh_settings(args, mode):
    from micro_worker.service.transport import ZenohSettings

    try:
        return ZenohSettings(
            mode=mode,
            connect=tuple(getattr(args, "connect", []) or ()),
            listen=tuple(getattr(args, "listen", []) or ()),
            config_file=args.zenoh_config,
            users_file=getattr(args, "users_file", None),
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None


def run_router(args) -> int:
    """``fe2dem router``."""
    from micro_worker.service.keys import Keys
    from services.cluster import run_router, stop_on_signals

    setup_logging(args.log_level)
    Keys(args.namespace)
    if not args.listen and not args.zenoh_config:
        raise CliError("--listen: give at least one endpoint, e.g. tcp/127.0.0.1:7447")
    run_router(
        _zenoh_settings(args, "router"),  # refuses to listen beyond loopback unauthenticated
        stop_on_signals(),
        on_ready=lambda: print(f"router listening on {', '.join(args.listen)}", flush=True),
    )
    return 0


def run_worker(args) -> int:
    """``fe2dem worker``."""
    from micro_worker.service.keys import Keys
    from micro_worker.service.worker import serve
    from services.cluster import stop_on_signals

    setup_logging(args.log_level)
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
