"""``fe2dem api``: the REST job service (and the macro server) on a deployment.

    fe2dem api --connect tcp/127.0.0.1:7447 --store /shared/store [--host 127.0.0.1 --port 8000]
    fe2dem api --workers 2 --store ./store          # router + 2 workers in one command

This module parses the options into :class:`services.api.config.ApiSettings` and calls
:func:`services.api.serve.serve`. It is imported whenever the parser is built, so it
imports nothing heavy at module level (FastAPI, uvicorn and zenoh come with ``serve``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from services.api.config import DEFAULT_MAX_BODY_BYTES, DEFAULT_MAX_JOB_SIZE, TOKEN_ENV
from services.cli.options import CliError, add_log_level, int_at_least, setup_logging


def add_parsers(sub) -> None:
    """Add ``api`` to the ``fe2dem`` sub-parsers ``sub``."""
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
    api.add_argument("--port", type=int_at_least("--port", 0), default=8000)
    api.add_argument(
        "--token-file",
        type=Path,
        default=None,
        help=f"file holding the bearer token (default: ${TOKEN_ENV}, if set)",
    )
    api.add_argument(
        "--max-body-bytes",
        type=int_at_least("--max-body-bytes", 1024),
        default=DEFAULT_MAX_BODY_BYTES,
        help="largest request body (413 above)",
    )
    api.add_argument(
        "--max-job-size",
        type=int_at_least("--max-job-size", 1),
        default=DEFAULT_MAX_JOB_SIZE,
        help="largest job: elements × Gauss points per element × particles per RVE (422 above)",
    )
    api.add_argument(
        "--max-job-memory-mb",
        type=int_at_least("--max-job-memory-mb", 1),
        default=None,
        help="largest estimated memory of a job in MiB (422 above; default: half the RAM)",
    )
    api.add_argument(
        "--allowed-host",
        action="append",
        default=None,
        metavar="HOST",
        help="a Host header name to serve (repeatable; * for any); default: on loopback only "
        "localhost, 127.0.0.1 and [::1], beyond loopback any",
    )
    api.add_argument(
        "--allowed-origin",
        action="append",
        default=None,
        metavar="ORIGIN",
        help="a browser origin (scheme://host[:port]) allowed besides the service's own "
        "(repeatable)",
    )
    api.add_argument(
        "--root-path",
        default="",
        metavar="PREFIX",
        help="the path prefix under which a reverse proxy publishes the service and which it "
        "strips before forwarding (e.g. /fe2dem); default: served at the root",
    )
    api.add_argument(
        "--workers",
        type=int_at_least("--workers", 0),
        default=0,
        help="0: use the deployment's workers; N > 0: start a router and N "
        "workers in this process (a one-command local service)",
    )
    add_log_level(api)
    api.set_defaults(handler=run_api)


def run_api(args) -> int:
    """``fe2dem api`` until SIGTERM/SIGINT; bad settings are a CliError (exit status 2)."""
    from services.api.config import ApiSettings, SettingsError
    from services.api.serve import serve

    setup_logging(args.log_level)
    try:
        return serve(ApiSettings.from_args(args))
    except SettingsError as exc:
        raise CliError(str(exc)) from None
