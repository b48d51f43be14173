"""What both CAN nodes share: command line, bus opening, stop signals, result files."""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import can

from .buses import BusError, add_bus_options, open_bus, resolve_bus
from .faults import FaultInjector, parse_fault
from .params import Config, ConfigError, load_config
from .protocol import Codec, ProtocolError, load_database

__all__ = ["NodeError", "node_parser", "NodeContext", "run_node", "StopFlag", "set_realtime_priority"]


class NodeError(Exception):
    """Bad usage or an environment problem: one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        raise NodeError(message)


def node_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """Options every node takes: configuration, run folder, duration, DBC and the bus."""
    ap = _Parser(prog=prog, description=description)
    ap.add_argument("--config", help="TOML configuration file (the same for both nodes)")
    ap.add_argument("--out", default=".", help="folder for this node's results (default: current)")
    ap.add_argument("--duration", type=float, help="simulated seconds (default: the whole experiment)")
    ap.add_argument("--dbc", help="protocol DBC file (default: the project's dbc/delta_hil.dbc)")
    ap.add_argument("--start-timeout", type=float, default=30.0, help="seconds to wait for the other node (default 30)")
    ap.add_argument("--fault", action="append", default=[], metavar="SPEC",
                    help="inject a fault (repeatable), e.g. drop:msg=Command,p=0.1,at=2; see delta_hil.faults")
    ap.add_argument("--fault-seed", type=int, default=0, help="seed of the fault injection (default 0)")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="run under SCHED_FIFO with this priority (1-99; 0 = normal scheduling, the default)")
    add_bus_options(ap)
    return ap


class StopFlag:
    """Set by SIGINT or SIGTERM; the loops poll it and shut down cleanly."""

    def __init__(self) -> None:
        self.reason = ""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handler)

    def _handler(self, signum: int, _frame: Any) -> None:
        self.reason = f"stopped by {signal.Signals(signum).name}"

    def __bool__(self) -> bool:
        return bool(self.reason)


class NodeContext:
    """Configuration, codec, bus and output folder of one node."""

    def __init__(self, args: argparse.Namespace, receiver: str) -> None:
        self.args = args
        self.config: Config = load_config(args.config)
        if args.duration is not None and not (0 < args.duration < 1e6):
            raise NodeError(f"--duration must be > 0 s, got {args.duration}")
        self.codec = Codec(load_database(args.dbc))
        self._check_dac_matches_protocol()
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        senders = {m.name: m.senders[0] for m in self.codec.db.messages if m.senders}
        specs = [parse_fault(text, senders) for text in args.fault]
        self.node = receiver.lower()
        self.faults = FaultInjector(specs, self.node, self.codec, args.fault_seed, self.out / f"faults-{self.node}.jsonl")
        self.bus_config, self.bus_choice = resolve_bus(args)
        # kernel-side (SocketCAN) or user-space filters: only the IDs this node consumes
        self.bus: can.BusABC = open_bus(self.bus_config, self.codec.can_filters(receiver))

    def _check_dac_matches_protocol(self) -> None:
        sig = self.codec.db.get_message_by_name("Command").get_signal_by_name("V1")
        lsb, (lo, hi) = self.config.daq.dac_lsb_v, self.config.daq.dac_code_range
        if abs(sig.scale - lsb) > 1e-12 or round(sig.minimum / sig.scale) != lo or round(sig.maximum / sig.scale) != hi:
            raise NodeError(f"the DBC's Command.V1 ({sig.scale} V per code, [{sig.minimum}, {sig.maximum}] V) does not match "
                            f"daq.dac_bits / daq.dac_range_v ({lsb} V per code, codes {lo}..{hi})")

    def recv(self, timeout: float, spin_s: float = 0.0) -> can.Message | None:
        """Next frame within ``timeout`` s; polls without sleeping for the first ``spin_s`` s.

        Lockstep polls: a blocking wake-up costs 60 us or more per frame here. Frames
        the fault injection delayed are sent when due, in here.
        """
        if self.faults.pending:
            self._send_due()
            nxt = self.faults.next_due()
            if nxt is not None:
                timeout = min(timeout, max(0.0, nxt - time.perf_counter()))
        if spin_s > 0.0:
            end = time.perf_counter() + min(spin_s, timeout)
            while True:
                frame = self.bus.recv(timeout=0.0)
                if frame is not None:
                    return frame
                now = time.perf_counter()
                if now >= end:
                    timeout -= spin_s
                    break
        return self.bus.recv(timeout=max(0.0, timeout))

    def drain(self) -> int:
        """Discard the frames queued while this node was still setting up; returns how many.

        Status frames keep arriving while a slow node builds its model, and a full socket
        queue would drop the first frames of the run that follow."""
        n = 0
        while self.bus.recv(timeout=0.0) is not None:
            n += 1
        return n

    def send(self, name: str, signals: dict[str, Any], t: float = 0.0, strict: bool = True) -> None:
        """Encode message ``name`` and put it on the bus (through the fault injection, if any).

        ``t`` is the simulated time, for faults that start or stop at a time; ``strict=False``
        skips the range check for the per-tick frames (see :meth:`Codec.encode`).
        """
        frame = self.codec.encode(name, signals, strict=strict)
        frames = self.faults.outgoing(frame, name, t, time.perf_counter()) if self.faults else (frame,)
        for f in frames:
            self._put(f)

    def _send_due(self) -> None:
        for f in self.faults.due(time.perf_counter()):
            self._put(f)

    def _put(self, frame: can.Message) -> None:
        try:
            self.bus.send(frame, timeout=0.01)
        except can.CanError:
            self.codec.stats.rejected["tx_error"] += 1
            return
        msg = self.codec.by_id.get(frame.arbitration_id)
        self.codec.stats.sent[msg.name if msg else "unknown"] += 1

    def node_fault(self, t: float) -> None:
        """Stall or kill this process when a node fault starts at simulated time t."""
        action = self.faults.node_action(t) if self.faults.node_faults else None
        if action is None:
            return
        kind, seconds = action
        if kind == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        time.sleep(seconds)

    def write_json(self, name: str, data: dict[str, Any]) -> None:
        """Write this node's result file, adding the bus it used and its receive statistics."""
        data = {**data, "bus": {"choice": self.bus_choice, **{k: str(v) for k, v in self.bus_config.items()}},
                "rx": self.codec.stats.as_dict()}
        (self.out / name).write_text(json.dumps(data, indent=2) + "\n")

    def close(self) -> None:
        self.faults.close()
        try:
            self.bus.shutdown()
        except Exception:
            pass


def set_realtime_priority(priority: int) -> str:
    """Switch this process to SCHED_FIFO ``priority``; returns what happened, in words.

    Linux throttles real-time tasks to 95 % of each second by default
    (kernel.sched_rt_runtime_us), so a runaway loop cannot lock the machine.
    """
    if priority == 0:
        return "normal scheduling"
    if not 1 <= priority <= 99:
        raise NodeError(f"--rt-priority must be 0 (off) or 1..99, got {priority}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, AttributeError, OSError) as exc:
        return f"normal scheduling (SCHED_FIFO {priority} refused: {exc})"
    return f"SCHED_FIFO priority {priority}"


def run_node(body: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None = None) -> int:
    """Run a node's main; bad usage or environment gives one line on stderr and status 2."""
    prog = Path(sys.argv[0]).name
    try:
        return body(argv)
    except (NodeError, ConfigError, ProtocolError, BusError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
