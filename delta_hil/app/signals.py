"""The signal state that the console entry, the command line and the launcher share.

SIGTERM is raised as :class:`Terminated`, a KeyboardInterrupt, so every clean-up Ctrl-C gets runs for it too.

A handler's exception can be lost: raised inside C code that clears the errors it meets (a library's import), it
never reaches Python, and on a loaded machine a Ctrl-C in the import's 0.7 s once let a whole run complete. So the
handlers also record the signal, and :func:`check_interrupted` raises what a recorded signal asked for where the
program looks (after the import; the launcher's supervision loop); :func:`handled` forgets it once caught. Raised
where Python can only drop it (a weakref callback, such as the import system's module locks, or a finaliser), it is
not printed as an ignored exception with its traceback: the recorded signal is acted on all the same.
:func:`signals_held` holds both signals over a block that must finish (a child's start, a run's collection).

A module of its own, below everything that imports it: the console entry (:mod:`delta_hil.app.entry`) imports the
command line, which imports the launcher, and all three need this state."""
from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, NoReturn

__all__ = ["Terminated", "terminate", "interrupt", "check_interrupted", "handled", "install_handlers", "signals_held"]


class Terminated(KeyboardInterrupt):
    """SIGTERM to delta-hil: handled where Ctrl-C is (the exit status is 143, not 130)."""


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
