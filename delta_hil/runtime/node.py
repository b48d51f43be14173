"""The node runtime both CAN nodes subclass: options, bus, stop signals, handshake, status cadence, results.

A node is a model wired to a bus and a clock. :class:`Node` holds what the two
nodes share: the command line (:func:`node_parser`: configuration, run folder,
run specification and python-can's bus options), the stop flag (SIGINT,
SIGTERM), the handshake (announce at the DBC cycle of its status message, after
draining what queued while it set up), the status cadence (the DBC cycle time
in samples), the results file (``<node>.json`` with a :class:`RunStatus`) and
``main()`` with its exit codes (0 completed, 1 otherwise, 2 bad usage).
"""
from __future__ import annotations

import argparse
import errno
import os
import resource
import signal
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import can

from delta_hil.bus.choose import add_bus_options, open_bus, resolve_bus
from delta_hil.bus.emulated.wire import ERR
from delta_hil.bus.frame import FrameSender, Received, flags_of, recv_of, send_of
from delta_hil.bus.protocol import Codec, check_config_against_dbc, load_database, senders
from delta_hil.errors import InputError, OneLineParser, one_line
from delta_hil.model.params import Config, load_config
from delta_hil.runtime.faults import FaultInjector
from delta_hil.runtime.results import NodeResults
from delta_hil.runtime.spec import RunSpec, RunStatus, add_run_options, spec_from_args
from delta_hil.system import compiled
from delta_hil.system.files import write_atomic
from delta_hil.system.rt import RealtimeSetup, enter_realtime, leave_realtime, stop_with_launcher

__all__ = ["node_parser", "NodeContext", "Node", "StopFlag", "BusHealth", "send_while_useful", "arrival",
           "max_rss_mb", "handshake"]

T = TypeVar("T")


#: a receive timestamp further than this from the host's clock is not on it (a hardware clock of the interface)
_CLOCK_SANITY_S = 1.0


def arrival(frame: Received) -> float:
    """When a frame arrived, on the host's wall clock (``time.time()``): its receive timestamp where the interface
    gives one on the host's clock (SocketCAN and udp_loopback: the kernel's), else now."""
    now = time.time()
    return frame.timestamp if abs(frame.timestamp - now) < _CLOCK_SANITY_S else now


def max_rss_mb() -> float:
    """The peak resident memory of this program so far [MB]: ``VmHWM`` of /proc/self/status, which starts anew at
    exec (``ru_maxrss`` does not: a node would report its launcher's peak at the fork), else ``ru_maxrss``."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024, 1)
    except (OSError, ValueError, IndexError):
        pass
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def node_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """Options every node takes: configuration, run folder, duration, the run options (or ``--spec``) and the bus."""
    ap = OneLineParser(prog=prog, description=description)
    ap.add_argument("--config", help="TOML configuration file (the same for both nodes)")
    ap.add_argument("--out", default=".", help="folder for this node's results (default: current)")
    ap.add_argument("--duration", type=float, help="simulated seconds (default: the whole experiment)")
    ap.add_argument("--spec", help="run specification (run.json, written by delta-hil run); options given here override it")
    add_run_options(ap)
    add_bus_options(ap)
    return ap


GONE = "stopped: the launcher is gone (SIGHUP)"


class StopFlag:
    """Set by SIGINT, SIGTERM or SIGHUP; the loops poll it and shut down cleanly.

    A node started by ``delta-hil run`` gets SIGHUP from the kernel when its launcher dies (``PR_SET_PDEATHSIG``:
    a SIGKILLed launcher would otherwise leave both nodes running under SCHED_FIFO to the end of the run); it
    then ends as on a stop signal, amplifiers off first, results written, with that reason."""

    def __init__(self) -> None:
        self.reason = ""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, self._handler)
        launcher = stop_with_launcher(signal.SIGHUP)
        if launcher is not None and os.getppid() != launcher:  # it died before the request took effect
            self.reason = GONE

    def _handler(self, signum: int, _frame: Any) -> None:
        self.reason = GONE if signum == signal.SIGHUP else f"stopped by {signal.Signals(signum).name}"

    def __bool__(self) -> bool:
        return bool(self.reason)


#: SocketCAN error-frame classes (linux/can/error.h: can_id bits; data[1] the controller's state) by what they mean
_ERR_CLASSES = ((ERR.BUSOFF, "bus_off"), (ERR.RESTARTED, "restarted"), (ERR.ACK, "ack_error"), (ERR.PROT, "protocol_error"),
                (ERR.LOSTARB, "arbitration_lost"), (ERR.TX_TIMEOUT, "tx_timeout"))
_CRTL_PASSIVE = ERR.CRTL_RX_PASSIVE | ERR.CRTL_TX_PASSIVE
_CRTL_WARNING = ERR.CRTL_RX_WARNING | ERR.CRTL_TX_WARNING
EVENTS_KEPT = 100


def _failure_kind(exc: can.CanError) -> str:
    """What a failed send or receive means: ``no_buffer`` (ENOBUFS: the TX queue is full), ``down`` (ENETDOWN,
    ENODEV, ENXIO, the emulated bus process gone: the interface is down or gone), ``timeout`` (also python-can socketcan's "Transmit buffer full":
    no room within the send's timeout), or ``other``."""
    code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    text = str(exc).lower()
    return ("no_buffer" if code == errno.ENOBUFS or "no buffer space" in text else
            "down" if code in (errno.ENETDOWN, errno.ENODEV, errno.ENXIO) or "network is down" in text or "has gone" in text else
            "timeout" if "timed out" in text or "timeout" in text or "transmit buffer full" in text else "other")


class BusHealth:
    """What a node's interface said about the bus: failed sends and receives by kind, error frames by class, the
    simulated time of the first ``EVENTS_KEPT`` of these (a failure kind only when it starts, not at every tick it
    goes on), and the controller's error state (active, warning, passive, bus_off)."""

    def __init__(self) -> None:
        self.tx_errors: Counter = Counter()
        self.tx_retries = 0  # sends retried because the TX queue was full (see send_while_useful)
        self.rx_errors: Counter = Counter()
        self.errors: Counter = Counter()
        self.events: list[dict[str, Any]] = []
        self.state = "active"
        self.passive_since: float | None = None  # simulated time the interface went error-passive (None: it is not)
        self._failing: set[str] = set()  # "tx:down", ...: failures going on, timed once when they start

    def send_failed(self, exc: can.CanError, t: float) -> None:
        self._failed("tx", self.tx_errors, _failure_kind(exc), t)

    def receive_failed(self, exc: can.CanError, t: float) -> None:
        self._failed("rx", self.rx_errors, _failure_kind(exc), t)

    def failing(self, way: str) -> bool:
        """A failure of sends (``"tx"``) or receives (``"rx"``) is going on."""
        return bool(self._failing) and any(f.startswith(f"{way}:") for f in self._failing)

    def sent(self) -> None:
        """A send went through: tx failures that follow are a new episode."""
        if self._failing:
            self._failing = {f for f in self._failing if not f.startswith("tx:")}

    def _failed(self, way: str, counts: Counter, kind: str, t: float) -> None:
        counts[kind] += 1
        if f"{way}:{kind}" not in self._failing:
            self._failing.add(f"{way}:{kind}")
            self._event(t, f"{way}_{kind}")

    def _event(self, t: float, what: str) -> None:
        if len(self.events) < EVENTS_KEPT:
            self.events.append({"t_s": round(t, 6), "error": what})

    def error_frame(self, frame: Received, t: float) -> None:
        """Count an error frame and follow the state it reports."""
        cls, data = frame.arbitration_id, bytes(frame.data)
        kinds = [name for bit, name in _ERR_CLASSES if cls & bit]
        if cls & ERR.CRTL and len(data) > 1:
            state = ("passive" if data[1] & _CRTL_PASSIVE else "warning" if data[1] & _CRTL_WARNING else
                     "active" if data[1] & ERR.CRTL_ACTIVE else None)
            if state:
                kinds.append(f"error_{state}")
                self.state = state
        if cls & ERR.BUSOFF:
            self.state = "bus_off"
        elif cls & ERR.RESTARTED:
            self.state = "active"
        if self.state != "passive":
            self.passive_since = None
        elif self.passive_since is None:
            self.passive_since = t
        for kind in kinds or ["other"]:
            self.errors[kind] += 1
            self._event(t, kind)

    def as_dict(self) -> dict[str, Any]:
        return {"tx_errors": dict(self.tx_errors), "tx_retries": self.tx_retries, "rx_errors": dict(self.rx_errors),
                "error_frames": dict(self.errors),
                "state": self.state, "first_events": self.events}


RETRY_PAUSE_S = 100e-6  #: between attempts to send a frame the TX queue had no room for


def send_while_useful(bus: can.BusABC, frame: can.Message, health: BusHealth, useful_s: float, t: float) -> bool:
    """Send ``frame``; True when it went out.

    A full TX queue (ENOBUFS, python-can's "Transmit buffer full") is retried for at most ``useful_s`` (one
    sample: the next tick brings a fresh frame of each per-tick message, and a status frame's next cycle is its
    retry), and only when the queue was not already failing: in a lasting outage each send fails at once and the
    node's loop goes on. Any other failure (the interface down, bus-off, no ACK) is not retried. A failed send is
    counted in ``health`` by kind at simulated time ``t``."""
    return _while_useful(lambda timeout: bus.send(frame, timeout=timeout), health, useful_s, t)


def send_fields_while_useful(send: FrameSender, arbitration_id: int, flags: int, dlc: int, data: bytes, timestamp: float,
                             health: BusHealth, useful_s: float, t: float) -> bool:
    """:func:`send_while_useful` of a frame given by its fields, through ``send`` (:func:`delta_hil.bus.frame.send_of`)."""
    return _while_useful(lambda timeout: send(arbitration_id, flags, dlc, data, timestamp, timeout), health, useful_s, t)


def _while_useful(attempt: Callable[[float | None], None], health: BusHealth, useful_s: float, t: float) -> bool:
    end = time.perf_counter() + useful_s
    retry = not health.failing("tx")
    while True:
        try:
            attempt(max(0.0, end - time.perf_counter()) if retry else None)
        except can.CanError as exc:
            if retry and _failure_kind(exc) in ("no_buffer", "timeout") and time.perf_counter() + RETRY_PAUSE_S < end:
                health.tx_retries += 1
                time.sleep(RETRY_PAUSE_S)
                continue
            health.send_failed(exc, t)
            return False
        health.sent()
        return True


class NodeContext:
    """Configuration, run specification, codec, bus and output folder of one node."""

    def __init__(self, args: argparse.Namespace, receiver: str) -> None:
        self.args = args
        self.config: Config = load_config(args.config)
        base = RunSpec.load(args.spec) if args.spec else RunSpec()
        self.spec = spec_from_args(args, base)
        self.codec = Codec(load_database(self.spec.dbc))
        specs = self.spec.validate(self.config, senders(self.codec.db))
        self._check_config_matches_protocol()
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.node = receiver.lower()
        self.bus_config, self.bus_choice = resolve_bus(args, from_spec=self.spec.bus)
        # kernel-side (SocketCAN) or user-space filters: the IDs this node consumes, and the IDs it sends: no
        # interface hands a node its own frames back, so one that arrives is from a second sender on the bus
        self.own_ids = {m.frame_id: m.name for m in self.codec.db.messages if receiver in m.senders}
        named = {"node": self.node} if self.bus_config.get("interface") == "emulated" else {}  # its name on the wire
        filters = self.codec.can_filters(receiver) + [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self.own_ids]
        self.bus: can.BusABC = open_bus(self.bus_config, filters, **named)
        self._recv, self._send = recv_of(self.bus), send_of(self.bus)  # without Messages where the interface allows
        self.own_id_conflict = ""
        self.health = BusHealth()
        self.sim_time = 0.0  # the node's simulated time, set by its loop: when the bus events happened
        self.faults = FaultInjector(specs, self.node, self.codec, self.spec.fault_seed, self.out / f"faults-{self.node}.jsonl")
        self.last_bus_error = ""  # the interface's last receive error, reported in the results

    def _check_config_matches_protocol(self) -> None:
        check_config_against_dbc(self.config, self.codec.db)  # a ProtocolError: one line, exit 2 (Node.main)

    def recv(self, timeout: float) -> Received | None:
        """Next frame within ``timeout`` s, blocking on the interface; frames the fault injection delayed are sent
        when due, in here."""
        if self.faults.pending:
            self._send_due()
            nxt = self.faults.next_due()
            if nxt is not None:
                timeout = min(timeout, max(0.0, nxt - time.perf_counter()))
        end = time.perf_counter() + timeout
        try:
            while True:
                frame = self._recv(max(0.0, end - time.perf_counter()))
                if frame is not None and frame.is_error_frame:
                    self.health.error_frame(frame, self.sim_time)  # and the node's decode counts it rejected
                if (frame is None or frame.is_error_frame or frame.is_remote_frame or frame.is_extended_id
                        or frame.arbitration_id not in self.own_ids):
                    return frame  # a remote frame on an own ID is another node asking for it, not sending it
                self.codec.stats.rejected["own_id"] += 1
                if not self.own_id_conflict:
                    name = self.own_ids[frame.arbitration_id]
                    self.own_id_conflict = f"a second sender of {name} (0x{frame.arbitration_id:03X}), an ID only this node sends"
        except can.CanError as exc:  # the interface failed: silence for this node (its watchdog or timeout decides)
            self.codec.stats.rejected["rx_error"] += 1
            self.health.receive_failed(exc, self.sim_time)
            self.last_bus_error = str(exc)
            time.sleep(max(0.0, min(timeout, 0.01)))
            return None

    @property
    def conflict(self) -> str:
        """The first sign of an ID conflict: a frame of an ID only this node sends, or two interleaved E2E streams of
        a message it receives ('' while there is none)."""
        return self.own_id_conflict or self.codec.conflict

    def drain(self) -> int:
        """Discard the frames queued while this node was still setting up; returns how many.

        Status frames keep arriving while a slow node builds its model, and a full socket
        queue would drop the first frames of the run that follow."""
        n = 0
        while self.recv(0.0) is not None:
            n += 1
        return n

    def send(self, name: str, signals: dict[str, Any], t: float = 0.0, strict: bool = True) -> None:
        """Encode message ``name`` and put it on the bus (through the fault injection, if any).

        ``t`` is the simulated time, for faults that start or stop at a time; ``strict=False``
        skips the range check for the per-tick frames (see :meth:`Codec.encode`).
        """
        if not self.faults.frame_faults:
            frame_id, data = self.codec.encode_data(name, signals, strict=strict)
            self._put(name, frame_id, 0, data, t)
            return
        frame = self.codec.encode(name, signals, strict=strict)
        frame.timestamp = t  # the simulated send time: the emulated bus's lockstep clock reads it, others ignore it
        for f in self.faults.outgoing(frame, name, t, time.perf_counter()):
            self._put_message(f)

    def _send_due(self) -> None:
        for f in self.faults.due(time.perf_counter()):
            self._put_message(f)

    def _put_message(self, frame: can.Message) -> None:
        msg = self.codec.by_id.get(frame.arbitration_id)
        self._put(msg.name if msg else "unknown", frame.arbitration_id, flags_of(frame), bytes(frame.data),
                  frame.timestamp)

    def _put(self, name: str, frame_id: int, flags: int, data: bytes, t: float) -> None:
        """Send one frame of message ``name`` stamped with simulated time ``t`` (the emulated bus's lockstep clock
        reads it, others ignore it)."""
        if not send_fields_while_useful(self._send, frame_id, flags, len(data), data, t, self.health,
                                        self.config.timing.sample_time_s, self.sim_time):
            self.codec.stats.rejected["tx_error"] += 1  # lost, counted by kind in health, not as sent; the node goes on
            return
        self.codec.stats.sent[name] += 1

    def node_fault(self, t: float) -> None:
        """Stall or kill this process when a node fault starts at simulated time t."""
        action = self.faults.node_action(t) if self.faults.node_faults else None
        if action is None:
            return
        kind, seconds = action
        if kind == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        time.sleep(seconds)

    def write_results(self, results: NodeResults) -> None:
        """Write this node's results file (``<node>.json``), adding the bus it used and its receive statistics."""
        results.bus = {"choice": self.bus_choice, **{k: str(v) for k, v in self.bus_config.items()},
                       "last_error": self.last_bus_error, **self.health.as_dict()}
        results.rx = self.codec.stats.as_dict()
        name = f"{self.node}.json"
        try:
            write_atomic(self.out / name, results.to_json())
        except OSError as exc:  # a full disk: the launcher reports the missing file; this node says why, once
            print(f"{self.node}: error: {name} could not be written ({exc.strerror or exc})", file=sys.stderr, flush=True)

    def close(self) -> None:
        self.faults.close()
        try:
            self.bus.shutdown()
        except Exception:
            pass


def handshake(announce: Callable[[int], None], poll: Callable[[float], T | None], period_s: float, timeout_s: float,
              waiting: Callable[[], bool] = lambda: True) -> T | None:
    """One side of the start handshake: ``announce(n)`` once every ``period_s`` (n = 0, 1, ...) and ``poll(seconds)``
    the bus between announcements, until ``poll`` returns something (returned), ``waiting()`` turns false or
    ``timeout_s`` pass (None). The nodes and the active checker both start this way."""
    now = time.perf_counter()
    until, next_announce, n = now + timeout_s, now, 0
    while waiting() and (now := time.perf_counter()) < until:
        if now >= next_announce:
            announce(n)
            n += 1
            next_announce += period_s
        got = poll(max(0.0, min(next_announce, until) - time.perf_counter()))
        if got is not None:
            return got
    return None


class Node:
    """The lifecycle both nodes share; a subclass sets the class attributes and implements :meth:`run`."""

    #: DBC node name (receive filters) and the program name in messages
    receiver: ClassVar[str] = ""
    prog: ClassVar[str] = ""
    description: ClassVar[str] = ""
    #: the status message it announces itself with, on its DBC cycle
    status_message: ClassVar[str] = ""

    def __init__(self, ctx: NodeContext, stop: StopFlag) -> None:
        self.ctx, self.stop = ctx, stop
        self.spec = ctx.spec
        self.Ts = ctx.config.timing.sample_time_s
        self.status_every = ctx.codec.cycle_ticks(self.status_message, self.Ts)
        self.status, self.reason = RunStatus.COMPLETED, ""
        self.realtime_setup = RealtimeSetup()

    # -- to implement ----------------------------------------------------------
    def run(self) -> None:
        """Handshake, the ticks, then the results file (:meth:`write_results`)."""
        raise NotImplementedError

    # -- shared ----------------------------------------------------------------
    def status_due(self, k: int) -> bool:
        """True on the last tick of each status cycle."""
        return k % self.status_every == self.status_every - 1

    def handshake(self, announce: Callable[[int], None], poll: Callable[[float], T | None],
                  waiting: Callable[[], bool] = lambda: True) -> T | None:
        """Drain what queued while this node set up, then announce itself (``announce(n)``) once per DBC cycle of
        its status message and ``poll(seconds)`` the bus between announcements, until ``poll`` returns something,
        ``waiting()`` turns false, a stop signal arrives or the start timeout passes."""
        self.ctx.drain()
        return handshake(announce, poll, self.status_every * self.Ts, self.spec.start_timeout_s,
                         lambda: not self.stop and waiting())

    def end(self, status: RunStatus, reason: str) -> None:
        """Record how this node's run ended (the first ending that is not "completed" stays)."""
        if self.status == RunStatus.COMPLETED:
            self.status, self.reason = status, reason

    def write_results(self, results: NodeResults) -> None:
        """``<node>.json``: status, reason, what the node adds (its own :class:`NodeResults`), the bus and the
        receive statistics."""
        results.status, results.reason = str(self.status), self.reason
        results.realtime, results.max_rss_mb = self.realtime_setup.as_dict(), max_rss_mb()
        self.ctx.write_results(results)

    @classmethod
    def add_options(cls, ap: argparse.ArgumentParser) -> None:
        """The node's own options beside :func:`node_parser`'s (none here)."""

    @classmethod
    def main(cls, argv: Sequence[str] | None = None) -> int:
        """Parse, build, run; exit 0 completed, 1 otherwise, 2 bad usage or environment (one line on stderr)."""
        try:
            ap = node_parser(cls.prog, cls.description)
            cls.add_options(ap)
            args = ap.parse_args(argv)
            stop = StopFlag()
            ctx = NodeContext(args, receiver=cls.receiver)
        except InputError as exc:  # one line; anything else is a bug and keeps its traceback (every error: --debug)
            return one_line(cls.prog, exc, 2)
        try:
            try:
                node = cls(ctx, stop)
            except InputError as exc:
                return one_line(cls.prog, exc, 2)
            node.realtime_setup = enter_realtime(ctx.node, ctx.spec.rt_priority, lockstep=ctx.spec.mode != "realtime")
            print(f"{cls.prog}: bus {ctx.bus_config.get('interface')} {ctx.bus_config.get('channel')} ({ctx.bus_choice}), "
                  f"mode {ctx.spec.mode}, {node.realtime_setup.summary()}", flush=True)
            if notice := compiled.notice():
                print(notice, flush=True)
            try:
                node.run()
            finally:
                leave_realtime()
        finally:
            ctx.close()
        print(f"{cls.prog}: {node.status}{': ' + node.reason if node.reason else ''}", flush=True)
        return 0 if node.status == RunStatus.COMPLETED else 1
