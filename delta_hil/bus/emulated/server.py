"""The emulated bus process: its packets and its server (:class:`BusServer`), the wire's clients on one socket.

One module, kept whole on purpose: its compiled functions and classes call one another
as C, which across modules would take a ``.pxd`` and a cimport for each, and a module is
the unit Cython compiles and the tests compare with its interpreted source.

:mod:`delta_hil.bus.emulated.client` is the python-can side (the client, and the
``delta-hil bus`` command that runs this server). The server owns a
:class:`~delta_hil.bus.emulated.wire.Wire`; each connection on its Unix socket in the
abstract namespace is one node on the wire.

A process of another user is refused as it connects (an ``E`` packet saying why,
a line on stderr, a count by uid in the report), unless its groups include the
one the bus was told to allow: any local user can see the bus's address.
Every byte a client sends is checked before it reaches the wire: a packet that
breaks the protocol (a hello that is not the JSON object below, a second hello,
a packet of an unknown kind or length) closes that connection with an ``E``
packet saying why and a line on the bus's stderr; a well-formed frame the wire
cannot carry (an ID that does not fit its format, a DLC above 8, a lockstep
timestamp that is not finite or runs away) is refused with a ``c`` record and
counted in the report under the client's node, and the client stays. The bus
never waits for a client: it sends without blocking, and a client that does not
read loses frames as a controller with a full receive FIFO (counted); one whose
receive queue stays full for DEAF_DROP_S (it reads nothing at all) is dropped,
and its node leaves the wire.

Written in Cython's pure Python mode, as :mod:`delta_hil.bus.emulated.wire`: compiled
at install, the same file interpreted with ``DELTA_HIL_COMPILED=0``. Compiled,
its I/O is C (sysio.pxd): epoll_wait, ppoll, recv, send and ioctl on the
sockets' file descriptors, each packet read into one buffer, records built in
place, timeline rows printed digit by digit into a buffer that is written when
full, the wall clock read with clock_gettime; interpreted, the same functions go through the socket, select,
fcntl, struct and time modules (and where the host is big-endian, the packets'
little-endian fields are read and built with struct even compiled). The bytes
on the sockets and in the timeline are the same either way.
"""
from __future__ import annotations

import array
import fcntl
import json
import math
import os
import select
import signal
import socket
import struct
import sys
import termios
import time
from pathlib import Path
from typing import Any

import cython

from delta_hil.system.compiled import choose
from delta_hil.system.stats import Distribution

_wire = choose("delta_hil.bus.emulated.wire")  # compiled, or the same source interpreted: what the cimports below find
# the wire's classes as C types (delta_hil/bus/emulated/wire.pxd): compiled, the server reads frames and events and calls the
# wire without Python attribute lookups; interpreted, these are the classes of the module chosen above
from cython.cimports.delta_hil.bus.emulated.wire import Wire, WireEvent, WireFrame, new_frame  # noqa: E402
from cython.cimports.delta_hil.bus.emulated.wire import frame_error as _frame_error  # noqa: E402

if cython.compiled:  # the C side of the I/O; interpreted, the branches that use these names never run
    from cython.cimports.cpython.bytes import PyBytes_AS_STRING, PyBytes_FromStringAndSize
    from cython.cimports.cpython.unicode import PyUnicode_AsUTF8AndSize
    from cython.cimports.delta_hil.bus.emulated.sysio import (
        C_CLOCK_REALTIME,
        C_FIONREAD,
        C_MSG_DONTWAIT,
        C_MSG_NOSIGNAL,
        C_POLLIN,
        EWOULDBLOCK,
        c_clock_gettime,
        c_epoll_wait,
        c_ioctl,
        c_ppoll,
        c_recv,
        c_send,
        epoll_event,
        pollfd,
        timespec,
    )
    from cython.cimports.libc.errno import EAGAIN, EINTR, errno
    from cython.cimports.libc.math import ceil, floor, isfinite, signbit
    from cython.cimports.libc.string import memcpy, memset

BitErrors, frame_error = _wire.BitErrors, _wire.frame_error

__all__ = ["BusServer", "address", "frame_error", "record", "DEFAULT_CHANNEL", "RECORD", "TRANSMIT", "FRAME", "SENT",
           "RX_BUFFER", "EXT", "RTR", "ERR_FLAG", "STATE_NAMES", "COMPILED", "DEAF_DROP_S", "SYNC", "fixed9"]

#: True in the extension module, False where this source is interpreted
COMPILED: bool = cython.compiled
#: compiled on a little-endian host: packets are read and built with C (their fields are little-endian)
FAST = cython.declare(cython.bint, cython.compiled and sys.byteorder == "little")

# The packets on the bus process's socket (SOCK_SEQPACKET: one send, one packet). To the bus: ``H`` + a JSON hello
# (once, first), ``T`` + a record + the sender's wall-clock send time (a frame to send), ``F`` alone (its queue looks
# full: answer when what the bus had for it has gone). From the bus: ``W`` + a JSON welcome (once), ``E`` + a line of
# text (why the bus closes this connection), ``F`` alone (the answer to an ``F``), and packets of one or more records
# of RECORD bytes each: ``R`` a received frame, ``C`` the client's own frame sent (a transmit slot freed), ``c`` its
# frame refused (a slot freed, nothing sent), ``S`` its error state changed (the state's number in the ID field).
FRAME = struct.Struct("<dIBB8s")  # time [s], CAN ID, flags, DLC, data
SENT = struct.Struct("<d")  # a transmit request's wall-clock send time [s], after the frame
RECORD = 1 + FRAME.size
TRANSMIT = RECORD + SENT.size
HELLO_MAX = 1024  # bytes of a hello's JSON
SO_PEERGROUPS = getattr(socket, "SO_PEERGROUPS", 59)  # Linux >= 4.13 (<asm-generic/socket.h>); the socket module may not name it
PEER_GROUPS_MAX = 256  # supplementary groups read of a peer (Linux's NGROUPS_MAX is 65536; a longer list counts as none)
NAME_MAX = 64  # characters of a node's name
BATCH = 128  # records in one packet from the bus (RECORD x BATCH stays under the clients' receive buffer)
EPOLL_EVENTS = 64  # ready sockets taken from one epoll_wait
TIMELINE_BUFFER = 4096  # bytes of timeline rows gathered and written in one call
RX_BUFFER = 4096
EXT, RTR, ERR_FLAG = 1, 2, 4  # a record's flags: extended ID, remote frame, error frame
STATE_NAMES = ("active", "passive", "bus_off")
DEFAULT_CHANNEL = "hil0"
VIRTUAL_RETRIES = 64
#: the longest a client may let the bus hold its records (``rx_batch_ms``: it reads in batches, as a logger) [ms]
RX_BATCH_MAX_MS = 100
#: real time: a send time older than this or in the future (another clock) is replaced by the bus's reading time
SENT_WINDOW_S = 0.1
#: lockstep: a frame stamped further than this ahead of the wire's time is refused (a clock that ran away)
VIRTUAL_AHEAD_S = 10.0
#: a client whose receive queue has stayed full this long (wall time: it reads nothing) is dropped [s]
DEAF_DROP_S = 1.0
#: the bus's answer to a client's ``F``, a packet of its own after the records it had for the client
SYNC = b"F"
#: a client's confirmations alone (no frame, state or refusal for it) wait this long for its next such record, which
#: they then join: a send to a client that sleeps in select wakes it, and one that only waits for its peer's answer
#: would wake for nothing twice a tick. They go at once when they free half its transmit queue (a client that only
#: sends), when the client asks with an ``F`` (its queue looks full) and when it echoes its own frames
#: (receive_own_messages) [wall s]
CONFIRM_HOLD_S = 0.02
# the same as C constants for the server's passes (compiled, a module's Python constant is a dictionary lookup and a
# boxed value at each use)
_EXT = cython.declare(cython.int, EXT)
_RTR = cython.declare(cython.int, RTR)
_ERR_FLAG = cython.declare(cython.int, ERR_FLAG)
_BATCH = cython.declare(cython.Py_ssize_t, BATCH)
_TRANSMIT = cython.declare(cython.Py_ssize_t, TRANSMIT)
_EPOLL_EVENTS = cython.declare(cython.int, EPOLL_EVENTS)
# a timeline row's bytes beside its node's name and outcome: two times, five integers, two flags, commas, newline
_ROW_FIXED = cython.declare(cython.Py_ssize_t, 2 * 28 + 5 * 20 + 2 + 10 + 1)
_RETRIES = cython.declare(cython.int, VIRTUAL_RETRIES)
_WINDOW = cython.declare(cython.double, SENT_WINDOW_S)
_AHEAD = cython.declare(cython.double, VIRTUAL_AHEAD_S)
_DEAF = cython.declare(cython.double, DEAF_DROP_S)
_BLOCK = cython.declare(cython.Py_ssize_t, Distribution.BLOCK)
INF = cython.declare(cython.double, math.inf)


def address(channel: str) -> bytes:
    """The bus process's socket: abstract namespace, never a file."""
    return b"\0delta-hil/bus/" + str(channel).encode()


@cython.ccall
def record(kind: bytes, t: cython.double, can_id: cython.ulonglong, flags: cython.int, dlc: cython.int,
           data: bytes) -> bytes:
    """One record of RECORD bytes: its kind, then FRAME (data padded to 8 bytes, or cut to 8)."""
    rec: bytes
    q: cython.p_char
    id32: cython.uint = can_id
    if FAST:
        rec = PyBytes_FromStringAndSize(cython.NULL, RECORD)
        q = PyBytes_AS_STRING(rec)
        q[0] = kind[0]
        memcpy(q + 1, cython.address(t), 8)
        memcpy(q + 9, cython.address(id32), 4)
        q[13], q[14] = flags, dlc
        memset(q + 15, 0, 8)
        memcpy(q + 15, cython.cast(cython.p_char, data), min(len(data), 8))
        return rec
    return kind + FRAME.pack(t, can_id, flags, dlc, data.ljust(8, b"\0"))


@cython.cfunc
@cython.inline
def _now() -> cython.double:
    """The wall clock [s], as time.time() reads it (compiled: clock_gettime(CLOCK_REALTIME), no Python call)."""
    if not cython.compiled:
        return time.time()
    ts = cython.declare(timespec)
    c_clock_gettime(C_CLOCK_REALTIME, cython.address(ts))
    return cython.cast(cython.double, ts.tv_sec * 1_000_000_000 + ts.tv_nsec) / 1e9


@cython.cfunc
@cython.inline
def _finite(x: cython.double) -> cython.bint:
    """math.isfinite(x) (compiled: C's isfinite, no Python call)."""
    if not cython.compiled:
        return math.isfinite(x)
    return isfinite(x)


@cython.cfunc
@cython.exceptval(check=False)
def _decimal(q: cython.p_char, v: cython.ulonglong, end: cython.char) -> cython.int:
    """Write v in decimal at q, as ``str(v)`` prints it, then ``end`` (at most 21 bytes, not NUL-terminated): the
    characters written. The timeline's integers are counts, flags and identifiers, none negative."""
    digits = cython.declare(cython.char[20])
    k: cython.int = 0
    i: cython.int = 0
    while True:  # least significant digit first
        digits[k] = 48 + v % 10
        v //= 10
        k += 1
        if v == 0:
            break
    while k > 0:
        k -= 1
        q[i] = digits[k]
        i += 1
    q[i] = end
    return i + 1


@cython.cfunc
@cython.exceptval(check=False)
def _fixed9(q: cython.p_char, x: cython.double) -> cython.int:
    """Write x at q as ``f"{x:.9f}"`` prints it (at most 27 bytes, NUL-terminated), from whole nanoseconds: the
    characters written, or -1 where that cannot be sure of the rounding (x negative, -0.0, not below 2**53, or
    its nanoseconds within 1e-6 of a half), for the caller to print it the slow way. floor(x) and x - floor(x) are
    exact, and the fraction's nanoseconds are within 1.2e-7 of their true value, so away from a half they round
    as the exact value does."""
    sec: cython.double
    ns: cython.double
    whole: cython.longlong
    n: cython.longlong
    k: cython.int
    i: cython.int
    if not (0.0 <= x < 9007199254740992.0) or signbit(x):
        return -1
    sec = floor(x)
    ns = (x - sec) * 1e9
    n = cython.cast(cython.longlong, floor(ns))
    if -1e-6 < ns - n - 0.5 < 1e-6:
        return -1
    if ns - n > 0.5:
        n += 1
    whole = cython.cast(cython.longlong, sec)
    if n == 1_000_000_000:
        whole, n = whole + 1, 0
    i = _decimal(q, whole, 46) - 1  # the seconds and "."; i: where the "." is
    for k in range(9, 0, -1):
        q[i + k] = 48 + n % 10
        n //= 10
    q[i + 10] = 0
    return i + 10


@cython.cfunc
@cython.exceptval(check=False)
def _text(q: cython.p_char, s: str, end: cython.char) -> cython.int:
    """Write s's UTF-8 at q, then ``end`` (not NUL-terminated): the bytes written."""
    n: cython.Py_ssize_t = 0
    u: cython.p_const_char = PyUnicode_AsUTF8AndSize(s, cython.address(n))
    memcpy(q, u, n)
    q[n] = end
    return cython.cast(cython.int, n + 1)


@cython.ccall
def fixed9(x: cython.double) -> str:
    """``f"{x:.9f}"``, as the timeline's rows print their times (compiled: from whole nanoseconds, see _fixed9)."""
    q = cython.declare(cython.char[32])
    n: cython.int
    if cython.compiled:
        n = _fixed9(q, x)
        if n >= 0:
            return q[:n].decode("ascii")
    return f"{x:.9f}"


@cython.cclass
class Client:
    """One connection to the bus process: its node's name once it said hello, its clock (lockstep), the records
    waiting to go to it, and what it sent that the bus refused."""

    sock = cython.declare(object, visibility="readonly")
    fd: cython.int
    name = cython.declare(str, visibility="public")
    clock = cython.declare(cython.double, visibility="public")  # lockstep: the end of the last frame it received [s]
    berr = cython.declare(cython.bint, visibility="public")
    out = cython.declare(list, visibility="public")
    held_since = cython.declare(cython.double, visibility="public")
    batch_s = cython.declare(cython.double, visibility="public")
    refused = cython.declare(dict, visibility="readonly")
    full_since = cython.declare(cython.double, visibility="public")
    dropped = cython.declare(str, visibility="public")
    urgent = cython.declare(cython.bint, visibility="public")
    sync: cython.bint
    echo: cython.bint

    def __init__(self, sock: socket.socket) -> None:
        self.sock, self.fd, self.name, self.clock, self.berr = sock, sock.fileno(), "", 0.0, False
        self.out = []  # records for this client, sent together when the wire's pass ends
        self.held_since = 0.0  # when the oldest record in out was put there [wall s]
        self.batch_s = 0.0  # it reads in batches: its records may wait this long (rx_batch_ms) [s]
        self.refused = {}  # frames the bus did not put on the wire, by reason
        self.full_since = 0.0  # when its receive queue was first found full, since it last took a packet [wall s]
        self.dropped = ""  # why the bus closed this connection
        self.urgent = False  # out holds a record the client waits for (a frame, a state, a refusal), not confirmations only
        self.sync = False  # it sent an F: it gets one back after this pass's records
        self.echo = False  # it receives its own frames (receive_own_messages): its confirmations are urgent


@cython.cclass
class BusServer:
    """The bus process: a :class:`Wire`, its clients, and what it measured."""

    channel = cython.declare(str, visibility="readonly")
    mode = cython.declare(str, visibility="readonly")
    virtual: cython.bint
    wire = cython.declare(Wire, visibility="readonly")
    faults: list
    fault_log: object
    sim_time = cython.declare(cython.double, visibility="readonly")
    bitrate = cython.declare(cython.longlong, visibility="readonly")
    tx_queue: cython.int
    hold_s: cython.double
    listen = cython.declare(object, visibility="readonly")
    fds: list
    poller: object
    by_fd: dict
    clients = cython.declare(dict, visibility="readonly")
    by_name = cython.declare(dict, visibility="readonly")
    left: dict
    attempts: list
    timeline: object
    stopping = cython.declare(cython.bint, visibility="public")
    frames = cython.declare(cython.longlong, visibility="readonly")
    latency: object
    arbitration: object
    t0: cython.double
    wake: object
    wake_w: object
    cpu0: cython.double
    allow_gid: object
    strangers = cython.declare(dict, visibility="readonly")
    queued: object
    rx: bytearray
    rows: bytearray
    used: cython.Py_ssize_t
    epfd: cython.int
    delays: list

    def __init__(self, channel: str = DEFAULT_CHANNEL, bitrate: int = 1_000_000, tx_queue: int = 10,
                 restart_ms: float = 100.0, mode: str = "realtime", timeline: Path | None = None,
                 faults: list[dict[str, Any]] | None = None, fault_log: Path | None = None, seed: int = 0,
                 confirm_hold_s: float = CONFIRM_HOLD_S, allow_gid: int | None = None) -> None:
        if mode not in ("realtime", "virtual"):
            raise ValueError(f"mode must be realtime or virtual, got {mode!r}")
        self.channel, self.mode, self.virtual, self.tx_queue = channel, mode, mode == "virtual", tx_queue
        self.hold_s = confirm_hold_s
        self.wire = Wire(bitrate, tx_queue, restart_ms, seed, timeline=timeline is not None)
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
        self.fds, self.by_fd, self.poller = [], {}, select.epoll()
        self._watch(self.listen)
        self.clients, self.by_name = {}, {}
        self.left = {}  # clients that went (what the bus refused of them stays in the report)
        self.attempts = []  # timeline events of this pass
        self.timeline = open(timeline, "wb") if timeline else None  # noqa: SIM115 - closed in close()
        if self.timeline:
            self.timeline.write(b"start_s,end_s,node,id,extended,remote,dlc,bits,attempt,outcome,contenders\n")
        self.stopping = False
        self.frames = 0
        self.latency = Distribution()  # a frame's time from reaching the bus to its end of frame [s]
        self.arbitration = Distribution()  # ... to winning arbitration (queueing behind others included) [s]
        self.t0 = time.time()  # the start of a real-time run's elapsed time
        self.cpu0 = time.process_time()  # the report's CPU time counts from here (imports and set-up before)
        self.queued = array.array("i", [0])  # FIONREAD's answer (interpreted)
        self.rx = bytearray(max(RX_BUFFER, TRANSMIT * tx_queue))  # each packet a client sends is read into this
        self.rows = bytearray(TIMELINE_BUFFER)  # compiled: timeline rows are printed into this, over passes
        self.used = 0  # ... its first used bytes
        self.epfd = self.poller.fileno()
        self.delays = []  # (latency, arbitration) of delivered frames not yet binned into their Distributions [s]
        self.wake = self.wake_w = None  # the process's signal wake-up socket pair (stop_on_signals)
        self.allow_gid = allow_gid  # besides its own user's processes, the bus accepts this group's members
        self.strangers = {}  # connections refused for their user: count by uid

    # -- clients ------------------------------------------------------------
    def _accept(self) -> None:
        sock, _ = self.listen.accept()
        why = self._stranger(sock)
        if why:
            print(f"delta-hil bus: refused a connection: {why}", file=sys.stderr, flush=True)
            try:
                sock.send(b"E" + why.encode()[:RX_BUFFER - 1], socket.MSG_DONTWAIT)
            except OSError:
                pass
            sock.close()
            return
        self.clients[sock] = Client(sock)
        self._watch(sock)

    def _stranger(self, sock: socket.socket) -> str:
        """Why the process at the other end of ``sock`` may not join ("" when it may): the bus accepts the processes
        of its own user, root's, and with ``allow_gid`` those whose primary or supplementary groups include it (the
        kernel's SO_PEERCRED and SO_PEERGROUPS, taken when the peer connected)."""
        pid, uid, gid = struct.unpack("3i", sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, 12))
        if uid in (os.geteuid(), 0):
            return ""
        if self.allow_gid is not None:
            if gid == self.allow_gid:
                return ""
            try:
                raw = sock.getsockopt(socket.SOL_SOCKET, SO_PEERGROUPS, 4 * PEER_GROUPS_MAX)
            except OSError:
                raw = b""
            if self.allow_gid in struct.unpack(f"{len(raw) // 4}I", raw):
                return ""
        self.strangers[uid] = self.strangers.get(uid, 0) + 1
        group = f" or a member of group {self.allow_gid}" if self.allow_gid is not None else ""
        return (f"process {pid} runs as uid {uid}; this bus accepts uid {os.geteuid()}'s processes{group} "
                f"(delta-hil bus --allow-group GROUP lets a group join)")

    def _watch(self, sock: socket.socket) -> None:
        """Wait on sock: epoll(7) for its readiness, select(2) for waits under a millisecond (epoll sleeps to the
        millisecond, select to the microsecond)."""
        self.fds.append(sock)
        self.by_fd[sock.fileno()] = sock
        self.poller.register(sock.fileno(), select.EPOLLIN)

    def _unwatch(self, sock: socket.socket) -> None:
        self.fds.remove(sock)
        del self.by_fd[sock.fileno()]
        self.poller.unregister(sock.fileno())

    def _drop(self, c: Client, why: str = "") -> None:
        """Close a connection (``why``: the protocol error it made, told to the client and printed)."""
        if why:
            c.dropped = why
            print(f"delta-hil bus: closed the connection of {c.name or 'a client before its hello'}: {why}",
                  file=sys.stderr, flush=True)
            try:
                c.sock.send(b"E" + why.encode()[:RX_BUFFER - 1], socket.MSG_DONTWAIT)
            except OSError:
                pass
        if c.sock in self.clients:
            self._unwatch(c.sock)
            del self.clients[c.sock]
        c.sock.close()
        if self.by_name.get(c.name) is c:
            del self.by_name[c.name]
            self.wire.detach(c.name)
            self.left[c.name] = c

    @cython.cfunc
    def _read(self, c: Client) -> cython.void:
        """Take in every packet the client has queued (a node's Feedback1 and Feedback2 come back to back: taken
        in together, they reach the wire and their receivers in one pass). Whether another waits is asked with
        FIONREAD (the next packet's length, 0 when none), which costs half the receive that would fail."""
        why: str
        n: cython.Py_ssize_t
        while c.sock in self.clients:
            n = self._recv(c)
            if n == -1:  # nothing (more) queued
                return
            if n <= 0:  # closed, or gone
                self._drop(c)
                return
            why = self._packet(c, n)
            if why:
                self._drop(c, why)
                return
            if c.sock in self.clients and self._queued(c) == 0:
                return

    @cython.cfunc
    def _recv(self, c: Client) -> cython.Py_ssize_t:
        """The client's next packet into ``rx``: its length, 0 when the client closed, -1 when none is queued, -2
        when the connection failed."""
        n: cython.Py_ssize_t
        buf: cython.p_char
        if cython.compiled:
            buf = self.rx
            while True:
                n = c_recv(c.fd, buf, len(self.rx), C_MSG_DONTWAIT)
                if n >= 0:
                    return n
                if errno != EINTR:
                    return -1 if errno == EAGAIN or errno == EWOULDBLOCK else -2
        else:
            try:
                return c.sock.recv_into(self.rx, len(self.rx), socket.MSG_DONTWAIT)
            except BlockingIOError:
                return -1
            except OSError:
                return -2

    @cython.cfunc
    def _queued(self, c: Client) -> cython.int:
        """The length of the client's next queued packet (FIONREAD; 0 when none): half the cost of a receive that
        would fail."""
        q: cython.int = 0
        if cython.compiled:
            c_ioctl(c.fd, C_FIONREAD, cython.address(q))
        else:
            fcntl.ioctl(c.fd, termios.FIONREAD, self.queued, True)
            q = self.queued[0]
        return q

    @cython.cfunc
    def _send(self, c: Client, data: bytes) -> cython.int:
        """One packet to the client without waiting: 0 sent, 1 its receive queue is full, 2 the connection failed."""
        n: cython.Py_ssize_t
        if cython.compiled:
            while True:
                n = c_send(c.fd, cython.cast(cython.p_char, data), len(data), C_MSG_DONTWAIT | C_MSG_NOSIGNAL)
                if n >= 0:
                    return 0
                if errno != EINTR:
                    return 1 if errno == EAGAIN or errno == EWOULDBLOCK else 2
        else:
            try:
                c.sock.send(data, socket.MSG_DONTWAIT)
                return 0
            except BlockingIOError:
                return 1
            except OSError:
                return 2

    def _hello(self, c: Client, packet: bytes) -> str:
        """A client's hello: attach its node to the wire. Returns the protocol error ("" when none)."""
        if c.name:
            return "a second hello on one connection (one connection is one node)"
        if len(packet) > 1 + HELLO_MAX:
            return f"a hello of {len(packet) - 1} bytes (accepted: a JSON object of at most {HELLO_MAX} bytes)"
        try:
            hello = json.loads(packet[1:])
        except ValueError:
            hello = None
        keys = {"node": str, "listen_only": bool, "berr_reporting": bool, "receive_own_messages": bool,
                "rx_batch_ms": (int, float)}
        if not isinstance(hello, dict) or not isinstance(hello.get("node"), str) or \
                any(k not in keys or not isinstance(v, keys[k]) for k, v in hello.items()) or \
                not 0 <= hello.get("rx_batch_ms", 0) <= RX_BATCH_MAX_MS:
            return ('a hello that is not {"node": NAME, "listen_only": BOOL, "berr_reporting": BOOL, '
                    f'"receive_own_messages": BOOL, "rx_batch_ms": 0..{RX_BATCH_MAX_MS}}} '
                    "(node required, the others optional)")
        name = hello["node"]
        if not name or len(name) > NAME_MAX or not name.isprintable() or "," in name:
            return f"node name {name[:NAME_MAX]!r}: accepted 1-{NAME_MAX} printable characters without commas"
        unique, n = name, 1
        while unique in self.by_name:  # names are unique on the wire
            n += 1
            unique = f"{name}-{n}"
        c.name, c.berr = unique, hello.get("berr_reporting", False)
        c.batch_s = hello.get("rx_batch_ms", 0) * 1e-3
        c.echo = hello.get("receive_own_messages", False)
        self.by_name[c.name] = c
        self.wire.attach(c.name, hello.get("listen_only", False))
        try:
            c.sock.send(b"W" + json.dumps({"node": c.name, "bitrate": self.bitrate, "tx_queue": self.tx_queue,
                                           "mode": self.mode}).encode(), socket.MSG_DONTWAIT)
        except OSError:
            return "the welcome could not be sent"
        return ""

    @cython.cfunc
    def _packet(self, c: Client, n: cython.Py_ssize_t) -> str:
        """One packet from a client, its ``n`` bytes in ``rx``. Returns the protocol error that closes its
        connection ("" when none); a well-formed frame the wire cannot carry is refused (a ``c`` record) and
        counted, the client stays."""
        rx: bytearray = self.rx
        kind: cython.int = rx[0]
        if kind == ord("H"):
            return self._hello(c, bytes(rx[:n]))
        if kind == ord("F") and c.name:  # its queue looks full: an F back once the records of this pass have gone
            if n != 1:
                return f"a sync packet of {n} bytes (accepted: F alone)"
            c.sync = True
            return ""
        if kind != ord("T") or not c.name:
            return f"a packet {bytes(rx[:min(n, 8)])!r} {'before the hello' if not c.name else 'of an unknown kind'}"
        at: cython.Py_ssize_t
        step: cython.Py_ssize_t = _TRANSMIT
        ok: cython.bint = n % step == 0
        at = 0
        while at < n:
            ok = ok and rx[at] == kind
            at += step
        if not ok:
            return f"a transmit packet of {n} bytes (accepted: one or more requests of {TRANSMIT} bytes)"
        at = 0
        while at < n:
            self._transmit(c, at)
            at += step
        return ""

    @cython.cfunc
    def _transmit(self, c: Client, at: cython.Py_ssize_t) -> cython.void:
        """The transmit request at ``at`` in ``rx``: onto the wire, or refused (a ``c`` record) and counted; the
        client stays."""
        t: cython.double = 0.0
        ready: cython.double = 0.0
        now: cython.double
        sent: cython.double = 0.0
        can_id: cython.ulonglong
        id32: cython.uint = 0
        flags: cython.int
        dlc: cython.int
        data: bytes
        p: cython.p_char
        if FAST:  # FRAME then SENT, read where they lie
            p = self.rx
            p += at + 1
            memcpy(cython.address(t), p, 8)
            memcpy(cython.address(id32), p + 8, 4)
            can_id, flags, dlc = id32, cython.cast(cython.uchar, p[12]), cython.cast(cython.uchar, p[13])
            data = p[14:22]
            memcpy(cython.address(sent), p + 22, 8)
        else:
            t, can_id, flags, dlc, data = FRAME.unpack_from(self.rx, at + 1)
            sent = SENT.unpack_from(self.rx, at + RECORD)[0]
        ext: cython.bint = flags & _EXT
        rtr: cython.bint = flags & _RTR
        why = _frame_error(can_id, ext, rtr, dlc, 0 if rtr else dlc) or ("" if flags & ~(_EXT | _RTR) == 0 else
                                                         "flags other than extended and remote")
        if not self.virtual:  # queued when the client sent it (same host clock), not when this process woke
            now = _now()
            ready = sent if now - _WINDOW <= sent <= now else now
        elif not why:
            if not (_finite(t) and 0.0 <= t <= self.wire.idle_at + _AHEAD):
                why = f"timestamp {t} (accepted: 0 .. {VIRTUAL_AHEAD_S:g} s after the wire's time)"
            ready = max(t, c.clock)
        if why:
            c.refused[why] = c.refused.get(why, 0) + 1
            self._put(c, record(b"c", t if _finite(t) else 0.0, can_id, flags, dlc, data), True)
            return
        self.sim_time = max(self.sim_time, t) if _finite(t) else self.sim_time
        if not self.wire.submit(new_frame(c.name, can_id, ext, rtr, dlc, b"" if rtr else data[:dlc], ready)):
            self._put(c, record(b"c", t, can_id, flags, dlc, data), True)  # the client counts its own queue

    @cython.cfunc
    def _flush(self) -> cython.double:
        """Send each client the records of this pass, up to BATCH in a packet; a client that does not read loses
        them, as a controller whose receive FIFO is full (counted), and the bus never waits for it; after
        DEAF_DROP_S of that it is dropped.
        Records a client waits for (frames, states, refusals) go first, to the clients whose records are only
        confirmations after them (so a receiver may act on a frame before its sender has heard it was sent: a
        client whose queue looks full asks, with an ``F`` that comes back after the pass's records). A client that
        reads in batches (``rx_batch_ms``) gets its records when they are that old or fill a packet, and a client's
        confirmations alone wait up to ``confirm_hold_s`` (CONFIRM_HOLD_S) for a record it waits for.
        Returns how long the bus may sleep before held records are due [s]."""
        now: cython.double = _now()
        wait: cython.double = INF
        hold: cython.double
        c: Client
        due: list = []
        out: list
        at: cython.Py_ssize_t
        k: cython.Py_ssize_t
        _i: cython.Py_ssize_t
        sent: cython.int
        for c in self.clients.values():
            if not c.out and not c.sync:
                continue
            hold = c.batch_s if c.urgent else max(c.batch_s, self.hold_s)
            if now - c.held_since < hold and len(c.out) < _BATCH and not c.sync:
                wait = min(wait, c.held_since + hold - now)
            elif c.urgent:
                due.insert(0, c)
            else:
                due.append(c)
        for c in due:
            c.urgent, sync, c.sync = False, c.sync, False
            out, c.out = c.out, []
            at = 0
            while at < len(out):
                k = min(_BATCH, len(out) - at)  # records in this packet
                sent = self._send(c, out[at] if k == 1 else b"".join(out[at:at + k]))
                at += k
                if sent == 0:
                    c.full_since = 0.0
                elif sent == 1:
                    node = self.wire.nodes.get(c.name)
                    if node is not None:
                        for _i in range(k):
                            node.overflowed()
                    if c.full_since == 0.0:
                        c.full_since = now
                    elif now - c.full_since >= _DEAF:
                        self._drop(c, f"it read nothing for {now - c.full_since:.1f} s (its receive queue full; "
                                      f"a client must read within {DEAF_DROP_S:g} s)")
                        break
                else:
                    self._drop(c)
                    break
            if sync and c.sock in self.clients:
                self._send(c, SYNC)  # after its records; its receive queue full: it stops waiting after SYNC_WAIT_S
        return wait

    @cython.cfunc
    def _put(self, c: Client, record: bytes, urgent: cython.bint) -> cython.void:
        """Queue a record for c; confirmations alone stop being held once they free half its transmit queue (a
        client that only sends then finds its slots free without asking with an ``F``)."""
        if not c.out:
            c.held_since = _now()
        c.out.append(record)
        c.urgent = c.urgent or urgent or 2 * len(c.out) >= self.tx_queue

    @cython.cfunc
    def _to(self, name: str, record: bytes) -> cython.void:
        c: Client = self.by_name.get(name)
        if c is not None:
            self._put(c, record, True)

    @cython.cfunc
    def _dispatch(self, events: list) -> cython.void:
        c: Client
        e: WireEvent
        f: WireFrame
        t: cython.double
        for e in events:
            f = e.frame
            t = e.t
            if e.kind == "deliver" and f is not None:
                self.frames += 1
                self.delays.append((t - f.ready, f.won - f.ready))
                if len(self.delays) >= _BLOCK:
                    self._bin_delays()
                rec = record(b"R", t, f.can_id, (_EXT if f.extended else 0) | (_RTR if f.remote else 0), f.dlc, f.data)
                for name in e.to:
                    c = self.by_name.get(name)
                    if c is not None:
                        self._put(c, rec, True)
                        if self.virtual:
                            c.clock = max(c.clock, t)
            elif e.kind == "confirm" and f is not None:  # the frame itself: a client may echo it (receive_own_messages)
                c = self.by_name.get(f.node)
                if c is not None:
                    self._put(c, record(b"C", t, f.can_id, (_EXT if f.extended else 0) | (_RTR if f.remote else 0),
                                        f.dlc, f.data), c.echo)
                    if self.virtual:
                        c.clock = max(c.clock, t)
            elif e.kind == "error":
                for name in e.to:
                    c = self.by_name.get(name)
                    if c is not None and (not e.bus_error or c.berr):
                        self._put(c, record(b"R", t, e.error_id, _ERR_FLAG, 8, e.error_data), True)
            elif e.kind == "state":
                for name in e.to:
                    self._to(name, record(b"S", t, STATE_NAMES.index(e.info["state"]), 0, 0, b""))
            elif e.kind == "timeline" and self.timeline is not None:
                self.attempts.append(e)  # written after the pass's records have gone out

    @cython.cfunc
    def _bin_delays(self) -> cython.void:
        """Count the delivered frames' delays gathered so far in their Distributions, in one call each."""
        if self.delays:
            latency, arbitration = zip(*self.delays)
            self.latency.add(latency)
            self.arbitration.add(arbitration)
            self.delays = []

    @cython.cfunc
    def _write_timeline(self) -> cython.void:
        """The pass's transmission attempts, a row each. Compiled, the rows are printed into ``rows`` as the f-string
        of :meth:`_row` prints them (the times from whole nanoseconds, _fixed9; the integers with _decimal) and
        gathered there over passes: written when the next row might not fit, and at :meth:`close`."""
        e: WireEvent
        if not self.attempts:
            return
        if self.timeline is not None and cython.compiled:
            for e in self.attempts:
                if not self._print_row(e):  # the slow way: what was gathered before it goes first
                    self._write_rows()
                    self.timeline.write(self._row(e).encode())
        elif self.timeline is not None:
            self.timeline.write("".join([self._row(e) for e in self.attempts]).encode())
        self.attempts = []

    @cython.cfunc
    def _print_row(self, e: WireEvent) -> cython.bint:
        """Compiled: e's row at the end of ``rows`` (written out first when it might not fit); False where its
        times need the slow way (_fixed9) or its names do not fit an empty buffer."""
        f: WireFrame = e.frame
        q: cython.p_char
        name_len: cython.Py_ssize_t = 0
        i: cython.Py_ssize_t
        PyUnicode_AsUTF8AndSize(f.node, cython.address(name_len))
        need: cython.Py_ssize_t = name_len + len(e.outcome) + _ROW_FIXED
        if need > len(self.rows):
            return False
        if self.used + need > len(self.rows):
            self._write_rows()
        q = self.rows
        q += self.used
        i = _fixed9(q, e.t)
        if i < 0:
            return False
        q[i] = 44  # ","
        i += 1
        k: cython.int = _fixed9(q + i, e.end)
        if k < 0:
            return False
        i += k
        q[i] = 44
        i += 1
        i += _text(q + i, f.node, 44)
        i += _decimal(q + i, f.can_id, 44)
        i += _decimal(q + i, f.extended, 44)
        i += _decimal(q + i, f.remote, 44)
        i += _decimal(q + i, f.dlc, 44)
        i += _decimal(q + i, e.bits, 44)
        i += _decimal(q + i, e.attempt, 44)
        i += _text(q + i, e.outcome, 44)
        self.used += i + _decimal(q + i, e.contenders, 10)  # the row's "\n"
        return True

    @cython.cfunc
    def _write_rows(self) -> cython.void:
        """The rows gathered in ``rows`` to the timeline file."""
        if self.used:
            self.timeline.write(self.rows[:self.used])
            self.used = 0

    def _row(self, e: WireEvent) -> str:
        """A transmission attempt's row of the timeline."""
        f: WireFrame = e.frame
        return (f"{fixed9(e.t)},{fixed9(e.end)},{f.node},{f.can_id},{int(f.extended)},{int(f.remote)},"
                f"{f.dlc},{e.bits},{e.attempt},{e.outcome},{e.contenders}\n")

    # -- the loop ------------------------------------------------------------
    def _apply_faults(self) -> None:
        """Start and end the wire's faults at the simulated time the senders stamp their frames with."""
        t, now = self.sim_time, (_now() if not self.virtual else self.wire.idle_at)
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
                f["load"] = self.wire.add_load(f["id"], f["dlc"], 1.0 / f["rate"], at=now)
            elif f["kind"] == "busload":
                f["load"].until = now
            if self.fault_log:
                self.fault_log.write(json.dumps({"t_s": round(t, 6), "node": "bus", "fault": f["text"],
                                                 "detail": "started" if active else "ended"}) + "\n")

    @cython.cfunc
    def _advance(self) -> cython.double:
        """Run the wire; returns how long select may wait for clients [s]."""
        if self.faults:
            self._apply_faults()
        if not self.virtual:  # a frame's events go out when it starts; clients hold them to its end
            self._dispatch(self.wire.advance(_now()) + self.wire.finish_current())
            return min(0.2, max(0.0, self.wire._next() - _now()))  # the wire's next event (inf: none)
        # virtual time: as fast as the frames come, but a frame nobody acknowledges is retried only VIRTUAL_RETRIES
        # times per millisecond of wall time, so a lone sender cannot run the clock away from its peers
        self._dispatch(self.wire.run(_RETRIES))
        return 1e-3 if self.wire.busy() else 0.2

    def serve(self, until: float = math.inf) -> None:
        """Serve until :meth:`stop` (or SIGTERM/SIGINT through :func:`main`) or the wall clock reaches ``until``."""
        timeout: cython.double
        while not self.stopping and _now() < until:
            timeout = self._advance()  # the wire's pass first, then its records go out
            timeout = min(timeout, self._flush())
            self._write_timeline()
            if cython.compiled:
                self._wait(timeout)
            elif timeout == 0.0 or timeout >= 1e-3:
                for fd, _ in self.poller.poll(timeout, EPOLL_EVENTS):
                    self._ready(self.by_fd.get(fd))
            else:
                for sock in select.select(self.fds, [], [], timeout)[0]:
                    self._ready(sock)

    @cython.cfunc
    def _wait(self, timeout: cython.double) -> cython.void:
        """Compiled: wait up to ``timeout`` s for the sockets and serve the ready ones. A wait under a millisecond is
        ppoll(2) on the epoll descriptor (to the microsecond, as select), a longer one epoll_wait's own, rounded up
        to the millisecond as select.epoll.poll rounds it."""
        events = cython.declare(epoll_event[64])  # EPOLL_EVENTS
        pfd = cython.declare(pollfd)
        ts = cython.declare(timespec)
        ms: cython.int = 0
        n: cython.int
        i: cython.int
        epfd: cython.int = self.epfd
        most: cython.int = min(_EPOLL_EVENTS, 64)  # no more than events holds
        short: cython.bint = 0.0 < timeout < 1e-3
        if short:
            pfd.fd, pfd.events, pfd.revents = epfd, C_POLLIN, 0
            ts.tv_sec, ts.tv_nsec = 0, cython.cast(cython.long, timeout * 1e9)
        elif timeout > 0.0:
            ms = cython.cast(cython.int, ceil(timeout * 1e3))
        with cython.nogil:  # as the select module does: another thread of this process (a test's) runs meanwhile
            if short:
                c_ppoll(cython.address(pfd), 1, cython.address(ts), cython.NULL)
            n = c_epoll_wait(epfd, events, most, ms)
        for i in range(n):  # none when it failed (EINTR: a signal, whose wake-up socket is then ready)
            self._ready(self.by_fd.get(events[i].data.fd))

    @cython.cfunc
    def _ready(self, sock: object) -> cython.void:
        """A socket epoll or select found readable (None: one closed in this pass)."""
        c: Client
        if sock is None:
            return
        if sock is self.wake:  # a signal: stop (its Python handler may not run in compiled code)
            self.stopping = True
        elif sock is self.listen:
            self._accept()
        else:
            c = self.clients.get(sock)
            if c is not None:
                self._read(c)

    def stop_on_signals(self, signals: tuple[int, ...]) -> None:
        """Stop when one of ``signals`` arrives (the main thread only). A Python signal handler runs only when the
        interpreter next runs Python code, which the compiled loop may not do for as long as no client speaks: the
        signals are written to a socket the loop selects on (``signal.set_wakeup_fd``) and stop it at once."""
        r, w = socket.socketpair()
        r.setblocking(False)
        w.setblocking(False)
        for sig in signals:
            signal.signal(sig, lambda *_: None)  # not the default action (which would end the process unclean)
        signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)
        self.wake, self.wake_w = r, w
        self._watch(r)

    def stop(self) -> None:
        self.stopping = True

    def report(self) -> dict[str, Any]:
        """What the bus measured: load, per-node counters and states, each frame's time on the way."""
        elapsed = (time.time() - self.t0) if not self.virtual else self.wire.idle_at
        self._bin_delays()
        return {"channel": self.channel, "bitrate": self.bitrate, "mode": self.mode, "compiled": COMPILED, "frames": self.frames,
                "wire_busy_s": round(self.wire.busy_s, 6), "elapsed_s": round(elapsed, 6),
                "cpu_s": round(time.process_time() - self.cpu0, 3),
                "load_pct": round(100.0 * self.wire.busy_s / elapsed, 2) if elapsed > 0 else None,
                "frame_latency_us": self.latency.summary_us(), "arbitration_delay_us": self.arbitration.summary_us(),
                "refused_users": {str(uid): n for uid, n in sorted(self.strangers.items())},
                "nodes": {name: self._node_report(name, counters) for name, counters in self.wire.counters().items()}}

    def _node_report(self, name: str, counters: dict[str, Any]) -> dict[str, Any]:
        """A node's counters, what the bus refused of it, and why the bus dropped it (when it did)."""
        c = self.by_name.get(name) or self.left.get(name)
        out = {**counters, "rejected": dict(c.refused) if c is not None else {}}
        if c is not None and c.dropped:
            out["dropped"] = c.dropped
        return out

    def close(self) -> None:
        for c in list(self.clients.values()):
            c.sock.close()
        self.listen.close()
        self.poller.close()
        if self.wake is not None:
            signal.set_wakeup_fd(-1)
            self.wake.close()
            self.wake_w.close()
        if self.timeline:
            if cython.compiled:
                self._write_rows()
            self.timeline.close()
        if self.fault_log:
            self.fault_log.close()


