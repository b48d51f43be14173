"""``delta-hil bus``: the emulated CAN bus process, which parses its own options (``delta-hil bus --help``)."""
from __future__ import annotations

import argparse

__all__ = ["add_parser"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``delta-hil bus``: its parser."""
    bus = sub.add_parser("bus", help="run an emulated CAN bus (bit timing, arbitration, errors) for python-can clients",
                         add_help=False)
    bus.set_defaults(func=command, bus_args=[])


def command(args: argparse.Namespace) -> int:
    """``delta-hil bus ...``: the emulated bus process (its own options; ``delta-hil bus --help``)."""
    from delta_hil.bus.emulated.client import main as bus_main

    return bus_main(args.bus_args)
