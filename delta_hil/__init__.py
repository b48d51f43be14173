"""delta-hil: HIL stack for an input-delayed Delta robot.

Layers, imports only downward and never in a circle (import-linter contracts in the tests): what both nodes share,
by concern: ``delta_hil.errors`` <- ``delta_hil.system`` (OS helpers) <- ``delta_hil.model`` (the rig's physics
and parameters) beside ``delta_hil.bus`` (protocol and buses) <- ``delta_hil.runtime`` (the node runtime); then
``controller``, ``plant_emulator`` (the two nodes, independent of each other) <- ``delta_hil.app`` (command line,
launcher, simulator, checker, plots). ``delta_hil.kinematics``,
``delta_hil.dynamics``, ``delta_hil.params`` and ``delta_hil.protocol`` keep
their documented import paths.
"""
__version__ = "0.2.0"
