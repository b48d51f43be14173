"""``delta-hil view RUN_DIR``: a finished run's page (zoomable, linked plots of its telemetry, its figures beside
their targets) on 127.0.0.1 until Ctrl-C."""
from __future__ import annotations

import argparse
from pathlib import Path

from .options import add_page_options, page_socket

__all__ = ["add_parser"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``delta-hil view``: its parser."""
    view = sub.add_parser("view", help="a finished run's page in the browser: zoomable plots, its figures "
                                       "(needs delta-hil[live])")
    view.add_argument("run_dir", metavar="RUN_DIR", help="a run folder (report.json and telemetry.csv)")
    add_page_options(view, "--port", "the port to serve on (default: a free one)", default=0, host_option="--host")
    view.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    """Serve the page until Ctrl-C (exit 130, as the command line says); a folder that is not a run is one line
    before a port is taken."""
    from ..live import read_run, run_view

    folder = Path(args.run_dir)
    data = read_run(folder)
    run_view(folder, page_socket(args, "view"), data)
    return 0
