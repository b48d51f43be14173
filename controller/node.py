"""The controller as a CAN node (``python -m controller``).

It knows nothing of the plant beyond the frames of the DBC, so the same node
drives the virtual rig over ``udp_loopback`` or ``vcan0`` and a real robot over
``can0``. Per feedback tick k (Feedback1 and the Feedback2 with the same E2E
counter) it runs one controller tick and answers with Command k. Before the
first feedback it announces itself (ControllerStatus "ready" every 100 ms).

A skipped feedback tick is a missing measurement: the controller latches its
0 V fault, as the controller does in process. It also faults (and keeps
answering with 0 V) when ``safety.e2e_fault_after`` feedback frames in a row fail
their E2E check, on an implausible encoder step or a joint past its limits, and
when the plant reports its watchdog tripped; it stops when feedback stops for
``safety.feedback_timeout_s``. It enables the plant's amplifiers (PlantControl)
when it is ready, and never re-enables them by itself after a trip. Results in ``--out``:
``controller.rows`` (its telemetry per tick, streamed: a SIGKILL loses at most
the last 100 ticks) and ``controller.json``.
"""
from __future__ import annotations

import time
from typing import Sequence

from delta_hil.experiment import Telemetry
from delta_hil.node import NodeContext, StopFlag, node_parser, run_node, set_realtime_priority

from .laws import Controller

__all__ = ["ControllerNode", "main"]

MODES = {"starting": 0, "ready": 1, "running": 2, "fault": 3, "finished": 4}
LAWS = {"gpi-smith": 0, "adrc": 1, "pd": 2}
PLANT_DONE = {2: "finished", 3: "fault", 4: "aborted"}
SPIN_S = 0.5e-3  # lockstep: poll this long before blocking
MAX_TICK_GAP = 50  # feedback ticks that may be missing at once before the tick number itself is suspect


class ControllerNode:
    """Runs a :class:`Controller` on the feedback frames of a bus."""

    def __init__(self, ctx: NodeContext, duration_s: float | None, feedback_timeout_s: float, stop: StopFlag) -> None:
        self.ctx, self.stop = ctx, stop
        self.ctl = Controller(ctx.config, duration_s)
        self.ticks = int(round(self.ctl.duration_s / self.ctl.Ts))
        self.lsb = ctx.config.daq.dac_lsb_v
        self.feedback_timeout = feedback_timeout_s
        self.telemetry = Telemetry(self.ticks, self.ctl.Ts)
        self.rows = self.telemetry.stream(ctx.out / "controller.rows",
                                          tuple(g for g in self.telemetry.data if g not in Telemetry.PLANT_GROUPS))
        self._fb1: dict[int, tuple[int, int]] = {}  # E2E counter -> (tick mod 65536, count1)
        self._fb2: dict[int, tuple[int, int]] = {}  # E2E counter -> (count2, count3)
        self.stale = 0
        self.status, self.reason = "completed", ""
        self.plant_status: str | None = None
        self.realtime = False
        self.feedback_ids = {ctx.codec.db.get_message_by_name(n).frame_id for n in ("Feedback1", "Feedback2")}
        self.e2e_in_row: dict[int, int] = {}  # per feedback ID: rejected frames in a row
        self.e2e_limit = ctx.config.safety.e2e_fault_after

    def _send_status(self, mode: str) -> None:
        fault_code = 0
        if self.ctl.fault:
            f = self.ctl.fault
            fault_code = 1 if "missing" in f else 3 if "E2E" in f else 4 if "plant" in f else 2
        self.ctx.send("ControllerStatus", {
            "Mode": MODES[mode], "Law": LAWS[self.ctl.law], "FaultCode": fault_code,
            "RxErrors": min(65535, sum(self.ctx.codec.stats.rejected.values())),
            "LastTick": max(0, self.ctl.tick - 1) % 65536,
        }, self.ctl.tick * self.ctl.Ts)

    def _feedback(self, timeout: float) -> tuple[int, tuple[int, int, int]] | None:
        """The next complete feedback (full tick number, raw counters), or None on timeout."""
        until = time.perf_counter() + timeout
        while not self.stop:
            remaining = until - time.perf_counter()
            if remaining <= 0:
                return None
            frame = self.ctx.recv(remaining, 0.0 if self.realtime else SPIN_S)  # polling in real time only adds jitter
            if frame is None:
                continue  # a timeout, or a wake-up to send a delayed frame (fault injection)
            e2e_before = self.ctx.codec.stats.e2e_errors
            got = self.ctx.codec.decode(frame)
            if got is None:
                fid = frame.arbitration_id
                if fid in self.feedback_ids and self.ctx.codec.stats.e2e_errors > e2e_before:  # a CRC or counter failure
                    self.e2e_in_row[fid] = n = self.e2e_in_row.get(fid, 0) + 1
                    if n >= self.e2e_limit and not self.ctl.fault:
                        self.ctl.fault = f"E2E: {n} frames of ID 0x{fid:03X} in a row rejected at tick {self.ctl.tick}"
                continue
            name, v = got
            if name in ("Feedback1", "Feedback2"):
                self.e2e_in_row[frame.arbitration_id] = 0
            if name == "PlantStatus":
                if int(v["Watchdog"]) == 1 and not self.ctl.fault and self.ctl.tick:
                    self.ctl.fault = f"plant watchdog tripped (reported at tick {self.ctl.tick})"
                self.realtime = int(v["TimingMode"]) == 1
                if int(v["Mode"]) in PLANT_DONE:
                    self.plant_status = PLANT_DONE[int(v["Mode"])]
                    return None
                continue
            c = frame.data[1] & 0x0F
            if name == "Feedback1":
                self._fb1[c] = (int(v["Tick"]), int(v["Count1"]))
            elif name == "Feedback2":
                self._fb2[c] = (int(v["Count2"]), int(v["Count3"]))
            if c in self._fb1 and c in self._fb2:
                (tick16, c1), (c2, c3) = self._fb1.pop(c), self._fb2.pop(c)
                self._fb1.clear()
                self._fb2.clear()
                expected = self.ctl.tick
                return expected + ((tick16 - expected + 32768) % 65536 - 32768), (c1, c2, c3)
        return None

    def _wait_for_plant(self, timeout: float) -> tuple[int, tuple[int, int, int]] | None:
        self.ctx.drain()  # what queued up while the reference table was built is stale
        until = time.perf_counter() + timeout
        n = 0
        while not self.stop and time.perf_counter() < until and self.plant_status is None:
            self._send_status("ready")  # every 10 ms, its cycle time
            if n % 10 == 0:
                self.ctx.send("PlantControl", {"Request": 1})  # enable the amplifiers: we are ready (every 100 ms)
            n += 1
            got = self._feedback(0.01)
            if got is not None:
                return got
        return None

    def run(self, start_timeout: float) -> None:
        got = self._wait_for_plant(start_timeout)
        if got is None:
            self.status = "aborted" if self.stop else "fault"
            if self.stop:
                self.reason = self.stop.reason
            elif self.plant_status:
                self.reason = f"plant {self.plant_status} before the first tick"
            else:
                self.reason = f"no feedback within {start_timeout:g} s"
            self._finish()
            return
        ctl = self.ctl
        while got is not None:
            k, counts = got
            if k < ctl.tick:
                self.stale += 1  # a repeated or late feedback
            elif k - ctl.tick > MAX_TICK_GAP:  # a tick number no frame loss explains: the frame is not trusted
                self.stale += 1
                if not ctl.fault:
                    ctl.fault = f"implausible feedback tick {k} while expecting {ctl.tick}"
            else:
                while ctl.tick < k:  # feedback ticks skipped: missing measurements
                    ctl.step_counts(None)
                self.ctx.node_fault(k * ctl.Ts)
                codes = ctl.step_counts(counts)
                self.ctx.send("Command", {"Tick": k % 1024, "V1": codes[0] * self.lsb, "V2": codes[1] * self.lsb,
                                          "V3": codes[2] * self.lsb}, k * ctl.Ts, strict=False)
                if k < self.ticks:
                    self.telemetry.record_controller(k, ctl)
                    self.rows.write(k)
                if k % 10 == 9:
                    self._send_status("fault" if ctl.fault else "running")
                if ctl.tick >= self.ticks:
                    break
            got = self._feedback(self.feedback_timeout)
        if self.stop:
            self.status, self.reason = "aborted", self.stop.reason
        elif ctl.fault:
            self.status, self.reason = "fault", ctl.fault
        elif ctl.tick < self.ticks:
            if self.plant_status:
                self.status, self.reason = "aborted", f"plant {self.plant_status} at tick {ctl.tick}"
            else:
                self.status, self.reason = "fault", f"feedback stopped for {self.feedback_timeout:g} s at tick {ctl.tick}"
        self._finish()

    def _finish(self) -> None:
        if self.status == "aborted":  # stopped by a signal: take the amplifiers off at once
            self.ctx.send("PlantControl", {"Request": 2})
        final = "finished" if self.status == "completed" else "fault"
        self._send_status(final)
        self.rows.close()
        self.ctx.write_json("controller.json", {
            "status": self.status, "reason": self.reason, "ticks": self.ctl.tick, "fault": self.ctl.fault,
            "stale_feedback": self.stale, "b0": list(self.ctl.b0), "faults_injected": self.ctx.faults.events,
        })


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m controller``: exit 0 completed, 1 fault/aborted, 2 bad usage."""
    return run_node(_main, argv)


def _main(argv: Sequence[str] | None) -> int:
    ap = node_parser("controller", "The Delta controller as a CAN node.")
    args = ap.parse_args(argv)
    stop = StopFlag()
    ctx = NodeContext(args, receiver="Controller")
    try:
        node = ControllerNode(ctx, args.duration, ctx.config.safety.feedback_timeout_s, stop)
        sched = set_realtime_priority(args.rt_priority)
        print(f"controller: bus {ctx.bus_config.get('interface')} {ctx.bus_config.get('channel')} ({ctx.bus_choice}), {sched}", flush=True)
        node.run(args.start_timeout)
    finally:
        ctx.close()
    print(f"controller: {node.status}{': ' + node.reason if node.reason else ''}", flush=True)
    return 0 if node.status == "completed" else 1
