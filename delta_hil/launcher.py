"""``delta-hil run``: the plant emulator and the controller as two OS processes on one bus.

The launcher writes the effective configuration to ``RUN/config.toml`` (both
nodes load it), records the whole bus with python-can's logger (BLF by
default; ASC, candump ``.log`` or CSV by the file extension of ``--log``),
shows progress from the plant's status frames, stops both nodes cleanly on
completion, error or Ctrl-C (SIGINT, then SIGTERM, then SIGKILL after grace
periods) and merges their results into the same report, telemetry and figures
as ``delta-hil sim``, plus the bus and timing figures.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import can
import numpy as np

from .buses import bus_argv, open_bus, resolve_bus
from .experiment import RunResult, Telemetry, summarise, write_run
from .params import Config, dump_config
from .protocol import Codec, frame_bits_worst_case, load_database

__all__ = ["launch"]


class _Tap(can.Listener):
    """Counts frames per message and follows the plant's simulated time (runs in the recorder thread)."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self.ids = {m.frame_id: m.name for m in codec.db.messages}
        self.status_id = codec.db.get_message_by_name("PlantStatus").frame_id
        self.frames: Counter = Counter()
        self.bits = 0
        self.sim_time = 0.0
        self.first = self.last = None

    def on_message_received(self, msg: can.Message) -> None:
        now = time.perf_counter()
        self.first = self.first or now
        self.last = now
        name = self.ids.get(msg.arbitration_id, "unknown") if not msg.is_error_frame else "error_frame"
        self.frames[name] += 1
        self.bits += frame_bits_worst_case(len(msg.data), msg.is_extended_id)
        if msg.arbitration_id == self.status_id and len(msg.data) == 8:
            try:
                self.sim_time = float(self.codec.db.decode_message(msg.arbitration_id, bytes(msg.data))["SimTime"])
            except Exception:
                pass


class _Recorder(threading.Thread):
    """Drains the bus every few milliseconds into the listeners.

    Waking once per frame (as can.Notifier does) makes the launcher compete with
    both nodes for the two cores three times per tick; draining in batches keeps
    it out of their way. Kernel receive timestamps keep the log's times exact.
    """

    def __init__(self, bus: can.BusABC, listeners: list[can.Listener], period_s: float = 0.005) -> None:
        super().__init__(name="bus-recorder", daemon=True)
        self.bus, self.listeners, self.period = bus, listeners, period_s
        self._stop_event = threading.Event()
        self.error: str = ""

    def run(self) -> None:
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
        self._stop_event.set()
        self.join(timeout=5.0)
        for listener in self.listeners:
            listener.stop()


def _percentiles_us(x: np.ndarray) -> dict[str, float] | None:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return None
    return {"p50": round(float(np.percentile(x, 50)) * 1e6, 1), "p99": round(float(np.percentile(x, 99)) * 1e6, 1),
            "max": round(float(np.max(x)) * 1e6, 1)}


def launch(cfg: Config, args, out: Path, plots: bool = True) -> tuple[dict[str, Any], list[Path]]:
    """Run one HIL experiment; returns the report and the files written."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(dump_config(cfg))
    codec = Codec(load_database(args.dbc))
    bus_config, choice = resolve_bus(args, fresh_loopback_port=True)
    print(f"bus: {bus_config.get('interface')} {bus_config.get('channel')} ({choice})", flush=True)
    duration = args.duration if args.duration is not None else cfg.trajectory.default_duration_s
    log_path = out / (args.log or "bus.blf")
    rt = args.rt_priority if args.mode == "realtime" else 0  # lockstep polls: under SCHED_FIFO it starves the recorder
    common = ["--config", str(out / "config.toml"), "--out", str(out), "--duration", repr(duration),
              "--start-timeout", repr(args.start_timeout), "--rt-priority", str(rt), *bus_argv(bus_config)]
    if args.dbc:
        common += ["--dbc", args.dbc]
    tap_bus = open_bus({**bus_config, **({"receive_buffer_bytes": 8 << 20} if bus_config.get("interface") == "udp_loopback" else {})})
    tap = _Tap(codec)
    recorder = _Recorder(tap_bus, [can.Logger(str(log_path)), tap])
    recorder.start()
    procs: dict[str, subprocess.Popen] = {}
    aborted = ""
    t_start = time.perf_counter()
    try:
        for name, module, extra in (
            ("controller", "controller", []),
            ("plant", "plant_emulator", ["--mode", args.mode, "--command-deadline-ms", repr(args.command_deadline_ms)]),
        ):
            log = open(out / f"{name}.log", "w")
            procs[name] = subprocess.Popen([sys.executable, "-m", module, *common, *extra], stdout=log, stderr=subprocess.STDOUT,
                                           stdin=subprocess.DEVNULL)
        aborted = _supervise(procs, tap, duration)
    except KeyboardInterrupt:
        aborted = "interrupted (Ctrl-C)"
    finally:
        _stop_all(procs)
        time.sleep(0.05)
        recorder.stop()  # drains, then flushes and closes the log
        tap_bus.shutdown()
    wall = time.perf_counter() - t_start
    result, report = _collect(cfg, out, duration, procs, tap, bus_config, choice, log_path, aborted, wall)
    return report, write_run(out, result, report, plots=plots) + [log_path]


def _supervise(procs: dict[str, subprocess.Popen], tap: _Tap, duration: float) -> str:
    """Wait for both nodes, printing progress; returns why the run was cut short ('' if it was not)."""
    last_print = 0.0
    while True:
        codes = {n: p.poll() for n, p in procs.items()}
        if all(c is not None for c in codes.values()):
            return ""
        for name, code in codes.items():
            if code not in (None, 0):
                other = "plant" if name == "controller" else "controller"
                if codes[other] is None:  # give the other node a moment to notice by itself
                    try:
                        procs[other].wait(timeout=3.0)
                    except subprocess.TimeoutExpired:
                        return f"{name} exited with status {code}"
        now = time.perf_counter()
        if now - last_print > 1.0 and sys.stdout.isatty() or now - last_print > 5.0:
            print(f"  t = {tap.sim_time:6.2f} s / {duration:g} s", flush=True)
            last_print = now
        time.sleep(0.05)


def _stop_all(procs: dict[str, subprocess.Popen]) -> None:
    """SIGINT, then SIGTERM, then SIGKILL, each after a grace period."""
    for sig_method, grace in (("send_signal", 3.0), ("terminate", 2.0), ("kill", 2.0)):
        alive = [p for p in procs.values() if p.poll() is None]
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


def _collect(cfg: Config, out: Path, duration: float, procs, tap: _Tap, bus_config, choice, log_path: Path,
             aborted: str, wall: float) -> tuple[RunResult, dict[str, Any]]:
    """Merge the nodes' results into one RunResult and its report."""
    plant, ctl = _read_json(out / "plant.json"), _read_json(out / "controller.json")
    Ts = cfg.timing.sample_time_s
    tel = Telemetry(int(round(duration / Ts)), Ts)
    for part in ("controller.npz", "plant.npz"):
        if (out / part).exists():
            tel.merge(out / part)
    n = min(plant.get("ticks", 0), tel.ticks)
    tel.n = n
    status = plant.get("status", "fault")
    reason = plant.get("reason", "")
    if ctl.get("status") not in (None, "completed") and status == "completed":
        status, reason = ctl["status"], f"controller: {ctl.get('reason')}"
    if aborted:
        status, reason = "aborted", aborted
    if not plant:
        status, reason = "fault", f"the plant wrote no results (status {procs.get('plant') and procs['plant'].returncode}); see plant.log"
    window_lo = cfg.trajectory.constant_speed_s if cfg.trajectory.kind == "paper" and n * Ts > cfg.trajectory.constant_speed_s else 0.0
    result = RunResult(cfg, tel, status=status, reason=reason, ended_at_s=None if status == "completed" else n * Ts, wall_s=wall)
    result.extra.update(b0=ctl.get("b0", [math.nan] * 3), max_constraint_drift_m=plant.get("max_constraint_drift_m"),
                        window_s=[window_lo, n * Ts])
    report = summarise(result, mode=plant.get("mode", "unknown"))
    timing_file = out / "plant_timing.npz"
    timing: dict[str, Any] = {"ticks": n, "missed_commands": plant.get("missed_commands"),
                              "late_commands": plant.get("late_commands"),
                              "realtime_factor": round(n * Ts / plant["wall_s"], 3) if plant.get("wall_s") else None}
    if timing_file.exists():
        with np.load(timing_file) as f:
            if report["mode"] == "realtime":
                timing["tick_lateness_us"] = _percentiles_us(f["lateness_s"])
            else:
                timing["tick_lateness_us"] = None
            timing["feedback_to_command_us"] = _percentiles_us(f["latency_s"])
    seconds = (tap.last - tap.first) if tap.first and tap.last else 0.0
    report["bus"] = {
        "interface": bus_config.get("interface"), "channel": str(bus_config.get("channel")), "choice": choice,
        "frames": dict(tap.frames), "log": log_path.name,
        "e2e_errors": sum(int(side.get("rx", {}).get("rejected", {}).get(r, 0)) for side in (plant, ctl) for r in ("crc", "counter")),
        "rejected": {"plant": plant.get("rx", {}).get("rejected", {}), "controller": ctl.get("rx", {}).get("rejected", {})},
        "load_pct": round(100.0 * tap.bits / (seconds * 1_000_000), 2) if seconds > 0 else None,
    }
    report["timing"] = timing
    return result, report
