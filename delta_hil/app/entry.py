"""The ``delta-hil`` command's first step: Ctrl-C or SIGTERM while the application is still being imported (about
0.7 s) exits 130 or 143 with one line, as it does once the command runs, not with a traceback or a folder left half
made. SIGTERM is raised as :class:`Terminated`, a KeyboardInterrupt, so every clean-up Ctrl-C gets runs for it too.

A handler's exception can be lost: raised inside C code that clears the errors it meets (a library's import), it
never reaches Python, and on a loaded machine a Ctrl-C in the import's 0.7 s once let a whole run complete. So the
handlers also record the signal, and :func:`check_interrupted` raises what a recorded signal asked for where the
program looks (after the import; the launcher's supervision loop); :func:`handled` forgets it once caught. Raised
where Python can only drop it (a weakref callback, such as the import system's module locks, or a finaliser), it is
not printed as an ignored exception with its traceback: the recorded signal is acted on all the same. A command
that handled a signal ends the process itself, with its status (130 or 143), for the same reason.

Where ``delta-hil[mf4]`` is installed, ``import can`` brings python-can's MF4 libraries (asammdf, pandas) into the
process: 60 MB. ``sim``, ``sweep``, ``bus`` and ``monitor`` never read or write a CAN log, and ``run`` writes an
MF4 one only when its command line names one (``--log bus.mf4``): these keep them out
(:func:`delta_hil.core.startup.skip_mf4`). The other commands, which read logs of any format (``check``, ``view``)
or report what is installed (``doctor``), keep them."""
from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any, NoReturn

from delta_hil.core.startup import skip_mf4

__all__ = ["main", "needs_mf4", "Terminated", "terminate", "interrupt", "check_interrupted", "handled", "install_handlers",
           "signals_held"]


class Terminated(KeyboardInterrupt):
    """SIGTERM to delta-hil: handled where Ctrl-C is (the exit status is 143, not 130)."""


#: the commands that never read or write a CAN log (a sweep's lockstep points log BLF; the bus process writes its
#: timeline as CSV of its own; the live page of a bus reads frames, not files)
NO_LOG_COMMANDS = frozenset({"sim", "sweep", "bus", "monitor"})
#: the commands that write a log of the format their command line names, and read none
WRITE_LOG_COMMANDS = frozenset({"run"})

#: the signals received and not yet handled (SIGINT, SIGTERM)
_received: list[int] = []


def terminate(signum: int, _frame: Any) -> NoReturn:
    """The SIGTERM handler: raise :class:`Terminated` where the program is (recorded)."""
    _received.append(signum)
    raise Terminated()


def interrupt(signum: int, _frame: Any) -> NoReturn:
    """The command's SIGINT handler: raise KeyboardInterrupt where the program is (recorded)."""
    _received.append(signum)
    raise KeyboardInterrupt()


def check_interrupted() -> None:
    """Raise the Terminated or KeyboardInterrupt that a recorded signal asked for and that never arrived."""
    if _received:
        sigterm = signal.SIGTERM in _received
        _received.clear()
        raise Terminated() if sigterm else KeyboardInterrupt()


def handled() -> None:
    """The interrupt was caught: forget the signals behind it."""
    _received.clear()


@contextmanager
def signals_held(deliver: bool = True) -> Iterator[list[int]]:
    """SIGINT and SIGTERM that arrive inside the block are recorded, not acted on, until it ends: a child process
    started inside always reaches the handle that stops it, a clean-up inside always finishes. At the end each is
    raised again to the handler that was in place (``deliver``), or left to the caller, who gets the list of the
    signals that came. Outside the main thread, where signals are never handled, it holds nothing."""
    came: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield came
        return
    previous = {sig: signal.signal(sig, lambda signum, _frame: came.append(signum)) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield came
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if deliver and came:  # SIGTERM before SIGINT, as check_interrupted ranks them
            signal.raise_signal(signal.SIGTERM if signal.SIGTERM in came else signal.SIGINT)


def _unraisable(unraisable: Any) -> None:
    """``sys.unraisablehook``: a handler's exception that Python dropped goes unprinted (its signal is recorded);
    anything else as Python prints it."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt) and _received:
        return
    sys.__unraisablehook__(unraisable)


def install_handlers() -> None:
    """SIGTERM and SIGINT raise :class:`Terminated` and KeyboardInterrupt, recorded; one that Python drops is silent."""
    signal.signal(signal.SIGTERM, terminate)
    signal.signal(signal.SIGINT, interrupt)
    sys.unraisablehook = _unraisable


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
