"""The ``fe2dem`` command line.

    fe2dem rve shear|compress|biaxial|bounds|size-study   single-RVE runs   (services.cli.rve)
    fe2dem run JOB.toml [--workers N]     a two-scale job                   (services.cli.run)
    fe2dem router --listen tcp/127.0.0.1:7447                               (services.cli.deploy)
    fe2dem worker --connect tcp/127.0.0.1:7447 --store DIR                  (services.cli.deploy)
    fe2dem api --store DIR [--connect ... | --workers N]   the REST service (services.cli.api)

Each command module adds its sub-parsers and registers its handler on them with
``set_defaults(handler=...)``; :func:`main` parses and calls ``args.handler(args)``. A
handler returns the exit status; a :class:`~services.cli.options.CliError` it raises is
printed as ``fe2dem: error: ...`` with exit status 2, like argparse's own errors.
"""

from __future__ import annotations

import argparse
import sys

from services.cli import api, deploy, run, rve
from services.cli.options import CliError

__all__ = ["CliError", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The ``fe2dem`` parser; every leaf sub-command carries its ``handler``."""
    parser = argparse.ArgumentParser(
        prog="fe2dem", description="Two-scale FE x DEM for granular media"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    rve.add_parsers(sub)
    run.add_parsers(sub)
    deploy.add_parsers(sub)
    api.add_parsers(sub)
    return parser


def main(argv=None) -> int:
    """Run ``fe2dem`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except CliError as exc:
        parser.exit(2, f"fe2dem: error: {exc}\n")


if __name__ == "__main__":
    sys.exit(main())
