"""Documented import path of :mod:`delta_hil.core.kinematics` (kept where it was before the core moved)."""
from delta_hil.core.kinematics import *  # noqa: F401,F403
from delta_hil.core.kinematics import __all__  # noqa: F401
