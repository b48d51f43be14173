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
"""
from __future__ import annotations

import json
import math
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import can
from tqdm import tqdm

from delta_hil.core.buses import BITRATE, BusError, InTimeOrder, open_bus, tap_options
from delta_hil.core.errors import first_line
from delta_hil.core.faults import WIRE_KINDS, FaultSpec
from delta_hil.core.hostload import HostCounters, host_load
from delta_hil.core.node import max_rss_mb
from delta_hil.core.params import Config, dump_config, plant_config
from delta_hil.core.protocol import (
    Codec,
    alive_counter,
    check_config_against_dbc,
    dbc_path,
    frame_bits_worst_case,
    load_database,
    worst_case_bus_load,
)
from delta_hil.core.results import ControllerResults, NodeResults, PlantResults
from delta_hil.core.rt import LAUNCHER_PID_ENV, RealtimeSlot
from delta_hil.core.run import RunSpec, RunStatus
from delta_hil.core.telemetry import CONTROLLER_TIMING, PLANT_TIMING, RunRows

from .experiment import RunResult, figures_window, summarise, unwritten, write_run
from .runfolder import BUS_PROCESS_LOG, RunFolder
from .signals import Terminated, check_interrupted, handled, signals_held, terminate
from .timing import MISSED_TARGET, Attribution, plot_timing

__all__ = ["launch"]

#: how long the live page stays up after the run's report is written, so that an open page shows how it ended [s]
LIVE_LINGER_S = 2.0


def _node_env() -> dict[str, str]:
    """The nodes' environment, as it is when they start: one BLAS thread each (OpenBLAS starts a thread per core that
    spins after every call, on the other node's CPU, and reserves a 32-64 MB buffer per thread); a value the user
    set is kept."""
    return {**os.environ, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1"),
            LAUNCHER_PID_ENV: str(os.getpid())}


def _logger(path: Path, dbc: str | None) -> can.Listener:
    """python-can's writer for the log's extension, fed in time order (:class:`~delta_hil.core.buses.InTimeOrder`);
    an MF4 log carries the DBC, so that asammdf's viewer shows the decoded signals (``--log`` checked that asammdf
    is there, :func:`~.runfolder.check_log_name`)."""
    if path.suffix.lower() == ".mf4":
        return InTimeOrder(can.Logger(str(path), database=str(dbc_path(dbc))))
    return InTimeOrder(can.Logger(str(path)))


class _Tap(can.Listener):
    """Counts frames per message and follows the plant's simulated time, missed commands and watchdog and the
    controller's mode from their status frames (runs in the recorder thread). The bus load is measured over the
    run itself: the frames from the first Feedback1 on, over their receive timestamps' span (the start-up's
    handshake, however long a loaded machine makes it, carries a few status frames and would dilute it)."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self.ids = {m.frame_id: m.name for m in codec.db.messages}
        self.status_id = codec.db.get_message_by_name("PlantStatus").frame_id
        self.feedback_id = codec.db.get_message_by_name("Feedback1").frame_id
        self.controller_id = codec.db.get_message_by_name("ControllerStatus").frame_id
        self.missed, self.watchdog, self.controller = 0, "", ""
        self.frames: Counter = Counter()
        self.bits = 0  # from the first Feedback1 on
        self.sim_time = 0.0
        self.first: float | None = None  # the first Feedback1's receive timestamp [s]
        self.host_first: HostCounters | None = None  # the host's counters then
        self.last: float | None = None  # the last frame's

    def on_message_received(self, msg: can.Message) -> None:
        name = self.ids.get(msg.arbitration_id, "unknown") if not msg.is_error_frame else "error_frame"
        self.frames[name] += 1
        if self.first is None and msg.arbitration_id == self.feedback_id and not msg.is_error_frame:
            self.first = msg.timestamp
            self.host_first = HostCounters.now()
        if self.first is not None:
            self.bits += frame_bits_worst_case(len(msg.data), msg.is_extended_id)
            self.last = msg.timestamp
        if msg.arbitration_id in (self.status_id, self.controller_id) and len(msg.data) == 8:
            try:
                values = cast(dict[str, Any], self.codec.codecs[self.ids[msg.arbitration_id]].decode(bytes(msg.data), decode_choices=True))
            except Exception:
                return
            if msg.arbitration_id == self.status_id:
                self.sim_time, self.missed, self.watchdog = float(values["SimTime"]), int(values["MissedCommands"]), str(values["Watchdog"])
            else:
                self.controller = f"{values['Mode']} ({values['FaultCode']})" if str(values["Mode"]) == "fault" else str(values["Mode"])


class _Recorder(threading.Thread):
    """Drains the bus every ``period_s`` into the listeners, at SCHED_FIFO ``priority`` (0: normal scheduling).

    Waking once per frame (as can.Notifier does) makes the launcher compete with
    both nodes for the two cores three times per tick; draining in batches keeps
    it out of their way. Kernel receive timestamps keep the log's times exact.

    Real time: normal scheduling every 5 ms; the nodes wait for the clock most of each sample and leave it the
    CPU. Lockstep: the nodes use most of both CPUs, and at normal scheduling the recorder fell behind and the
    log lost frames; there it runs above the nodes, every 50 ms (fewer, larger batches cost less per frame): a
    slower run, never a log with gaps (docs/timing.md, "Lockstep speed").
    """

    def __init__(self, bus: can.BusABC, listeners: list[can.Listener], period_s: float = 0.005, priority: int = 0) -> None:
        super().__init__(name="bus-recorder", daemon=True)
        self.bus, self.listeners, self.period, self.priority = bus, listeners, period_s, priority
        self._stop_event = threading.Event()
        self.error: str = ""
        self.write_error: str = ""  # the log could not be written to its end (a full disk)
        self.scheduling = "normal scheduling"

    def run(self) -> None:
        if self.priority:
            try:  # this thread only (Linux schedules threads)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
                self.scheduling = f"SCHED_FIFO priority {self.priority}"
            except (AttributeError, OSError) as exc:
                self.scheduling = f"normal scheduling (SCHED_FIFO {self.priority} refused: {exc})"
        try:
            while not self._stop_event.wait(self.period):
                self._drain()
            self._drain()
        except Exception as exc:  # a broken bus must not kill the run silently
            self.error = f"bus recorder: {exc}"

    def _drain(self) -> None:
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            for listener in self.listeners:
                listener.on_message_received(msg)

    def stop(self) -> None:
        """Drain, then stop the listeners (the log flushed and closed); a log that does not fit on the disk is
        :attr:`write_error`, not an exception."""
        self._stop_event.set()
        if self.ident is not None:  # started
            self.join(timeout=5.0)
        for listener in self.listeners:
            try:
                listener.stop()
            except OSError as exc:
                self.write_error = f"the bus log ({exc.strerror or exc})"


class _ThirdNode(threading.Thread):
    """A third node of the launcher's for a fault (``flood``, ``forge``): its own bus, from the fault's simulated
    start time (followed through the plant's status frames) for its duration in wall seconds."""

    def __init__(self, spec: FaultSpec, bus_config: dict, tap: _Tap, log_path: Path) -> None:
        super().__init__(name=spec.kind, daemon=True)
        self.spec, self.bus_config, self.tap, self.log_path = spec, bus_config, tap, log_path
        self._stop_event = threading.Event()
        self.sent = 0

    def run(self) -> None:
        # on the bus from the fault's start only: a node that reads nothing fills its receive queue, and the emulated
        # bus drops a client whose queue stays full for a second (a CI run's forger, before it had forged a frame)
        while not self._stop_event.is_set() and self.tap.sim_time < self.spec.at:
            time.sleep(0.01)
        error = ""
        try:
            if not self._stop_event.is_set():
                bus = open_bus(self.bus_config, **self.bus_options())
                try:
                    t0 = time.perf_counter()
                    while not self._stop_event.is_set() and time.perf_counter() - t0 < self.spec.duration:
                        self.act(bus, t0)
                finally:
                    bus.shutdown()
        except (BusError, can.CanError) as exc:  # the bus refused or dropped this node: said in its log, not raised
            error = first_line(exc)
        with open(self.log_path, "a") as fh:
            fh.write(json.dumps({"node": self.spec.kind, "fault": self.spec.text, "detail": self.detail()}
                                | ({"error": error} if error else {})) + "\n")

    def bus_options(self) -> dict[str, Any]:
        return {}

    def act(self, bus: can.BusABC, t0: float) -> None:
        raise NotImplementedError

    def detail(self) -> str:
        raise NotImplementedError

    def put(self, bus: can.BusABC, msg: can.Message) -> None:
        try:
            bus.send(msg)
            self.sent += 1
        except can.CanError:
            pass

    def stop(self) -> None:
        self._stop_event.set()
        if self.ident is not None:  # started
            self.join(timeout=5.0)


class _Flood(_ThirdNode):
    """Floods the bus with random frames (the ``flood`` fault).

    Half of them use the protocol's own IDs with random DLC and data, so they pass
    the nodes' receive filters and exercise their rejection paths (and, on the IDs a
    node sends itself, its ID conflict detection); the rest have random standard or
    extended IDs, which the filters keep away.
    """

    def __init__(self, spec: FaultSpec, bus_config: dict, tap: _Tap, seed: int, log_path: Path, ids: list[int]) -> None:
        super().__init__(spec, bus_config, tap, log_path)
        self.ids = ids
        self.rng = random.Random(f"{seed}:flood")

    def act(self, bus: can.BusABC, t0: float) -> None:
        rng = self.rng
        ours = rng.random() < 0.5
        ext = not ours and rng.random() < 0.3
        dlc = rng.randrange(9)
        can_id = rng.choice(self.ids) if ours else rng.randrange(1 << (29 if ext else 11))
        msg = can.Message(arbitration_id=can_id, is_extended_id=ext,
                          is_remote_frame=rng.random() < 0.05, dlc=dlc, data=bytes(rng.randrange(256) for _ in range(dlc)))
        if msg.is_remote_frame:
            msg.data = bytearray()
        self.put(bus, msg)
        next_at = t0 + self.sent / self.spec.rate
        while (left := next_at - time.perf_counter()) > 0:  # paced by reading what the bus sends it (it keeps none)
            bus.recv(left)

    def detail(self) -> str:
        return f"{self.sent} random frames sent"


class _Forge(_ThirdNode):
    """A second sender of Command (the ``forge`` fault): for each genuine Command it hears, a well-formed one with
    a valid CRC, the alive counter one ahead and the same tick, at ``v`` volts on every joint: the ID collision a
    misconfigured second controller or an attacker makes. The plant must not apply them."""

    def __init__(self, spec: FaultSpec, bus_config: dict, tap: _Tap, log_path: Path, codec: Codec) -> None:
        super().__init__(spec, bus_config, tap, log_path)
        self.codec = Codec(codec.db)
        self.command = codec.db.get_message_by_name("Command")
        self.command_codec = self.codec.codecs["Command"]

    def bus_options(self) -> dict[str, Any]:
        return {"can_filters": [{"can_id": self.command.frame_id, "can_mask": 0x7FF, "extended": False}]}

    def act(self, bus: can.BusABC, t0: float) -> None:
        frame = bus.recv(0.05)
        if frame is None or frame.arbitration_id != self.command.frame_id or len(frame.data) != self.command.length:
            return
        tick = cast(dict[str, Any], self.command_codec.decode(bytes(frame.data), decode_choices=True))["Tick"]
        v = self.spec.extra["v"]
        self.put(bus, self.codec.encode("Command", {"Tick": tick, "V1": v, "V2": v, "V3": v}, counter=(alive_counter(frame.data) + 1) % 16))

    def detail(self) -> str:
        return f"{self.sent} forged Command frames sent"



@dataclass
class _Setup:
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


def _discard(out: Path | None, tap_bus: can.BusABC | None, started: dict[str, subprocess.Popen]) -> None:
    """Nothing ran: close the recorder's bus (when it was opened), stop what was started (the run's own wire), remove
    the run folder (when it was made)."""
    if tap_bus is not None:
        tap_bus.shutdown()
    _stop_all(started.values())
    if out is not None:
        shutil.rmtree(out, ignore_errors=True)


def _spawn(into: dict[str, subprocess.Popen], name: str, cmd: list[str], log_path: Path) -> subprocess.Popen:
    """Start one of the run's processes, its output into ``log_path``, kept in ``into`` under ``name`` before a signal
    can act: Ctrl-C or SIGTERM inside ``Popen`` (which waits for the child's exec) is raised once the handle that
    stops the child is kept, not before, when the child would run on."""
    with open(log_path, "w") as log, signals_held():
        into[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=_node_env())
    return into[name]


@dataclass
class _Outcome:
    """How the nodes ran: their processes, the recorder, why the run was cut short ("" when it was not)."""

    procs: dict[str, subprocess.Popen]
    recorder: _Recorder
    aborted: str
    stopped_by: signal.Signals | None
    wall_s: float
    page: _LiveRun | None
    host: dict[str, Any]  # what the host did from the first tick to the end of the supervision (core.hostload.host_load)


def launch(cfg: Config, spec: RunSpec, faults: list[FaultSpec], folder: RunFolder, log_name: str, bus_choice: str,
           plots: bool = True, plant_overlay: dict[str, dict[str, Any]] | None = None,
           live: socket.socket | None = None) -> tuple[dict[str, Any], list[Path]]:
    """Run one HIL experiment with a validated configuration and run specification (``spec.bus`` resolved);
    returns the report and the files written. ``plant_overlay`` (``--plant-config``): the plant node gets the
    configuration with it applied (``RUN/plant_config.toml``), the controller keeps ``cfg`` as its nominal model.
    ``live``: a bound socket to serve the run's page on (``--live``, :mod:`delta_hil.app.live`)."""
    slot = RealtimeSlot()
    if spec.mode == "realtime":  # before the folder and the clock of the start-up: a wait is neither
        slot.acquire(f"pid {os.getpid()}, {folder.path}", lambda line: print(f"  {line}", flush=True))
    started: dict[str, subprocess.Popen] = {}
    setup, page = None, None
    try:  # a Ctrl-C or SIGTERM before the nodes' supervision leaves no folder; from its start on, an aborted run
        t_launch = time.time()
        setup = _set_up(cfg, spec, faults, folder, plant_overlay, started)
        duration = spec.duration_s if spec.duration_s is not None else cfg.trajectory.default_duration_s
        log_path = setup.out / log_name
        tap = _Tap(setup.codec)
        page = _LiveRun(cfg, spec, setup.codec, live, setup.out, duration) if live is not None else None
        run = _run_nodes(cfg, spec, faults, setup, tap, log_path, duration, page)
    except KeyboardInterrupt:
        if page is not None:
            page.close()
        if setup is None:  # inside the set-up (which cleared up after itself) or as it returned
            _discard(folder.path if folder.made else None, None, started)
        elif not setup.supervised:
            _discard(setup.out, setup.tap_bus, started)
        raise
    finally:
        slot.release()  # the nodes have ended: collecting the run needs no real-time CPU
    try:  # a Ctrl-C or SIGTERM while the run is collected comes after it: the folder is whole, with its report
        with signals_held():
            report, files = _finish(cfg, setup, run, tap, faults, duration, spec.bus, bus_choice, log_path, t_launch,
                                    plots, plant_overlay)
    finally:
        if page is not None:
            page.close()
    return report, files


def _finish(cfg: Config, setup: _Setup, run: _Outcome, tap: _Tap, faults: list[FaultSpec], duration: float,
            bus_config: dict[str, Any], bus_choice: str, log_path: Path, t_launch: float, plots: bool,
            plant_overlay: dict[str, dict[str, Any]] | None) -> tuple[dict[str, Any], list[Path]]:
    """Collect the nodes' results into the report, telemetry and figures, written into the run folder."""
    print("  collecting the run: report.json, telemetry.csv" + (", figures" if plots else ""), flush=True)
    extra: list[Path] = []
    result, report = _collect(cfg, setup.out, duration, run.procs, tap, bus_config, bus_choice, log_path, run.aborted,
                              run.wall_s, t_launch, extra, plant_overlay)
    report["faults"] = _fault_report(faults, setup.out)
    report["host"] = run.host
    if run.stopped_by is not None:
        report["stopped_by"] = run.stopped_by.name  # the command line exits 128 + its number, as shells do
    recorder = run.recorder
    report["realtime"]["recorder"] = {"scheduling": recorder.scheduling, "period_s": recorder.period,
                                      "error": recorder.error or recorder.write_error}
    unwritten(report, [recorder.write_error] if recorder.write_error else [])
    files = write_run(setup.out, result, report, plots=plots) + extra + [log_path]
    if run.page is not None:
        run.page.feed.ended = str(report["status"])  # the page's banner: how the run ended, once it is written
    return report, files


class _LiveRun:
    """``--live``: the run's page, fed from the recorder's tap and the nodes' row files as they are written; its stop
    asks the supervision to end the run."""

    def __init__(self, cfg: Config, spec: RunSpec, codec: Codec, sock: socket.socket, out: Path, duration: float) -> None:
        from .live import LiveFeed, LivePage, RowsTail

        self.feed = LiveFeed(cfg, codec, float(spec.bus.get("bitrate") or BITRATE))
        Ts = cfg.timing.sample_time_s
        self.feed.rows = RowsTail(out, Ts, int(round(duration / Ts)), spec.command_deadline_s, self.feed.every)
        rails = cfg.amplifier.rail_v / cfg.amplifier.gain
        self.page = LivePage(sock, f"delta-hil run {out.name}", self.feed.snapshot, {"mode": "live", "rails": rails},
                             on_stop=self.feed.stop_requested.set)

    def start(self) -> None:
        self.page.start()
        print(f"  live page: {self.page.url}", flush=True)

    def close(self) -> None:
        self.page.close(linger_s=LIVE_LINGER_S)


def _set_up(cfg: Config, spec: RunSpec, faults: list[FaultSpec], folder: RunFolder,
            plant_overlay: dict[str, dict[str, Any]] | None, started: dict[str, subprocess.Popen]) -> _Setup:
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
    _check_load(codec, bus_config)
    check_config_against_dbc(cfg, codec.db)
    rig = plant_config(cfg, plant_overlay)
    check_config_against_dbc(rig, codec.db)
    on_wire = [f for f in faults if f.kind in WIRE_KINDS]
    own_wire = _own_wire(bus_config)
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
            _refuse_a_second_plant(tap_bus, codec, bus_config)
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
            _start_wire(bus_config, spec, out, on_wire, codec, started)
            tap_bus = open_bus(bus_config, **recorder_options)
    except (BusError, KeyboardInterrupt):  # the wire did not start, or Ctrl-C / SIGTERM: nothing ran, nothing is kept
        _discard(out if folder.made else None, tap_bus, started)
        raise
    assert tap_bus is not None  # opened before the folder, or after the run's own wire
    configs = {"controller": out / "config.toml", "plant": out / ("plant_config.toml" if plant_overlay else "config.toml")}
    return _Setup(out, codec, tap_bus, started, configs)


#: how long the launcher listens on a bus it did not start for a plant already there, before it starts its own [s]
PLANT_PRESENCE_S = 0.1


def _refuse_a_second_plant(bus: can.BusABC, codec: Codec, bus_config: dict[str, Any]) -> None:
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


def _run_nodes(cfg: Config, spec: RunSpec, faults: list[FaultSpec], setup: _Setup, tap: _Tap, log_path: Path,
               duration: float, page: _LiveRun | None = None) -> _Outcome:
    """Record the bus, start the third nodes (floods, forgers) and the two node processes, supervise them until the
    run ends, is cut short or is interrupted, then stop everything in order (nodes, recorder, bus, wire). Nothing
    starts before its ``try``: an interruption before it leaves nothing running (the caller removes the folder)."""
    out, bus_config = setup.out, spec.bus
    listeners: list[can.Listener] = [_logger(log_path, spec.dbc), tap] + ([page.feed] if page is not None else [])
    if spec.mode == "realtime":
        recorder = _Recorder(setup.tap_bus, listeners)
    else:
        # above the nodes, also at normal scheduling (a short drain every 50 ms): a log with gaps is worse than a
        # slower run
        recorder = _Recorder(setup.tap_bus, listeners, 0.05, min(99, spec.rt_priority + 1))
    procs: dict[str, subprocess.Popen] = {}
    third_nodes: list[_ThirdNode] = []
    aborted, stopped_by = "", None
    common = ["--spec", str(out / "run.json"), "--out", str(out)]
    t_start = time.perf_counter()
    previous = signal.signal(signal.SIGTERM, terminate)  # as the command line does (for a launch from Python)
    try:
        setup.supervised = True  # from here on an interruption is an aborted run, with its report
        recorder.start()
        ids = [m.frame_id for m in setup.codec.db.messages]
        third_nodes += [_Flood(f, bus_config, tap, spec.fault_seed, out / "faults-flood.jsonl", ids)
                        for f in faults if f.kind == "flood"]
        third_nodes += [_Forge(f, bus_config, tap, out / "faults-forge.jsonl", setup.codec) for f in faults if f.kind == "forge"]
        if page is not None:
            page.start()
        for node in third_nodes:  # the floods and forgers: senders of their own on the run's bus
            node.start()
        print(f"  starting the controller and the plant ({spec.mode}, {duration:g} s simulated) in {out}", flush=True)
        for name, module in (("controller", "controller"), ("plant", "plant_emulator")):
            # -P: the nodes import what this interpreter imports, not a source tree in the current folder
            _spawn(procs, name, [sys.executable, "-P", "-m", module, *common, "--config", str(setup.configs[name])],
                   out / f"{name}.log")
        aborted = _supervise(procs, tap, duration, cfg.timing.sample_time_s, spec.mode == "realtime", setup.wire,
                             page.feed.stop_requested if page is not None else None)
    except Terminated:
        aborted, stopped_by = "terminated (SIGTERM)", signal.SIGTERM
        handled()
    except KeyboardInterrupt:
        aborted, stopped_by = "interrupted (Ctrl-C)", signal.SIGINT
        handled()
    finally:
        signal.signal(signal.SIGTERM, previous)
        host_end = HostCounters.now()
        with signals_held(deliver=False) as came:  # a second Ctrl-C asks for what this does: it cannot cut it short
            for node in third_nodes:
                node.stop()
            _stop_all(procs.values())
            time.sleep(0.05)
            recorder.stop()  # drains, then flushes and closes the log
            setup.tap_bus.shutdown()
            _stop_wire(setup.wire)
    if came and not aborted:  # the run had ended; the signal came as it was being stopped
        stopped_by = signal.SIGTERM if signal.SIGTERM in came else signal.SIGINT
        aborted = "terminated (SIGTERM)" if stopped_by == signal.SIGTERM else "interrupted (Ctrl-C)"
    return _Outcome(procs, recorder, aborted, stopped_by, time.perf_counter() - t_start, page,
                    host_load(tap.host_first, host_end) if tap.host_first is not None else {})


def _check_load(codec: Codec, bus_config: dict[str, Any]) -> None:
    """Refuse a bitrate that cannot carry the DBC's worst-case load (one line with the load)."""
    bitrate = bus_config.get("bitrate")
    if bitrate:
        load, _ = worst_case_bus_load(codec.db, int(bitrate))
        if load >= 100.0:
            raise BusError(f"the DBC's worst-case bus load is {load:.0f} % at {int(bitrate)} bit/s; "
                           "it needs a bitrate that carries it (at least "
                           f"{int(bitrate) * load / 100:.0f} bit/s)")


def _own_wire(bus_config: dict[str, Any]) -> bool:
    """An emulated bus the launcher starts for the run (``--bus emulated``)."""
    return bus_config.get("interface") == "emulated" and str(bus_config.get("channel", "")).startswith("run-")


def _start_wire(bus_config: dict[str, Any], spec: RunSpec, out: Path, faults: list[FaultSpec], codec: Codec,
                started: dict[str, subprocess.Popen]) -> None:
    """Start the emulated CAN wire of a ``--bus emulated`` run, its own process kept in ``started`` as "bus" (nothing
    for other buses), and wait until it answers: virtual time in lockstep, the wall clock in real time; its timeline,
    report and the wire's faults go into the run folder."""
    if not _own_wire(bus_config):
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
    cmd = [sys.executable, "-P", "-m", "delta_hil.core.emulated", "-c", str(bus_config["channel"]), "-b",
           str(bus_config.get("bitrate") or 1_000_000), "--mode", mode, "--timeline", str(out / "bus_timeline.csv"),
           "--report", str(out / "bus_wire.json"), "--faults", str(out / "wire_faults.json"),
           "--fault-log", str(out / "faults-bus.jsonl")]
    if spec.rt_priority:  # above the nodes in both modes: starved by them it delays every frame (lockstep 0.99x -> 1.09x)
        cmd += ["--rt-priority", str(min(99, spec.rt_priority + 1))]
    if spec.bus_group is not None:
        cmd += ["--allow-group", spec.bus_group]
    cmd += ["--pin"]  # on the controller's CPU (delta_hil.core.rt.CPU_SLOT): lockstep 70-72 % -> 79-82 % of loopback (buses.md)
    proc = _spawn(started, "bus", cmd, out / BUS_PROCESS_LOG)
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


def _stop_wire(proc: subprocess.Popen | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()


def _fault_report(specs, out: Path) -> dict[str, Any]:
    """The faults asked for and the events the nodes recorded (faults-*.jsonl)."""
    events: Counter = Counter()
    for path in sorted(out.glob("faults-*.jsonl")):
        for line in path.read_text().splitlines():
            try:
                events[json.loads(line)["fault"]] += 1
            except (ValueError, KeyError):
                continue
    return {"injected": [dict(s.as_dict(), events=events.get(s.text, 0)) for s in specs],
            "logs": sorted(p.name for p in out.glob("faults-*.jsonl"))}


def _not_in_log(recorded: Counter, *nodes: NodeResults) -> dict[str, int]:
    """Frames per message that the nodes put on the bus and the bus log lacks (the recorder fell behind, or the
    bus never carried them: on the emulated wire, frames queued at a node that went bus-off)."""
    sent: Counter = Counter()
    for node in nodes:
        sent.update(node.rx.get("sent", {}))
    return {name: n - recorded.get(name, 0) for name, n in sorted(sent.items()) if n > recorded.get(name, 0)}


def _supervise(procs: dict[str, subprocess.Popen], tap: _Tap, duration: float, Ts: float, realtime: bool,
               wire: subprocess.Popen | None = None, stop: threading.Event | None = None) -> str:
    """Wait for both nodes, printing progress; returns why the run was cut short ('' if it was not).

    A dead controller is the plant's business (its watchdog takes it to the safe state and
    it finishes the run); a dead plant ends the run after the controller had 3 s to notice.
    The run's own emulated bus (``wire``) dying ends the run at once: the nodes have no bus left. ``stop`` set (the
    live page's stop) ends it as Ctrl-C does: the plant goes to its safe state and both nodes write their results.
    """
    progress = _Progress(duration, Ts, realtime)
    try:
        while True:
            codes = {n: p.poll() for n, p in procs.items()}
            if all(c is not None for c in codes.values()):
                return ""
            if stop is not None and stop.is_set():
                return f"stopped from the live page at t = {tap.sim_time:.2f} s"
            if wire is not None and (code := wire.poll()) is not None:
                how = f"signal {-code}" if code < 0 else f"exit status {code}"
                return f"the emulated bus process died ({how}) at t = {tap.sim_time:.2f} s (see {BUS_PROCESS_LOG})"
            if codes["plant"] not in (None, 0) and codes["controller"] is None:
                try:
                    procs["controller"].wait(timeout=3.0)
                except subprocess.TimeoutExpired:
                    return f"plant exited with status {codes['plant']}"
            progress.update(tap)
            time.sleep(0.05)
            check_interrupted()  # a Ctrl-C or SIGTERM whose exception C code lost
    finally:
        progress.close()


class _Progress:
    """What the user sees while a run goes, on stderr (stdout keeps the results, as a sweep does): on a terminal a
    tqdm bar of simulated seconds with the elapsed and remaining wall time, else a plain line every 5 s; in real
    time with the missed commands so far, in lockstep with its rate (simulated over wall seconds since the first
    tick). A warning line, once each, when the missed commands so far pass the target over at least a second of
    ticks, the plant's watchdog trips or the controller faults, at the simulated time they did."""

    #: the fewest ticks over which a share of missed commands is judged while the run goes
    JUDGED_AFTER_TICKS = 1000

    def __init__(self, duration: float, Ts: float, realtime: bool) -> None:
        self.duration, self.Ts, self.realtime = duration, Ts, realtime
        self.bar = tqdm(total=duration, unit="s", file=sys.stderr, dynamic_ncols=True, leave=False,
                        bar_format="  t = {n:.2f} / {total:g} s |{bar}| {elapsed} elapsed, {remaining} to go{postfix}") \
            if sys.stderr.isatty() else None
        self.last_line = time.perf_counter()
        self.first: tuple[float, float] | None = None  # (wall clock, simulated time) when the ticks were first seen
        self.warned: set[str] = set()

    def _so_far(self, tap: _Tap) -> str:
        """The missed commands in real time; the rate in lockstep (empty before it can be told)."""
        if self.realtime:
            return f"{tap.missed} missed commands"
        now = time.perf_counter()
        if self.first is None:
            if tap.sim_time > 0:
                self.first = now, tap.sim_time
            return ""
        wall, sim = now - self.first[0], tap.sim_time - self.first[1]
        return f"{sim / wall:.1f}x real time" if wall > 0.2 and sim > 0 else ""

    def update(self, tap: _Tap) -> None:
        t = min(self.duration, tap.sim_time)
        so_far = self._so_far(tap)
        if self.bar is not None:
            self.bar.n = t
            self.bar.set_postfix_str(f", {so_far}" if so_far else "", refresh=False)
            self.bar.refresh()
        elif time.perf_counter() - self.last_line > 5.0:
            print(f"  t = {t:6.2f} s / {self.duration:g} s" + (f", {so_far}" if so_far else ""), file=sys.stderr, flush=True)
            self.last_line = time.perf_counter()
        ticks = tap.sim_time / self.Ts
        if ticks >= self.JUDGED_AFTER_TICKS and tap.missed > MISSED_TARGET * ticks:
            self._warn("misses", f"{tap.missed} missed commands in the first {tap.sim_time:.2f} s "
                                 f"({100 * tap.missed / ticks:.2f} %): above the {100 * MISSED_TARGET:g} % target so far")
        if tap.watchdog == "tripped":
            self._warn("watchdog", f"the plant's watchdog tripped by t = {tap.sim_time:.2f} s: amplifiers off")
        if tap.controller.startswith("fault"):
            self._warn("controller", f"the controller is in its fault state by t = {tap.sim_time:.2f} s: {tap.controller}")

    def _warn(self, key: str, text: str) -> None:
        if key in self.warned:
            return
        self.warned.add(key)
        if self.bar is not None:
            self.bar.write(f"  warning: {text}", file=sys.stderr)
        else:
            print(f"  warning: {text}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _stop_all(procs: Iterable[subprocess.Popen]) -> None:
    """SIGINT, then SIGTERM, then SIGKILL, each after a grace period."""
    procs = list(procs)
    for sig_method, grace in (("send_signal", 3.0), ("terminate", 2.0), ("kill", 2.0)):
        alive = [p for p in procs if p.poll() is None]
        if not alive:
            return
        for p in alive:
            if sig_method == "send_signal":
                p.send_signal(2)
            else:
                getattr(p, sig_method)()
        deadline = time.perf_counter() + grace
        for p in alive:
            try:
                p.wait(timeout=max(0.0, deadline - time.perf_counter()))
            except subprocess.TimeoutExpired:
                pass


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _collect(cfg: Config, out: Path, duration: float, procs, tap: _Tap, bus_config, choice: str, log_path: Path,
             aborted: str, wall: float, t_launch: float, files: list[Path],
             plant_overlay: dict[str, dict[str, Any]] | None = None) -> tuple[RunResult, dict[str, Any]]:
    """Merge the nodes' results into one RunResult and its report (``t_launch``: wall clock when the launch began);
    figures it draws are added to ``files``."""
    plant, ctl = PlantResults.read(out / "plant.json"), ControllerResults.read(out / "controller.json")
    Ts = cfg.timing.sample_time_s
    # the ticks the plant ran; without its results, what its streamed rows hold
    rows = RunRows([out / "controller.rows", out / "plant.rows"], Ts, plant.ticks if plant.ticks is not None else int(round(duration / Ts)))
    n = rows.n
    status, reason = _run_status(plant, ctl, procs, aborted)
    result = RunResult(cfg, rows, status=status, reason=reason, ended_at_s=None if status == RunStatus.COMPLETED else n * Ts, wall_s=wall,
                       plant_overlay=plant_overlay or None)
    result.extra.update(b0=ctl.b0 if ctl.b0 is not None else [math.nan] * 3, max_constraint_drift_m=plant.max_constraint_drift_m,
                        window_s=figures_window(cfg, n * Ts), estimates=ctl.estimates)
    report = summarise(result, mode=plant.mode or "unknown")
    unwritten(report, [d.rows_error for d in (plant, ctl) if d.rows_error])  # a row file hit a full disk
    report["bus"] = _bus_report(tap, bus_config, choice, log_path, plant, ctl, _read_json(out / "bus_wire.json"))
    report["timing"] = _timing(rows, plant, Ts, report, t_launch, out, files)
    report["watchdog"] = plant.watchdog
    report["id_conflict"] = {"plant": plant.id_conflict, "controller": ctl.id_conflict}
    report["realtime"] = {"plant": plant.realtime, "controller": ctl.realtime}
    if "realtime" in report["bus"].get("wire", {}):  # the emulated bus process's own steps, from its bus_wire.json
        report["realtime"]["bus"] = report["bus"]["wire"].pop("realtime")
    report["memory"] = {"plant_max_rss_mb": plant.max_rss_mb, "controller_max_rss_mb": ctl.max_rss_mb,
                        "launcher_max_rss_mb": max_rss_mb()}  # the launcher's before it writes the CSV and figures
    report["controller_node"] = {"status": ctl.status, "reason": ctl.reason if ctl.written else None, "fault": ctl.fault,
                                 "fault_code": ctl.fault_code,
                                 "exit_status": procs["controller"].returncode if "controller" in procs else None}
    return result, report


def _run_status(plant: PlantResults, ctl: ControllerResults, procs: dict[str, subprocess.Popen],
                aborted: str) -> tuple[RunStatus, str]:
    """How the run ended, from the nodes' results (either may be missing), their exit statuses and the launcher's
    own reason to stop (``aborted``): the plant's word, unless the controller or the launcher knows worse."""
    status = RunStatus(plant.status or "fault")
    reason = plant.reason
    if ctl.status not in (None, "completed") and status == RunStatus.COMPLETED:
        status, reason = RunStatus(ctl.status), f"controller: {ctl.reason}"
    ctl_exit = procs["controller"].returncode if "controller" in procs else None
    if status == RunStatus.COMPLETED and (not ctl.written or ctl_exit not in (0, None)):  # a dead controller is never "completed"
        status, reason = RunStatus.FAULT, (f"the controller exited with status {ctl_exit}" + ("" if ctl.written else " and wrote no results")
                                           + "; see controller.log")
    if aborted:
        status, reason = RunStatus.ABORTED, aborted
    if not plant.written:
        code = procs.get("plant") and procs["plant"].returncode
        status, reason = ((RunStatus.ABORTED, f"{aborted} while the plant was starting (it wrote no results)") if aborted else
                          (RunStatus.FAULT, f"the plant wrote no results (status {code}); see plant.log"))
    return status, reason


def _timing(rows: RunRows, plant: PlantResults, Ts: float, report: dict[str, Any], t_launch: float, out: Path,
            files: list[Path]) -> dict[str, Any]:
    """report.json's ``timing``: misses and their causes, lateness, latencies, start-up; ``timing.png`` in real time."""
    n = rows.n
    timing: dict[str, Any] = {"ticks": n, "missed_commands": plant.missed_commands,
                              "late_commands": plant.late_commands,
                              "realtime_factor": round(n * Ts / plant.wall_s, 3) if plant.wall_s else None,
                              "startup_s": None, "lookahead": plant.lookahead}
    if "t_feedback" not in rows.groups:
        return timing
    acc = Attribution(n, float(plant.command_deadline_s if plant.command_deadline_s is not None else Ts))
    for part in rows.chunks():
        acc.add(part.k0, {name: part[name] for name in (*PLANT_TIMING, *CONTROLLER_TIMING) if name in part.data})
        if timing["startup_s"] is None and part.n and math.isfinite(part["t_feedback"][0, 0]):
            timing["startup_s"] = round(float(part["t_feedback"][0, 0]) - t_launch, 3)
    timing["tick_lateness_us"] = acc.parts["lateness"].summary_us() if report["mode"] == "realtime" else None
    timing["feedback_to_command_us"] = acc.parts["latency"].summary_us()
    timing.update(acc.result(plant.plant_overruns))
    if report["mode"] == "realtime" and n:
        overruns = [t for t, _ in (plant.plant_overruns or {}).get("first", [])]
        try:
            files.append(plot_timing(out / "timing.png", acc, Ts, overruns,
                                     f"{report['status']}: {plant.missed_commands or 0} missed commands"))
        except Exception as exc:  # a figure must not lose the run's report
            timing["plot_error"] = str(exc)
    return timing


def _bus_report(tap: _Tap, bus_config: dict[str, Any], choice: str, log_path: Path, plant: PlantResults,
                ctl: ControllerResults, wire: dict[str, Any]) -> dict[str, Any]:
    """report.json's ``bus``: the recorder's counts and load, what each node rejected and its interface reported,
    the frames the log lacks; with the emulated wire (``wire``: its bus_wire.json), the wire's own figures."""
    seconds = (tap.last - tap.first) if tap.first is not None and tap.last is not None else 0.0
    load_bitrate = int(bus_config.get("bitrate") or BITRATE)
    bus = {
        "interface": bus_config.get("interface"), "channel": str(bus_config.get("channel")), "choice": choice,
        "frames": dict(tap.frames), "log": log_path.name,
        "e2e_errors": sum(int(side.rejected.get(r, 0)) for side in (plant, ctl) for r in ("crc", "counter")),
        "rejected": {"plant": plant.rejected, "controller": ctl.rejected},
        # at the bus's bitrate (the DBC's 1 Mbit/s when the interface was given none), over the run from its first
        # Feedback1
        "load_pct": round(100.0 * tap.bits / (seconds * load_bitrate), 2) if seconds > 0 else None,
        "load_bitrate": load_bitrate,
        "not_in_log": _not_in_log(tap.frames, plant, ctl),
        # what each node's interface said: failed sends by kind, error frames by class, its last error state
        "health": {name: {k: side.bus.get(k) for k in ("tx_errors", "tx_retries", "rx_errors", "error_frames", "state",
                                                                     "first_events")}
                   for name, side in (("plant", plant), ("controller", ctl))},
    }
    if wire:  # the emulated wire measured the real load, per-node error counters and states
        bus["load_pct"] = wire.get("load_pct")
        bus["wire"] = wire
    return bus
