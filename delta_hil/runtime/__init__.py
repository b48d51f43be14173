"""What runs a node: the node runtime, the tick clock, the tick-protocol pieces, the run specification, the
nodes' results files, the telemetry schema and row files, fault injection. Built on :mod:`delta_hil.model` and
:mod:`delta_hil.bus`."""
