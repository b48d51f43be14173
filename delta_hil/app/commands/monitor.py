"""``delta-hil monitor -i IFACE -c CHANNEL``: the experiment page on any live bus that carries this protocol (a
real ``can0`` with the controller alone on it, a VM's SJA1000 pair): its signals plotted, a decoded trace of the
last frames, the passive checker's findings as they happen. Read-only: it sends nothing, so it has no stop (a
stop sent from here would be a second sender of the controller's PlantControl ID; the rig's own emergency stop
is the stop)."""
from __future__ import annotations

import argparse

from delta_hil.bus.choose import BITRATE, add_bus_options, open_bus, resolve_bus, tap_options
from delta_hil.bus.protocol import Codec, load_database
from delta_hil.model.params import load_config

from .options import add_page_options, page_socket

__all__ = ["add_parser"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``delta-hil monitor``: its parser."""
    monitor = sub.add_parser("monitor", help="the experiment page on a live bus carrying this protocol (read-only; "
                                             "needs delta-hil[live])")
    add_page_options(monitor, "--port", "the port to serve on (default: a free one)", default=0, host_option="--host")
    monitor.add_argument("--config", help="the rig's configuration (encoder, rails, start pose, reference)")
    monitor.add_argument("--dbc", help="protocol DBC file (default: the packaged one)")
    add_bus_options(monitor)
    monitor.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    """Serve the page until Ctrl-C."""
    from ..checker import PassiveChecker
    from ..live import MonitorFeed, run_monitor

    cfg, db = load_config(args.config), load_database(args.dbc)
    sock = page_socket(args, "monitor")
    config, why = resolve_bus(args)
    bus = open_bus(config, **tap_options(config.get("interface"), "monitor"))
    try:
        run_monitor(bus, sock, MonitorFeed(cfg, Codec(db), PassiveChecker(db), float(config.get("bitrate") or BITRATE)),
                    f"{config.get('interface')} {config.get('channel')} ({why})")
    finally:
        bus.shutdown()
    return 0
