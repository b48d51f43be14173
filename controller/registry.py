"""The registry of control laws: the built-in ones by name, those of installed ``delta_hil.laws`` entry points,
and ``package.module:Class``; and the check that a configuration sets nothing the chosen law does not read.

A module of its own so that a law's module (``controller.laws``, ``controller.predictor``, a user's) imports only
the interface it builds on, never the registry that lists it; the registry names the built-in laws by
``module:Class`` and imports one only when it is chosen.
"""
from __future__ import annotations

import dataclasses
import importlib
from importlib.metadata import entry_points
from typing import cast

from delta_hil.model.params import Config, ConfigError

from .laws import ControlLaw

__all__ = ["BUILTIN_LAWS", "ENTRY_POINT_GROUP", "law_names", "resolve_law", "with_law", "check_settings"]

#: the entry-point group through which installed distributions register laws by name
ENTRY_POINT_GROUP = "delta_hil.laws"

#: the laws of this package: name -> ``module:Class``, imported when resolved (as python-can's interface table)
BUILTIN_LAWS: dict[str, str] = {
    "gpi-smith": "controller.laws:GPISmith",
    "adrc": "controller.laws:ADRC",
    "pd": "controller.laws:PD",
    "gpi-predictor": "controller.predictor:GPIPredictor",
}


def _load(target: str) -> object:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def check_settings(law: type[ControlLaw], config: Config) -> None:
    """ConfigError (one line) when the configuration changes a setting the law does not read (:attr:`ControlLaw.ignores`)."""
    default = Config()
    for item in law.ignores:
        section, _, key = item.partition(".")
        now, then = getattr(config, section), getattr(default, section)
        for name in ([f.name for f in dataclasses.fields(now)] if key == "*" else [key]):
            if getattr(now, name) != getattr(then, name):
                raise ConfigError(f"{section}.{name} = {getattr(now, name)!r} does not apply to --controller {law.name} "
                                  f"(it is not read){'; ' + law.ignores_hint if law.ignores_hint else ''}")


def _entry_point_laws() -> dict[str, object]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name not in BUILTIN_LAWS}


def law_names() -> list[str]:
    """Every registered name: the built-in laws, then those of installed ``delta_hil.laws`` entry points."""
    return [*BUILTIN_LAWS, *sorted(_entry_point_laws())]


def with_law(config: Config, spec: str, option: str = "--controller") -> Config:
    """``config`` with the law ``spec`` (a command line's ``option``): an error names the option, not the setting."""
    try:
        resolve_law(spec)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("controller.law", option, 1)) from None
    return config.replace(controller={"law": spec})


def resolve_law(spec: str) -> type[ControlLaw]:
    """The law class for a registered name or ``package.module:Class``; ConfigError naming what is accepted."""
    if spec in BUILTIN_LAWS:  # the package's own: a failure to import is a bug, and keeps its traceback
        return cast(type[ControlLaw], _load(BUILTIN_LAWS[spec]))
    accepted = f"accepted: {', '.join(law_names())}, or package.module:Class"
    eps = _entry_point_laws()
    if spec not in eps and ":" not in spec:
        raise ConfigError(f"controller.law: unknown law {spec!r}; {accepted}")
    try:
        if spec in eps:
            obj = eps[spec].load()  # type: ignore[attr-defined]
        else:
            obj = _load(spec)
    except (ImportError, AttributeError, ValueError) as exc:
        raise ConfigError(f"controller.law: cannot load {spec!r} ({type(exc).__name__}: {exc}); {accepted}") from None
    if not (isinstance(obj, type) and issubclass(obj, ControlLaw)):
        raise ConfigError(f"controller.law: {spec!r} is not a subclass of controller.laws.ControlLaw")
    return obj

