"""How a run ends (:class:`RunStatus`) and what a run is asked to do (:class:`RunSpec`), in one typed place.

The run options are defined once (:func:`add_run_options`), validated once
(:meth:`RunSpec.validate`), written into the run folder as ``run.json`` beside
``config.toml`` by the launcher, and read by both nodes (``--spec run.json``).
Options given on a node's command line override the file, so
``python -m plant_emulator --mode lockstep ...`` works without one.
"""
from __future__ import annotations

import argparse
import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from enum import StrEnum
from pathlib import Path
from typing import Any

from delta_hil.errors import InputError
from delta_hil.model.params import Config
from delta_hil.runtime.faults import FaultSpec, parse_fault

__all__ = ["RunStatus", "RunSpec", "RunSpecError", "add_run_options", "spec_from_args", "MAX_DURATION_S"]

#: the longest run accepted [s]: the reference and telemetry tables are sized for the whole run
MAX_DURATION_S = 1e6


class RunStatus(StrEnum):
    """How a run (or a node's part of it) ended; the ``status`` of report.json and of the nodes' results."""

    COMPLETED = "completed"
    DIVERGED = "diverged"  # the plant's integration or the tracking error left what is physical
    LIMIT = "limit"  # an arm driven into a mechanical stop under power
    FAULT = "fault"  # a node's fault (controller fault state, silent peer, ...)
    SAFE_STATE = "safe_state"  # the plant's watchdog tripped and was not re-enabled
    ABORTED = "aborted"  # stopped by a signal or the user


class RunSpecError(InputError):
    """A run option is out of range: one line naming the option and what is accepted."""


@dataclass(frozen=True)
class RunSpec:
    """The options of one HIL run (SI units; the command line speaks ms where it says so)."""

    mode: str = "realtime"  # "realtime": 1 kHz wall clock; "lockstep": the plant waits for each command
    duration_s: float | None = None  # simulated seconds; None: the whole experiment
    command_deadline_s: float = 0.8e-3  # realtime: Command k accepted until this long after Feedback2 of tick k
    command_timeout_s: float | None = None  # lockstep: wall seconds after which a command counts as missed; None: wait
    liveness_timeout_s: float = 10.0  # lockstep: a node silent this long (wall seconds) ends the run as a fault
    start_timeout_s: float = 30.0  # wall seconds each node waits for the other
    rt_priority: int = 0  # SCHED_FIFO priority of the nodes' loops, both modes (0: normal scheduling)
    faults: tuple[str, ...] = ()  # --fault specs (see delta_hil.runtime.faults)
    fault_seed: int = 0
    dbc: str | None = None  # protocol DBC file; None: the packaged one
    bus_group: str | None = None  # the run's own emulated bus also accepts this group's processes (name or number)
    bus: dict[str, Any] = field(default_factory=dict)  # python-can bus configuration; empty: from the options

    def validate(self, cfg: Config, senders: dict[str, str]) -> list[FaultSpec]:
        """Check every option against the configuration; returns the parsed faults. RunSpecError on the first bad one."""
        if self.mode not in ("realtime", "lockstep"):
            raise RunSpecError(f"--mode must be realtime or lockstep, got {self.mode!r}")
        d = self.duration_s
        if d is not None and not (math.isfinite(d) and 0 < d < MAX_DURATION_S):
            raise RunSpecError(f"--duration must be > 0 s and below {MAX_DURATION_S:g} s, got {d:g}")
        Ts = cfg.timing.sample_time_s
        if not 0 < self.command_deadline_s < Ts:
            raise RunSpecError(f"--command-deadline-ms must be > 0 and below the sample time ({Ts * 1e3:g} ms), "
                               f"got {self.command_deadline_s * 1e3:g}")
        if self.command_timeout_s is not None and not 0 < self.command_timeout_s < 1e3:
            raise RunSpecError(f"--command-timeout must be > 0 s and below 1000 s, got {self.command_timeout_s:g}")
        if not 0 < self.liveness_timeout_s < 1e5:
            raise RunSpecError(f"--liveness-timeout must be > 0 s and below 100000 s, got {self.liveness_timeout_s:g}")
        if not 0 < self.start_timeout_s < 1e5:
            raise RunSpecError(f"--start-timeout must be > 0 s and below 100000 s, got {self.start_timeout_s:g}")
        if not 0 <= self.rt_priority <= 99:
            raise RunSpecError(f"--rt-priority must be 0 (off) or 1..99, got {self.rt_priority}")
        if self.bus_group is not None:
            from delta_hil.bus.emulated.client import group_id

            try:
                group_id(self.bus_group)
            except ValueError as exc:
                raise RunSpecError(str(exc).replace("--allow-group", "--bus-group")) from None
        try:
            return [parse_fault(text, senders) for text in self.faults]
        except ValueError as exc:
            raise RunSpecError(str(exc)) from None

    def to_json(self) -> str:
        return json.dumps({**asdict(self), "faults": list(self.faults)}, indent=2) + "\n"

    @classmethod
    def load(cls, path: str | Path) -> RunSpec:
        """Read ``run.json``; RunSpecError naming the file and the key on anything unexpected."""
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise RunSpecError(f"--spec {path}: cannot be read as JSON: {exc}") from None
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known) if isinstance(data, dict) else ["(not an object)"]
        if unknown:
            raise RunSpecError(f"--spec {path}: unknown keys {', '.join(unknown)}; accepted: {', '.join(sorted(known))}")
        data["faults"] = tuple(data.get("faults", ()))
        return cls(**data)


# (option, RunSpec field, type, scale from the option's unit to SI, help)
_OPTIONS: list[tuple[str, str, type, float, str]] = [
    ("--mode", "mode", str, 1.0, "realtime: 1 kHz wall clock (default); lockstep: the plant waits for each command"),
    ("--command-deadline-ms", "command_deadline_s", float, 1e-3,
     "realtime: a command later than this after Feedback2 of its tick went to the bus (or the tick's scheduled start, if "
     "later) is a miss (default 0.8; docs/protocol.md rule 5)"),
    ("--command-timeout", "command_timeout_s", float, 1.0,
     "lockstep: wall seconds after which a command counts as missed, as a late one in real time (default: none, the plant "
     "waits; for fault studies)"),
    ("--liveness-timeout", "liveness_timeout_s", float, 1.0,
     "lockstep: a controller silent this many wall seconds ends the run as a fault naming it (default 10)"),
    ("--start-timeout", "start_timeout_s", float, 1.0, "seconds the nodes wait for each other (default 30)"),
    ("--rt-priority", "rt_priority", int, 1.0,
     "SCHED_FIFO priority of the nodes where permitted, both modes (lockstep only with a CPU per node; 0 = off; "
     "default 10 for a real-time delta-hil run, 0 for a lockstep run and for a node)"),
    ("--fault-seed", "fault_seed", int, 1.0, "seed of the fault injection (default 0)"),
    ("--dbc", "dbc", str, 1.0, "protocol DBC file (default: the packaged dbc/delta_hil.dbc)"),
    ("--bus-group", "bus_group", str, 1.0,
     "the run's own emulated bus also accepts the processes of this group's members (a name or number; default: only "
     "its own user's and root's)"),
]


def add_run_options(ap: argparse.ArgumentParser) -> None:
    """The run options, for ``delta-hil run`` and both nodes (absent unless given: see :func:`spec_from_args`)."""
    for flag, _, kind, _, text in _OPTIONS:
        extra: dict[str, Any] = {"choices": ["realtime", "lockstep"]} if flag == "--mode" else {}
        ap.add_argument(flag, type=kind, default=argparse.SUPPRESS, help=text, **extra)
    ap.add_argument("--fault", action="append", default=argparse.SUPPRESS, metavar="SPEC",
                    help="inject a fault, repeatable: drop|delay|duplicate|reorder|bitflip|freeze_counter:msg=NAME,..., "
                         "stall|kill:node=controller,..., flood:rate=N (see delta_hil.runtime.faults)")


def spec_from_args(args: argparse.Namespace, base: RunSpec) -> RunSpec:
    """``base`` with the run options given on the command line (and ``--duration``) applied."""
    over: dict[str, Any] = {}
    for flag, name, _, scale, _ in _OPTIONS:
        attr = flag[2:].replace("-", "_")
        if attr in args:
            value = getattr(args, attr)
            over[name] = value * scale if scale != 1.0 else value
    if "fault" in args:
        over["faults"] = tuple(args.fault)
    if getattr(args, "duration", None) is not None:
        over["duration_s"] = args.duration
    return replace(base, **over)
