"""The ``delta-hil`` command's first step: Ctrl-C or SIGTERM while the application is still being imported (about
0.7 s) exits 130 or 143 with one line, as it does once the command runs, not with a traceback or a folder left half
made. SIGTERM is raised as :class:`Terminated`, a KeyboardInterrupt, so every clean-up Ctrl-C gets runs for it too."""
from __future__ import annotations

import os
import signal
import sys
from collections.abc import Sequence
from typing import Any, NoReturn

__all__ = ["main", "Terminated", "terminate"]


class Terminated(KeyboardInterrupt):
    """SIGTERM to delta-hil: handled where Ctrl-C is (the exit status is 143, not 130)."""


def terminate(_signum: int, _frame: Any) -> NoReturn:
    """The SIGTERM handler: raise :class:`Terminated` where the program is."""
    raise Terminated()


def main(argv: Sequence[str] | None = None) -> int:
    """Import the command line and run it (see :func:`delta_hil.app.cli.main`)."""
    signal.signal(signal.SIGTERM, terminate)
    try:
        from .cli import main as run
    except KeyboardInterrupt as exc:
        terminated = isinstance(exc, Terminated)
        print("delta-hil: terminated (SIGTERM)" if terminated else "delta-hil: interrupted", file=sys.stderr, flush=True)
        # at once: an interrupt inside an extension module's initialisation can leave CPython's "unhandled
        # KeyboardInterrupt" flag set, and the interpreter would then end this process by SIGINT (-2), not 130;
        # nothing has been written yet, so there is nothing to flush or close
        os._exit(143 if terminated else 130)
    return run(list(argv) if argv is not None else None)
