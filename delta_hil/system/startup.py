"""What a process that never reads or writes an MF4 log does before its first ``import can``.

python-can imports asammdf (and with it pandas and pyarrow) at ``import can``
whenever asammdf is installed, for its MF4 log reader and writer: with
``delta-hil[mf4]`` installed that is about 0.4 s and 80 MB more in every
process. The nodes and the emulated bus process never log to a file of their
own (the launcher's recorder does), so their entry points keep it out; the
command line keeps it out where its command needs no MF4 log
(:func:`delta_hil.app.entry.needs_mf4`).
"""
from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

__all__ = ["skip_mf4", "run_without_mf4"]


def skip_mf4() -> None:
    """Keep asammdf out of this process: python-can then reports MF4 as unavailable here. Call it before the first
    ``import can`` (after it, this does nothing)."""
    if "can" not in sys.modules:
        sys.modules.setdefault("asammdf", None)  # type: ignore[arg-type]  # None in sys.modules: its import raises


def run_without_mf4(module: str, argv: Sequence[str] | None = None) -> int:
    """A node's entry point (``python -m`` and its installed command): keep asammdf out, then import ``module``
    and return what its ``main(argv)`` returns."""
    skip_mf4()
    return importlib.import_module(module).main(argv)
