"""delta-hil: HIL stack for an input-delayed Delta robot.

Layers, imports only downward (an import-linter contract in the tests):
``delta_hil.core`` (what both nodes share) <- ``controller``, ``plant_emulator``
(the two nodes, independent of each other) <- ``delta_hil.app`` (command line,
launcher, simulator, checker, plots). ``delta_hil.kinematics``,
``delta_hil.dynamics``, ``delta_hil.params`` and ``delta_hil.protocol`` keep
their documented import paths.
"""
__version__ = "0.2.0"
