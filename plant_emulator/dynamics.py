"""Documented import path of the rigid-body model (``plant_emulator.dynamics.DeltaDynamics``); it lives in
:mod:`delta_hil.model.dynamics` because the controller uses the same nominal model."""
from delta_hil.model.dynamics import DeltaDynamics

__all__ = ["DeltaDynamics"]
