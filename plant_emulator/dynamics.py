"""The Delta mechanics the rig integrates (defined in :mod:`delta_hil.dynamics`, shared with the controller)."""
from delta_hil.dynamics import DeltaDynamics

__all__ = ["DeltaDynamics"]
