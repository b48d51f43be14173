"""``emulated``: a python-can interface whose frames cross one bus process that models a classic CAN wire.

One bus process (:class:`BusServer`; ``delta-hil bus`` or ``python -m
delta_hil.bus.emulated``) owns a :class:`~delta_hil.bus.emulated.wire.Wire` and
serves any number of processes on this machine through a Unix socket in the
abstract namespace (``@delta-hil/bus/CHANNEL``: no file, nothing leaves the
host). Each client (:class:`EmulatedBus`, registered as python-can interface
``emulated``) is one controller on the wire, so the nodes, the launcher's
recorder, ``python -m can.logger -i emulated -c CHANNEL`` and ``can.viewer``
share one bus with bit timing, arbitration, ACK, error counters and bus-off.

- ``send()`` never blocks on the bus: the client counts its frames the wire
  has not confirmed yet; when ``tx_queue`` of them are pending it takes in the
  confirmations the bus has sent (the bus sends them at the latest when they
  free half the queue), and when it still looks full it asks the bus for those
  on their way (the bus hands a frame to its
  receivers before it confirms it to its sender), waits up to ``timeout``
  for one and then raises ``can.CanOperationError`` with errno ENOBUFS, as
  python-can's SocketCAN interface does when the kernel's queue is full. A
  send costs one system call; confirmations are read when the queue looks
  full and with the received frames.
- Received frames carry the time of their end of frame. Error events arrive
  as python-can error frames in SocketCAN's layout (see
  :mod:`delta_hil.bus.emulated.wire`); ``bus.state`` follows the node's error state.
- A client holds at most RX_HOLD_MAX frames for ``recv()``; one that never
  reads on a busy bus drops the newest beyond them and counts them in
  ``rx_overflow``, as a full receive queue does.
- ``receive_own_messages=True``: each frame the client sent comes back to it
  when the wire has sent it (end of frame, ``is_rx=False``), as SocketCAN's
  ``CAN_RAW_RECV_OWN_MSGS``.
- ``listen_only=True`` (a logger): it receives everything and never
  acknowledges, as a controller in listen-only mode. ``rx_batch_ms=N`` (a
  client that reads in batches, as the run's recorder): the bus may hold the
  frames for it up to N ms (at most 100) and send them together.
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
import signal
import socket
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import can

from delta_hil.bus.frame import FD, FilterMatch, Frame, flags_of, to_message
from delta_hil.system.compiled import choose
from delta_hil.system.rt import enter_realtime, stop_with_launcher

__all__ = ["EmulatedBus", "BusServer", "address", "main"]

_hub = choose("delta_hil.bus.emulated.server")  # the bus process's packets and server: compiled, or the source interpreted
BusServer, address, frame_error, record = _hub.BusServer, _hub.address, _hub.frame_error, _hub.record
FRAME, SENT, RECORD, RX_BUFFER, DEFAULT_CHANNEL = _hub.FRAME, _hub.SENT, _hub.RECORD, _hub.RX_BUFFER, _hub.DEFAULT_CHANNEL
EXT, RTR, ERR_FLAG, SYNC = _hub.EXT, _hub.RTR, _hub.ERR_FLAG, _hub.SYNC
SYNC_WAIT_S = 0.5  # the longest a client whose queue looks full waits for the bus's answer to its F [s]
SPIN_S = 200e-6  # a held frame due sooner than this is waited for by spinning (a timed sleep wakes 50-100 us late)
#: frames a client holds for recv() (taken in while it sends or reads its state, or not yet at their end of frame):
#: a client that never calls recv() on a busy bus would otherwise grow without bound; beyond, new frames are dropped
#: and counted in ``rx_overflow``, as a full socket receive queue drops them
RX_HOLD_MAX = 4096
_STATES = {"active": can.BusState.ACTIVE, "passive": can.BusState.PASSIVE, "bus_off": can.BusState.ERROR}


def _flag(value: Any) -> bool:
    """A boolean option that may come as text (python-can's --bus-kwargs, a config file)."""
    return value if isinstance(value, bool) else str(value).strip().lower() in ("1", "true", "yes", "on")


class EmulatedBus(can.BusABC):
    """A client of the emulated bus: one CAN controller on its wire."""

    def __init__(self, channel: Any = DEFAULT_CHANNEL, node: str | None = None, listen_only: bool = False,
                 berr_reporting: bool = False, bitrate: int | None = None, receive_own_messages: bool = False,
                 rx_batch_ms: float = 0.0, **kwargs: Any) -> None:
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
        greeting = b"H" + json.dumps({"node": name, "listen_only": _flag(listen_only), "berr_reporting": _flag(berr_reporting),
                                      "receive_own_messages": self._own, "rx_batch_ms": float(rx_batch_ms)}).encode()
        try:
            self._sock.sendall(greeting)
        except OSError:
            pass  # the bus closed the connection as it accepted it (it refused this process): its E packet says why
        try:
            reply = self._sock.recv(RX_BUFFER)
        except OSError as exc:  # closed with our hello unread: the reset is reported first, then the bus's E packet
            try:
                reply = self._sock.recv(RX_BUFFER, socket.MSG_DONTWAIT)
            except OSError:
                reply = b"E" + (exc.strerror or "").encode()
        if reply[:1] != b"W":
            self._sock.close()
            raise can.CanInitializationError(f"the emulated bus {channel!r} refused this client: "
                                             f"{reply[1:].decode(errors='replace') or 'no welcome'}")
        hello = json.loads(reply[1:])
        if bitrate is not None and int(bitrate) != hello["bitrate"]:
            self._sock.close()
            raise can.CanInitializationError(f"the emulated bus {channel!r} runs at {hello['bitrate']} bit/s, not {bitrate}")
        self.node, self.tx_queue, self.bitrate = hello["node"], hello["tx_queue"], hello["bitrate"]
        self._hold = hello["mode"] == "realtime"  # frames arrive early: held until their end of frame
        self._pending = 0
        self._confirms: deque[float] = deque()  # end times of own frames not yet done
        self._rx: deque[Frame] = deque()  # frames due or held, in order of their end of frame
        self.rx_overflow = 0  # frames dropped: RX_HOLD_MAX were held
        self._state = can.BusState.ACTIVE
        self.channel_info = f"emulated CAN {channel} at {self.bitrate} bit/s ({hello['mode']}), node {self.node}"
        self._channel = channel  # a received frame's channel, as SocketCAN's is its interface's name (one word in a candump log)
        super().__init__(channel, **kwargs)

    @property
    def state(self) -> can.BusState:
        self._drain()
        return self._state

    @state.setter
    def state(self, value: can.BusState) -> None:
        raise can.CanOperationError("the emulated bus's state follows its error counters; it cannot be set")

    def _handle(self, packet: bytes) -> None:
        """Take in one packet from the bus process: frames into the hold queue, confirmations, state."""
        if packet[:1] == b"E":
            raise can.CanOperationError(f"the emulated bus closed this connection: {packet[1:].decode(errors='replace')}")
        for at in range(0, len(packet) - RECORD + 1, RECORD):
            kind = packet[at:at + 1]
            t, can_id, flags, dlc, data = FRAME.unpack_from(packet, at + 1)
            if kind == b"R" or (kind == b"C" and self._own):  # a frame for recv(); an own one as sent, not received
                if len(self._rx) < RX_HOLD_MAX:
                    self._rx.append(Frame(can_id, dlc, b"" if flags & RTR else data[:dlc], t, bool(flags & EXT),
                                          bool(flags & RTR), bool(flags & ERR_FLAG), False, kind == b"R"))
                else:
                    self.rx_overflow += 1
            if kind == b"c":  # refused by the wire (a full queue): a slot freed, nothing sent
                self._confirms.append(0.0)
            elif kind == b"C":
                self._confirms.append(t)
            elif kind == b"S":
                self._state = _STATES[_hub.STATE_NAMES[can_id]]

    def _read(self, timeout: float) -> bytes | None:
        """Take in the next packet the bus process sent within ``timeout`` s (its frames into the hold queue) and
        return it; None when none came. One packet carries all the bus had for this client at once."""
        if not select.select([self._sock], [], [], max(0.0, timeout))[0]:  # select: microseconds, not poll's 1 ms
            return None
        try:
            packet = self._sock.recv(RX_BUFFER, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None
        except OSError as exc:
            raise can.CanOperationError(f"the emulated bus process has gone ({exc.strerror})") from None
        if not packet:
            raise can.CanOperationError("the emulated bus process has gone")
        self._handle(packet)
        return packet

    def _drain(self) -> None:
        """Take in every packet the bus has sent so far, without waiting (its frames wait for recv())."""
        while self._read(0.0):
            pass

    def _write(self, packet: bytes) -> None:
        try:
            self._sock.sendall(packet)
        except OSError as exc:
            raise can.CanOperationError(f"the emulated bus process has gone ({exc.strerror})") from None

    def _sync(self) -> None:
        """Take in every confirmation the bus has sent this client: it sends a frame's receivers their records
        before its sender's confirmation, so a queue that looks full may not be. Asked with an ``F``, the bus
        answers ``F`` after them."""
        self._write(SYNC)
        end = time.time() + SYNC_WAIT_S
        while (left := end - time.time()) > 0 and self._read(left) != SYNC:  # the answer holds no record
            pass
        self._due()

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

    def _poll(self, timeout: float | None) -> Frame | None:
        """The next frame whose end of frame has passed, within ``timeout`` s (None: wait as long as it takes).
        Frames already taken in come first (those still in the socket ended later): no system call for them."""
        end = math.inf if timeout is None else time.time() + timeout
        while True:
            wait = self._due()
            if wait == 0.0:
                return self._rx.popleft()
            now = time.time()
            if wait <= SPIN_S and wait <= end - now:  # due in a moment: spin to it
                due = now + wait
                while time.time() < due:
                    pass
                continue
            left = min(wait - SPIN_S if wait < math.inf else wait, end - now, 0.5)
            if not self._read(left) and time.time() >= end:
                return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.send_frame(msg.arbitration_id, flags_of(msg), msg.dlc, bytes(msg.data), msg.timestamp, timeout)

    def send_frame(self, arbitration_id: int, flags: int, dlc: int, data: bytes, timestamp: float,
                   timeout: float | None = None) -> None:
        """:meth:`send` of a frame given by its fields (:mod:`delta_hil.bus.frame`)."""
        self._due()
        if self._pending >= self.tx_queue:  # the confirmations the bus has sent free slots
            self._drain()
            self._due()
        if self._pending >= self.tx_queue:  # still full, or confirmations on their way: ask the bus
            self._sync()
        if self._pending >= self.tx_queue and timeout:
            end = time.time() + timeout
            while self._pending >= self.tx_queue and (left := end - time.time()) > 0:
                nxt = self._confirms[0] - time.time() if self._confirms else left
                self._read(min(left, max(0.0, nxt)))
                self._due()
        if self._pending >= self.tx_queue:
            raise can.CanOperationError("Failed to transmit: No buffer space available", errno.ENOBUFS)
        if flags & (FD | ERR_FLAG):
            raise can.CanOperationError("the emulated bus carries classic data and remote frames only")
        why = frame_error(arbitration_id, bool(flags & EXT), bool(flags & RTR), dlc, len(data))
        stamp = timestamp or 0.0
        if not why and not self._hold and not (math.isfinite(stamp) and stamp >= 0):
            why = f"a lockstep frame's timestamp is its simulated time, finite and >= 0 s; got {stamp}"
        if why:
            raise can.CanOperationError(why)
        packet = record(b"T", stamp, arbitration_id, flags & (EXT | RTR), dlc,
                         b"" if flags & RTR else data) + SENT.pack(time.time())
        self._write(packet)
        self._pending += 1

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        frame = self._poll(timeout)
        return (None if frame is None else to_message(frame, self._channel)), False

    def _matches_filters(self, msg: can.Message) -> bool:
        """Error frames pass whatever the ID filters say, as on SocketCAN (its error mask decides, not the filters)."""
        return msg.is_error_frame or super()._matches_filters(msg)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        self._match = FilterMatch(filters)  # recv_frame's test; recv() keeps python-can's own

    def recv_frame(self, timeout: float | None = None) -> Frame | None:
        """:meth:`recv` as a :class:`~delta_hil.bus.frame.Frame`: the same frames, filters and errors."""
        end = None if timeout is None else time.time() + timeout
        while True:
            frame = self._poll(None if end is None else max(0.0, end - time.time()))
            if frame is None:
                return None
            if frame.is_error_frame or self._match(frame.arbitration_id, frame.is_extended_id):
                return frame
            if end is not None and time.time() >= end:
                return None

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        """The buses running now: every bus process listens on ``address(channel)`` in the abstract namespace, which
        Linux lists in /proc/net/unix as ``@delta-hil/bus/CHANNEL`` (elsewhere: none found)."""
        prefix = "@" + address("").decode()[1:]
        try:
            with open("/proc/net/unix") as f:
                names = {line.split()[-1][len(prefix):] for line in f if line.split()[-1:] and line.split()[-1].startswith(prefix)}
        except OSError:
            return []
        return [{"interface": "emulated", "channel": name} for name in sorted(names)]


def group_id(group: str) -> int:
    """The group ID of ``group``, a group's name or number (ValueError naming what is accepted)."""
    import grp

    try:
        return grp.getgrgid(int(group)).gr_gid if group.strip().isdigit() else grp.getgrnam(group).gr_gid
    except (KeyError, OverflowError):
        raise ValueError(f"--allow-group {group!r}: no such group (accepted: a group's name or number from "
                         "/etc/group, `getent group`)") from None


def main(argv: list[str] | None = None) -> int:
    """``delta-hil bus`` / ``python -m delta_hil.bus.emulated``: run one emulated bus until SIGINT or SIGTERM."""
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
    ap.add_argument("--allow-group", metavar="GROUP",
                    help="also accept the processes of this group's members (a name or a number); without it the bus "
                         "accepts only its own user's processes (and root's)")
    ap.add_argument("--pin", action="store_true",
                    help="pin the bus process to the CPU a run's controller node is pinned to (the second allowed CPU)")
    args = ap.parse_args(argv)
    try:
        faults = json.loads(Path(args.faults).read_text()) if args.faults else []
        server = BusServer(args.channel, args.bitrate, args.tx_queue, args.restart_ms, args.mode,
                           Path(args.timeline) if args.timeline else None, faults,
                           Path(args.fault_log) if args.fault_log else None,
                           allow_gid=group_id(args.allow_group) if args.allow_group is not None else None)
    except (OSError, ValueError, KeyError) as exc:
        print(f"delta-hil bus: error: {exc}", file=sys.stderr)
        return 2
    server.stop_on_signals((signal.SIGINT, signal.SIGTERM, signal.SIGHUP))
    launcher = stop_with_launcher(signal.SIGHUP)  # the run's own bus ends with its launcher
    if launcher is not None and os.getppid() != launcher:
        server.stop()
    setup = enter_realtime("bus", args.rt_priority, pin=args.pin, lock=args.rt_priority > 0)
    print(f"delta-hil bus: emulated CAN {args.channel!r} at {args.bitrate} bit/s ({args.mode}); "
          f"python-can: interface='emulated', channel={args.channel!r}; {setup.summary()}", flush=True)
    try:
        server.serve()
    finally:
        if args.report:
            Path(args.report).write_text(json.dumps({**server.report(), "realtime": setup.as_dict()}, indent=2) + "\n")
        server.close()
    return 0

