"""Which build of the numeric kernels runs: compiled, or the same source interpreted.

The kernels are ``.py`` files written in Cython's pure Python mode:
:mod:`delta_hil.model.kernel` (the rig's sample and the models it is made of) and
``controller.tick`` (the controller's tick). ``pip install`` compiles each into
an extension module beside its source, which Python's import finds first. The
interpreted source is used instead

- when ``DELTA_HIL_COMPILED=0`` is set (debugging, or as a reference: the tests
  run both and compare them tick for tick), or
- when the extension is missing or does not load (no C compiler at install
  time, another platform, a stale build), or when it is not the file the build
  wrote. :func:`notice` then gives the one line a run prints about it.

The build writes a record beside each extension, ``NAME.so.sha256`` in
``sha256sum``'s format (``setup.py``). An extension is loaded only when it and
every project extension it cimports match their records: a file cut short
(a full disk, an interrupted copy) would otherwise be mapped by the dynamic
loader and end the process with SIGBUS at its first page past the end,
before any Python code could say why.

Both builds can be loaded in one process (:func:`load`): the interpreted one
under its own module name, so it never shadows the compiled one.
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.machinery
import importlib.util
import os
import re
import sys
from pathlib import Path
from types import ModuleType

__all__ = ["ENV", "EXTENSIONS", "RECORD", "load", "choose", "verify", "interpreted", "notice", "kernel", "compiled", "why_interpreted"]

#: set to 0 to run the interpreted kernels
ENV = "DELTA_HIL_COMPILED"
#: why each kernel chosen in this process runs interpreted ("" where it is compiled), by module name
interpreted: dict[str, str] = {}
#: the modules compiled at install (setup.py builds the same list; a test holds the two together)
EXTENSIONS = ("delta_hil.model.kernel", "delta_hil.bus.emulated.wire", "delta_hil.bus.emulated.server", "controller.tick", "delta_hil.app.closedloop",
              "delta_hil.app.passive")
#: the suffix of an extension's build record (its SHA-256 and name, as ``sha256sum`` writes them)
RECORD = ".sha256"
#: a project module a kernel's source cimports (the compiled kernel maps that extension when it loads)
_CIMPORT = re.compile(r"^\s*from cython\.cimports\.((?:delta_hil|controller)(?:\.\w+)+) import", re.MULTILINE)


def load(compiled: bool, name: str = "delta_hil.model.kernel") -> ModuleType:
    """The compiled module ``name`` (ImportError when it is missing) or the interpreted source of the same file."""
    if compiled:
        if name not in sys.modules:
            verify(name)
        module = importlib.import_module(name)
        if not module.COMPILED:
            raise ImportError(f"no compiled {name} beside {module.__file__} (the source was imported)")
        return module
    package, _, leaf = name.rpartition(".")
    source = Path(importlib.import_module(package).__path__[0]) / f"{leaf}.py"  # beside the extension, never through it
    spec = importlib.util.spec_from_file_location(f"{name}_interpreted", source)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def verify(name: str) -> None:
    """Check, before anything maps it, that the extension module ``name`` and the project extensions it cimports are
    the files the build wrote (ImportError naming the file and what is wrong when one is not, or has no record)."""
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None or not spec.origin.endswith(tuple(importlib.machinery.EXTENSION_SUFFIXES)):
        return  # no extension: importing gives the source, which load() refuses with its own reason
    so = Path(spec.origin)
    record = so.with_name(so.name + RECORD)
    try:
        expected = record.read_text().split()[0]
    except (OSError, IndexError, UnicodeDecodeError):
        raise ImportError(f"{so} has no readable build record {record.name} (rebuild it)") from None
    try:
        digest = hashlib.sha256(so.read_bytes()).hexdigest()
    except OSError as exc:
        raise ImportError(f"{so} cannot be read: {exc.strerror}") from None
    if digest != expected:
        raise ImportError(f"{so} is not the file its build wrote ({so.stat().st_size} bytes, SHA-256 {digest[:12]}... "
                          f"where {record.name} says {expected[:12]}...: cut short or replaced; rebuild it)")
    source = so.parent / f"{name.rpartition('.')[2]}.py"
    for cimported in sorted(set(_CIMPORT.findall(source.read_text()))) if source.exists() else ():
        if cimported not in sys.modules:
            verify(cimported)


def choose(name: str) -> ModuleType:
    """The build of kernel ``name`` this process uses: compiled unless ``DELTA_HIL_COMPILED=0`` or it cannot load
    (recorded in :data:`interpreted`)."""
    if os.environ.get(ENV, "").strip() == "0":
        module, why = load(False, name), f"{ENV}=0"
    else:
        try:
            module, why = load(True, name), ""
        except Exception as exc:  # any failure to load an extension module: the source still runs
            module, why = load(False, name), f"{type(exc).__name__}: {exc}"
    interpreted[name] = why
    _cimportable(name, module)
    return module


def _cimportable(name: str, module: ModuleType) -> None:
    """Let the interpreted source of a kernel that cimports ``name`` (``from cython.cimports.NAME import X``, its C
    types when compiled) find ``module``, the build chosen here: Cython's shadow module resolves only the
    standard library's cimports. A compiled kernel never looks here (it cimports at build time)."""
    parts = name.split(".")
    for i in range(1, len(parts)):
        sys.modules.setdefault("cython.cimports." + ".".join(parts[:i]), ModuleType("cython.cimports." + ".".join(parts[:i])))
    sys.modules["cython.cimports." + name] = module


def notice() -> str:
    """One line for a run's log when a kernel runs interpreted for a reason other than the user's choice, else ""."""
    failed = {name: why for name, why in interpreted.items() if why and not why.startswith(ENV)}
    if not failed:
        return ""
    what = "; ".join(f"{name}: {why}" for name, why in failed.items())
    return (f"delta-hil: the compiled kernel is not available ({what}); running it interpreted, 25-100x slower a "
            f"sample and a tick (reinstall with a C compiler: pip install --force-reinstall --no-deps .; {ENV}=0 chooses this "
            f"and silences the line)")


#: the rig's kernel every model uses in this process
kernel = choose("delta_hil.model.kernel")
#: True when :data:`kernel` is the compiled extension
compiled: bool = kernel.COMPILED
why_interpreted = interpreted["delta_hil.model.kernel"]
