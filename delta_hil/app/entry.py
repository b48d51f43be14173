"""The ``delta-hil`` command's first step: Ctrl-C or SIGTERM while the application is still being imported (about
0.7 s) exits 130 or 143 with one line, as it does once the command runs, not with a traceback or a folder left half
made. SIGTERM is raised as :class:`Terminated`, a KeyboardInterrupt, so every clean-up Ctrl-C gets runs for it too.

The handlers (:mod:`delta_hil.app.signals`) also record each signal, because a handler's exception raised inside C
code that clears the errors it meets (a library's import) never reaches Python: a recorded signal is acted on
after the import all the same. A command that handled a signal ends the process itself, with its status (130 or
143), for the same reason.

Where ``delta-hil[mf4]`` is installed, ``import can`` brings python-can's MF4 libraries (asammdf, pandas) into the
process: 60 MB. ``sim``, ``sweep``, ``bus`` and ``monitor`` never read or write a CAN log, and ``run`` writes an
MF4 one only when its command line names one (``--log bus.mf4``): these keep them out
(:func:`delta_hil.system.startup.skip_mf4`). The other commands, which read logs of any format (``check``, ``view``)
or report what is installed (``doctor``), keep them."""
from __future__ import annotations

import os
import sys
from collections.abc import Sequence

from delta_hil.system.startup import skip_mf4

from .signals import Terminated, check_interrupted, install_handlers

__all__ = ["main", "needs_mf4"]


#: the commands that never read or write a CAN log (a sweep's lockstep points log BLF; the bus process writes its
#: timeline as CSV of its own; the live page of a bus reads frames, not files)
NO_LOG_COMMANDS = frozenset({"sim", "sweep", "bus", "monitor"})
#: the commands that write a log of the format their command line names, and read none
WRITE_LOG_COMMANDS = frozenset({"run"})


def needs_mf4(argv: Sequence[str]) -> bool:
    """Whether the command ``argv`` names (its first word that is not an option) may read or write an MF4 log."""
    command = next((a for a in argv if not a.startswith("-")), "")
    if command in NO_LOG_COMMANDS:
        return False
    return command not in WRITE_LOG_COMMANDS or any(a.lower().endswith(".mf4") for a in argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Import the command line and run it (see :func:`delta_hil.app.cli.main`)."""
    install_handlers()
    if not needs_mf4(sys.argv[1:] if argv is None else argv):
        skip_mf4()
    try:
        from .cli import main as run

        check_interrupted()  # a signal whose exception an import lost
    except KeyboardInterrupt as exc:
        terminated = isinstance(exc, Terminated)
        print("delta-hil: terminated (SIGTERM)" if terminated else "delta-hil: interrupted", file=sys.stderr, flush=True)
        # at once: an interrupt inside an extension module's initialisation can leave CPython's "unhandled
        # KeyboardInterrupt" flag set, and the interpreter would then end this process by SIGINT (-2), not 130;
        # nothing has been written yet, so there is nothing to flush or close
        os._exit(143 if terminated else 130)
    code = run(list(argv) if argv is not None else None)
    if code in (130, 143):
        # the command handled Ctrl-C or SIGTERM and its clean-up has run (every file written and closed); end here:
        # an interrupt that landed inside an extension module's code run (a lazy import) can have left CPython's
        # "unhandled KeyboardInterrupt" flag set, and `python -m delta_hil` would then still die by SIGINT (-2)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code
