"""One HIL run in order: the set-up, the nodes under supervision with the recorder and the third nodes, then
the collection into the run folder; an interruption before the supervision leaves no folder, one after it an
aborted run with its report."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from delta_hil.bus.choose import BITRATE
from delta_hil.bus.protocol import Codec
from delta_hil.model.params import Config
from delta_hil.runtime.faults import FaultSpec
from delta_hil.runtime.spec import RunSpec
from delta_hil.system.hostload import HostCounters, host_load
from delta_hil.system.rt import RealtimeSlot

from ..experiment import unwritten, write_run
from ..runfolder import RunFolder
from ..signals import Terminated, handled, signals_held, terminate
from .collect import collect, fault_report
from .recording import Recorder, Tap, logger
from .setup import Setup, discard, set_up, stop_wire
from .supervise import spawn, stop_all, supervise
from .third_nodes import Flood, Forge, ThirdNode

__all__ = ["launch", "finish", "run_nodes", "Outcome", "LiveRun", "LIVE_LINGER_S"]

#: how long the live page stays up after the run's report is written, so that an open page shows how it ended [s]
LIVE_LINGER_S = 2.0


@dataclass
class Outcome:
    """How the nodes ran: their processes, the recorder, why the run was cut short ("" when it was not)."""

    procs: dict[str, subprocess.Popen]
    recorder: Recorder
    aborted: str
    stopped_by: signal.Signals | None
    wall_s: float
    page: LiveRun | None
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
        setup = set_up(cfg, spec, faults, folder, plant_overlay, started)
        duration = spec.duration_s if spec.duration_s is not None else cfg.trajectory.default_duration_s
        log_path = setup.out / log_name
        tap = Tap(setup.codec)
        page = LiveRun(cfg, spec, setup.codec, live, setup.out, duration) if live is not None else None
        run = run_nodes(cfg, spec, faults, setup, tap, log_path, duration, page)
    except KeyboardInterrupt:
        if page is not None:
            page.close()
        if setup is None:  # inside the set-up (which cleared up after itself) or as it returned
            discard(folder.path if folder.made else None, None, started)
        elif not setup.supervised:
            discard(setup.out, setup.tap_bus, started)
        raise
    finally:
        slot.release()  # the nodes have ended: collecting the run needs no real-time CPU
    try:  # a Ctrl-C or SIGTERM while the run is collected comes after it: the folder is whole, with its report
        with signals_held():
            report, files = finish(cfg, setup, run, tap, faults, duration, spec.bus, bus_choice, log_path, t_launch,
                                    plots, plant_overlay)
    finally:
        if page is not None:
            page.close()
    return report, files


def finish(cfg: Config, setup: Setup, run: Outcome, tap: Tap, faults: list[FaultSpec], duration: float,
            bus_config: dict[str, Any], bus_choice: str, log_path: Path, t_launch: float, plots: bool,
            plant_overlay: dict[str, dict[str, Any]] | None) -> tuple[dict[str, Any], list[Path]]:
    """Collect the nodes' results into the report, telemetry and figures, written into the run folder."""
    print("  collecting the run: report.json, telemetry.csv" + (", figures" if plots else ""), flush=True)
    extra: list[Path] = []
    result, report = collect(cfg, setup.out, duration, run.procs, tap, bus_config, bus_choice, log_path, run.aborted,
                              run.wall_s, t_launch, extra, plant_overlay)
    report["faults"] = fault_report(faults, setup.out)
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


class LiveRun:
    """``--live``: the run's page, fed from the recorder's tap and the nodes' row files as they are written; its stop
    asks the supervision to end the run."""

    def __init__(self, cfg: Config, spec: RunSpec, codec: Codec, sock: socket.socket, out: Path, duration: float) -> None:
        from ..live import LiveFeed, LivePage, RowsTail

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


def run_nodes(cfg: Config, spec: RunSpec, faults: list[FaultSpec], setup: Setup, tap: Tap, log_path: Path,
               duration: float, page: LiveRun | None = None) -> Outcome:
    """Record the bus, start the third nodes (floods, forgers) and the two node processes, supervise them until the
    run ends, is cut short or is interrupted, then stop everything in order (nodes, recorder, bus, wire). Nothing
    starts before its ``try``: an interruption before it leaves nothing running (the caller removes the folder)."""
    out, bus_config = setup.out, spec.bus
    listeners: list[can.Listener] = [logger(log_path, spec.dbc), tap] + ([page.feed] if page is not None else [])
    if spec.mode == "realtime":
        recorder = Recorder(setup.tap_bus, listeners)
    else:
        # above the nodes, also at normal scheduling (a short drain every 50 ms): a log with gaps is worse than a
        # slower run
        recorder = Recorder(setup.tap_bus, listeners, 0.05, min(99, spec.rt_priority + 1))
    procs: dict[str, subprocess.Popen] = {}
    third_nodes: list[ThirdNode] = []
    aborted, stopped_by = "", None
    common = ["--spec", str(out / "run.json"), "--out", str(out)]
    t_start = time.perf_counter()
    previous = signal.signal(signal.SIGTERM, terminate)  # as the command line does (for a launch from Python)
    try:
        setup.supervised = True  # from here on an interruption is an aborted run, with its report
        recorder.start()
        ids = [m.frame_id for m in setup.codec.db.messages]
        third_nodes += [Flood(f, bus_config, tap, spec.fault_seed, out / "faults-flood.jsonl", ids)
                        for f in faults if f.kind == "flood"]
        third_nodes += [Forge(f, bus_config, tap, out / "faults-forge.jsonl", setup.codec) for f in faults if f.kind == "forge"]
        if page is not None:
            page.start()
        for node in third_nodes:  # the floods and forgers: senders of their own on the run's bus
            node.start()
        print(f"  starting the controller and the plant ({spec.mode}, {duration:g} s simulated) in {out}", flush=True)
        for name, module in (("controller", "controller"), ("plant", "plant_emulator")):
            # -P: the nodes import what this interpreter imports, not a source tree in the current folder
            spawn(procs, name, [sys.executable, "-P", "-m", module, *common, "--config", str(setup.configs[name])],
                   out / f"{name}.log")
        aborted = supervise(procs, tap, duration, cfg.timing.sample_time_s, spec.mode == "realtime", setup.wire,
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
            stop_all(procs.values())
            time.sleep(0.05)
            recorder.stop()  # drains, then flushes and closes the log
            setup.tap_bus.shutdown()
            stop_wire(setup.wire)
    if came and not aborted:  # the run had ended; the signal came as it was being stopped
        stopped_by = signal.SIGTERM if signal.SIGTERM in came else signal.SIGINT
        aborted = "terminated (SIGTERM)" if stopped_by == signal.SIGTERM else "interrupted (Ctrl-C)"
    return Outcome(procs, recorder, aborted, stopped_by, time.perf_counter() - t_start, page,
                    host_load(tap.host_first, host_end) if tap.host_first is not None else {})
