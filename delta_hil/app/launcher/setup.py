"""Before anything runs: the checks that can be made first, the recorder's bus (refused when a plant already
sends on it), the run folder with the nodes' configuration and the run specification, and the run's own
emulated wire; whatever fails or is interrupted leaves nothing behind."""
from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from delta_hil.bus.choose import BusError, open_bus, tap_options
from delta_hil.bus.protocol import Codec, check_config_against_dbc, load_database, worst_case_bus_load
from delta_hil.errors import first_line
from delta_hil.model.params import Config, dump_config, plant_config
from delta_hil.runtime.faults import WIRE_KINDS, FaultSpec
from delta_hil.runtime.spec import RunSpec

from ..runfolder import BUS_PROCESS_LOG, RunFolder
from .supervise import spawn, stop_all

__all__ = ["Setup", "set_up", "discard", "PLANT_PRESENCE_S", "refuse_a_second_plant", "check_load", "is_own_wire", "start_wire", "stop_wire"]


@dataclass
class Setup:
    """What the set-up made: the run folder with its files, the bus the recorder listens on, the run's own wire."""

    out: Path
    codec: Codec
    tap_bus: can.BusABC
    started: dict[str, subprocess.Popen]  # the run's own wire ("bus") when it has one
    configs: dict[str, Path]  # the configuration file of each node
    supervised: bool = False  # the nodes' supervision has begun: an interruption from here on is an aborted run

    @property
    def wire(self) -> subprocess.Popen | None:
        return self.started.get("bus")


def discard(out: Path | None, tap_bus: can.BusABC | None, started: dict[str, subprocess.Popen]) -> None:
    """Nothing ran: close the recorder's bus (when it was opened), stop what was started (the run's own wire), remove
    the run folder (when it was made)."""
    if tap_bus is not None:
        tap_bus.shutdown()
    stop_all(started.values())
    if out is not None:
        shutil.rmtree(out, ignore_errors=True)


def set_up(cfg: Config, spec: RunSpec, faults: list[FaultSpec], folder: RunFolder,
            plant_overlay: dict[str, dict[str, Any]] | None, started: dict[str, subprocess.Popen]) -> Setup:
    """Check what can be checked before anything starts, open the recorder's bus (a bus that cannot be opened leaves
    no run folder behind), create the run folder with the nodes' configuration and the run's specification, and
    start the run's own emulated bus when it has one, kept in ``started`` (a wire that fails to start leaves no folder
    either)."""
    codec = Codec(load_database(spec.dbc))
    bus_config = spec.bus
    for k, v in bus_config.items():
        if not isinstance(v, str | int | float | bool):
            raise BusError(f"bus option {k}={v!r} cannot be passed to the nodes (only plain values); "
                           "start the nodes by hand with it")
    check_load(codec, bus_config)
    check_config_against_dbc(cfg, codec.db)
    rig = plant_config(cfg, plant_overlay)
    check_config_against_dbc(rig, codec.db)
    on_wire = [f for f in faults if f.kind in WIRE_KINDS]
    own_wire = is_own_wire(bus_config)
    if on_wire and not own_wire:
        raise BusError(f"--fault {on_wire[0].text}: faults on the wire need the run's own emulated bus (--bus emulated)")
    recorder_options = tap_options(bus_config.get("interface"), "recorder")
    tap_bus = None
    if spec.bus_group is not None and not own_wire:
        raise BusError(f"--bus-group {spec.bus_group}: only the run's own emulated bus (--bus emulated) takes it; a bus "
                       "started with delta-hil bus takes --allow-group")
    if not own_wire:
        tap_bus = open_bus(bus_config, **recorder_options)
        try:
            refuse_a_second_plant(tap_bus, codec, bus_config)
        except BusError:
            tap_bus.shutdown()
            raise
    out = None
    try:  # the folder and the run's files, then its own wire, which writes into the run folder
        out = folder.create()
        (out / "config.toml").write_text(dump_config(cfg))
        if plant_overlay:
            (out / "plant_config.toml").write_text(dump_config(rig))
        (out / "run.json").write_text(spec.to_json())
        if own_wire:
            start_wire(bus_config, spec, out, on_wire, codec, started)
            tap_bus = open_bus(bus_config, **recorder_options)
    except (BusError, KeyboardInterrupt):  # the wire did not start, or Ctrl-C / SIGTERM: nothing ran, nothing is kept
        discard(out if folder.made else None, tap_bus, started)
        raise
    assert tap_bus is not None  # opened before the folder, or after the run's own wire
    configs = {"controller": out / "config.toml", "plant": out / ("plant_config.toml" if plant_overlay else "config.toml")}
    return Setup(out, codec, tap_bus, started, configs)


#: how long the launcher listens on a bus it did not start for a plant already there, before it starts its own [s]
PLANT_PRESENCE_S = 0.1


def refuse_a_second_plant(bus: can.BusABC, codec: Codec, bus_config: dict[str, Any]) -> None:
    """BusError (one line) when a data frame that only a plant sends (the DBC's senders) is heard on ``bus`` within
    :data:`PLANT_PRESENCE_S`, before this run's plant exists: a run on the robot's own bus would put a second plant
    beside the rig, answering the controller twice. Other traffic on a shared bus, and a remote frame on a plant's
    ID, are no reason to refuse."""
    plant_ids = {m.frame_id: m.name for m in codec.db.messages if "Plant" in m.senders}
    end = time.monotonic() + PLANT_PRESENCE_S
    while (left := end - time.monotonic()) > 0:
        try:
            frame = bus.recv(left)
        except can.CanError as exc:  # a bus that fails already: one line, before anything starts
            raise BusError(f"cannot listen on CAN bus interface={bus_config.get('interface')!r} channel="
                           f"{bus_config.get('channel')!r} before the run: {first_line(exc)}") from None
        if (frame is None or frame.is_error_frame or frame.is_remote_frame or frame.is_extended_id
                or frame.arbitration_id not in plant_ids):  # a remote frame asks for the ID: nobody need send it
            continue
        where = f"-i {bus_config.get('interface')} -c {bus_config.get('channel')}"
        raise BusError(f"a plant already sends on this bus ({plant_ids[frame.arbitration_id]}, "
                       f"0x{frame.arbitration_id:03X}, heard before this run's plant started): a run would put a second "
                       f"plant on it; to drive that one, start the controller alone: python -m controller {where} "
                       "--config rig.toml (docs/buses.md, \"The controller alone on a real bus\")")


def check_load(codec: Codec, bus_config: dict[str, Any]) -> None:
    """Refuse a bitrate that cannot carry the DBC's worst-case load (one line with the load)."""
    bitrate = bus_config.get("bitrate")
    if bitrate:
        load, _ = worst_case_bus_load(codec.db, int(bitrate))
        if load >= 100.0:
            raise BusError(f"the DBC's worst-case bus load is {load:.0f} % at {int(bitrate)} bit/s; "
                           "it needs a bitrate that carries it (at least "
                           f"{int(bitrate) * load / 100:.0f} bit/s)")


def is_own_wire(bus_config: dict[str, Any]) -> bool:
    """An emulated bus the launcher starts for the run (``--bus emulated``)."""
    return bus_config.get("interface") == "emulated" and str(bus_config.get("channel", "")).startswith("run-")


def start_wire(bus_config: dict[str, Any], spec: RunSpec, out: Path, faults: list[FaultSpec], codec: Codec,
                started: dict[str, subprocess.Popen]) -> None:
    """Start the emulated CAN wire of a ``--bus emulated`` run, its own process kept in ``started`` as "bus" (nothing
    for other buses), and wait until it answers: virtual time in lockstep, the wall clock in real time; its timeline,
    report and the wire's faults go into the run folder."""
    if not is_own_wire(bus_config):
        return  # -i emulated -c NAME: a bus somebody started (delta-hil bus)
    try:  # the run's own wire, on a channel another bus already serves, would join that bus and its run
        open_bus(bus_config, node="startup-probe", listen_only=True).shutdown()
    except BusError:
        pass
    else:
        raise BusError(f"the emulated bus channel {bus_config['channel']!r} is already in use by another bus "
                       "(another run's?); leave out -c for a channel of the run's own")
    wire_faults = [{"kind": f.kind, "text": f.text, "at": f.at, "until": f.at + f.duration if math.isfinite(f.duration) else 1e18,
                    "p": f.p if f.kind == "biterror" else 0.0, "burst": f.extra.get("burst", 0),
                    "ids": [codec.db.get_message_by_name(f.msg).frame_id] if f.msg else [],
                    "nodes": [f.node] if f.node else [], "node": f.node, "rate": f.rate,
                    "id": f.extra.get("id"), "dlc": f.extra.get("dlc")} for f in faults]
    (out / "wire_faults.json").write_text(json.dumps(wire_faults, indent=2) + "\n")
    mode = "realtime" if spec.mode == "realtime" else "virtual"
    cmd = [sys.executable, "-P", "-m", "delta_hil.bus.emulated", "-c", str(bus_config["channel"]), "-b",
           str(bus_config.get("bitrate") or 1_000_000), "--mode", mode, "--timeline", str(out / "bus_timeline.csv"),
           "--report", str(out / "bus_wire.json"), "--faults", str(out / "wire_faults.json"),
           "--fault-log", str(out / "faults-bus.jsonl")]
    if spec.rt_priority:  # above the nodes in both modes: starved by them, it delays every frame
        cmd += ["--rt-priority", str(min(99, spec.rt_priority + 1))]
    if spec.bus_group is not None:
        cmd += ["--allow-group", spec.bus_group]
    cmd += ["--pin"]  # on the controller's CPU (delta_hil.system.rt.CPU_SLOT), where lockstep runs faster (docs/buses.md)
    proc = spawn(started, "bus", cmd, out / BUS_PROCESS_LOG)
    deadline = time.perf_counter() + 10.0  # until it answers; whatever ends the wait (Ctrl-C too) is the caller's to clear
    while time.perf_counter() < deadline and proc.poll() is None:
        try:
            open_bus(bus_config, node="startup-probe", listen_only=True).shutdown()
        except BusError:
            time.sleep(0.05)
            continue
        if proc.poll() is None:  # the bus that answered is this run's
            return
    raise BusError(f"the emulated CAN bus did not start (see {out / BUS_PROCESS_LOG})")


def stop_wire(proc: subprocess.Popen | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
