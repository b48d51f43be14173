"""The subcommands of ``delta-hil``, one module each (as cantools' ``subparsers``): each has ``add_parser(sub)``,
which adds its parser and sets ``func`` to the function that runs it. :mod:`.options` holds the options that
``sim`` and ``run`` share, :mod:`.report` the run summary both print."""
from __future__ import annotations

from . import bus, check, demo, doctor, monitor, run, sim, sweep, view

#: in the order ``delta-hil --help`` lists them
COMMANDS = (demo, sim, run, check, doctor, sweep, view, monitor, bus)

__all__ = ["COMMANDS"]
