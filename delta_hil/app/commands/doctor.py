"""``delta-hil doctor -c can0``: a SocketCAN link's settings against the DBC, what to fix line by line."""
from __future__ import annotations

import argparse
import json
import sys

from delta_hil.core.errors import UsageError
from delta_hil.core.protocol import load_database

__all__ = ["add_parser"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``delta-hil doctor``: its parser."""
    doctor = sub.add_parser("doctor", help="is a SocketCAN interface set up for this protocol? what to fix, line by line")
    doctor.add_argument("-c", "--channel", required=True, help="the SocketCAN interface (can0, vcan0, ...)")
    doctor.add_argument("-i", "--interface", default="socketcan", help="python-can interface (only socketcan is read)")
    doctor.add_argument("--dbc", help="protocol DBC file (default: the packaged one)")
    doctor.add_argument("--json", choices=["-"], help="-: the findings as JSON on stdout instead of the lines")
    doctor.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    """``delta-hil doctor -c can0``: the link's settings against the DBC; exit 1 when something must be fixed."""
    from ..doctor import diagnose, read_link

    if args.interface != "socketcan":
        raise UsageError(f"doctor reads SocketCAN links only (-i socketcan), got -i {args.interface}: for a vendor "
                         "interface use its own tool, then `delta-hil check --listen` on it")
    link = read_link(args.channel)  # a LinkError: one line, exit 2
    found = diagnose(link, load_database(args.dbc))
    failed = any(f.level == "fail" for f in found)
    if args.json == "-":
        sys.stdout.write(json.dumps({"channel": args.channel, "ready": not failed,
                                     "findings": [{"level": f.level, "what": f.what, "fix": f.fix} for f in found]},
                                    indent=2) + "\n")
        return 1 if failed else 0
    for f in found:
        print(f"{f.level.upper():<4}  {f.what}" + (f"\n      fix: {f.fix}" if f.fix and f.level != "ok" else ""))
    print(f"{args.channel}: " + ("must be fixed before a run" if failed else "ready" +
                                 (" (see the warnings)" if any(f.level == "warn" for f in found) else "")))
    return 1 if failed else 0
