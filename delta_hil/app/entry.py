"""The ``delta-hil`` command's first step: Ctrl-C while the application is still being imported (about 0.7 s)
exits 130 with one line, as it does once the command runs, not with a traceback."""
from __future__ import annotations

import os
import sys
from collections.abc import Sequence

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Import the command line and run it (see :func:`delta_hil.app.cli.main`)."""
    try:
        from .cli import main as run
    except KeyboardInterrupt:
        print("delta-hil: interrupted", file=sys.stderr, flush=True)
        # at once: an interrupt inside an extension module's initialisation can leave CPython's "unhandled
        # KeyboardInterrupt" flag set, and the interpreter would then end this process by SIGINT (-2), not 130;
        # nothing has been written yet, so there is nothing to flush or close
        os._exit(130)
    return run(list(argv) if argv is not None else None)
