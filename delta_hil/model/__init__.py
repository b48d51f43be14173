"""The rig's physics and its parameters: kinematics, dynamics, the DAQ, the compiled kernel of the rig's sample.
Plain objects that know nothing about CAN or clocks; imports nothing of :mod:`delta_hil.bus` or
:mod:`delta_hil.runtime`."""
