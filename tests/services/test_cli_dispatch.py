"""`fe2dem`'s dispatch table: every sub-command has a handler and a help; the CLI and the
API package import each other in one direction only."""

import argparse
import subprocess
import sys

import pytest

from services.cli import build_parser, main

COMMANDS = [
    ("rve", "shear"),
    ("rve", "bounds"),
    ("rve", "size-study"),
    ("rve", "compress"),
    ("rve", "biaxial"),
    ("run",),
    ("router",),
    ("worker",),
    ("api",),
]


def _leaves(parser, prefix=()):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield prefix, parser
        return
    for name, child in subs[0].choices.items():
        yield from _leaves(child, (*prefix, name))


def test_every_leaf_command_has_a_handler():
    leaves = dict(_leaves(build_parser()))
    assert sorted(leaves) == sorted(COMMANDS)
    for cmd, parser in leaves.items():
        assert callable(parser.get_default("handler")), cmd


@pytest.mark.parametrize("cmd", [(), ("rve",), *COMMANDS], ids=" ".join)
def test_help_exits_0(cmd, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([*cmd, "--help"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: fe2dem {' '.join(cmd)}".rstrip())


def test_the_api_package_does_not_import_the_cli():
    code = (
        "import sys, services.api.serve, services.api.app\n"
        "assert not [m for m in sys.modules if m.startswith('services.cli')], sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
