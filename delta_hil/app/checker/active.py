"""The active check: the checker plays the counterpart of the node under test (``--node plant`` or
``--node controller``) and judges how it answers."""
from __future__ import annotations

import math
import time
from typing import Any

import can
import numpy as np

from delta_hil.bus.choose import InTimeOrder
from delta_hil.bus.protocol import alive_counter, signal_wrap, signal_wrap_value
from delta_hil.errors import InputError
from delta_hil.model.daq import Encoder
from delta_hil.runtime.node import handshake
from delta_hil.runtime.ticks import FeedbackAssembler, unwrap_tick

from .passive import PassiveChecker
from .report import Check, CheckOptions, Report

# The active checks' limits (docs/protocol.md, "What delta-hil check --node ... allows"):
#: the longest the handshake may take, either way [s]
HANDSHAKE_S = 30.0

#: how often the checker repeats its side of the handshake while it waits [s] (the DBC's waiting cadence x 10:
#: each PlantControl enable comes with a ControllerStatus ready, as the reference controller's every tenth)
HANDSHAKE_REPEAT_S = 0.1


#: a controller must answer this share of the ticks, and this share of its answers within the deadline
ANSWERED_SHARE, ON_TIME_SHARE = 0.9, 0.95


#: a fault when feedback stops: within ``safety.feedback_timeout_s`` and this much more for reporting [s]
FAULT_REPORT_S = 2.0

#: an implausible feedback jump: this share of a link revolution in one sample (half: no motion does that)
IMPLAUSIBLE_JUMP_REV = 0.5

#: ... and the commands must be 0 V from this many ticks after the jump (the jump's tick, the controller's own
#: measurement check and its output on the next feedback, with margin for one late frame)
ZERO_AFTER_TICKS = 12

#: fresh commands after the watchdog tripped must not re-arm it within this long [s]
NO_REARM_S = 0.3

#: the watchdog must re-arm within this long of a PlantControl enable [s]
REARM_S = 5.0

#: the largest hold voltage the checker commands a plant with [V]: the arms respond, they are not driven hard
HOLD_VOLTS_MAX = 2.0

#: the longest the checker waits for a watchdog to trip once commands stop [s]
TRIP_WAIT_S = 20.0

#: how far behind its own frames the checker may read the node's [s]: its own are stamped when sent, the node's when
#: the kernel queued them, and a checker that falls behind reading its socket (a loaded host: 107 ms seen) reads the
#: node's after its own later ones; the passive rules see both sides in time order
PEER_REORDER_S = 0.5


class _Peer:
    """The checker's own node on the bus: encodes through the DBC, feeds what it sends and receives to a passive
    checker in time order (:meth:`flush` before its report)."""

    def __init__(self, bus: can.BusABC, codec, passive: PassiveChecker) -> None:
        self.bus, self.codec, self.passive = bus, codec, passive
        self.order = InTimeOrder(passive, window_s=PEER_REORDER_S)
        self.record = True  # False during deliberate silences, which the timing checks must not see

    def send(self, name: str, signals: dict[str, Any]) -> None:
        frame = self.codec.encode(name, signals)
        sent = time.time()  # taken before it is sent: an answer to it cannot be stamped earlier
        self.bus.send(frame)
        frame.timestamp = sent  # set after: a lockstep wire reads a frame's own timestamp as its virtual time
        if self.record:
            self.order.on_message_received(frame)

    def recv(self, timeout: float):
        frame = self.bus.recv(timeout=max(0.0, timeout))
        if frame is None:
            return None
        if self.record:
            self.order.on_message_received(frame)
        got = self.codec.decode(frame)
        return (got[0], got[1], frame) if got else None


class _PlantProbe:
    """The checker playing the controller: it answers each feedback pair with a Command of ``code`` DAC steps
    (while ``answer``), follows the plant's PlantStatus, and judges the plant's start, watchdog and re-arm."""

    def __init__(self, bus: can.BusABC, codec, cfg, code: int, options: CheckOptions | None) -> None:
        self.passive = PassiveChecker(codec.db, options, judge={"Plant"})
        self.peer, self.codec, self.cfg, self.code = _Peer(bus, codec, self.passive), codec, cfg, code
        self.lsb, self.Ts = cfg.daq.dac_lsb_v, cfg.timing.sample_time_s
        self.status_every = codec.cycle_ticks("ControllerStatus", self.Ts)
        self.wrap = signal_wrap(codec.db, "Command", "Tick")
        self.status = {"Mode": "ready", "Law": "gpi-smith", "FaultCode": "none", "RxErrors": 0, "LastTick": 0}
        self.feedback = FeedbackAssembler()
        self.watchdog: str | None = None  # the plant's Watchdog signal, as last reported
        self.sim = 0.0  # its SimTime, as last reported [s]
        self.last_tick: int | None = None  # the last tick answered
        self.trip_sim: float | None = None  # SimTime of the first report of a tripped watchdog [s]
        self.checks: list[Check] = []
        self.start = time.monotonic()

    def pump(self, until: float, answer: bool) -> None:
        """Read the plant until ``until`` (monotonic s), answering each completed feedback pair when ``answer``."""
        while time.monotonic() < until:
            got = self.peer.recv(until - time.monotonic())
            if got is None:
                continue
            name, v, frame = got
            if name == "PlantStatus":
                self.watchdog, self.sim = str(v["Watchdog"]), float(v["SimTime"])
                if self.watchdog == "tripped" and self.trip_sim is None:
                    self.trip_sim = self.sim  # the first report of the trip
            elif name in ("Feedback1", "Feedback2"):
                done = self.feedback.feed(name, v, alive_counter(frame.data), self.last_tick or 0)
                if done is None or not answer:
                    continue
                tick, volts = done[0], self.code * self.lsb
                self.peer.send("Command", {"Tick": tick % self.wrap, "V1": volts, "V2": volts, "V3": volts})
                self.last_tick = tick
                if tick % self.status_every == self.status_every - 1:
                    self.peer.send("ControllerStatus", {**self.status, "Mode": "running", "LastTick": tick % 65536})

    def report(self) -> Report:
        self.peer.order.flush()
        return Report(self.checks + self.passive.report().checks, self.passive.frames, time.monotonic() - self.start)

    def handshake(self) -> bool:
        """Ready + enable until feedback comes (rule 2), at most HANDSHAKE_S."""
        def announce(_n: int) -> None:
            self.peer.send("ControllerStatus", self.status)
            self.peer.send("PlantControl", {"Request": "enable"})

        def poll(seconds: float) -> int | None:
            self.pump(time.monotonic() + seconds, answer=True)  # answers the first feedback pair already
            return self.last_tick

        if handshake(announce, poll, HANDSHAKE_REPEAT_S, HANDSHAKE_S) is None:
            self.checks.append(Check("handshake", "fail",
                                     f"no feedback within {HANDSHAKE_S:g} s of ControllerStatus ready + PlantControl enable"))
            return False
        self.checks.append(Check("handshake", "pass", "feedback started after ready + enable"))
        return True

    def watchdog_trips(self) -> bool:
        """The commands stop (a deliberate silence, not judged as timing): the watchdog must trip in its time."""
        armed_before = self.watchdog
        self.peer.record = False
        stop_tick, t_stop = self.last_tick or 0, time.monotonic()  # after the handshake: a tick
        while self.watchdog not in ("tripped", "disabled") and time.monotonic() - t_stop < TRIP_WAIT_S:
            self.pump(time.monotonic() + 0.05, answer=False)  # a disabled watchdog will not trip: no need to wait it out
        if self.watchdog == "tripped" and armed_before == "armed":
            reaction = self.trip_sim - (stop_tick + 1) * self.Ts
            # + one status period of reporting delay, and the sample the last command was applied in
            ok = reaction <= self.cfg.safety.watchdog_s + (self.codec.cycle_ticks("PlantStatus", self.Ts) + 1) * self.Ts
            self.checks.append(Check("watchdog trips", "pass" if ok else "fail",
                                     f"tripped, reported {reaction * 1e3:.0f} ms (simulated) after the last command "
                                     f"(limit {self.cfg.safety.watchdog_s * 1e3:g} ms + one status period)",
                                     {"reaction_s": round(reaction, 6)}))
            return True
        if armed_before == "tripped":
            why = (f"the watchdog had tripped already while the checker was still commanding (first reported at SimTime "
                   f"{self.trip_sim:g} s): the checker's commands reached the plant too late for its deadline (a loaded "
                   "machine); check again on a quiet one, or with the plant in lockstep (--mode lockstep --command-timeout 0.1)")
        elif armed_before == "disabled":
            why = "the plant reports its watchdog disabled (safety.watchdog_s = 0)"
        else:
            why = f"the watchdog did not trip within {TRIP_WAIT_S:g} s of the commands stopping (Watchdog signal {self.watchdog})"
        self.checks.append(Check("watchdog trips", "fail", why))
        return False

    def no_rearm_then_rearm(self) -> None:
        """A fresh command stream must not re-arm the watchdog (rule 8); a PlantControl enable must."""
        self.pump(time.monotonic() + NO_REARM_S, answer=True)
        tripped = self.watchdog == "tripped"
        self.checks.append(Check("no re-arm by commands", "pass" if tripped else "fail",
                                 f"still tripped after {NO_REARM_S:g} s of fresh commands" if tripped else
                                 "the watchdog re-armed on a fresh command stream, without PlantControl enable"))
        self.peer.send("PlantControl", {"Request": "enable"})
        t_en = time.monotonic()
        while self.watchdog != "armed" and time.monotonic() - t_en < REARM_S:
            self.pump(time.monotonic() + 0.05, answer=True)
        armed = self.watchdog == "armed"
        self.checks.append(Check("re-arm on enable", "pass" if armed else "fail",
                                 "armed again after PlantControl enable" if armed else f"still not armed {REARM_S:g} s after enable"))

    def finish(self, mode: str) -> None:
        """The check is over: the amplifiers off, and the run's end (``finished`` after a pass, else ``aborted``)."""
        self.peer.send("PlantControl", {"Request": "disable"})
        self.peer.send("ControllerStatus", {**self.status, "Mode": mode})


def check_plant(bus: can.BusABC, codec, cfg, seconds: float = 2.0, hold_volts: float = 0.0,
                options: CheckOptions | None = None) -> Report:
    """Play the controller against a plant: zero-volt (or small hold) commands, then the watchdog and re-enable.

    ``hold_volts`` is limited to +-:data:`HOLD_VOLTS_MAX`.
    """
    if not -HOLD_VOLTS_MAX <= hold_volts <= HOLD_VOLTS_MAX:
        raise InputError(f"--hold-volts must be within +-{HOLD_VOLTS_MAX:g} V, got {hold_volts:g}")
    probe = _PlantProbe(bus, codec, cfg, round(hold_volts / cfg.daq.dac_lsb_v), options)
    ended = "aborted"  # what the plant is told at the end, whatever ends the check (a failure, an interruption)
    try:
        if probe.handshake():
            probe.pump(time.monotonic() + seconds, answer=True)
            if probe.watchdog_trips():
                probe.no_rearm_then_rearm()
        ended = "finished" if probe.report().passed else "aborted"
    finally:
        probe.finish(ended)
    return probe.report()


class _ControllerProbe:
    """The checker playing a plant at rest: it sends feedback pairs on the sample clock, follows what the controller
    sends (its enable, its mode and fault code, its Commands by the full tick they answer) and judges it."""

    def __init__(self, bus: can.BusABC, codec, cfg, opt: CheckOptions) -> None:
        self.passive = PassiveChecker(codec.db, opt, judge={"Controller"}, reactive=frozenset({"Command"}))
        self.peer, self.codec, self.cfg, self.opt = _Peer(bus, codec, self.passive), codec, cfg, opt
        self.Ts = cfg.timing.sample_time_s
        self.status_every = codec.cycle_ticks("PlantStatus", self.Ts)
        self.bits = signal_wrap(codec.db, "Command", "Tick").bit_length() - 1
        self.sim_wrap = signal_wrap_value(codec.db, "PlantStatus", "SimTime")  # [s]
        flags = {s.name: 0 for s in codec.db.get_message_by_name("PlantStatus").signals if s.name.startswith("Fault")}
        self.plant_status = {"Mode": "waiting", "TimingMode": "realtime", "Watchdog": "armed", **flags,
                             "Amplifiers": "disabled", "SimTime": 0.0, "MissedCommands": 0}
        self.enable = False  # a PlantControl enable seen
        self.mode: str | None = None  # the controller's mode and fault code, as last reported
        self.fault = "none"
        self.cmd: dict[int, tuple[float, float]] = {}  # by the full tick it answers: (arrival [perf s], largest |V|)
        self.volts = 0.0  # the largest |V| commanded
        self.k = 0  # the last tick sent
        self.checks: list[Check] = []
        self.start = time.perf_counter()

    def handle(self, until: float) -> None:
        """Read the controller until ``until`` (perf_counter s)."""
        while (rem := until - time.perf_counter()) > 0:
            got = self.peer.recv(rem)
            if got is None:
                continue
            name, v, _ = got
            if name == "PlantControl" and v["Request"] == "enable":
                self.enable = True
            elif name == "ControllerStatus":
                self.mode, self.fault = str(v["Mode"]), str(v["FaultCode"])
            elif name == "Command":
                largest = max(abs(v["V1"]), abs(v["V2"]), abs(v["V3"]))
                self.cmd[unwrap_tick(int(v["Tick"]), self.k, self.bits)] = (time.perf_counter(), largest)
                self.volts = max(self.volts, largest)

    def report(self) -> Report:
        self.peer.order.flush()
        return Report(self.checks + self.passive.report().checks, self.passive.frames, time.perf_counter() - self.start)

    def handshake(self) -> bool:
        """PlantStatus waiting until ControllerStatus ready (or running) and a PlantControl enable, at most
        HANDSHAKE_S; the amplifiers are then enabled, as the plant confirms an enable."""
        def poll(seconds: float) -> bool | None:
            self.handle(time.perf_counter() + seconds)
            return True if self.enable and self.mode in ("ready", "running") else None

        handshake(lambda _n: self.peer.send("PlantStatus", self.plant_status), poll, HANDSHAKE_REPEAT_S, HANDSHAKE_S)
        if not self.enable:
            self.checks.append(Check("handshake", "fail", f"no ControllerStatus ready + PlantControl enable within {HANDSHAKE_S:g} s"))
            return False
        self.checks.append(Check("handshake", "pass", "ControllerStatus ready and PlantControl enable seen"))
        self.plant_status["Amplifiers"] = "enabled"
        return True

    def feed(self, n: int, jump_at: int | None) -> dict[int, float]:
        """Ticks 0 .. n - 1 on the sample clock, joint 1's counter jumping from ``jump_at`` on; returns when each
        tick's feedback was sent (perf_counter s)."""
        counts = [self.cfg.daq.counter_preload] * 3
        jump = round(IMPLAUSIBLE_JUMP_REV * 2 * math.pi * Encoder(self.cfg.daq, self.cfg.drive.N).counts_per_rad)
        sent: dict[int, float] = {}
        t0 = time.perf_counter()
        for k in range(n):
            deadline = t0 + k * self.Ts
            while time.perf_counter() < deadline:
                self.handle(min(deadline, time.perf_counter() + 0.0002))
            c = list(counts)
            if jump_at is not None and k >= jump_at:
                c[0] = (c[0] + jump) % (1 << self.cfg.daq.counter_bits)
            self.peer.send("Feedback1", {"Tick": k % 65536, "Count1": c[0]})
            self.peer.send("Feedback2", {"Count2": c[1], "Count3": c[2]})
            sent[k], self.k = time.perf_counter(), k
            if k % self.status_every == self.status_every - 1:
                self.peer.send("PlantStatus", {**self.plant_status, "Mode": "running", "SimTime": round(k * self.Ts, 3) % self.sim_wrap})
        self.handle(time.perf_counter() + 0.05)
        return sent

    def judge_commands(self, sent: dict[int, float], n: int) -> None:
        """Enough answers, on time (unless --no-timing), within the rails."""
        lat = np.array([self.cmd[k][0] - sent[k] for k in sent if k in self.cmd])
        on_time = float(np.mean(lat <= self.opt.command_deadline_ms * 1e-3)) if lat.size else 0.0
        enough = lat.size >= ANSWERED_SHARE * n
        timely = on_time >= ON_TIME_SHARE or not self.opt.timing
        self.checks.append(Check("command timing", "pass" if enough and timely else "fail",
                                 f"{lat.size} answers, {100 * on_time:.1f} % within {self.opt.command_deadline_ms:g} ms"
                                 + ("" if self.opt.timing else " (deadline not judged: --no-timing)"),
                                 {"answers": int(lat.size), "on_time_fraction": round(on_time, 4),
                                  "p99_us": round(float(np.percentile(lat, 99)) * 1e6, 1) if lat.size else None}))
        rail = self.cfg.amplifier.rail_v
        self.checks.append(Check("commands within rails", "pass" if self.volts <= rail + 1e-9 else "fail",
                                 f"largest |V| {self.volts:.3f} V (rails +-{rail:g} V)"))

    def judge_implausible(self, jump_at: int, n: int) -> None:
        """Fault state by the end, and 0 V from ZERO_AFTER_TICKS after the jump."""
        late_cmds = [self.cmd[k][1] for k in range(jump_at + ZERO_AFTER_TICKS, n) if k in self.cmd]
        zero = bool(late_cmds) and max(late_cmds) == 0.0
        self.checks.append(Check("fault on implausible feedback", "pass" if self.mode == "fault" and zero else "fail",
                                 f"ControllerStatus mode {self.mode} (fault code {self.fault}), commands after the jump "
                                 f"{'all 0 V' if zero else 'not all 0 V'}"))

    def judge_silence(self) -> None:
        """The feedback stops (a deliberate silence): ControllerStatus fault within its timeout + FAULT_REPORT_S."""
        self.peer.record = False
        t_stop = time.perf_counter()
        limit = self.cfg.safety.feedback_timeout_s + FAULT_REPORT_S
        while self.mode != "fault" and time.perf_counter() - t_stop < limit:
            self.handle(time.perf_counter() + 0.1)
        self.checks.append(Check("fault when feedback stops", "pass" if self.mode == "fault" else "fail",
                                 f"fault reported {time.perf_counter() - t_stop:.2f} s after the feedback stopped" if self.mode == "fault"
                                 else f"no fault state reported within {limit:g} s (mode {self.mode})"))

    def finish(self, n: int) -> None:
        self.peer.send("PlantStatus", {**self.plant_status, "Mode": "finished", "SimTime": round(n * self.Ts, 3) % self.sim_wrap})


def check_controller(bus: can.BusABC, codec, cfg, seconds: float = 2.0, scenario: str = "stop",
                     options: CheckOptions | None = None) -> Report:
    """Play a plant at rest against a controller: command timing, E2E and rails, then its fault state
    when feedback stops (``scenario="stop"``) or jumps implausibly (``"implausible"``)."""
    probe = _ControllerProbe(bus, codec, cfg, options or CheckOptions())
    if not probe.handshake():
        return probe.report()
    n = int(round(seconds / cfg.timing.sample_time_s))
    jump_at = n // 2 if scenario == "implausible" else None
    probe.judge_commands(probe.feed(n, jump_at), n)
    if jump_at is not None:
        probe.judge_implausible(jump_at, n)
    else:
        probe.judge_silence()
    probe.finish(n)
    return probe.report()
