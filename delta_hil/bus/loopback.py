"""``udp_loopback``: a python-can interface for a cross-process bus that never leaves the host.

python-can's ``udp_multicast`` joins its group on INADDR_ANY and sends through
the default multicast route, i.e. out of the machine's real network interface.
This interface reuses its message packing and receive path but creates the
socket itself, pinned to loopback from the first system call on:

- receive: bound to the group address, joined with ``IP_ADD_MEMBERSHIP`` on
  interface 127.0.0.1 (never on INADDR_ANY, not even briefly);
- send: from a socket bound to 127.0.0.1, ``IP_MULTICAST_IF = 127.0.0.1``,
  TTL 0 (host-local), loopback on.

Registered through the ``can.interface`` entry point, so every python-can
tool can use it, e.g. ``python -m can.logger -i udp_loopback -c 239.255.74.1:43114``.
The channel is ``GROUP[:PORT]`` (IPv4 multicast group, default port 43114);
``port`` may also be given as a keyword (``--bus-kwargs port=...``).

Like udp_multicast it has no arbitration and no delivery guarantee; it is a
1 kHz HIL transport, not a load tester (see the platform notes). Filters are
applied in user space. A datagram is a frame as python-can's ``udp_multicast``
packs it (msgpack); :meth:`LoopbackBus.recv_frame` and
:meth:`LoopbackBus.send_frame` read and write the same datagrams without a
:class:`can.Message` (:mod:`delta_hil.bus.frame`).
"""
from __future__ import annotations

import ctypes
import socket
import struct
import sys
import time
from typing import Any

import can
import msgpack
from can import CanProtocol
from can.interfaces.udp_multicast.bus import GeneralPurposeUdpMulticastBus, UdpMulticastBus
from can.interfaces.udp_multicast.utils import unpack_message

from delta_hil.bus.frame import EXT, FD, RTR, FilterMatch, Frame

__all__ = ["LoopbackBus", "DEFAULT_GROUP", "DEFAULT_PORT", "parse_channel"]

DEFAULT_GROUP = "239.255.74.1"
DEFAULT_PORT = 43114
LOOPBACK = "127.0.0.1"
SO_TIMESTAMPNS = 35
SO_ATTACH_FILTER = 26
#: classic BPF (linux/filter.h): load a half-word at an absolute offset, jump if equal to k, return k
_BPF_LDH_ABS, _BPF_JEQ_K, _BPF_RET_K = 0x28, 0x15, 0x06


def parse_channel(channel: Any, port: int | None = None) -> tuple[str, int]:
    """(group, port) from ``GROUP[:PORT]``; ValueError naming what is accepted on bad input."""
    text = str(channel) if channel not in (None, "") else DEFAULT_GROUP
    group, _, port_text = text.partition(":")
    try:
        p = int(port_text) if port_text else int(port) if port is not None else DEFAULT_PORT
        packed = socket.inet_aton(group)
    except (ValueError, OSError):
        raise ValueError(f"udp_loopback channel must be an IPv4 multicast group[:port], got {text!r}") from None
    if not (224 <= packed[0] <= 239) or not (1 <= p <= 65535):
        raise ValueError(f"udp_loopback channel must be an IPv4 multicast group (224.0.0.0/4)[:port 1-65535], got {text!r}")
    return group, p


class _LoopbackMulticast(GeneralPurposeUdpMulticastBus):
    """python-can's send/receive handler with a socket that only ever touches loopback."""

    def _create_socket(self, address_family: socket.AddressFamily) -> socket.socket:
        if address_family != socket.AF_INET:
            raise OSError("udp_loopback is IPv4 only")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(LOOPBACK))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("@I", 0))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            try:
                sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                self.timestamp_nanosecond = True
            except OSError:
                self.timestamp_nanosecond = False
            sock.bind((self.group, self.port))
            mreq = socket.inet_aton(self.group) + socket.inet_aton(LOOPBACK)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            return sock
        except OSError:
            sock.close()
            raise


def _pack(timestamp: float, arbitration_id: int, extended: bool, remote: bool, error: bool, channel: Any, dlc: int,
          data: bytes | bytearray, fd: bool, brs: bool, esi: bool) -> bytes:
    """A frame's datagram: python-can's ``udp_multicast.utils.pack_message``, field for field and byte for byte."""
    return msgpack.packb({"timestamp": timestamp, "arbitration_id": arbitration_id, "is_extended_id": extended,
                          "is_remote_frame": remote, "is_error_frame": error, "channel": channel, "dlc": dlc, "data": data,
                          "is_fd": fd, "bitrate_switch": brs, "error_state_indicator": esi}, use_bin_type=True)


def _drop_from_port(sock: socket.socket, port: int) -> bool:
    """Have the kernel drop, before they are queued, the datagrams that ``sock`` receives from source port ``port``
    (a socket filter: offset 0 of what a UDP socket's filter sees is its UDP header, whose first half-word is the
    source port). True when it took; False off Linux (the option's number is Linux's) or where the kernel refuses
    it: the receive path then drops them itself."""
    if not sys.platform.startswith("linux"):
        return False
    program = ((_BPF_LDH_ABS, 0, 0, 0), (_BPF_JEQ_K, 0, 1, port), (_BPF_RET_K, 0, 0, 0), (_BPF_RET_K, 0, 0, 0xFFFFFFFF))
    code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *op) for op in program))
    try:  # the kernel copies the program: the buffer need not outlive the call
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, struct.pack("HP", len(program), ctypes.addressof(code)))
    except OSError:
        return False
    return True


def _sender_socket() -> socket.socket:
    """An unbound UDP socket that sends to multicast groups through loopback only, TTL 0."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(LOOPBACK))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("@I", 0))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        sock.bind((LOOPBACK, 0))
    except OSError:
        sock.close()
        raise
    return sock


class LoopbackBus(UdpMulticastBus):
    """A python-can bus over IPv4 multicast pinned to the loopback interface (classic CAN frames).

    Frames are sent from a second, unbound socket of this bus, so the bus can
    recognise its own datagrams by their source port and drop them before
    unpacking: a CAN controller does not receive its own frames either. On
    Linux a socket filter on the receive socket drops them in the kernel, before
    they are queued (:attr:`own_frames_dropped_in_kernel`); the receive path
    checks the port all the same.
    """

    def __init__(self, channel: Any = None, port: int | None = None, receive_own_messages: bool = False,
                 fd: bool = False, receive_buffer_bytes: int | None = None, **kwargs: Any) -> None:
        try:
            group, p = parse_channel(channel, port)
        except ValueError as exc:
            raise can.CanInitializationError(str(exc)) from None
        if receive_own_messages:
            raise can.CanInterfaceNotImplementedError("udp_loopback cannot receive its own messages")
        kwargs.pop("bitrate", None)  # no bit timing on a datagram bus; accepted for tool compatibility
        can.BusABC.__init__(self, f"{group}:{p}", **kwargs)
        self._multicast = _LoopbackMulticast(group, p, hop_limit=0)
        if receive_buffer_bytes:  # a recorder that drains in batches needs room (capped by net.core.rmem_max)
            self._multicast._socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(receive_buffer_bytes))
        self._tx = _sender_socket()
        self._tx_destination = (group, p)
        self._own_port = self._tx.getsockname()[1]
        #: the kernel drops this bus's own datagrams (no receive, no wake-up for them); else the receive path does
        self.own_frames_dropped_in_kernel = _drop_from_port(self._multicast._socket, self._own_port)
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self.channel_info = f"udp_loopback {group}:{p} on {LOOPBACK}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd and self._can_protocol is not CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        self._put(_pack(msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame,
                        msg.channel, msg.dlc, msg.data, msg.is_fd, msg.bitrate_switch, msg.error_state_indicator))

    def send_frame(self, arbitration_id: int, flags: int, dlc: int, data: bytes, timestamp: float,
                   timeout: float | None = None) -> None:
        """:meth:`send` of a classic data or remote frame given by its fields (:mod:`delta_hil.bus.frame`): the same
        datagram as of the Message with these fields."""
        if flags & FD:
            raise can.CanOperationError("send_frame sends classic frames; send a CAN FD frame as a Message")
        self._put(_pack(timestamp, arbitration_id, bool(flags & EXT), bool(flags & RTR), False, None, dlc, data,
                        False, False, False))

    def _put(self, packet: bytes) -> None:
        try:
            self._tx.sendto(packet, self._tx_destination)
        except OSError as error:
            raise can.CanOperationError(f"failed to send via socket: {error}") from error

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        self._match = FilterMatch(filters)  # recv_frame's test; recv() keeps python-can's own

    def _next(self, end: float | None) -> tuple[bytes, float] | None:
        """The next datagram another socket sent (payload, kernel receive time) before perf_counter() reaches ``end``
        (None: wait as long as it takes)."""
        while True:
            result = self._read() or self._wait_and_read(end)
            if not result:
                return None
            data, sender, timestamp = result
            if sender[1] != self._own_port:
                return data, timestamp
            if end is not None and time.perf_counter() >= end:
                return None

    def _message(self, data: bytes, timestamp: float) -> can.Message | None:
        """python-can's Message of a datagram (CanOperationError when it is none; None for CAN FD on a classic bus)."""
        try:
            msg = unpack_message(data, replace={"timestamp": timestamp}, check=True)
        except Exception as exception:
            raise can.CanOperationError("could not unpack received message") from exception
        if msg.is_fd and self._can_protocol is not CanProtocol.CAN_FD:
            return None
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        got = self._next(None if timeout is None else time.perf_counter() + timeout)
        return (None, False) if got is None else (self._message(*got), False)

    def recv_frame(self, timeout: float | None = None) -> Frame | None:
        """:meth:`recv` as a :class:`~delta_hil.bus.frame.Frame`: the same frames, filters and errors.

        A datagram as this interface or python-can's ``udp_multicast`` writes a classic data frame is read field by
        field; any other (a remote, error or FD frame, another sender's layout, a malformed one) goes through
        python-can's own unpacking and checks, as in :meth:`recv`."""
        end = None if timeout is None else time.perf_counter() + timeout
        while True:
            got = self._next(end)
            if got is None:
                return None
            frame = self._frame(*got)
            if frame is not None and self._match(frame.arbitration_id, frame.is_extended_id):
                return frame
            if end is not None and time.perf_counter() >= end:
                return None

    def _frame(self, data: bytes, timestamp: float) -> Frame | None:
        try:
            d = msgpack.unpackb(data, raw=False)
        except Exception as exception:
            raise can.CanOperationError("could not unpack received message") from exception
        if type(d) is dict and len(d) == 11:
            aid, ext, payload, dlc = d.get("arbitration_id"), d.get("is_extended_id"), d.get("data"), d.get("dlc")
            if (type(aid) is int and type(ext) is bool and type(payload) is bytes and type(dlc) is int
                    and d.get("is_remote_frame") is False and d.get("is_error_frame") is False and d.get("is_fd") is False
                    and d.get("bitrate_switch") is False and d.get("error_state_indicator") is False
                    and "timestamp" in d and "channel" in d
                    and 0 <= aid <= (0x1FFFFFFF if ext else 0x7FF) and dlc == len(payload) <= 8):
                return Frame(aid, dlc, payload, timestamp, ext)
        msg = self._message(data, timestamp)
        return None if msg is None else Frame.of(msg)

    def _read(self) -> tuple[bytes, Any, float] | None:
        """One queued datagram (data, sender, kernel receive time) without waiting, or None.

        python-can's handler selects before every read; a node woken for a frame and the recorder draining a
        batch find it queued, and the select costs as much as the read (docs/timing.md, "Lockstep speed")."""
        m = self._multicast
        try:
            data, ancillary, _flags, sender = m._socket.recvmsg(m.max_buffer, m.received_ancillary_buffer_size,
                                                                 socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            raise can.CanOperationError(f"failed to receive via socket: {exc}") from exc
        if m.timestamp_nanosecond and len(ancillary) == 1 and ancillary[0][1] == SO_TIMESTAMPNS:
            seconds, nanoseconds = struct.unpack(m.received_timestamp_struct, ancillary[0][2])
            return data, sender, seconds + nanoseconds * 1e-9
        return data, sender, time.time()

    def _wait_and_read(self, end: float | None) -> tuple[bytes, Any, float] | None:
        """Wait until ``end`` (perf_counter; None: forever) through python-can's handler."""
        timeout = None if end is None else max(0.0, end - time.perf_counter())
        return self._multicast.recv(timeout) if timeout != 0.0 else None

    def shutdown(self) -> None:
        super().shutdown()
        self._tx.close()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return [{"interface": "udp_loopback", "channel": f"{DEFAULT_GROUP}:{DEFAULT_PORT}"}]
