"""The package's errors: one tree, so that a command tells bad input from a bug.

    DeltaHilError                 everything this package raises on purpose
    ├── InputError (ValueError)   bad input from a user, a file, the bus's set-up or the environment:
    │   │                         one line naming what is wrong and what is accepted, exit status 2
    │   ├── UsageError            a command line (``OneLineParser``)
    │   ├── ConfigError, RunSpecError, RunFolderError, SweepError, FaultSpecError
    │   ├── ProtocolError, BusError, LinkError
    │   └── UnreachablePoseError, HurwitzError
    ├── WriteError (RuntimeError) a run happened and its results could not be written: exit status 1
    └── PlantDiverged (RuntimeError)  the rig left every physical assembly: an outcome the runner reports

The command line and the nodes catch :class:`InputError` (and :class:`WriteError`) only: any other exception is
a bug and keeps its traceback. With ``delta-hil --debug`` (or ``DELTA_HIL_DEBUG=1``, which it passes on to the
nodes it starts) every error keeps its traceback, as cantools' ``--debug`` does. Each class lives beside the code
that raises it.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from importlib import metadata
from pathlib import Path
from typing import NoReturn
from urllib.parse import unquote, urlparse

__all__ = ["DeltaHilError", "InputError", "UsageError", "OneLineParser", "DEBUG_ENV", "debugging", "one_line",
           "install_hint", "first_line"]

#: set to 1 for the traceback of every error, bad input included (``delta-hil --debug`` sets it)
DEBUG_ENV = "DELTA_HIL_DEBUG"


def first_line(exc: BaseException) -> str:
    """An exception's message for a one-line error: its first line, or its type's name when it has none."""
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def install_hint(extra: str) -> str:
    """The pip command that adds the optional dependencies ``extra`` to this installation: the checkout's (``-e``)
    when this code runs from one, the checkout or wheel file it was installed from (``pip install .``, as pip's
    ``direct_url.json`` records it), else the published package's name; ``.`` for the current folder."""
    def spelled(source: Path, editable: str) -> str:
        where = "." if source.is_dir() and source.resolve() == Path.cwd().resolve() else str(source)
        return f"pip install {editable}'{where}[{extra}]'"

    package = Path(__file__).resolve().parent
    if (package.parent / "pyproject.toml").is_file():
        return spelled(package.parent, "-e ")
    for dist in metadata.distributions(name="delta-hil"):
        if Path(str(dist.locate_file("delta_hil"))).resolve() != package:
            continue  # another installation's record
        try:
            url = urlparse(str(json.loads(dist.read_text("direct_url.json") or "{}").get("url", "")))
        except ValueError:
            continue
        if url.scheme == "file" and Path(unquote(url.path)).exists():
            return spelled(Path(unquote(url.path)), "")
    return f"pip install 'delta-hil[{extra}]'"


def debugging() -> bool:
    """True when every error should keep its traceback (:data:`DEBUG_ENV` set to anything but 0)."""
    return os.environ.get(DEBUG_ENV, "").strip() not in ("", "0")


def one_line(prog: str, exc: BaseException, status: int) -> int:
    """Report an error a command expects (bad input, an unwritable result) as one line on stderr and return the
    exit ``status``; with :func:`debugging`, raise it again, traceback and all."""
    if debugging():
        raise exc
    print(f"{prog}: error: {exc}", file=sys.stderr)
    return status


class DeltaHilError(Exception):
    """The base of every error this package raises on purpose."""


class InputError(DeltaHilError, ValueError):
    """Bad input (a user's, a file's, the environment's): its text is the one line the user sees; exit status 2."""


class UsageError(InputError):
    """A command line that cannot be used."""


class OneLineParser(argparse.ArgumentParser):
    """argparse that raises :class:`UsageError` with its message instead of printing the usage and exiting."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(message)
