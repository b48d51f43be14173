"""The virtual rig as a CAN node (``python -m plant_emulator``). It owns simulated time.

Tick k: publish Feedback1/Feedback2 (the counters after k samples), wait for
Command k, apply it to the delay FIFO at the sample boundary and advance one
sample, as the Sensoray loop read, computed and wrote within one 1 ms sample.

- ``--mode lockstep``: wait for Command k; only a controller silent for
  ``--liveness-timeout`` wall seconds ends the run (a fault naming it), or, with
  ``--command-timeout``, the tick counts as missed after that many wall seconds
  (fault studies). Deterministic and as fast as the processes go: both nodes
  block on their socket (see :mod:`delta_hil.system.rt` for why that is faster
  than polling here).
- ``--mode realtime``: tick k starts at t0 + k Ts (absolute deadlines, sleep then
  spin); Command k is accepted until ``--command-deadline-ms`` after the start of
  the tick (after the feedback was sent, if the plant itself ran late and is
  catching up); past it the previous command is held and the miss is counted.

Safety: the amplifiers start disabled and are enabled by the controller's
PlantControl "enable". When no valid command has arrived for
``safety.watchdog_s`` of simulated time (20 ms), the watchdog trips: 0 V at
once (the FIFO is flushed), Watchdog "tripped" in PlantStatus, and the rig does
not move again until an explicit PlantControl "enable"; a fresh command stream
is not enough. Once tripped in lockstep the plant stops waiting for commands,
unless ``--command-timeout`` is given: then every tick, tripped or not, waits
up to that long, so a controller (or ``delta-hil check``) that answers again
keeps simulated time in step with it.
SIGINT/SIGTERM: 0 V, status "aborted", results written.

Results in ``--out``: ``plant.rows`` (per tick: true joint angles and platform
position, wake-up lateness, feedback-to-command latency, when feedback went out
and the command arrived and was read, missed; streamed through a ring buffer,
see :class:`delta_hil.runtime.telemetry.RowStream`) and ``plant.json`` (status,
counts, figures).
"""
from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

from delta_hil.bus.choose import delivered_by_copy
from delta_hil.bus.frame import Received
from delta_hil.bus.protocol import signal_wrap, signal_wrap_value
from delta_hil.runtime.clock import TickClock
from delta_hil.runtime.node import Node, NodeContext, StopFlag, arrival
from delta_hil.runtime.results import PlantResults
from delta_hil.runtime.spec import RunStatus
from delta_hil.runtime.telemetry import PLANT_GROUPS, PLANT_TIMING, RowStream
from delta_hil.runtime.ticks import CommandGate

from .plant import Plant

__all__ = ["PlantNode", "main"]

FAULT_COMMAND_MISSED, FAULT_DIVERGED, FAULT_REJECTED, FAULT_WATCHDOG, FAULT_CONFLICT = 1, 2, 4, 8, 16  # PlantNode.faults
#: PlantStatus's one-bit flag signal of each fault bit
FAULT_SIGNALS = {"FaultCommandMissed": FAULT_COMMAND_MISSED, "FaultDiverged": FAULT_DIVERGED,
                 "FaultRejected": FAULT_REJECTED, "FaultWatchdog": FAULT_WATCHDOG, "FaultConflict": FAULT_CONFLICT}
#: the final PlantStatus for each way a run ends
FINAL_MODE = {RunStatus.COMPLETED: "finished", RunStatus.ABORTED: "aborted"}
#: the most samples a lockstep plant advances ahead of the last command it received (frames in flight: the
#: receivers' socket buffers hold many times more)
MAX_AHEAD = 32
OVERRUNS_KEPT = 1000  # overruns (and implausible commands) listed one by one in plant.json (all are counted)
IMPLAUSIBLE = (-1, -1, -1)  # _wait_for_command's answer for a command that came in time but is implausible


class PlantNode(Node):
    """Serves a :class:`Plant` over a bus, tick by tick."""

    receiver, prog, status_message = "Plant", "plant_emulator", "PlantStatus"
    description = "The virtual Delta rig as a CAN node."

    def __init__(self, ctx: NodeContext, stop: StopFlag) -> None:
        super().__init__(ctx, stop)
        cfg, spec = ctx.config, ctx.spec
        self.mode = spec.mode
        self.plant = Plant(cfg)
        duration_s = spec.duration_s if spec.duration_s is not None else cfg.trajectory.default_duration_s
        self.ticks = int(round(duration_s / self.Ts))
        self.clock = TickClock(self.Ts, realtime=(self.mode == "realtime"))
        self.gate = CommandGate(cfg.daq.dac_lsb_v, signal_wrap(ctx.codec.db, "Command", "Tick"))
        # per tick: the true state, and for the attribution of misses (wall clock, time.time(), shared with the
        # controller's records): wake-up lateness [s], feedback sent to command read [s], feedback k handed to the
        # bus, Command k arrived (its receive timestamp, on time or late) and read, missed (1) or not (0)
        self.rows = RowStream(ctx.out / "plant.rows", PLANT_GROUPS + PLANT_TIMING, self.Ts)
        self.missed = 0
        self.overruns: list[tuple[int, float]] = []  # the first OVERRUNS_KEPT (tick, how late the plant itself woke [s])
        self.overrun_count, self.overrun_total, self.overrun_max = 0, 0.0, 0.0
        self.fault_flags = 0  # the FAULT_* bits PlantStatus reports (the injected faults are ctx.faults)
        self.sim_wrap = signal_wrap_value(self.ctx.codec.db, "PlantStatus", "SimTime")  # [s]
        self.last_codes = (0, 0, 0)
        self.controller_mode: str | None = None
        self.watchdog_ticks = int(round(cfg.safety.watchdog_s / self.Ts))
        self.watchdog = "armed" if self.watchdog_ticks else "disabled"
        self.last_valid = 0  # tick of the last valid command (or of the last enable)
        self.trips: list[dict[str, Any]] = []
        self.conflict: dict[str, Any] | None = None  # an ID conflict seen: 0 V to the end of the run
        lsb = cfg.daq.dac_lsb_v
        self.max_step_codes = cfg.safety.max_command_step_v / lsb if cfg.safety.max_command_step_v else math.inf
        self.max_codes = cfg.safety.max_command_v / lsb
        self.implausible: list[dict[str, Any]] = []  # the first OVERRUNS_KEPT implausible commands (all are counted)
        self.implausible_count = 0
        # the last command that passed E2E and the tick check, plausible or not (None before the first)
        self.last_received: tuple[int, int, int] | None = None
        self.enable_requests = 0
        self.sent: dict[int, tuple[float, float, float]] = {}  # feedback k: (its deadline, sent (perf_counter, time.time()))
        self.stopped_ahead: dict[int, str] = {}  # samples advanced ahead that ended at a stop: the run's end if Command k is not 0 V
        self.ahead_limit, self.ahead_max = self.lookahead(), 0  # samples it may advance ahead of its last command; the most it did
        self.answered_ahead = -1  # the latest tick a Command answered while the plant waited for an earlier one's
        self.plant.disable()

    @property
    def late_commands(self) -> int:
        """Commands that answered an earlier tick and arrived after their deadline."""
        return self.gate.late

    # -- frames ------------------------------------------------------------
    def _send_feedback(self, k: int) -> None:
        c, t = self.plant.counts, k * self.Ts
        if self.ctx.faults.sensor_faults:
            c = self.ctx.faults.counts(c, t)
        self.ctx.send("Feedback1", {"Tick": k % 65536, "Count1": c[0]}, t, strict=False)
        self.ctx.send("Feedback2", {"Count2": c[1], "Count3": c[2]}, t, strict=False)

    def _send_status(self, mode: str, k: int) -> None:
        faults = self.fault_flags | (FAULT_REJECTED if sum(self.ctx.codec.stats.rejected.values()) else 0)
        self.ctx.send("PlantStatus", {
            "Mode": mode, "TimingMode": self.mode, "Watchdog": self.watchdog,
            **{name: int(bool(faults & bit)) for name, bit in FAULT_SIGNALS.items()},
            "Amplifiers": "enabled" if self.plant.enabled else "disabled",
            "SimTime": round(k * self.Ts, 3) % self.sim_wrap, "MissedCommands": min(16383, self.missed),
        }, k * self.Ts)

    def _receive(self, timeout: float) -> tuple[str, dict[str, Any]] | None:
        """One decoded frame (name, values) or None on timeout; tracks the controller's status."""
        frame = self.ctx.recv(max(0.0, timeout))
        return None if frame is None else self._handle(frame)

    def _handle(self, frame: Received) -> tuple[str, dict[str, Any]]:
        """Decode a frame; serve ControllerStatus and PlantControl; ("rejected", {}) for a frame that is not valid."""
        got = self.ctx.codec.decode(frame)
        if got and got[0] == "ControllerStatus":
            self.controller_mode = str(got[1]["Mode"])
        elif got and got[0] == "PlantControl":
            self._control(str(got[1]["Request"]))
        return got or ("rejected", {})

    def _control(self, request: str) -> None:
        """PlantControl: "enable" switches the amplifiers on (and re-arms a tripped watchdog), "disable" off."""
        if request == "enable":
            self.enable_requests += 1
            if not self.plant.enabled and self.conflict is None:  # after a conflict an "enable" may be the forger's
                self.plant.enable()
                self.last_valid = self.plant.tick
                if self.watchdog == "tripped":
                    self.watchdog = "armed"
                    self.trips[-1]["reenabled_at_s"] = self.plant.tick * self.Ts
        elif request == "disable":
            self.plant.disable()

    def _wait_for_command(self, k: int, until: float, until_wall: float) -> tuple[int, int, int] | None:
        """Codes of Command k if it arrives before perf_counter() reaches ``until``.

        Past ``until`` the frames already queued are still read once: a Command k whose receive timestamp is before
        the deadline (``until_wall``, wall clock) was on time, and only the plant was late to read it."""
        late_read = False
        while not self.stop:
            remaining = until - time.perf_counter()
            if remaining <= 0:
                if late_read:
                    return None
                late_read, remaining = True, 0.0
            frame = self.ctx.recv(min(remaining, 0.1))
            if frame is None:
                if late_read:
                    return None
                continue
            got = self._handle(frame)
            if got is None or got[0] != "Command":
                continue
            rx = arrival(frame)
            codes = self.gate.accept(got[1], k)
            if codes is None:
                ahead = (int(got[1]["Tick"]) - k) % self.gate.wrap
                if ahead <= self.ahead_limit:  # an answer to a feedback sent ahead: Command k was lost, or comes after it
                    self.answered_ahead = max(self.answered_ahead, k + ahead)
                    continue
                j = k - ((k - int(got[1]["Tick"])) % self.gate.wrap)  # the tick this late answer was for
                seen = self.rows.get(j, "t_cmd_rx")
                if seen is not None and math.isnan(seen):
                    self.rows.update(j, "t_cmd_rx", rx)
                continue
            self.rows.record(k, {"t_cmd_rx": rx, "t_cmd_read": time.time()})
            if late_read and rx > until_wall:
                self.gate.late += 1
                return None
            why = self._implausible(codes)
            self.last_received = codes
            if why:
                self._reject_command(k, codes, why)
                return IMPLAUSIBLE
            return codes
        return None

    def _implausible(self, codes: tuple[int, int, int]) -> str:
        """Why a command that passed E2E cannot be what the controller meant ('' when it is plausible): a joint
        above ``safety.max_command_v``, or a jump of more than ``safety.max_command_step_v`` in one sample from both
        the last applied command and the last one received (a single corrupted frame whose CRC was recomputed
        jumps away from both; a stream that moved on, after a corrupted frame that was small enough to pass,
        agrees with its own previous frame). 0 V on all joints, the safe state a faulting controller sends, is
        always plausible; the run's first command is held to ``safety.max_command_v`` only (a law that starts
        with its gravity feed-forward steps from the FIFO's 0 V to the holding voltage at once)."""
        c1, c2, c3 = codes
        if not (c1 or c2 or c3):
            return ""
        top, step, a = self.max_codes, self.max_step_codes, self.last_codes
        if (abs(c1) <= top and abs(c2) <= top and abs(c3) <= top
                and abs(c1 - a[0]) <= step and abs(c2 - a[1]) <= step and abs(c3 - a[2]) <= step):
            return ""  # the common case, every tick: within range and near the applied command
        lsb = self.ctx.config.daq.dac_lsb_v
        for j in range(3):
            if abs(codes[j]) > self.max_codes:
                return f"joint {j + 1} at {codes[j] * lsb:+.3f} V (safety.max_command_v {self.max_codes * lsb:g} V)"
        applied, received = self.last_codes, self.last_received
        if received is None:
            return ""
        if any(abs(c - a) > step for c, a in zip(codes, applied)) and any(abs(c - r) > step for c, r in zip(codes, received)):
            j = max(range(3), key=lambda i: abs(codes[i] - applied[i]))
            return (f"joint {j + 1} {applied[j] * lsb:+.3f} -> {codes[j] * lsb:+.3f} V in one sample "
                    f"(safety.max_command_step_v {step * lsb:g} V)")
        return ""

    def _reject_command(self, k: int, codes: tuple[int, int, int], why: str) -> None:
        self.ctx.codec.stats.rejected["implausible"] += 1
        self.implausible_count += 1
        if len(self.implausible) < OVERRUNS_KEPT:
            self.implausible.append({"tick": k, "reason": why})

    def _check_conflict(self, k: int) -> None:
        """A second sender on the bus (a frame of an ID only the plant sends, or two interleaved Command streams):
        the amplifiers off at once and for the rest of the run; no PlantControl "enable" re-arms them."""
        if self.conflict is None and self.ctx.conflict:
            self.plant.disable()
            self.fault_flags |= FAULT_CONFLICT
            self.conflict = {"at_s": k * self.Ts, "reason": self.ctx.conflict}
            self._send_status("running", k)

    def _check_watchdog(self, k: int) -> None:
        """Trip when no valid command has arrived for safety.watchdog_s of simulated time."""
        if self.watchdog == "armed" and self.plant.enabled and k - self.last_valid >= self.watchdog_ticks:
            self.plant.disable()
            self.watchdog = "tripped"
            self.fault_flags |= FAULT_WATCHDOG
            self.trips.append({"tripped_at_s": k * self.Ts, "last_valid_command_s": self.last_valid * self.Ts,
                               "reaction_s": (k - self.last_valid) * self.Ts})
            self._send_status("running", k)

    # -- the loop ------------------------------------------------------------
    def lookahead(self) -> int:
        """How many samples a lockstep plant may advance ahead of the last command it received: the rig's delay in
        samples (no sample before k + D depends on Command k), at most :data:`MAX_AHEAD` and less than half the
        Command tick's wrap; 0 in real time, with ``--command-timeout`` (a wall-clock miss per tick), on the
        emulated wire, whose virtual time is the run's (its frames' times, arbitration, error counters and faults
        follow the order frames reach it, which must be the order of simulated time), and on a CAN controller: a
        burst of D samples' feedback overruns its receiver's hardware FIFO wherever the bus does not pace the frames
        (:func:`~delta_hil.bus.choose.delivered_by_copy`)."""
        if (self.mode != "lockstep" or self.spec.command_timeout_s is not None
                or not delivered_by_copy(self.ctx.bus_config)):
            return 0
        return min(self.plant.delay_samples, MAX_AHEAD, self.gate.wrap // 2 - 1)

    def run(self) -> None:
        ready = self.handshake(lambda n: self._send_status("waiting", 0), self._controller_ready)
        if ready is None:
            if self.stop:
                self.end(RunStatus.ABORTED, self.stop.reason)
            else:
                self.end(RunStatus.FAULT, f"no controller answered within {self.spec.start_timeout_s:g} s")
            self._finish(0)
            return
        self.clock.start()
        k = self._ticks(self.ahead_limit)
        if self.status == RunStatus.COMPLETED and self.conflict is not None:
            self.end(RunStatus.SAFE_STATE, f"ID conflict at t = {self.conflict['at_s']:.3f} s: {self.conflict['reason']}; "
                                           "amplifiers off to the end of the run")
        if self.status == RunStatus.COMPLETED and self.watchdog == "tripped":
            trip = self.trips[-1]
            self.end(RunStatus.SAFE_STATE, f"watchdog tripped at t = {trip['tripped_at_s']:.3f} s: no valid command since "
                                           f"t = {trip['last_valid_command_s']:.3f} s; not re-enabled")
        self._finish(k)

    def _ticks(self, ahead: int) -> int:
        """The run's ticks; returns the tick it ended at. Tick k: Command k (the answer to feedback k) is taken and
        written at sample k; sample ``lead`` is the next one advanced, and feedback ``lead`` is out. Up to ``ahead``
        samples are advanced before their own command has arrived (with zeros where its codes go, which
        :meth:`Plant.write_late` puts into the FIFO when they come), never one whose watchdog check would need it."""
        lead = 0
        if self.ticks and not self._publish(0):
            return 0
        for k in range(self.ticks):
            while lead < min(self.ticks, k + ahead) and self._may_advance(lead):
                if self._advance(lead, None):
                    return lead
                lead += 1
                if lead < self.ticks and not self._publish(lead):
                    return k
            self.ahead_max = max(self.ahead_max, lead - k)
            codes = self._take(k)
            if codes is None:
                return k
            if k < lead:  # advanced ahead: the codes go into the FIFO now, and the sample's stop ends the run now
                self.plant.write_late(k, codes)
                self.last_codes = codes
                why = self.stopped_ahead.pop(k, "")
                if why and any(codes):
                    self.fault_flags |= FAULT_DIVERGED
                    self.end(RunStatus.LIMIT, why)
                    return k
                continue
            if self._advance(k, codes):
                return k
            self.last_codes = codes
            lead += 1
            if lead < self.ticks and not self._publish(lead):
                return k + 1
        return self.ticks

    def _publish(self, k: int) -> bool:
        """Start tick k: wait for its deadline (real time), send feedback k, record its row. False when a stop
        signal came (the run ends aborted)."""
        if self.stop:
            self.end(RunStatus.ABORTED, self.stop.reason)
            return False
        deadline = self.clock.deadline(k)
        late = self.clock.wait_until(deadline)
        if self.clock.realtime and late > self.Ts:  # the plant itself stalled: simulated time slips, the controller is not blamed
            self._overrun(k, late)
            self.clock.reanchor(k)
            deadline = self.clock.deadline(k)
        self.ctx.node_fault(k * self.Ts)
        self.ctx.sim_time = k * self.Ts
        t_handed = time.time()  # feedback handed to the bus (the transport is measured from here)
        self._send_feedback(k)
        self.sent[k] = (deadline, time.perf_counter(), time.time())
        self.rows.record(k, {"theta_true": self.plant.theta, "p_true": self.plant.p, "lateness_s": late,
                             "t_feedback": t_handed, "missed": 0.0})
        return True

    def _may_advance(self, m: int) -> bool:
        """Whether sample m can be advanced before Command m arrives: its watchdog check cannot trip whatever the
        commands still to come are (a valid command within the window is in already)."""
        return not (self.watchdog == "armed" and self.plant.enabled and m - self.last_valid >= self.watchdog_ticks)

    def _take(self, k: int) -> tuple[int, int, int] | None:
        """The codes tick k writes: Command k's, or the held ones for an implausible or missed command; None when
        the run ends here (a stop signal, a silent controller in lockstep)."""
        deadline, t_fb, t_fb_wall = self.sent.pop(k)
        if self.clock.realtime:  # measured from the feedback actually sent: a late plant must not blame the controller
            until = max(deadline, t_fb) + self.spec.command_deadline_s
        elif self.spec.command_timeout_s is not None:  # lockstep with a wall-clock miss (fault studies), tripped or not
            until = t_fb + self.spec.command_timeout_s
        elif self.watchdog == "tripped":
            until = t_fb  # safe state in lockstep: nobody to wait for; still serve PlantControl
        else:  # lockstep: wait; only a silent controller ends the run
            until = max(t_fb, time.perf_counter()) + self.spec.liveness_timeout_s
        codes = self._wait_for_command(k, until, t_fb_wall + (until - t_fb))
        if codes is IMPLAUSIBLE:  # it came in time: not a miss, but not applied either (the watchdog counts on)
            return self.last_codes
        if codes is None:
            if self.stop:
                self.end(RunStatus.ABORTED, self.stop.reason)
                return None
            if not self.clock.realtime and self.spec.command_timeout_s is None and self.watchdog != "tripped":
                lost = (f"; it answered later ticks (up to {self.answered_ahead}): Command {k} was lost on the way, or the "
                        f"controller skipped it" if self.answered_ahead > k else "")
                self.end(RunStatus.FAULT, f"the controller sent no command for tick {k} within the lockstep liveness "
                                          f"limit of {self.spec.liveness_timeout_s:g} s (wall clock){lost}")
                return None
            self.missed += 1
            self.rows.record(k, {"missed": 1.0})
            self.fault_flags |= FAULT_COMMAND_MISSED
            return self.last_codes
        self.rows.record(k, {"latency_s": time.perf_counter() - t_fb})
        self.last_valid = max(self.last_valid, k)
        return codes

    def _advance(self, m: int, codes: tuple[int, int, int] | None) -> bool:
        """Sample m with the codes written at it (None: advanced ahead of its command, zeros in their place);
        True when the run ends here."""
        self._check_conflict(m)
        self._check_watchdog(m)
        ended = self.plant.step_checked(codes if codes is not None else (0, 0, 0))
        if ended is None and codes is None and (why := self.plant.at_stop()):
            self.stopped_ahead[m] = why  # the end of the run if Command m is not 0 V
        if ended is not None:
            self.fault_flags |= FAULT_DIVERGED
            self.end(*ended)
            return True
        if self.status_due(m):
            self._send_status("running", m)
        return False

    def _overrun(self, k: int, late: float) -> None:
        self.overrun_count += 1
        self.overrun_total += late
        self.overrun_max = max(self.overrun_max, late)
        if len(self.overruns) < OVERRUNS_KEPT:
            self.overruns.append((k, late))

    def _controller_ready(self, timeout: float) -> bool | None:
        self._receive(timeout)
        return True if self.controller_mode in ("ready", "running") and self.plant.enabled else None

    def _finish(self, k: int) -> None:
        """Final status (three times, one status cycle apart: it may be the last frame anyone sees) and the results."""
        self.plant.disable()  # the run is over: amplifiers off
        final = FINAL_MODE.get(self.status, "fault")
        for _ in range(3):
            self._send_status(final, k)
            time.sleep(self.status_every * self.Ts)
        wall = self.clock.elapsed()
        self.rows.close()
        self.write_results(PlantResults(
            mode=self.mode, ticks=int(k), rows_error=self.rows.error, rows_lost=self.rows.rows_lost,
            ticks_planned=self.ticks, wall_s=wall, missed_commands=self.missed, late_commands=self.late_commands,
            max_constraint_drift_m=self.plant.max_drift_m, command_deadline_s=self.spec.command_deadline_s,
            plant_overruns={"count": self.overrun_count, "total_s": round(self.overrun_total, 6),
                            "max_s": round(self.overrun_max, 6), "first": [[t, round(s, 6)] for t, s in self.overruns]},
            watchdog={"state": self.watchdog, "timeout_s": self.watchdog_ticks * self.Ts, "trips": self.trips,
                      "enable_requests": self.enable_requests},
            faults_injected=self.ctx.faults.events, id_conflict=self.conflict,
            implausible_commands={"count": self.implausible_count, "first": self.implausible},
            lookahead={"limit": self.ahead_limit, "max": self.ahead_max} if self.mode == "lockstep" else None))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m plant_emulator``: exit 0 completed, 1 fault/diverged/aborted, 2 bad usage."""
    return PlantNode.main(argv)
