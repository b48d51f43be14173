"""The controller as a CAN node (``python -m controller``).

It knows nothing of the plant beyond the frames of the DBC, so the same node
drives the virtual rig over ``udp_loopback`` or ``vcan0`` and a real robot over
``can0``. Per feedback tick k (Feedback1 and the Feedback2 with the same E2E
counter) it runs one controller tick and answers with Command k. Before the
first feedback it announces itself (ControllerStatus "ready" on its DBC cycle, 10 ms, and PlantControl
"enable" with every tenth: the plant drops what queued before it was up).

A skipped feedback tick is a missing measurement: the controller latches its
0 V fault, as the controller does in process. It also faults (and keeps
answering with 0 V) when ``safety.e2e_fault_after`` feedback frames in a row fail
their E2E check, on an implausible encoder step or a joint past its limits, and
when the plant reports its watchdog tripped; it stops when feedback stops for
``safety.feedback_timeout_s``. It enables the plant's amplifiers (PlantControl)
when it is ready, and never re-enables them by itself after a trip. Results in ``--out``:
``controller.rows`` (its telemetry and timing per tick, streamed through a ring
buffer: a SIGKILL loses at most the last 0.15 s) and ``controller.json``.
"""
from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from typing import Any

from delta_hil.bus.protocol import alive_counter, signal_wrap
from delta_hil.runtime.node import Node, NodeContext, StopFlag, arrival
from delta_hil.runtime.results import ControllerResults
from delta_hil.runtime.spec import RunStatus
from delta_hil.runtime.telemetry import CONTROLLER_TIMING, GROUPS, PLANT_GROUPS, RowStream
from delta_hil.runtime.ticks import FeedbackAssembler

from .loop import Controller
from .registry import check_settings, law_names, resolve_law, with_law

__all__ = ["ControllerNode", "main"]

#: PlantStatus modes that end the run, and what the controller calls them
PLANT_DONE = ("finished", "fault", "aborted")
#: ControllerStatus Mode at the end of a run, by how it ended (a fault: "fault", with its FaultCode)
FINAL_MODE = {RunStatus.COMPLETED: "finished", RunStatus.ABORTED: "aborted"}
MAX_TICK_GAP = 50  # feedback ticks that may be missing at once before the tick number itself is suspect


class ControllerNode(Node):
    """Runs a :class:`Controller` on the feedback frames of a bus."""

    receiver, prog, status_message = "Controller", "controller", "ControllerStatus"
    description = "The Delta controller as a CAN node."

    @classmethod
    def add_options(cls, ap: argparse.ArgumentParser) -> None:
        ap.add_argument("--controller", metavar="LAW", help=f"control law: {', '.join(law_names())} or "
                        "package.module:Class (default: the configuration's controller.law)")

    def __init__(self, ctx: NodeContext, stop: StopFlag) -> None:
        if ctx.args.controller is not None:  # as delta-hil sim and run take it
            ctx.config = with_law(ctx.config, ctx.args.controller)
            check_settings(resolve_law(ctx.config.controller.law), ctx.config)
        super().__init__(ctx, stop)
        self.ctl = Controller(ctx.config, ctx.spec.duration_s)
        self.ticks = int(round(self.ctl.duration_s / self.ctl.Ts))
        self.lsb = ctx.config.daq.dac_lsb_v
        self.feedback_timeout = ctx.config.safety.feedback_timeout_s
        # per tick: its telemetry groups, and for the attribution of misses (wall clock, time.time(), shared with the
        # plant's records): the feedback pair complete at the socket (receive timestamp), read by the controller,
        # Command k computed and about to be encoded and handed to the bus
        groups = tuple(g for g, *_ in GROUPS if g not in PLANT_GROUPS) + CONTROLLER_TIMING
        self.rows = RowStream(ctx.out / "controller.rows", groups, self.Ts)
        self.assembler = FeedbackAssembler()
        self.stale = 0
        self.plant_status: str | None = None
        self.realtime = False
        self.feedback_ids = {ctx.codec.db.get_message_by_name(n).frame_id for n in ("Feedback1", "Feedback2")}
        self.e2e_in_row: dict[int, int] = {}  # per feedback ID: rejected frames in a row
        self.e2e_limit = ctx.config.safety.e2e_fault_after
        self.law_dbc_name = self.ctl.law.dbc_name
        self.tick_wrap = signal_wrap(ctx.codec.db, "Command", "Tick")
        # a pair older than this when read is a backlog (the controller itself was stopped): the plant's watchdog has
        # tripped by then, so the controller skips to the newest feedback and faults with the reason
        self.backlog_s = max(ctx.config.safety.watchdog_s, 10 * self.Ts)
        self.skipped_backlog = 0
        self.stalled = False  # this process was stopped long enough for its feedback to go stale
        self.conflict: dict[str, Any] | None = None  # an ID conflict seen: when (simulated) and what
        self.bus_fault = False  # the bus_error fault taken (bus-off, or error-passive too long)
        self.error_passive_limit = ctx.config.safety.error_passive_fault_s
        self._rx_time = 0.0
        self._status_cycle = 0  # status cycles begun (ticks + 1 over the cycle) when ControllerStatus was last sent
        self._status_wall = time.perf_counter()  # when it was last sent [wall s]
        self._feedback_wall = self._status_wall  # when the last complete feedback was read [wall s]

    def _status_now(self) -> None:
        """ControllerStatus "fault" or "running", and when it went (both clocks)."""
        self._send_status("fault" if self.ctl.fault else "running")
        self._status_wall = time.perf_counter()

    def _send_status(self, mode: str) -> None:
        self.ctx.send("ControllerStatus", {
            "Mode": mode, "Law": self.law_dbc_name, "FaultCode": self.ctl.fault_code,
            "RxErrors": min(65535, sum(self.ctx.codec.stats.rejected.values())),
            "LastTick": max(0, self.ctl.tick - 1) % 65536,
        }, self.ctl.tick * self.ctl.Ts)

    def _feedback(self, timeout: float) -> tuple[int, tuple[int, int, int]] | None:
        """The next complete feedback (full tick number, raw counters), or None on timeout.

        In real time a pair that waited at the socket longer than ``backlog_s`` is skipped while newer frames are
        queued behind it (after a stop of this process): the controller answers the current tick, not the past."""
        until = time.perf_counter() + timeout
        stale: tuple[int, tuple[int, int, int]] | None = None
        period = self.status_every * self.Ts
        while not self.stop:
            self._check_bus()
            now = time.perf_counter()
            remaining = 0.0 if stale else until - now
            if remaining < 0:
                return None
            if self.realtime and self.ctl.tick:  # no feedback for a status cycle: the status goes on at its cycle
                due = max(self._status_wall, self._feedback_wall) + period
                if now >= due:
                    self._status_now()
                    due = self._status_wall + period
                remaining = min(remaining, max(0.0, due - now))
            frame = self.ctx.recv(remaining)
            if frame is None:
                if stale:
                    return stale  # the newest there is
                continue  # a timeout, or a wake-up to send a delayed frame (fault injection)
            rx = arrival(frame)
            age = time.time() - rx
            old = self.realtime and age > self.backlog_s  # it waited at the socket: this process was stopped
            if old and self.ctl.tick:
                self.stalled = True
                self.ctl.trip("feedback_missing", f"the controller itself stalled: frames waited {age * 1e3:.0f} ms at its "
                                                  f"socket (more than {self.backlog_s * 1e3:g} ms) at tick {self.ctl.tick}; "
                                                  "resynchronised to the newest feedback")
            e2e_before = self.ctx.codec.stats.e2e_errors
            got = self.ctx.codec.decode(frame)
            if got is None:
                fid = frame.arbitration_id
                if fid in self.feedback_ids and self.ctx.codec.stats.e2e_errors > e2e_before:  # a CRC or counter failure
                    self.e2e_in_row[fid] = n = self.e2e_in_row.get(fid, 0) + 1
                    if n >= self.e2e_limit:
                        self.ctl.trip("e2e", f"E2E: {n} frames of ID 0x{fid:03X} in a row rejected at tick {self.ctl.tick}")
                continue
            name, v = got
            if name == "PlantStatus":
                if v["Watchdog"] == "tripped" and self.ctl.tick:
                    self.ctl.trip("plant_lost", f"plant watchdog tripped (reported at tick {self.ctl.tick})")
                self.realtime = v["TimingMode"] == "realtime"
                if v["Mode"] in PLANT_DONE:
                    self.plant_status = str(v["Mode"])
                    return None
                continue
            self.e2e_in_row[frame.arbitration_id] = 0
            done = self.assembler.feed(name, v, alive_counter(frame.data), self.ctl.tick)
            if done is not None:
                self._rx_time, self._feedback_wall = rx, time.perf_counter()
                if old:
                    if stale:
                        self.skipped_backlog += 1
                    stale = done
                    continue
                return done
        return None

    def _check_bus(self) -> None:
        """The 0 V fault (``bus_error``) with the reason when its CAN interface went bus-off (it sent frames the bus
        did not accept, 32 errors or more: frames it sends may not arrive, whatever it answers after the recovery),
        or stayed error-passive (128 or more) for ``safety.error_passive_fault_s`` of its ticks."""
        health, now = self.ctx.health, self.ctl.tick * self.Ts
        if self.bus_fault:
            return
        if health.errors["bus_off"]:
            first = next((e["t_s"] for e in health.events if e["error"] == "bus_off"), now)
            self.bus_fault = True
            self.ctl.trip("bus_error", f"the controller's CAN interface went bus-off at t = {first:.3f} s")
        elif (health.passive_since is not None and self.error_passive_limit
              and now - health.passive_since >= self.error_passive_limit - 1e-9):
            self.bus_fault = True
            self.ctl.trip("bus_error", f"the controller's CAN interface error-passive since t = "
                                       f"{health.passive_since:.3f} s (safety.error_passive_fault_s = "
                                       f"{self.error_passive_limit:g} s)")

    def _conflict(self, k: int) -> None:
        """A second sender on the bus: the 0 V fault (the first fault's text stays), and PlantControl "disable" so
        the amplifiers go off even while forged commands keep arriving at the plant."""
        self.conflict = {"at_s": k * self.Ts, "reason": self.ctx.conflict}
        self.ctl.trip("id_conflict", f"ID conflict at t = {k * self.Ts:.3f} s: {self.ctx.conflict}")
        self.ctx.send("PlantControl", {"Request": "disable"})

    def _announce(self, n: int) -> None:
        self._send_status("ready")  # on its DBC cycle
        if n % 10 == 0:
            self.ctx.send("PlantControl", {"Request": "enable"})  # enable the amplifiers: we are ready (every 10 cycles)

    def run(self) -> None:
        got = self.handshake(self._announce, self._feedback, waiting=lambda: self.plant_status is None)
        if got is None:
            if self.stop:
                self.end(RunStatus.ABORTED, self.stop.reason)
            elif self.plant_status:
                self._fault("plant_lost", f"plant {self.plant_status} before the first tick")
            else:
                self._fault("feedback_missing", f"no feedback within {self.spec.start_timeout_s:g} s")
            self._finish()
            return
        ctl = self.ctl
        while got is not None:
            k, counts = got
            if k < ctl.tick:
                self.stale += 1  # a repeated or late feedback
            elif k - ctl.tick > MAX_TICK_GAP and not self.stalled:  # neither frame loss nor our own stall explains it
                self.stale += 1
                ctl.trip("measurement_invalid", f"implausible feedback tick {k} while expecting {ctl.tick}")
            else:
                while ctl.tick < k:  # feedback ticks skipped (frames lost): missing measurements
                    j = ctl.tick
                    held = ctl.step_counts(None)
                    if not self.realtime:  # a lockstep plant waits for every tick's command, in order
                        self._command(j, held)
                self.ctx.node_fault(k * ctl.Ts)
                self.ctx.sim_time = k * ctl.Ts
                if self.ctx.conflict and not self.conflict:
                    self._conflict(k)
                t_wake = time.time()
                codes = ctl.step_counts(counts)
                t_sent = time.time()  # the law is done; encoding and sending count as transport
                self._command(k, codes)
                if k < self.ticks:
                    self.rows.record(k, ctl.signals(k))
                    self.rows.record(k, {"t_feedback_rx": self._rx_time, "t_wake": t_wake, "t_sent": t_sent})
                if (k + 1) // self.status_every > self._status_cycle:  # on the last tick of a cycle, or the first tick
                    self._status_cycle = (k + 1) // self.status_every  # after one that feedback skipped
                    self._status_now()
                if ctl.tick >= self.ticks:
                    break
            got = self._feedback(self.feedback_timeout)
        if self.stop:
            self.end(RunStatus.ABORTED, self.stop.reason)
        elif ctl.fault:
            self.end(RunStatus.FAULT, ctl.fault)
        elif ctl.tick < self.ticks:
            if self.plant_status:
                self.end(RunStatus.ABORTED, f"plant {self.plant_status} at tick {ctl.tick}")
            else:
                self._fault("feedback_missing", f"feedback stopped for {self.feedback_timeout:g} s at tick {ctl.tick}")
        self._finish()

    def _command(self, k: int, codes: tuple[int, int, int]) -> None:
        """Command k: the answer to feedback k, DAC codes as volts on the wire."""
        self.ctx.send("Command", {"Tick": k % self.tick_wrap, "V1": codes[0] * self.lsb, "V2": codes[1] * self.lsb,
                                  "V3": codes[2] * self.lsb}, k * self.ctl.Ts, strict=False)

    def _fault(self, code: str, reason: str) -> None:
        """End the run in the fault state with its FaultCode (ControllerStatus says fault and why, never fault with
        FaultCode none)."""
        self.ctl.trip(code, reason)
        self.end(RunStatus.FAULT, self.ctl.fault or reason)

    def _finish(self) -> None:
        if self.status == RunStatus.ABORTED:  # stopped by a signal: take the amplifiers off at once
            self.ctx.send("PlantControl", {"Request": "disable"})
        self._send_status(FINAL_MODE.get(self.status, "fault"))
        self.rows.close()
        self.write_results(ControllerResults(
            ticks=self.ctl.tick, skipped_backlog=self.skipped_backlog, fault=self.ctl.fault, rows_error=self.rows.error,
            rows_lost=self.rows.rows_lost, reference_waits=self.ctl.reference.waits, fault_code=self.ctl.fault_code,
            stale_feedback=self.stale, b0=list(self.ctl.b0), law=self.ctl.law_name, faults_injected=self.ctx.faults.events,
            id_conflict=self.conflict, estimates=self.ctl.law.estimates()))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m controller``: exit 0 completed, 1 fault/aborted, 2 bad usage."""
    return ControllerNode.main(argv)
