"""The ``delta-hil`` command line: its parser and its one place that turns errors into exit statuses.

Each subcommand is a module of :mod:`delta_hil.app.commands`. Bad input is one line on stderr and exit
status 2, a run that fails exit 1; anything else is a bug and keeps its traceback (``--debug``: every error
keeps it).
"""
from __future__ import annotations

import argparse
import itertools
import os
import sys
from collections.abc import Sequence
from typing import Any

from delta_hil.bus.protocol import load_database
from delta_hil.errors import DEBUG_ENV, InputError, OneLineParser, one_line
from delta_hil.system import compiled

from . import commands
from .runfolder import WriteError
from .signals import Terminated, handled

__all__ = ["main", "build_parser"]


class _Version(argparse.Action):
    """``--version``: the package's version and the protocol's (the DBC's VERSION), read when asked."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        from importlib.metadata import PackageNotFoundError, version

        try:
            package = version("delta-hil")
        except PackageNotFoundError:  # a source tree that was not installed
            from delta_hil import __version__ as package
        print(f"delta-hil {package} ({load_database().version})")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``delta-hil``."""
    ap = OneLineParser(prog="delta-hil", description="HIL stack for an input-delayed Delta robot.",
                       epilog="Each node alone (on a real bus, the controller with the robot as its plant): "
                              "python -m controller, python -m plant_emulator (both take --help); "
                              "a first hour: docs/tutorial.md")
    ap.add_argument("--version", action=_Version, help="the version of delta-hil and of its DBC protocol")
    ap.add_argument("--debug", action="store_true", help="the traceback of every error, not only of a bug (also in the nodes)")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    for command in commands.COMMANDS:
        command.add_parser(sub)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    try:
        argv = list(sys.argv[1:] if argv is None else argv)
        if "--debug" in itertools.takewhile(lambda a: a.startswith("-"), argv):  # before the subcommand
            os.environ[DEBUG_ENV] = "1"  # the nodes it starts inherit it
        if argv[:1] == ["bus"]:  # the bus process parses its own options
            return commands.bus.command(argparse.Namespace(bus_args=argv[1:]))
        args = build_parser().parse_args(argv)
        if notice := compiled.notice():  # the run goes on, interpreted: say so once
            print(notice, file=sys.stderr)
        return args.func(args)
    except WriteError as exc:  # the run happened; its results did not fit
        return one_line("delta-hil", exc, 1)
    except InputError as exc:  # bad input or environment, one line; anything else is a bug and keeps its traceback
        return one_line("delta-hil", exc, 2)
    except Terminated:
        handled()
        print("delta-hil: terminated (SIGTERM)", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        handled()
        print("delta-hil: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout's reader went away (``| head``): the run's files are written, nothing to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit's flush does not fail again
        return 141


if __name__ == "__main__":
    sys.exit(main())
