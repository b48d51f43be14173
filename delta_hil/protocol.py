"""Documented import path of :mod:`delta_hil.bus.protocol` (kept where it was before the core moved)."""
from delta_hil.bus.protocol import *  # noqa: F401,F403
from delta_hil.bus.protocol import __all__  # noqa: F401
