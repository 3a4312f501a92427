"""What every ``fe2dem`` command shares: the user-error exception, the checked option types
and the logging set-up of the long-running commands.

The option types are argparse ``type=`` callables: a bad value is rejected while parsing,
with a message naming the option and its admissible range, and exit status 2.
"""

from __future__ import annotations

import argparse
import math


class CliError(Exception):
    """A user error: printed as ``fe2dem: error: ...`` with exit status 2."""


def positive_float(name: str):
    """Option type: a finite number > 0."""

    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"{name} must be > 0 and finite, got {text}")
        return value

    return parse


def nonneg_float(name: str):
    """Option type: a finite number >= 0."""

    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not (value >= 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"{name} must be >= 0 and finite, got {text}")
        return value

    return parse


def float_in(name: str, low: float, high: float):
    """Option type: a finite number in [low, high]."""

    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not (low <= value <= high):
            raise argparse.ArgumentTypeError(
                f"{name} = {text} is outside the admissible range [{low:g}, {high:g}]"
            )
        return value

    return parse


def int_at_least(name: str, low: int):
    """Option type: an integer >= ``low``."""

    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{name} must be >= {low}, got {value}")
        return value

    return parse


LOG_LEVELS = ["DEBUG", "INFO", "WARNING", "ERROR"]


def add_log_level(cmd) -> None:
    """The ``--log-level`` option of the long-running commands (router, worker, api)."""
    cmd.add_argument("--log-level", default="INFO", choices=LOG_LEVELS)


def setup_logging(level: str) -> None:
    """Log records to stderr with time, logger and level (the services' log format)."""
    import logging

    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
