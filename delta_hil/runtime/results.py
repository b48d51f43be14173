"""A node's results file (``plant.json``, ``controller.json``): one dataclass each, written by the node when its
run ends and read back by the launcher, so that both sides name the same fields.

A node that was killed writes nothing: :meth:`NodeResults.read` then gives the defaults with ``written`` False,
and every field that only a run can fill is None. The file carries :data:`VERSION`; a file of another version,
or one that is not this dataclass's JSON, reads as not written.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

__all__ = ["VERSION", "NodeResults", "PlantResults", "ControllerResults"]

#: the results files' format; a change of a field's meaning changes it
VERSION = 1

R = TypeVar("R", bound="NodeResults")


@dataclass
class NodeResults:
    """What every node reports: how its run ended, how it was scheduled, its bus and what it received."""

    status: str | None = None  # a RunStatus value; None: the node wrote nothing
    reason: str = ""
    ticks: int | None = None  # ticks the node ran
    realtime: dict[str, Any] | None = None  # RealtimeSetup.as_dict(): what was done for the loop, per step
    max_rss_mb: float | None = None
    bus: dict[str, Any] = field(default_factory=dict)  # the bus it used and what its interface reported (BusHealth)
    rx: dict[str, Any] = field(default_factory=dict)  # RxStats.as_dict(): frames sent, accepted, rejected by reason, lost
    rows_error: str = ""  # why its row file stopped taking rows (a full disk), "" when it did not
    rows_lost: int = 0
    faults_injected: int = 0  # frames and events its fault injection acted on
    id_conflict: dict[str, Any] | None = None  # a second sender on the bus: at_s (simulated), reason
    version: int = VERSION
    written: bool = field(default=False, compare=False, metadata={"file": False})  # read from a file of this version

    def to_json(self) -> str:
        return json.dumps({f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                           if f.metadata.get("file", True)}, indent=2) + "\n"

    @classmethod
    def read(cls: type[R], path: Path) -> R:
        """The results in ``path``; the defaults (``written`` False) when it is missing, unreadable or of another
        version."""
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            return cls()
        names = {f.name for f in dataclasses.fields(cls) if f.metadata.get("file", True)}
        if not isinstance(data, dict) or data.get("version") != VERSION or not set(data) <= names:
            return cls()
        return cls(**data, written=True)

    @property
    def rejected(self) -> dict[str, int]:
        """Received frames it refused, by reason."""
        return self.rx.get("rejected", {})


@dataclass
class PlantResults(NodeResults):
    """``plant.json``: the rig's run, its deadline and misses, its overruns, the watchdog."""

    mode: str | None = None  # realtime or lockstep
    ticks_planned: int | None = None
    wall_s: float | None = None  # wall time of the ticks
    missed_commands: int | None = None
    late_commands: int | None = None
    max_constraint_drift_m: float | None = None
    command_deadline_s: float | None = None
    plant_overruns: dict[str, Any] | None = None  # count, total_s, max_s, first: [[t, s], ...]
    watchdog: dict[str, Any] | None = None  # state, timeout_s, trips, enable_requests
    implausible_commands: dict[str, Any] | None = None  # count, first
    lookahead: dict[str, int] | None = None  # lockstep: limit (samples it may advance ahead of its last command), max (done)


@dataclass
class ControllerResults(NodeResults):
    """``controller.json``: the law's run, its fault and what it skipped."""

    skipped_backlog: int | None = None
    fault: str | None = None
    fault_code: str | None = None
    reference_waits: int | None = None
    stale_feedback: int | None = None
    b0: list[float] | None = None
    law: str | None = None
    estimates: dict[str, float] | None = None  # what the law estimated on line (ControlLaw.estimates)
