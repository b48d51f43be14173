"""After the run: the nodes' results, row files and the recorder's tap merged into one result and its
report (how the run ended, the bus, the timing, the faults)."""
from __future__ import annotations

import json
import math
import subprocess
from collections import Counter
from pathlib import Path
from typing import Any

from delta_hil.bus.choose import BITRATE
from delta_hil.model.params import Config
from delta_hil.runtime.node import max_rss_mb
from delta_hil.runtime.results import ControllerResults, NodeResults, PlantResults
from delta_hil.runtime.spec import RunStatus
from delta_hil.runtime.telemetry import CONTROLLER_TIMING, PLANT_TIMING, RunRows

from ..experiment import RunResult, figures_window, summarise, unwritten
from ..timing import Attribution, plot_timing
from .recording import Tap

__all__ = ["collect", "run_status", "timing_report", "bus_report", "not_in_log", "fault_report", "read_json"]


def collect(cfg: Config, out: Path, duration: float, procs, tap: Tap, bus_config, choice: str, log_path: Path,
             aborted: str, wall: float, t_launch: float, files: list[Path],
             plant_overlay: dict[str, dict[str, Any]] | None = None) -> tuple[RunResult, dict[str, Any]]:
    """Merge the nodes' results into one RunResult and its report (``t_launch``: wall clock when the launch began);
    figures it draws are added to ``files``."""
    plant, ctl = PlantResults.read(out / "plant.json"), ControllerResults.read(out / "controller.json")
    Ts = cfg.timing.sample_time_s
    # the ticks the plant ran; without its results, what its streamed rows hold
    rows = RunRows([out / "controller.rows", out / "plant.rows"], Ts, plant.ticks if plant.ticks is not None else int(round(duration / Ts)))
    n = rows.n
    status, reason = run_status(plant, ctl, procs, aborted)
    result = RunResult(cfg, rows, status=status, reason=reason, ended_at_s=None if status == RunStatus.COMPLETED else n * Ts, wall_s=wall,
                       plant_overlay=plant_overlay or None)
    result.extra.update(b0=ctl.b0 if ctl.b0 is not None else [math.nan] * 3, max_constraint_drift_m=plant.max_constraint_drift_m,
                        window_s=figures_window(cfg, n * Ts), estimates=ctl.estimates)
    report = summarise(result, mode=plant.mode or "unknown")
    unwritten(report, [d.rows_error for d in (plant, ctl) if d.rows_error])  # a row file hit a full disk
    report["bus"] = bus_report(tap, bus_config, choice, log_path, plant, ctl, read_json(out / "bus_wire.json"))
    report["timing"] = timing_report(rows, plant, Ts, report, t_launch, out, files)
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


def run_status(plant: PlantResults, ctl: ControllerResults, procs: dict[str, subprocess.Popen],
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


def timing_report(rows: RunRows, plant: PlantResults, Ts: float, report: dict[str, Any], t_launch: float, out: Path,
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


def bus_report(tap: Tap, bus_config: dict[str, Any], choice: str, log_path: Path, plant: PlantResults,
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
        "not_in_log": not_in_log(tap.frames, plant, ctl),
        # what each node's interface said: failed sends by kind, error frames by class, its last error state
        "health": {name: {k: side.bus.get(k) for k in ("tx_errors", "tx_retries", "rx_errors", "error_frames", "state",
                                                                     "first_events")}
                   for name, side in (("plant", plant), ("controller", ctl))},
    }
    if wire:  # the emulated wire measured the real load, per-node error counters and states
        bus["load_pct"] = wire.get("load_pct")
        bus["wire"] = wire
    return bus


def not_in_log(recorded: Counter, *nodes: NodeResults) -> dict[str, int]:
    """Frames per message that the nodes put on the bus and the bus log lacks (the recorder fell behind, or the
    bus never carried them: on the emulated wire, frames queued at a node that went bus-off)."""
    sent: Counter = Counter()
    for node in nodes:
        sent.update(node.rx.get("sent", {}))
    return {name: n - recorded.get(name, 0) for name, n in sorted(sent.items()) if n > recorded.get(name, 0)}


def fault_report(specs, out: Path) -> dict[str, Any]:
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


def read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
