"""``delta-hil run``: a HIL run, the plant and the controller as two processes on one bus."""
from __future__ import annotations

import argparse
import contextlib
import signal
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from delta_hil.bus.choose import add_bus_options, resolve_bus
from delta_hil.bus.protocol import load_database, senders
from delta_hil.runtime.spec import RunSpec, RunStatus, add_run_options, spec_from_args

from ..runfolder import RunFolder, check_log_name
from .options import add_experiment_options, add_page_options, duration_of, experiment_config, page_socket, plant_overlay_of
from .report import print_results

__all__ = ["add_parser"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``delta-hil run``: its parser."""
    run = sub.add_parser("run", help="HIL run: plant and controller as two processes over CAN")
    add_experiment_options(run)
    run.add_argument("--log", help="bus log file name in the run folder (default bus.blf; .asc, .log, .csv, .trc, "
                                   ".mf4 by extension; .mf4 needs delta-hil[mf4])")
    add_page_options(run, "--live", "serve the run's live page (plots, state, a stop) on 127.0.0.1 at PORT (default: "
                                    "a free one), printed as a URL with the run's token; needs delta-hil[live]")
    add_run_options(run)
    add_bus_options(run)
    run.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    """HIL run: plant emulator and controller as two processes on one bus."""
    with contextlib.redirect_stdout(sys.stderr) if args.json == "-" else contextlib.nullcontext():
        report, files = _launch_run(args)
    print_results(args, report, files)
    if "stopped_by" in report:  # Ctrl-C 130, SIGTERM 143: what shells and CI expect of an interrupted command
        return 128 + int(signal.Signals[report["stopped_by"]])
    return 0 if report["status"] == RunStatus.COMPLETED else 1


def _default_priority(args: argparse.Namespace) -> int:
    """The nodes' SCHED_FIFO priority when ``--rt-priority`` is not given: 10 in real time, 0 (normal scheduling) in
    lockstep. Lockstep nodes never wait for the clock and, with the plant running ahead of the commands, keep both
    CPUs of a 2-CPU machine busy at once: at SCHED_FIFO they left every other process the kernel's last 5 % (a
    browser showing the run's page lagged and its stop took 15-20 s; a candump beside the run lost frames), and
    lockstep is as fast without it."""
    return 0 if getattr(args, "mode", "realtime") == "lockstep" else 10


def _launch_run(args: argparse.Namespace) -> tuple[dict[str, Any], list[Path]]:
    from ..launcher import launch

    cfg = experiment_config(args)
    spec = spec_from_args(args, RunSpec(rt_priority=_default_priority(args)))
    page = page_socket(args, "--live") if args.live is not None else None
    db = load_database(spec.dbc)
    faults = spec.validate(cfg, senders(db))
    log_name = check_log_name(args.log)
    folder = RunFolder(args.out, "run", args.overwrite)
    folder.check_space("run", duration_of(args, cfg))
    bus_config, choice = resolve_bus(args, fresh_loopback_port=True, own_wire=True)
    print(f"bus: {bus_config.get('interface')} {bus_config.get('channel')} ({choice})", flush=True)
    overlay = plant_overlay_of(args, cfg)
    return launch(cfg, replace(spec, bus=bus_config), faults, folder, log_name, choice, plots=not args.no_plots,
                  plant_overlay=overlay, live=page)
