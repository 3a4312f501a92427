"""``fe2dem api``: the REST job service with the macro server in the same process.

    fe2dem api --connect tcp/127.0.0.1:7447 --store /shared/store [--host 127.0.0.1 --port 8000]
    fe2dem api --workers 2 --store ./store          # router + 2 workers in one command

A router, workers serving ``--store`` and one ``fe2dem api`` make a complete deployment:
the API's zenoh session carries a :class:`macro_server.distributed.dispatch.Dispatcher` through which
the queued RVE jobs are evaluated.  This module is imported when the parser is built, so it
imports nothing heavy at module level.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

log = logging.getLogger("fe2dem.api")


def _add_api_parser(sub) -> None:
    """Add the ``api`` sub-command to the ``fe2dem`` sub-parsers ``sub``."""
    from services.api.config import DEFAULT_MAX_BODY_BYTES, DEFAULT_MAX_JOB_SIZE, TOKEN_ENV
    from services.cli import _count as _int_at_least  # the CLI's integer option type

    api = sub.add_parser(
        "api",
        help="the REST job service (and macro server) on a deployment",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    api.add_argument(
        "--connect",
        action="append",
        default=[],
        help="zenoh endpoint of the deployment's router (repeatable)",
    )
    api.add_argument(
        "--listen", action="append", default=[], help="zenoh endpoint to listen on (repeatable)"
    )
    api.add_argument("--zenoh-config", default=None, help="a zenoh JSON5 configuration file")
    api.add_argument("--namespace", default="fe2dem", help="key namespace of the deployment")
    api.add_argument(
        "--store",
        type=Path,
        required=True,
        help="store root shared with the workers (their --store); jobs live in STORE/jobs/<id>/",
    )
    api.add_argument(
        "--host", default="127.0.0.1", help="address to bind; beyond loopback a token is mandatory"
    )
    api.add_argument("--port", type=_int_at_least("--port", 0), default=8000)
    api.add_argument(
        "--token-file",
        type=Path,
        default=None,
        help=f"file holding the bearer token (default: ${TOKEN_ENV}, if set)",
    )
    api.add_argument(
        "--max-body-bytes",
        type=_int_at_least("--max-body-bytes", 1024),
        default=DEFAULT_MAX_BODY_BYTES,
        help="largest request body (413 above)",
    )
    api.add_argument(
        "--max-job-size",
        type=_int_at_least("--max-job-size", 1),
        default=DEFAULT_MAX_JOB_SIZE,
        help="largest job: elements × Gauss points per element × particles per RVE (422 above)",
    )
    api.add_argument(
        "--workers",
        type=_int_at_least("--workers", 0),
        default=0,
        help="0: use the deployment's workers; N > 0: start a router and N "
        "workers in this process (a one-command local service)",
    )
    api.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def _make_server(config, on_exit):
    """uvicorn's server, calling ``on_exit`` as soon as it is asked to exit (the open event
    streams end then, so that the graceful shutdown does not wait for them)."""
    import uvicorn

    class Server(uvicorn.Server):
        def handle_exit(self, sig, frame):
            on_exit()
            super().handle_exit(sig, frame)

    return Server(config)


def _fail(message: str) -> int:
    print(f"fe2dem: error: {message}", file=sys.stderr)
    return 2


def run_api(args) -> int:
    """Run ``fe2dem api`` until SIGTERM/SIGINT; returns the exit status (2: bad settings)."""
    from services.api.config import ApiSettings, SettingsError

    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    try:
        settings = ApiSettings.from_args(args)
    except SettingsError as exc:
        return _fail(str(exc))
    try:
        settings.store.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return _fail(f"--store: cannot create {settings.store} ({exc.strerror or exc})")
    if settings.workers > 0:
        return _with_local_deployment(settings)
    from macro_server.distributed.dispatch import Dispatcher
    from micro_worker.service.keys import Keys
    from micro_worker.service.transport import ZenohSettings, open_session

    try:
        mode = "peer" if settings.listen else "client"
        zenoh_settings = ZenohSettings(
            mode=mode,
            connect=settings.connect,
            listen=settings.listen,
            config_file=settings.zenoh_config,
        )
    except ValueError as exc:
        return _fail(str(exc))
    keys = Keys(settings.namespace)
    session = open_session(zenoh_settings)
    dispatcher = None
    try:
        dispatcher = Dispatcher(session, keys)
        return _serve(settings, session, dispatcher, keys)
    finally:
        if dispatcher is not None:
            dispatcher.close()
        session.close()


def _with_local_deployment(settings) -> int:
    from services.cluster import LocalDeployment

    with LocalDeployment(
        settings.workers, settings.store, namespace=settings.namespace, quiet=False
    ) as deployment:
        log.info(
            "local deployment: router on %s, %d worker(s)", deployment.endpoint, settings.workers
        )
        return _serve(settings, deployment.session, deployment.dispatcher, deployment.keys)


def _serve(settings, session, dispatcher, keys) -> int:
    """uvicorn on the application until it is asked to stop; the manager is stopped too."""
    import uvicorn

    from services.api.app import create_app
    from services.api.manager import JobManager
    from services.cluster import stop_on_signals

    manager = JobManager(settings.store, dispatcher=dispatcher, session=session, keys=keys)
    app = create_app(settings, manager)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        timeout_graceful_shutdown=5,
        log_level=settings.log_level.lower(),
    )
    server = _make_server(config, on_exit=manager.end_streams)
    # uvicorn re-raises the signal it caught once it has shut down, under the handlers that
    # were there before it: ours only set an event, so the callers' finally-blocks run (the
    # zenoh session must be closed) and the exit status is 0
    stop_on_signals()
    try:
        server.run()
    finally:
        manager.stop()
    return 0 if server.started else 1
