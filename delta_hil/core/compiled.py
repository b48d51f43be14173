"""Which build of the numeric kernel (:mod:`delta_hil.core.kernel`) runs: compiled, or the same source interpreted.

``pip install`` compiles ``kernel.py`` into an extension module beside it; Python's
import finds the extension first. The interpreted source is used instead

- when ``DELTA_HIL_COMPILED=0`` is set (debugging, or as a reference: the tests
  run both and compare them sample for sample), or
- when the extension is missing or does not load (no C compiler at install
  time, another platform, a stale build). :func:`notice` then gives the one line
  a run prints about it.

Both builds can be loaded in one process (:func:`load`): the interpreted one
under its own module name, so it never shadows the compiled one.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
from pathlib import Path
from types import ModuleType

__all__ = ["ENV", "kernel", "load", "compiled", "why_interpreted", "notice"]

#: set to 0 to run the interpreted kernel
ENV = "DELTA_HIL_COMPILED"
_SOURCE = Path(__file__).with_name("kernel.py")


def load(compiled: bool) -> ModuleType:
    """The compiled kernel (ImportError when it is missing) or the interpreted source of the same file."""
    if compiled:
        module = importlib.import_module("delta_hil.core.kernel")
        if not module.COMPILED:
            raise ImportError(f"no compiled kernel beside {_SOURCE} (the source was imported)")
        return module
    spec = importlib.util.spec_from_file_location("delta_hil.core._kernel_interpreted", _SOURCE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _choose() -> tuple[ModuleType, str]:
    if os.environ.get(ENV, "").strip() == "0":
        return load(False), f"{ENV}=0"
    try:
        return load(True), ""
    except Exception as exc:  # any failure to load an extension module: the source still runs
        return load(False), f"{type(exc).__name__}: {exc}"


#: the kernel every model uses in this process
kernel, why_interpreted = _choose()
#: True when :data:`kernel` is the compiled extension
compiled: bool = kernel.COMPILED


def notice() -> str:
    """One line for a run's log when the kernel runs interpreted for a reason other than the user's choice, else ""."""
    if compiled or why_interpreted.startswith(ENV):
        return ""
    return (f"delta-hil: the compiled kernel is not available ({why_interpreted}); running it interpreted, about 30x "
            f"slower per rig sample (reinstall with a C compiler: pip install --force-reinstall --no-deps .; "
            f"{ENV}=0 chooses this and silences the line)")
