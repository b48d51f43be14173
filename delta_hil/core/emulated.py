"""``emulated``: a python-can interface whose frames cross one bus process that models a classic CAN wire.

One bus process (:class:`BusServer`; ``delta-hil bus`` or ``python -m
delta_hil.core.emulated``) owns a :class:`~delta_hil.core.wire.Wire` and
serves any number of processes on this machine through a Unix socket in the
abstract namespace (``@delta-hil/bus/CHANNEL``: no file, nothing leaves the
host). Each client (:class:`EmulatedBus`, registered as python-can interface
``emulated``) is one controller on the wire, so the nodes, the launcher's
recorder, ``python -m can.logger -i emulated -c CHANNEL`` and ``can.viewer``
share one bus with bit timing, arbitration, ACK, error counters and bus-off.

- ``send()`` never blocks on the bus: the client counts its frames the wire
  has not confirmed yet; when ``tx_queue`` of them are pending it waits up to
  ``timeout`` for a confirmation and then raises ``can.CanOperationError``
  with errno ENOBUFS, as python-can's SocketCAN interface does when the
  kernel's queue is full.
- Received frames carry the time of their end of frame. Error events arrive
  as python-can error frames in SocketCAN's layout (see
  :mod:`delta_hil.core.wire`); ``bus.state`` follows the node's error state.
- ``receive_own_messages=True``: each frame the client sent comes back to it
  when the wire has sent it (end of frame, ``is_rx=False``), as SocketCAN's
  ``CAN_RAW_RECV_OWN_MSGS``.
- ``listen_only=True`` (the recorder, a logger): it receives everything and
  never acknowledges, as a controller in listen-only mode.
  ``berr_reporting=True``: also one error frame per failed attempt (ACK, bit,
  stuff errors), as Linux's ``berr-reporting on``; without it only the state
  changes (warning, error-passive, bus-off, restarted) arrive as error frames.
- Two clocks (``--mode``): ``realtime``, the wall clock (``time.time()``, the
  clock the nodes timestamp with); a frame is handed to its receivers when it
  wins arbitration (its outcome is known then) and each client holds it until
  its end of frame has passed (spinning for the last 0.2 ms), so the delivery
  time depends on the receiving process's own wake-up, not on the bus
  process's. A frame is queued at the time its client sent it (the host's
  clock), not when the bus process read it. ``virtual`` (lockstep): no waiting; a frame is ready at the
  later of the simulated time its sender gave it (``msg.timestamp``) and the
  end of the last frame that sender received, so a lockstep log shows when
  each frame would have been on the wire. Frames reach the wire in the order
  they reach the bus process: frames of different senders are arbitrated only
  when they are pending at the same instant.
"""
from __future__ import annotations

import argparse
import errno
import json
import math
import os
import select
import selectors
import signal
import socket
import struct
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import can
import numpy as np

from .rt import enter_realtime, stop_with_launcher
from .stats import Distribution
from .wire import BitErrors, Wire, WireEvent, WireFrame

__all__ = ["EmulatedBus", "BusServer", "address", "main"]

_FRAME = struct.Struct("<dIBB8s")  # time [s], CAN ID, flags, DLC, data
_SENT = struct.Struct("<d")  # a transmit request's wall-clock send time [s], after the frame
SPIN_S = 200e-6  # a held frame due sooner than this is waited for by spinning (a timed sleep wakes 50-100 us late)
_EXT, _RTR, _ERR = 1, 2, 4
_STATES = {"active": can.BusState.ACTIVE, "passive": can.BusState.PASSIVE, "bus_off": can.BusState.ERROR}
DEFAULT_CHANNEL = "hil0"
VIRTUAL_RETRIES = 64


def address(channel: str) -> bytes:
    """The bus process's socket: abstract namespace, never a file."""
    return b"\0delta-hil/bus/" + str(channel).encode()


def _flag(value: Any) -> bool:
    """A boolean option that may come as text (python-can's --bus-kwargs, a config file)."""
    return value if isinstance(value, bool) else str(value).strip().lower() in ("1", "true", "yes", "on")


def _pack(kind: bytes, t: float, can_id: int, flags: int, dlc: int, data: bytes) -> bytes:
    return kind + _FRAME.pack(t, can_id, flags, dlc, bytes(data).ljust(8, b"\0"))


class EmulatedBus(can.BusABC):
    """A client of the emulated bus: one CAN controller on its wire."""

    def __init__(self, channel: Any = DEFAULT_CHANNEL, node: str | None = None, listen_only: bool = False,
                 berr_reporting: bool = False, bitrate: int | None = None, receive_own_messages: bool = False,
                 **kwargs: Any) -> None:
        channel = str(channel or DEFAULT_CHANNEL)
        self._own = _flag(receive_own_messages)  # echo each own frame when it has been sent, as CAN_RAW_RECV_OWN_MSGS
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._sock.connect(address(channel))
        except OSError:
            self._sock.close()
            raise can.CanInitializationError(f"no emulated CAN bus {channel!r} is running (start one with "
                                             f"`delta-hil bus --channel {channel}`)") from None
        name = node or f"{Path(sys.argv[0]).name or 'python'}-{os.getpid()}"
        self._sock.sendall(b"H" + json.dumps({"node": name, "listen_only": _flag(listen_only),
                                              "berr_reporting": _flag(berr_reporting)}).encode())
        hello = json.loads(self._sock.recv(4096)[1:])
        if bitrate is not None and int(bitrate) != hello["bitrate"]:
            self._sock.close()
            raise can.CanInitializationError(f"the emulated bus {channel!r} runs at {hello['bitrate']} bit/s, not {bitrate}")
        self.node, self.tx_queue, self.bitrate = hello["node"], hello["tx_queue"], hello["bitrate"]
        self._hold = hello["mode"] == "realtime"  # frames arrive early: held until their end of frame
        self._pending = 0
        self._confirms: deque[float] = deque()  # end times of own frames not yet done
        self._rx: deque[can.Message] = deque()  # frames due or held, in order of their end of frame
        self._state = can.BusState.ACTIVE
        self.channel_info = f"emulated CAN {channel} at {self.bitrate} bit/s ({hello['mode']}), node {self.node}"
        super().__init__(channel, **kwargs)

    @property
    def state(self) -> can.BusState:
        self._poll(0.0)
        return self._state

    @state.setter
    def state(self, value: can.BusState) -> None:
        raise can.CanOperationError("the emulated bus's state follows its error counters; it cannot be set")

    def _handle(self, packet: bytes) -> can.Message | None:
        kind = packet[:1]
        if kind == b"R":
            t, can_id, flags, dlc, data = _FRAME.unpack(packet[1:])
            return can.Message(timestamp=t, arbitration_id=can_id, is_extended_id=bool(flags & _EXT),
                               is_remote_frame=bool(flags & _RTR), is_error_frame=bool(flags & _ERR), dlc=dlc,
                               data=b"" if flags & _RTR else data[:dlc], channel=self.channel_info, check=False)
        if kind == b"C":
            if len(packet) == 1:  # refused by the wire (a full queue): a slot freed, nothing sent
                self._confirms.append(0.0)
                return None
            t, can_id, flags, dlc, data = _FRAME.unpack(packet[1:])
            self._confirms.append(t)
            if self._own:  # the frame as sent, at its end of frame, marked as not received from others
                return can.Message(timestamp=t, arbitration_id=can_id, is_extended_id=bool(flags & _EXT),
                                   is_remote_frame=bool(flags & _RTR), dlc=dlc, data=b"" if flags & _RTR else data[:dlc],
                                   channel=self.channel_info, is_rx=False, check=False)
        elif kind == b"S":
            self._state = _STATES[json.loads(packet[1:])["state"]]
        return None

    def _read(self, timeout: float) -> bool:
        """Take in what the bus process sent within ``timeout`` s (frames into the hold queue); False on timeout."""
        if not select.select([self._sock], [], [], max(0.0, timeout))[0]:  # select: microseconds, not poll's 1 ms
            return False
        while True:
            try:
                packet = self._sock.recv(64, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return True
            except OSError as exc:
                raise can.CanOperationError(f"the emulated bus process has gone ({exc.strerror})") from None
            if not packet:
                raise can.CanOperationError("the emulated bus process has gone")
            msg = self._handle(packet)
            if msg is not None:
                self._rx.append(msg)

    def _due(self) -> float:
        """Seconds until the first held frame is due (0: due now; inf: none held); own confirmations that are due
        free their queue slots."""
        now = time.time()
        while self._confirms and (not self._hold or self._confirms[0] <= now):
            self._confirms.popleft()
            self._pending = max(0, self._pending - 1)
        if not self._rx:
            return math.inf
        return max(0.0, self._rx[0].timestamp - now) if self._hold else 0.0

    def _poll(self, timeout: float | None) -> can.Message | None:
        """The next frame whose end of frame has passed, within ``timeout`` s (None: wait as long as it takes)."""
        end = math.inf if timeout is None else time.time() + timeout
        while True:
            self._read(0.0)
            wait = self._due()
            if wait == 0.0:
                return self._rx.popleft()
            now = time.time()
            if now >= end:
                return None
            if wait <= SPIN_S and wait <= end - now:  # due in a moment: spin to it
                due = now + wait
                while time.time() < due:
                    pass
                continue
            left = min(wait - SPIN_S if wait < math.inf else wait, end - now, 0.5)
            self._read(left)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._read(0.0)  # take in confirmations; frames wait for recv()
        self._due()
        if self._pending >= self.tx_queue and timeout:
            end = time.time() + timeout
            while self._pending >= self.tx_queue and (left := end - time.time()) > 0:
                nxt = self._confirms[0] - time.time() if self._confirms else left
                self._read(min(left, max(0.0, nxt)))
                self._due()
        if self._pending >= self.tx_queue:
            raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
        if msg.is_fd or msg.is_error_frame:
            raise can.CanOperationError("the emulated bus carries classic data and remote frames only")
        flags = (_EXT if msg.is_extended_id else 0) | (_RTR if msg.is_remote_frame else 0)
        try:
            self._sock.sendall(_pack(b"T", msg.timestamp or 0.0, msg.arbitration_id, flags, msg.dlc, bytes(msg.data))
                               + _SENT.pack(time.time()))
        except OSError as exc:
            raise can.CanOperationError(f"the emulated bus process has gone ({exc.strerror})") from None
        self._pending += 1

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self._poll(timeout), False

    def _matches_filters(self, msg: can.Message) -> bool:
        """Error frames pass whatever the ID filters say, as on SocketCAN (its error mask decides, not the filters)."""
        return msg.is_error_frame or super()._matches_filters(msg)

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return [{"interface": "emulated", "channel": DEFAULT_CHANNEL}]


class _Client:
    def __init__(self, sock: socket.socket) -> None:
        self.sock, self.name, self.clock, self.berr = sock, "", 0.0, False


class BusServer:
    """The bus process: a :class:`Wire`, its clients, and what it measured."""

    def __init__(self, channel: str = DEFAULT_CHANNEL, bitrate: int = 1_000_000, tx_queue: int = 10,
                 restart_ms: float = 100.0, mode: str = "realtime", timeline: Path | None = None,
                 faults: list[dict[str, Any]] | None = None, fault_log: Path | None = None, seed: int = 0) -> None:
        if mode not in ("realtime", "virtual"):
            raise ValueError(f"mode must be realtime or virtual, got {mode!r}")
        self.channel, self.mode = channel, mode
        self.wire = Wire(bitrate, tx_queue, restart_ms, seed)
        self.faults = [dict(f, active=False) for f in faults or []]
        for f in self.faults:
            if f["kind"] == "biterror":
                f["obj"] = BitErrors(f.get("p", 0.0), f.get("burst", 0), frozenset(f.get("ids", ())),
                                     frozenset(f.get("nodes", ())), enabled=False)
                self.wire.bit_errors.append(f["obj"])
        self.fault_log = open(fault_log, "a", buffering=1) if fault_log and self.faults else None  # noqa: SIM115
        self.sim_time = 0.0  # the latest simulated time a sender stamped a frame with
        self.bitrate = bitrate
        self.listen = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self.listen.bind(address(channel))
        except OSError:
            self.listen.close()
            raise OSError(f"an emulated CAN bus {channel!r} is already running") from None
        self.listen.listen(64)
        self.sel = selectors.SelectSelector()  # select(2) sleeps to the microsecond; epoll and poll round up to 1 ms
        self.sel.register(self.listen, selectors.EVENT_READ)
        self.clients: dict[socket.socket, _Client] = {}
        self.by_name: dict[str, _Client] = {}
        self.timeline = open(timeline, "w") if timeline else None  # noqa: SIM115 - closed in close()
        if self.timeline:
            self.timeline.write("start_s,end_s,node,id,extended,remote,dlc,bits,attempt,outcome,contenders\n")
        self.stopping = False
        self.frames = 0
        self.latency = Distribution()  # a frame's time from reaching the bus to its end of frame [s]
        self.arbitration = Distribution()  # ... to winning arbitration (queueing behind others included) [s]
        self._lat: list[float] = []  # samples not yet in the distributions (added in blocks: cheap per frame)
        self._arb: list[float] = []
        self.t0 = time.time()  # the start of a real-time run's elapsed time

    # -- clients ------------------------------------------------------------
    def _accept(self) -> None:
        sock, _ = self.listen.accept()
        self.clients[sock] = _Client(sock)
        self.sel.register(sock, selectors.EVENT_READ)

    def _drop(self, c: _Client) -> None:
        self.sel.unregister(c.sock)
        c.sock.close()
        self.clients.pop(c.sock, None)
        if self.by_name.get(c.name) is c:
            del self.by_name[c.name]
            self.wire.detach(c.name)

    def _read(self, c: _Client) -> None:
        """Take in every packet the client has queued (a node's Feedback1 and Feedback2 come back to back: taken
        in together, they reach the wire and their receivers in one pass)."""
        flags = 0
        while True:
            try:
                packet = c.sock.recv(4096, flags)
            except BlockingIOError:
                return
            except OSError:
                packet = b""
            if not packet:
                self._drop(c)
                return
            self._packet(c, packet)
            flags = socket.MSG_DONTWAIT

    def _packet(self, c: _Client, packet: bytes) -> None:
        kind = packet[:1]
        if kind == b"H":
            hello = json.loads(packet[1:])
            name, n = hello["node"], 1
            while hello["node"] in self.by_name:  # names are unique on the wire
                n += 1
                hello["node"] = f"{name}-{n}"
            c.name, c.berr = hello["node"], bool(hello.get("berr_reporting"))
            self.by_name[c.name] = c
            self.wire.attach(c.name, bool(hello.get("listen_only")))
            c.sock.sendall(b"W" + json.dumps({"node": c.name, "bitrate": self.bitrate, "tx_queue": self.wire.tx_queue,
                                              "mode": self.mode}).encode())
        elif kind == b"T" and c.name:
            t, can_id, flags, dlc, data = _FRAME.unpack_from(packet, 1)
            self.sim_time = max(self.sim_time, t)
            if self.mode == "realtime":  # queued when the client sent it (same host clock), not when this process woke
                sent = _SENT.unpack_from(packet, 1 + _FRAME.size)[0] if len(packet) >= 1 + _FRAME.size + _SENT.size else 0.0
                now = time.time()
                ready = min(now, sent) if sent > 0 else now
            else:
                ready = max(t, c.clock)
            frame = WireFrame(c.name, can_id, bool(flags & _EXT), bool(flags & _RTR), dlc,
                              b"" if flags & _RTR else data[:dlc], ready=ready)
            if not self.wire.submit(frame):  # the client counts its own queue; a full one here is its mistake
                c.sock.sendall(b"C")

    def _send(self, name: str, packet: bytes) -> None:
        c = self.by_name.get(name)
        if c is None:
            return
        try:
            c.sock.send(packet, socket.MSG_DONTWAIT)
        except OSError:  # a client that does not read fills its socket: it loses frames, as a controller's full RX FIFO
            node = self.wire.nodes.get(c.name)
            if node is not None:
                node.stats["rx_overflow"] += 1

    def _dispatch(self, events: list[WireEvent]) -> None:
        for e in events:
            f = e.frame
            if e.kind == "timeline" and f is not None and e.info["outcome"] == "ok":
                self._arb.append(e.t - f.ready)
            if e.kind == "deliver" and f is not None:
                self.frames += 1
                self._lat.append(e.t - f.ready)
                if len(self._lat) >= 4096:
                    self._flush_stats()
                packet = _pack(b"R", e.t, f.can_id, (_EXT if f.extended else 0) | (_RTR if f.remote else 0), f.dlc, f.data)
                for name in e.to:
                    self._send(name, packet)
                    if self.mode == "virtual" and name in self.by_name:
                        self.by_name[name].clock = max(self.by_name[name].clock, e.t)
            elif e.kind == "confirm" and f is not None:  # the frame itself: a client may echo it (receive_own_messages)
                self._send(f.node, _pack(b"C", e.t, f.can_id, (_EXT if f.extended else 0) | (_RTR if f.remote else 0),
                                         f.dlc, f.data))
                if self.mode == "virtual" and f.node in self.by_name:
                    self.by_name[f.node].clock = max(self.by_name[f.node].clock, e.t)
            elif e.kind == "error":
                for name in e.to:
                    if not e.info.get("bus_error") or (name in self.by_name and self.by_name[name].berr):
                        self._send(name, _pack(b"R", e.t, e.error_id, _ERR, 8, e.error_data))
            elif e.kind == "state":
                for name in e.to:
                    self._send(name, b"S" + json.dumps(e.info).encode())
            if e.kind == "timeline" and self.timeline and f is not None:
                i = e.info
                self.timeline.write(f"{e.t:.9f},{i['end']:.9f},{f.node},{f.can_id},{int(f.extended)},{int(f.remote)},"
                                    f"{f.dlc},{i['bits']},{i['attempt']},{i['outcome']},{i['contenders']}\n")

    # -- the loop ------------------------------------------------------------
    def _apply_faults(self) -> None:
        """Start and end the wire's faults at the simulated time the senders stamp their frames with."""
        t, now = self.sim_time, (time.time() if self.mode == "realtime" else self.wire.idle_at)
        for f in self.faults:
            active = f["at"] <= t < f["until"]
            if f["kind"] == "disconnect" and f["node"] in self.wire.nodes:
                self.wire.nodes[f["node"]].connected = not active
            if active == f["active"]:
                continue
            f["active"] = active
            if f["kind"] == "biterror":
                f["obj"].enabled = active
            elif f["kind"] == "busload" and active:
                self.wire.add_load(f["id"], f["dlc"], 1.0 / f["rate"], at=now)
                f["load"] = self.wire.loads[-1]
            elif f["kind"] == "busload":
                f["load"]["until"] = now
            if self.fault_log:
                self.fault_log.write(json.dumps({"t_s": round(t, 6), "node": "bus", "fault": f["text"],
                                                 "detail": "started" if active else "ended"}) + "\n")

    def _advance(self) -> float:
        """Run the wire; returns how long select may wait for clients [s]."""
        if self.faults:
            self._apply_faults()
        if self.mode == "realtime":  # a frame's events go out when it starts; clients hold them to its end
            self._dispatch(self.wire.advance(time.time()) + self.wire.finish_current())
            nxt = self.wire.next_event()
            return 0.2 if nxt is None else min(0.2, max(0.0, nxt - time.time()))
        # virtual time: as fast as the frames come, but a frame nobody acknowledges is retried only VIRTUAL_RETRIES
        # times per millisecond of wall time, so a lone sender cannot run the clock away from its peers
        for _ in range(VIRTUAL_RETRIES):
            nxt = self.wire.next_event()
            if nxt is None or not self._busy():
                return 0.2
            self._dispatch(self.wire.advance(nxt))
        return 1e-3

    def _busy(self) -> bool:
        return self.wire.current is not None or any(n.queue for name, n in self.wire.nodes.items() if name in self.by_name)

    def serve(self, until: float = math.inf) -> None:
        """Serve until :meth:`stop` (or SIGTERM/SIGINT through :func:`main`) or the wall clock reaches ``until``."""
        while not self.stopping and time.time() < until:
            timeout = self._advance()
            for key, _ in self.sel.select(timeout):
                if key.fileobj is self.listen:
                    self._accept()
                else:
                    c = self.clients.get(key.fileobj)  # type: ignore[call-overload]
                    if c is not None:
                        self._read(c)

    def stop(self) -> None:
        self.stopping = True

    def _flush_stats(self) -> None:
        self.latency.add(np.array(self._lat))
        self.arbitration.add(np.array(self._arb))
        self._lat, self._arb = [], []

    def report(self) -> dict[str, Any]:
        """What the bus measured: load, per-node counters and states, each frame's time on the way."""
        self._flush_stats()
        elapsed = (time.time() - self.t0) if self.mode == "realtime" else self.wire.idle_at
        return {"channel": self.channel, "bitrate": self.bitrate, "mode": self.mode, "frames": self.frames,
                "wire_busy_s": round(self.wire.busy_s, 6), "elapsed_s": round(elapsed, 6),
                "load_pct": round(100.0 * self.wire.busy_s / elapsed, 2) if elapsed > 0 else None,
                "frame_latency_us": self.latency.summary_us(), "arbitration_delay_us": self.arbitration.summary_us(),
                "nodes": self.wire.counters()}

    def close(self) -> None:
        for c in list(self.clients.values()):
            c.sock.close()
        self.listen.close()
        if self.timeline:
            self.timeline.close()
        if self.fault_log:
            self.fault_log.close()


def main(argv: list[str] | None = None) -> int:
    """``delta-hil bus`` / ``python -m delta_hil.core.emulated``: run one emulated bus until SIGINT or SIGTERM."""
    ap = argparse.ArgumentParser(prog="delta-hil bus", description="An emulated classic CAN bus for python-can clients.")
    ap.add_argument("-c", "--channel", default=DEFAULT_CHANNEL, help=f"bus name (default {DEFAULT_CHANNEL})")
    ap.add_argument("-b", "--bitrate", type=int, default=1_000_000, help="bit/s (default 1000000)")
    ap.add_argument("--tx-queue", type=int, default=10, help="frames per node's transmit queue (default 10, like txqueuelen)")
    ap.add_argument("--restart-ms", type=float, default=100.0, help="bus-off recovery starts after this (0: never; default 100)")
    ap.add_argument("--mode", choices=("realtime", "virtual"), default="realtime")
    ap.add_argument("--timeline", help="CSV file: one row per transmission attempt")
    ap.add_argument("--report", help="JSON file written at the end: load, per-node counters and states, latency")
    ap.add_argument("--faults", help="JSON file: the wire's faults (written by delta-hil run from its --fault options)")
    ap.add_argument("--fault-log", help="JSON-lines file: when each wire fault started and ended")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="SCHED_FIFO priority (above the nodes': a starved bus delays every frame; 0 = off)")
    args = ap.parse_args(argv)
    try:
        faults = json.loads(Path(args.faults).read_text()) if args.faults else []
        server = BusServer(args.channel, args.bitrate, args.tx_queue, args.restart_ms, args.mode,
                           Path(args.timeline) if args.timeline else None, faults,
                           Path(args.fault_log) if args.fault_log else None)
    except (OSError, ValueError, KeyError) as exc:
        print(f"delta-hil bus: error: {exc}", file=sys.stderr)
        return 2
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda *_: server.stop())
    launcher = stop_with_launcher(signal.SIGHUP)  # the run's own bus ends with its launcher
    if launcher is not None and os.getppid() != launcher:
        server.stop()
    setup = enter_realtime("bus", args.rt_priority, pin=False, lock=args.rt_priority > 0)
    print(f"delta-hil bus: emulated CAN {args.channel!r} at {args.bitrate} bit/s ({args.mode}); "
          f"python-can: interface='emulated', channel={args.channel!r}; {setup.summary()}", flush=True)
    try:
        server.serve()
    finally:
        if args.report:
            Path(args.report).write_text(json.dumps(server.report(), indent=2) + "\n")
        server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
