"""The virtual rig as a CAN node (``python -m plant_emulator``). It owns simulated time.

Tick k: publish Feedback1/Feedback2 (the counters after k samples), wait for
Command k, apply it to the delay FIFO at the sample boundary and advance one
sample, as the Sensoray loop read, computed and wrote within one 1 ms sample.

- ``--mode lockstep``: wait for Command k up to ``--command-timeout`` of wall
  time (then the tick counts as missed, as in real time). Deterministic and as
  fast as the processes go.
- ``--mode realtime``: tick k starts at t0 + k Ts (absolute deadlines, sleep then
  spin); Command k is accepted until ``--command-deadline-ms`` after the start of
  the tick (after the feedback was sent, if the plant itself ran late and is
  catching up); past it the previous command is held and the miss is counted.

Safety: the amplifiers start disabled and are enabled by the controller's
PlantControl "enable". When no valid command has arrived for
``safety.watchdog_s`` of simulated time (20 ms), the watchdog trips: 0 V at
once (the FIFO is flushed), Watchdog "tripped" in PlantStatus, and the rig does
not move again until an explicit PlantControl "enable"; a fresh command stream
is not enough. Once tripped in lockstep the plant stops waiting for commands.
SIGINT/SIGTERM: 0 V, status "aborted", results written.

Results in ``--out``: ``plant.rows`` (true joint angles and platform position per
tick, streamed; see :class:`delta_hil.experiment.RowStream`), ``plant_timing.npz`` (per-tick lateness, feedback-to-command latency,
misses) and ``plant.json`` (status, counts, figures).
"""
from __future__ import annotations

import time
from typing import Sequence

import numpy as np

from delta_hil.clock import TickClock
from delta_hil.experiment import Telemetry
from delta_hil.node import NodeContext, NodeError, StopFlag, node_parser, run_node, set_realtime_priority

from .plant import Plant, PlantDiverged

__all__ = ["PlantNode", "main"]

MODES = {"waiting": 0, "running": 1, "finished": 2, "fault": 3, "aborted": 4}
FAULT_COMMAND_MISSED, FAULT_DIVERGED, FAULT_REJECTED, FAULT_WATCHDOG = 1, 2, 4, 8
WATCHDOG = {"armed": 0, "tripped": 1, "disabled": 2}
SPIN_S = 0.5e-3  # lockstep: poll this long before blocking (a blocking wake-up costs ~60 us per round trip)


class PlantNode:
    """Serves a :class:`Plant` over a bus, tick by tick."""

    def __init__(self, ctx: NodeContext, mode: str, duration_s: float | None, command_deadline_s: float,
                 command_timeout_s: float, stop: StopFlag) -> None:
        self.ctx, self.mode, self.stop = ctx, mode, stop
        cfg = ctx.config
        self.plant = Plant(cfg)
        self.Ts = cfg.timing.sample_time_s
        if duration_s is None:
            duration_s = cfg.trajectory.default_duration_s
        self.ticks = int(round(duration_s / self.Ts))
        self.clock = TickClock(self.Ts, realtime=(mode == "realtime"))
        self.command_deadline = command_deadline_s
        self.command_timeout = command_timeout_s
        self.lsb = cfg.daq.dac_lsb_v
        self.telemetry = Telemetry(self.ticks, self.Ts)
        self.rows = self.telemetry.stream(ctx.out / "plant.rows", Telemetry.PLANT_GROUPS)
        self.lateness = np.full(self.ticks, np.nan)
        self.latency = np.full(self.ticks, np.nan)
        self.missed = np.zeros(self.ticks, dtype=bool)
        self.status, self.reason = "completed", ""
        self.faults = 0
        self.last_codes = (0, 0, 0)
        self.late_commands = 0
        self.controller_mode = None
        self.watchdog_ticks = int(round(cfg.safety.watchdog_s / self.Ts))
        self.watchdog = "armed" if self.watchdog_ticks else "disabled"
        self.last_valid = 0  # tick of the last valid command (or of the last enable)
        self.trips: list[dict] = []
        self.enable_requests = 0
        self.plant.disable()
        # lockstep polls for the command; in real time polling starves the controller of a core (measured:
        # misses rose from ~0.5 % to 4-7 %), so the plant blocks
        self.spin = 0.0 if mode == "realtime" else SPIN_S

    # -- frames ------------------------------------------------------------
    def _send_feedback(self, k: int) -> None:
        c, t = self.plant.counts, k * self.Ts
        self.ctx.send("Feedback1", {"Tick": k % 65536, "Count1": c[0]}, t, strict=False)
        self.ctx.send("Feedback2", {"Count2": c[1], "Count3": c[2]}, t, strict=False)

    def _send_status(self, mode: str, k: int) -> None:
        self.ctx.send("PlantStatus", {
            "Mode": MODES[mode], "TimingMode": int(self.mode == "realtime"), "Watchdog": WATCHDOG[self.watchdog],
            "Faults": self.faults | (FAULT_REJECTED if sum(self.ctx.codec.stats.rejected.values()) else 0),
            "SimTime": round(k * self.Ts, 3) % 16777.216, "MissedCommands": min(16383, int(self.missed.sum())),
        }, k * self.Ts)

    def _receive(self, timeout: float):
        """One decoded frame (name, values) or None on timeout; tracks the controller's status."""
        frame = self.ctx.recv(max(0.0, timeout), self.spin)
        if frame is None:
            return None
        got = self.ctx.codec.decode(frame)
        if got and got[0] == "ControllerStatus":
            self.controller_mode = int(got[1]["Mode"])
        elif got and got[0] == "PlantControl":
            self._control(int(got[1]["Request"]))
        return got or ("rejected", {})

    def _control(self, request: int) -> None:
        """PlantControl: 1 enables the amplifiers (and re-arms a tripped watchdog), 2 disables them."""
        if request == 1:
            self.enable_requests += 1
            if not self.plant.enabled:
                self.plant.enable()
                self.last_valid = self.plant.tick
                if self.watchdog == "tripped":
                    self.watchdog = "armed"
                    self.trips[-1]["reenabled_at_s"] = self.plant.tick * self.Ts
        elif request == 2:
            self.plant.disable()

    def _wait_for_command(self, k: int, until: float) -> tuple[int, int, int] | None:
        """Codes of Command k if it arrives before perf_counter() reaches ``until``."""
        while not self.stop:
            remaining = until - time.perf_counter()
            if remaining <= 0:
                return None
            got = self._receive(min(remaining, 0.1))
            if got is None or got[0] != "Command":
                continue
            v = got[1]
            if int(v["Tick"]) != k % 1024:
                self.late_commands += 1  # an answer to an earlier tick, arriving after its deadline
                continue
            return (round(v["V1"] / self.lsb), round(v["V2"] / self.lsb), round(v["V3"] / self.lsb))
        return None

    def _wait_for_controller(self, timeout: float) -> bool:
        """Until the controller is ready and has enabled the amplifiers."""
        self.ctx.drain()
        until = next_status = time.perf_counter()
        until += timeout
        while not self.stop and time.perf_counter() < until:
            if time.perf_counter() >= next_status:
                self._send_status("waiting", 0)
                next_status += 0.01  # PlantStatus keeps its 10 ms cycle while waiting
            self._receive(next_status - time.perf_counter())
            if self.controller_mode in (1, 2) and self.plant.enabled:
                return True
        return False

    def _check_watchdog(self, k: int) -> None:
        """Trip when no valid command has arrived for safety.watchdog_s of simulated time."""
        if self.watchdog == "armed" and self.plant.enabled and k - self.last_valid >= self.watchdog_ticks:
            self.plant.disable()
            self.watchdog = "tripped"
            self.faults |= FAULT_WATCHDOG
            self.trips.append({"tripped_at_s": k * self.Ts, "last_valid_command_s": self.last_valid * self.Ts,
                               "reaction_s": (k - self.last_valid) * self.Ts})
            self._send_status("running", k)

    # -- the loop ------------------------------------------------------------
    def run(self, start_timeout: float) -> None:
        if not self._wait_for_controller(start_timeout):
            self.status = "aborted" if self.stop else "fault"
            self.reason = self.stop.reason or f"no controller answered within {start_timeout:g} s"
            self._finish(0)
            return
        realtime = self.clock.realtime
        self.clock.start()
        k = 0
        for k in range(self.ticks):
            if self.stop:
                self.status, self.reason = "aborted", self.stop.reason
                break
            deadline = self.clock.deadline(k)
            self.lateness[k] = self.clock.wait_until(deadline)
            self.ctx.node_fault(k * self.Ts)
            self._send_feedback(k)
            t_fb = time.perf_counter()
            self.telemetry.record_plant(k, self.plant.theta, self.plant.p)
            self.rows.write(k)
            if self.watchdog == "tripped" and not realtime:
                until = t_fb  # safe state in lockstep: nobody to wait for; still serve PlantControl
            elif realtime:  # measured from the feedback actually sent: a late plant must not blame the controller
                until = max(deadline, t_fb) + self.command_deadline
            else:
                until = t_fb + self.command_timeout
            codes = self._wait_for_command(k, until)
            if codes is None:
                if self.stop:
                    self.status, self.reason = "aborted", self.stop.reason
                    break
                self.missed[k] = True
                self.faults |= FAULT_COMMAND_MISSED
                codes = self.last_codes
            else:
                self.latency[k] = time.perf_counter() - t_fb
                self.last_valid = k
            self._check_watchdog(k)
            try:
                self.plant.step_codes(codes)
            except PlantDiverged as exc:
                self.faults |= FAULT_DIVERGED
                self.status, self.reason = "diverged", str(exc)
                break
            if self.plant.stop_hit and self.plant.enabled and any(codes):
                self.faults |= FAULT_DIVERGED  # driven into a stop: the real arm would be damaged or the run unsafe
                self.status, self.reason = "limit", f"driven into a mechanical stop at t = {self.plant.t:.3f} s: {self.plant.stop_hit}"
                break
            self.last_codes = codes
            if k % 10 == 9:
                self._send_status("running", k)
        else:
            k = self.ticks
        if self.status == "completed" and self.watchdog == "tripped":
            trip = self.trips[-1]
            self.status = "safe_state"
            self.reason = (f"watchdog tripped at t = {trip['tripped_at_s']:.3f} s: no valid command since "
                           f"t = {trip['last_valid_command_s']:.3f} s; not re-enabled")
        self._finish(k)

    def _finish(self, k: int) -> None:
        """Final status (three times, 10 ms apart: it may be the last frame anyone sees) and the result files."""
        self.plant.disable()  # the run is over: amplifiers off
        final = {"completed": "finished", "aborted": "aborted"}.get(self.status, "fault")
        for _ in range(3):  # on its 10 ms cycle
            self._send_status(final, k)
            time.sleep(0.01)
        wall = self.clock.elapsed()
        out = self.ctx.out
        self.rows.close()
        np.savez(out / "plant_timing.npz", lateness_s=self.lateness[:k], latency_s=self.latency[:k], missed=self.missed[:k])
        self.ctx.write_json("plant.json", {
            "status": self.status, "reason": self.reason, "mode": self.mode, "ticks": int(k),
            "ticks_planned": self.ticks, "wall_s": wall, "missed_commands": int(self.missed[:k].sum()),
            "late_commands": self.late_commands, "max_constraint_drift_m": self.plant.max_drift_m,
            "watchdog": {"state": self.watchdog, "timeout_s": self.watchdog_ticks * self.Ts, "trips": self.trips,
                         "enable_requests": self.enable_requests},
            "faults_injected": self.ctx.faults.events,
        })


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m plant_emulator``: exit 0 completed, 1 fault/diverged/aborted, 2 bad usage."""
    return run_node(_main, argv)


def _main(argv: Sequence[str] | None) -> int:
    ap = node_parser("plant_emulator", "The virtual Delta rig as a CAN node.")
    ap.add_argument("--mode", choices=["lockstep", "realtime"], default="realtime")
    ap.add_argument("--command-deadline-ms", type=float, default=0.8,
                    help="real time: accept Command k until this long after the start of tick k (default 0.8)")
    ap.add_argument("--command-timeout", type=float, default=0.25,
                    help="lockstep: wall seconds to wait for a command before the tick counts as missed (default 0.25)")
    args = ap.parse_args(argv)
    stop = StopFlag()
    ctx = NodeContext(args, receiver="Plant")
    if not 0 < args.command_deadline_ms * 1e-3 < ctx.config.timing.sample_time_s:
        raise NodeError(f"--command-deadline-ms must be > 0 and shorter than the sample time "
                        f"({ctx.config.timing.sample_time_s * 1e3:g} ms), got {args.command_deadline_ms:g}")
    try:
        if not 0 < args.command_timeout < 1e3:
            raise NodeError(f"--command-timeout must be > 0 s, got {args.command_timeout:g}")
        node = PlantNode(ctx, args.mode, args.duration, args.command_deadline_ms * 1e-3, args.command_timeout, stop)
        sched = set_realtime_priority(args.rt_priority)
        print(f"plant_emulator: bus {ctx.bus_config.get('interface')} {ctx.bus_config.get('channel')} ({ctx.bus_choice}), "
              f"mode {args.mode}, {sched}", flush=True)
        node.run(args.start_timeout)
    finally:
        ctx.close()
    print(f"plant_emulator: {node.status}{': ' + node.reason if node.reason else ''}", flush=True)
    return 0 if node.status == "completed" else 1
