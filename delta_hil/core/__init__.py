"""Deprecated: the modules that were here moved into packages by concern in 0.3.0 (:mod:`delta_hil.system`,
:mod:`delta_hil.model`, :mod:`delta_hil.bus`, :mod:`delta_hil.runtime`, and :mod:`delta_hil.errors`). For one
release, ``import delta_hil.core.X`` still gives the module's new home (the same module object, so a patch or an
``isinstance`` through either name is the same), with a DeprecationWarning that names it. The bus process is ``python -m
delta_hil.bus.emulated`` now."""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings
from types import ModuleType

__all__ = ["MOVED"]

#: each old module of this package and where it is now
MOVED = {
    "errors": "delta_hil.errors",
    "rt": "delta_hil.system.rt",
    "startup": "delta_hil.system.startup",
    "files": "delta_hil.system.files",
    "compiled": "delta_hil.system.compiled",
    "stats": "delta_hil.system.stats",
    "hostload": "delta_hil.system.hostload",
    "params": "delta_hil.model.params",
    "kinematics": "delta_hil.model.kinematics",
    "dynamics": "delta_hil.model.dynamics",
    "daq": "delta_hil.model.daq",
    "kernel": "delta_hil.model.kernel",
    "protocol": "delta_hil.bus.protocol",
    "framecodec": "delta_hil.bus.framecodec",
    "buses": "delta_hil.bus.choose",
    "loopback": "delta_hil.bus.loopback",
    "wire": "delta_hil.bus.emulated.wire",
    "hub": "delta_hil.bus.emulated.server",
    "emulated": "delta_hil.bus.emulated.client",
    "node": "delta_hil.runtime.node",
    "clock": "delta_hil.runtime.clock",
    "ticks": "delta_hil.runtime.ticks",
    "run": "delta_hil.runtime.spec",
    "results": "delta_hil.runtime.results",
    "telemetry": "delta_hil.runtime.telemetry",
    "faults": "delta_hil.runtime.faults",
}


class _Moved(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds ``delta_hil.core.X`` for each X of :data:`MOVED` and loads it as the module at its new place."""

    def __init__(self) -> None:
        self._specs: dict[str, importlib.machinery.ModuleSpec | None] = {}

    def find_spec(self, fullname: str, path: object = None, target: object = None) -> importlib.machinery.ModuleSpec | None:
        package, _, name = fullname.rpartition(".")
        if package != __name__ or name not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        new = MOVED[spec.name.rpartition(".")[2]]
        warnings.warn(f"{spec.name} is deprecated: it is {new} now", DeprecationWarning, stacklevel=2)
        module = importlib.import_module(new)
        self._specs[new] = module.__spec__  # the import system sets the old name's spec on it next
        return module

    def exec_module(self, module: ModuleType) -> None:
        """The module at its new place ran already: its own ``__spec__`` is put back (``importlib.reload`` and
        ``python -m`` find it where it is)."""
        module.__spec__ = self._specs.pop(module.__name__)


if not any(isinstance(f, _Moved) for f in sys.meta_path):
    sys.meta_path.insert(0, _Moved())
