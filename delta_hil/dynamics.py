"""Documented import path of :mod:`delta_hil.model.dynamics` (kept where it was before the core moved)."""
from delta_hil.model.dynamics import *  # noqa: F401,F403
from delta_hil.model.dynamics import __all__  # noqa: F401
