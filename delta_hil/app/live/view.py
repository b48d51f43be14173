"""A finished run on the page (``view``: a run folder's telemetry, report, bus log and timing, decimated) and
``monitor``'s loop."""
from __future__ import annotations

import itertools
import json
import math
import socket
from collections import Counter
from pathlib import Path
from typing import Any, cast

import can
import numpy as np

from delta_hil.bus.protocol import Codec, codecs
from delta_hil.errors import UsageError
from delta_hil.runtime.telemetry import RunRows
from delta_hil.runtime.ticks import unwrap_tick

from ..timing import bucket_max
from .feeds import MonitorFeed
from .server import LivePage

#: points per signal the view sends of a finished run (decimated evenly; zooming shows them)
VIEW_POINTS = 6000
#: the view's bus plot: frames of a log read at most (five minutes of this protocol at 1 kHz) and its buckets'
#: least width in ticks
VIEW_BUS_FRAMES = 1_000_000
BUS_BUCKET_TICKS = 100
#: what the view reads of a run folder
VIEW_GROUPS = ("theta_ref", "theta_meas", "p_ref", "p_true", "v_cmd", "v_applied", "psi_now")


def read_run(folder: Path) -> dict[str, Any]:
    """A run folder's report and telemetry as the page's data (decimated to :data:`VIEW_POINTS` a signal);
    UsageError when the folder is not a run."""
    report_path, csv_path = folder / "report.json", folder / "telemetry.csv"
    if not folder.is_dir():
        raise UsageError(f"view: {folder} is not a folder (give a run folder: one with report.json and telemetry.csv)")
    missing = [p.name for p in (report_path, csv_path) if not p.is_file()]
    if missing:
        raise UsageError(f"view: {folder} is not a run folder: it has no {' and no '.join(missing)}")
    try:
        report = json.loads(report_path.read_text())
        with csv_path.open() as fh:  # every step-th row only: a long run's telemetry is never in memory at once
            names = fh.readline().strip().split(",")
            count = sum(1 for _ in fh)
        step = max(1, math.ceil(count / VIEW_POINTS))
        with csv_path.open() as fh:
            next(fh)
            rows = (np.loadtxt(itertools.islice(fh, 0, None, step), delimiter=",", ndmin=2) if count else
                    np.empty((0, len(names))))  # a run stopped before its first tick: the header alone
    except (OSError, ValueError, StopIteration) as exc:
        raise UsageError(f"view: {folder}'s report.json or telemetry.csv cannot be read ({exc})") from None
    if not isinstance(report, dict):
        raise UsageError(f"view: {folder}'s report.json is not a run's report (a JSON object), it holds a "
                         f"{type(report).__name__}")
    if rows.size and rows.shape[1] != len(names):
        raise UsageError(f"view: {folder}'s telemetry.csv has rows of {rows.shape[1]} values under a header of {len(names)}")
    notes = _sanitise(report)
    col = {n: i for i, n in enumerate(names)}

    def group(prefix: str) -> list[list[float]]:
        return [rows[:, i].tolist() for n, i in col.items() if n.startswith(prefix + "_")]

    series: dict[str, Any] = {"t": rows[:, col["t_s"]].tolist()} if "t_s" in col else {}
    for g in VIEW_GROUPS:
        series[g] = group(g)
    if series.get("p_ref") and series.get("p_true"):
        series["err_mm"] = np.linalg.norm(np.array(series["p_true"]) - np.array(series["p_ref"]), axis=0).tolist()
    try:
        timing = _timing_curves(folder, report)
    except Exception as exc:  # damaged row files: the page says so, the rest stands
        timing = None
        notes.append(f"the plant's timing rows cannot be read: {exc}")
    bus, note = _bus_curves(folder, report)
    state = {"word": str(report.get("status", ""))}
    if note:
        notes.append(note)
    if notes:
        state["note"] = "; ".join(notes)
    return {"seq": len(rows), "series": series, "timing": timing, "bus": bus, "report": report, "state": state}


#: the report's sections the view reads, each an object
_SECTIONS = ("config", "bus", "timing", "tracking", "voltage", "watchdog", "memory")


def _sanitise(report: dict[str, Any]) -> list[str]:
    """Make a report the view can read whatever a damaged file holds: a section that is not an object becomes empty,
    ``ticks`` that is not a whole number is dropped; returns what was left out, for the page's note."""
    notes = []
    for key in _SECTIONS:
        if key in report and not isinstance(report[key], dict):
            notes.append(f"report.json's {key} is not an object ({type(report[key]).__name__}): left out")
            report[key] = {}
    ticks = report.get("ticks")
    if ticks is not None and (isinstance(ticks, bool) or not isinstance(ticks, int) or ticks < 0):
        notes.append(f"report.json's ticks is not a number of ticks ({ticks!r}): left out")
        del report["ticks"]
    return notes


def _sample_time(report: dict[str, Any]) -> float:
    """The run's sample time [s] from its configuration; 1 ms (the DBC's cycle) where the report does not say."""
    try:
        Ts = float(report["config"]["timing"]["sample_time_s"])
    except (KeyError, TypeError, ValueError):
        return 1e-3
    return Ts if math.isfinite(Ts) and Ts > 0 else 1e-3


def _bus_curves(folder: Path, report: dict[str, Any]) -> tuple[dict[str, Any] | None, str]:
    """The run's bus log on the page: each message's frames per simulated second, in buckets of at least
    :data:`BUS_BUCKET_TICKS` ticks (a frame counts in the tick of the Feedback1 before it, so a lockstep run reads
    as a real-time one), and when an error frame or a frame not in the DBC came. Reads the first
    :data:`VIEW_BUS_FRAMES` frames at most. (None, why) without a log or when it cannot be read."""
    name = (report.get("bus") or {}).get("log")
    if not name or not (folder / name).is_file():
        return None, ""
    Ts = _sample_time(report)
    bucket = max(BUS_BUCKET_TICKS, math.ceil(int(report.get("ticks") or 0) / VIEW_POINTS))
    db = Codec().db
    ids = {m.frame_id: m.name for m in db.messages}
    fb = db.get_message_by_name("Feedback1")
    fb_codec = codecs(db)["Feedback1"]
    bits = fb.get_signal_by_name("Tick").length
    counts: dict[str, Counter] = {n: Counter() for n in ids.values()}
    errors: list[int] = []
    foreign: list[int] = []
    tick, last, read = 0, None, 0
    try:
        with can.LogReader(folder / name) as reader:
            for msg in reader:
                if read == VIEW_BUS_FRAMES:
                    break
                read += 1
                if msg.is_error_frame:
                    errors.append(tick)
                    continue
                got = None if msg.is_extended_id else ids.get(msg.arbitration_id)
                if got is None:
                    foreign.append(tick)
                    continue
                if got == "Feedback1" and len(msg.data) == fb.length:
                    raw = int(cast(dict[str, Any], fb_codec.decode(bytes(msg.data), decode_choices=True))["Tick"])
                    last = raw if last is None else unwrap_tick(raw, last, bits)
                    tick = last
                counts[got][tick // bucket] += 1
    except Exception as exc:  # a damaged log, or one whose format needs an extra: the page says so, the rest stands
        return None, f"the bus log {name} cannot be read: {exc}"
    n = 1 + max([k for c in counts.values() for k in c] + [0])
    per_s = 1.0 / (bucket * Ts)
    note = f"the bus plot shows the first {read} frames of {name}" if read == VIEW_BUS_FRAMES else ""
    return {"t": (np.arange(n) * bucket * Ts).tolist(), "bucket_ticks": bucket, "frames": read,
            "rates": {m: [c[i] * per_s for i in range(n)] for m, c in counts.items() if c},
            "error_t": [k * Ts for k in errors[:VIEW_POINTS]], "foreign_t": [k * Ts for k in foreign[:VIEW_POINTS]]}, note


def _timing_curves(folder: Path, report: dict[str, Any]) -> dict[str, Any] | None:
    """timing.png's content for the page: the plant's wake-up lateness and feedback to command over the run (the
    largest of each bucket of ticks) and the ticks whose command was missed; None without the plant's rows or for a
    run that was not in real time (lockstep's plant waits for each command: its wall-clock lateness means nothing)."""
    if report.get("mode") != "realtime":
        return None
    Ts = _sample_time(report)
    rows = RunRows([folder / "plant.rows"], Ts, int(report.get("ticks") or 0))
    if "lateness_s" not in rows.groups or not rows.n:
        return None
    bucket = max(1, math.ceil(rows.n / VIEW_POINTS))
    late, lat, missed = [], [], []
    for part in rows.chunks(bucket * 1000):  # whole buckets in each chunk
        late.append(bucket_max(part["lateness_s"][:, 0], bucket))
        lat.append(bucket_max(part["latency_s"][:, 0], bucket))
        missed.append(part.k0 + np.flatnonzero(part["missed"][:, 0] > 0))
    ticks_missed = np.concatenate(missed)[:VIEW_POINTS]
    return {"t": (np.arange(sum(len(x) for x in late)) * bucket * Ts).tolist(),
            "lateness_us": (np.concatenate(late) * 1e6).tolist(), "latency_us": (np.concatenate(lat) * 1e6).tolist(),
            "missed_t": (ticks_missed * Ts).tolist(), "bucket_ticks": bucket}


def run_view(folder: Path, sock: socket.socket, data: dict[str, Any]) -> None:
    """``delta-hil view RUN_DIR``: serve the page on a finished run's data (:func:`read_run`) until Ctrl-C."""
    page = LivePage(sock, f"delta-hil view {folder}", lambda since, _rows: data if since == 0 else
                    {"seq": data["seq"], "series": {}, "state": data["state"]},
                    {"mode": "view", "rails": _rails(data["report"]), "timing": data["timing"] is not None,
                     "bus": sorted(data["bus"]["rates"]) if data["bus"] else None})
    print(f"view of {folder}: {page.url}  (Ctrl-C to stop)", flush=True)
    page.serve_until_interrupted()


def run_monitor(bus: can.BusABC, sock: socket.socket, feed: MonitorFeed, what: str) -> None:
    """``delta-hil monitor``: the page on a live bus until Ctrl-C (read-only: it sends nothing)."""
    cfg = feed.cfg
    page = LivePage(sock, f"delta-hil monitor {what}", feed.snapshot,
                    {"mode": "monitor", "rails": cfg.amplifier.rail_v / cfg.amplifier.gain})
    notifier = can.Notifier(bus, [feed], timeout=0.2)
    print(f"monitor of {what}: {page.url}  (Ctrl-C to stop)", flush=True)
    try:
        page.serve_until_interrupted()
    finally:
        notifier.stop()


def _rails(report: dict[str, Any]) -> float | None:
    """The amplifier rails a run's configuration names, in volts of DAC command (the volts plot's limits)."""
    amp = report["config"].get("amplifier") if isinstance(report.get("config"), dict) else None
    rail, gain = (amp.get("rail_v"), amp.get("gain")) if isinstance(amp, dict) else (None, None)
    if isinstance(rail, (int, float)) and isinstance(gain, (int, float)) and rail > 0 and gain > 0 and math.isfinite(rail / gain):
        return rail / gain
    return None
