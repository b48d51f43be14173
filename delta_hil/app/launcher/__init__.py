"""``delta-hil run``: the plant emulator and the controller as two OS processes on one bus.

The launcher opens the bus first (so a bus that cannot be opened leaves no run
folder behind), then writes the effective configuration to ``RUN/config.toml``
and the run specification to ``RUN/run.json`` (both nodes load them: the
launcher passes the files, not a rebuilt command line), records the whole bus with python-can's logger (BLF by
default; ASC, candump ``.log`` or CSV by the file extension of ``--log``),
shows progress from the plant's status frames, stops both nodes cleanly on
completion, error or Ctrl-C (SIGINT, then SIGTERM, then SIGKILL after grace
periods) and merges their results into the same report, telemetry and figures
as ``delta-hil sim``, plus the bus and timing figures.

The parts, one module each: :mod:`.setup` (checks, the recorder's bus, the run folder, the run's own wire),
:mod:`.supervise` (the processes and the progress), :mod:`.recording` (the recorder and the tap),
:mod:`.third_nodes` (the faults' floods and forgers), :mod:`.collect` (the nodes' results into the report) and
:mod:`.run`, which runs them in order.
"""
from .run import launch

__all__ = ["launch"]
