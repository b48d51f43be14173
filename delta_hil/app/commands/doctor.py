"""``delta-hil doctor -c can0``: a SocketCAN link's settings against the DBC, what to fix line by line."""
from __future__ import annotations

import argparse
import json
import sys

from delta_hil.bus.protocol import load_database
from delta_hil.errors import UsageError

__all__ = ["add_parser"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``delta-hil doctor``: its parser."""
    doctor = sub.add_parser("doctor", help="is a SocketCAN interface set up for this protocol? what to fix, line by line")
    doctor.add_argument("-c", "--channel", help="the SocketCAN interface (can0, vcan0, ...; default: every one here)")
    doctor.add_argument("-i", "--interface", default="socketcan", help="python-can interface (only socketcan is read)")
    doctor.add_argument("--dbc", help="protocol DBC file (default: the packaged one)")
    doctor.add_argument("--json", choices=["-"], help="-: the findings as JSON on stdout instead of the lines")
    doctor.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    """``delta-hil doctor [-c can0]``: the link's settings (each SocketCAN link's, without ``-c``) against the DBC;
    exit 1 when something must be fixed, or when there is no SocketCAN link to run on."""
    from ..doctor import can_links, diagnose, make_vcan, read_link

    if args.interface != "socketcan":
        raise UsageError(f"doctor reads SocketCAN links only (-i socketcan), got -i {args.interface}: for a vendor "
                         "interface use its own tool, then `delta-hil check --listen` on it")
    links = [read_link(args.channel)] if args.channel else can_links()  # a LinkError: one line, exit 2
    db = load_database(args.dbc)
    checked = [(str(link.get("ifname", "?")), diagnose(link, db)) for link in links]
    ready = {name: not any(f.level == "fail" for f in found) for name, found in checked}
    if args.json == "-":
        results = [{"channel": name, "ready": ready[name],
                    "findings": [{"level": f.level, "what": f.what, "fix": f.fix} for f in found]} for name, found in checked]
        sys.stdout.write(json.dumps(results[0] if args.channel else {"links": results, "ready": bool(results) and all(ready.values())},
                                    indent=2) + "\n")
        return 0 if results and all(ready.values()) else 1
    if not checked:
        print(f"no SocketCAN interface here (ip link shows none of kind can or vcan)\n"
              f"      for a virtual one: {make_vcan()}\n"
              "      a CAN adapter's interface (can0) appears once its driver is loaded")
        return 1
    for name, found in checked:
        for f in found:
            print(f"{f.level.upper():<4}  {f.what}" + (f"\n      fix: {f.fix}" if f.fix and f.level != "ok" else ""))
        print(f"{name}: " + ("must be fixed before a run" if not ready[name] else "ready" +
                             (" (see the warnings)" if any(f.level == "warn" for f in found) else "")))
    return 0 if all(ready.values()) else 1
