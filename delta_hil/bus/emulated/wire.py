"""A classic CAN bus frame by frame: bit lengths with stuffing, arbitration, ACK and fault confinement.

One module, kept whole on purpose: its compiled functions and classes call one another
as C, which across modules would take a ``.pxd`` and a cimport for each, and a module is
the unit Cython compiles and the tests compare with its interpreted source.

The semantics follow ISO 11898-1 (classic CAN data link layer) at the level
of whole frames, as the FMI 3.0 LS-BUS CAN layer models a bus (transmit,
confirm, arbitration lost, bus error, bus status):

- **Timing.** A frame occupies the bus for its real length: the stuffed bit
  stream SOF .. CRC (stuff bits counted on the frame's actual bits, the CRC-15
  computed), then CRC delimiter, ACK slot and delimiter, 7 EOF bits and the
  3-bit interframe space. It is delivered at its end of frame.
- **Arbitration.** Frames pending when the bus goes idle start together; the
  lowest identifier wins (on a standard ID equal to an extended ID's base, the
  standard frame wins; a data frame beats a remote frame of the same ID).
  Each node has one transmit FIFO (a single TX buffer fed by a queue, as a
  Linux SocketCAN controller with its ``txqueuelen``): only its head frame
  arbitrates, so a node never reorders its own frames.
- **Queue.** ``tx_queue`` frames per node, counting the one in the controller
  (default 10, Linux's ``txqueuelen``); :meth:`Wire.submit` refuses more.
- **ACK.** A frame is acknowledged when another node that is connected, not
  listen-only and not bus-off is on the bus; otherwise it is an ACK error at
  the ACK slot, an error flag follows and the frame is retransmitted.
- **Fault confinement.** Transmitter error +8, receiver error +1, success -1
  (a receive counter above 127 drops to 127); error-passive from 128, bus-off
  above 255 on the transmit counter. The standard's exception: an
  error-passive transmitter's ACK error does not count, so a lone node climbs
  to error-passive and stays there, never bus-off. A bus-off node recovers
  ``restart_ms`` after it went bus-off (Linux's ``restart-ms``; 0 = never by
  itself) plus 128 x 11 recessive bit times, with both counters at 0.
- **Faults on the wire**: bit errors (a probability per frame, or a burst of
  consecutive frames, optionally on chosen IDs or senders; detected by the
  transmitter, +8, seen by the receivers, +1, error frame, retransmission), a
  node disconnected (its frames are not acknowledged and nobody sees them; it
  sees nothing), background load (a virtual node sending a frame periodically)
  and a stuck-dominant bus (no frame can start; transmitters see a bit error at
  each attempt).

Error events are reported in SocketCAN's error-frame layout
(``linux/can/error.h``: class bits in the ID, controller status in data[1],
protocol error type and location in data[2..3], the counters in data[6..7])
so one handler serves this bus and a real one; bus errors (one per failed
attempt: ACK, bit, stuff) are marked ``bus_error``, reported only to
clients that ask, as Linux reports them only with ``berr-reporting on``,
while state changes (warning, passive, bus-off, restarted) always are. Times are seconds on whatever
clock the caller advances (wall clock in real time, simulated time in
lockstep); the model itself knows no clock.

Written in Cython's pure Python mode, as :mod:`delta_hil.model.kernel`:
``pip install`` compiles this file (the frame's bit stream, CRC-15 and
stuffing, arbitration and fault confinement in C, no interpreter per frame);
the same file runs interpreted with ``DELTA_HIL_COMPILED=0`` or where the
extension is missing (:mod:`delta_hil.system.compiled`). The CRC-15 is the
standard's shift register, one bit at a time, fed with the stuffing in the
same pass (a library call per frame would cost more than the whole frame's
model); the tests check it against anycrc's CRC15-CAN and a second, separately
written bit-string formulation.
"""
from __future__ import annotations

import array
import math
import random
from collections import deque

import cython

__all__ = ["frame_bits", "frame_error", "crc15", "arbitration_key", "WireFrame", "new_frame", "WireEvent", "NodeState", "Wire", "BitErrors", "Load",
           "ERR", "ERROR_FLAG_BITS", "TAIL_BITS", "RECOVERY_BITS", "COMPILED"]

#: True in the extension module, False where this source is interpreted
COMPILED: bool = cython.compiled

#: bits after the CRC field: CRC delimiter, ACK slot, ACK delimiter, EOF, interframe space
TAIL_BITS = 1 + 1 + 1 + 7 + 3
#: an error flag (6), its echo is not counted, the error delimiter (8) and the interframe space (3)
ERROR_FLAG_BITS = 6 + 8 + 3
#: recessive bit times a bus-off node must see before it is error-active again
RECOVERY_BITS = 128 * 11
_TAIL = cython.declare(cython.int, TAIL_BITS)  # the same as C constants
_FLAG = cython.declare(cython.int, ERROR_FLAG_BITS)
_RECOVERY = cython.declare(cython.int, RECOVERY_BITS)
INF = cython.declare(cython.double, math.inf)
#: CAN's CRC-15 generator x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1, without its x^15 term
CRC15_POLY = cython.declare(cython.uint, 0x4599)

# a node's error state and a transmission's outcome: C constants, named for Python below
ACTIVE = cython.declare(cython.int, 0)
PASSIVE = cython.declare(cython.int, 1)
BUS_OFF = cython.declare(cython.int, 2)
STATES = ("active", "passive", "bus_off")
OK = cython.declare(cython.int, 0)
BIT_ERROR = cython.declare(cython.int, 1)
ACK_ERROR = cython.declare(cython.int, 2)
OUTCOMES = ("ok", "bit_error", "ack_error")


class ERR:
    """SocketCAN error-frame constants (``linux/can/error.h``)."""

    TX_TIMEOUT, LOSTARB, CRTL, PROT, TRX, ACK, BUSOFF, BUSERROR, RESTARTED, CNT = (
        0x1, 0x2, 0x4, 0x8, 0x10, 0x20, 0x40, 0x80, 0x100, 0x200)
    # data[1]: controller status
    CRTL_RX_WARNING, CRTL_TX_WARNING, CRTL_RX_PASSIVE, CRTL_TX_PASSIVE, CRTL_ACTIVE = 0x04, 0x08, 0x10, 0x20, 0x40
    # data[2]: protocol error type; data[3]: location
    PROT_BIT, PROT_FORM, PROT_STUFF, PROT_TX = 0x01, 0x02, 0x04, 0x80
    PROT_LOC_ACK = 0x19
    DLC = 8


# the error-frame bits the wire uses, as C constants
_E_CRTL = cython.declare(cython.int, ERR.CRTL)
_E_PROT = cython.declare(cython.int, ERR.PROT)
_E_ACK = cython.declare(cython.int, ERR.ACK)
_E_BUSOFF = cython.declare(cython.int, ERR.BUSOFF)
_E_BUSERROR = cython.declare(cython.int, ERR.BUSERROR)
_E_RESTARTED = cython.declare(cython.int, ERR.RESTARTED)
_E_CNT = cython.declare(cython.int, ERR.CNT)
_C_RX_WARNING = cython.declare(cython.int, ERR.CRTL_RX_WARNING)
_C_TX_WARNING = cython.declare(cython.int, ERR.CRTL_TX_WARNING)
_C_RX_PASSIVE = cython.declare(cython.int, ERR.CRTL_RX_PASSIVE)
_C_TX_PASSIVE = cython.declare(cython.int, ERR.CRTL_TX_PASSIVE)
_C_ACTIVE = cython.declare(cython.int, ERR.CRTL_ACTIVE)
_P_BIT = cython.declare(cython.int, ERR.PROT_BIT)
_P_STUFF = cython.declare(cython.int, ERR.PROT_STUFF)
_P_TX = cython.declare(cython.int, ERR.PROT_TX)
_P_LOC_ACK = cython.declare(cython.int, ERR.PROT_LOC_ACK)


@cython.cclass
class _Stream:
    """A frame's bits fed most significant first: its length, its stuff bits and (while ``crc_on``) its CRC-15.
    :meth:`feed_bits` goes bit by bit (the standard's rules); :meth:`feed_byte` takes 8 bits at once through
    tables that :meth:`feed_bits` built."""

    crc: cython.uint
    last: cython.int  # the last bit on the wire (-1 before SOF)
    run: cython.int  # how many equal bits end the stream (stuff bits included)
    stuffed: cython.int
    length: cython.int
    crc_on: cython.bint

    def __init__(self, state: cython.int = 0) -> None:
        self.crc, self.stuffed, self.length, self.crc_on = 0, 0, 0, True
        self.last, self.run = (-1, 0) if state == 0 else ((state - 1) // 4, (state - 1) % 4 + 1)

    @cython.cfunc
    @cython.inline
    def state(self) -> cython.int:
        """(last, run) as one of 9 numbers: 0 before SOF, else 1 + 4 last + run - 1."""
        return 0 if self.last < 0 else 1 + 4 * self.last + self.run - 1

    @cython.cfunc
    def feed(self, value: cython.ulonglong, n: cython.int) -> cython.void:
        """n bits of value, most significant first: whole bytes through the tables."""
        while n >= 8:
            n -= 8
            self.feed_byte((value >> n) & 0xFF)
        self.feed_bits(value, n)

    @cython.cfunc
    def feed_bits(self, value: cython.ulonglong, n: cython.int) -> cython.void:
        """n bits of value one at a time, by the standard's rules (the tables are built from this)."""
        i: cython.int
        b: cython.int
        for i in range(n - 1, -1, -1):
            b = (value >> i) & 1
            if self.crc_on:  # ISO 11898-1's CRC shift register
                top: cython.int = (self.crc >> 14) & 1
                self.crc = (self.crc << 1) & 0x7FFF
                if b != top:
                    self.crc ^= CRC15_POLY
            if b == self.last:  # after five equal bits a complementary stuff bit, which counts in the next run
                self.run += 1
            else:
                self.last, self.run = b, 1
            if self.run == 5:
                self.stuffed += 1
                self.last, self.run = 1 - b, 1
        self.length += n

    @cython.cfunc
    def feed_byte(self, byte: cython.uint) -> cython.void:
        if self.crc_on:
            self.crc = ((self.crc << 8) & 0x7FFF) ^ _CRC_TABLE[((self.crc >> 7) ^ byte) & 0xFF]
        e: cython.uint = _STUFF_TABLE[self.state() * 256 + byte]
        self.stuffed += e & 0xF
        nxt: cython.int = e >> 4
        self.last, self.run = (-1, 0) if nxt == 0 else ((nxt - 1) // 4, (nxt - 1) % 4 + 1)
        self.length += 8


def _tables() -> tuple[array.array, array.array]:
    """Per byte: the CRC register after it from zero; per stuffing state and byte: stuff bits | state after << 4."""
    crc, stuff = array.array("H", [0] * 256), array.array("H", [0] * (9 * 256))
    for byte in range(256):
        s = _Stream()
        s.feed_bits(byte, 8)
        crc[byte] = s.crc
        for state in range(9):
            s = _Stream(state)
            s.crc_on = False
            s.feed_bits(byte, 8)
            stuff[state * 256 + byte] = s.stuffed | (s.state() << 4)
    return crc, stuff


_CRC_TABLE_A, _STUFF_TABLE_A = _tables()
_CRC_TABLE = cython.declare(cython.ushort[:], _CRC_TABLE_A)
_STUFF_TABLE = cython.declare(cython.ushort[:], _STUFF_TABLE_A)


@cython.cfunc
def _stream(can_id: cython.ulonglong, extended: cython.bint, remote: cython.bint, dlc: cython.int,
            data: bytes) -> _Stream:
    """The frame SOF .. end of data fed into a stream (its CRC computed, not yet appended)."""
    s: _Stream = _Stream()
    i: cython.Py_ssize_t
    s.feed(0, 1)  # SOF
    if extended:  # base ID, SRR and IDE (recessive), ID extension, RTR, r1, r0
        s.feed(can_id >> 18, 11)
        s.feed(3, 2)
        s.feed(can_id & 0x3FFFF, 18)
        s.feed(remote, 1)
        s.feed(0, 2)
    else:  # ID, RTR, IDE (dominant), r0
        s.feed(can_id, 11)
        s.feed(remote, 1)
        s.feed(0, 2)
    s.feed(dlc, 4)
    if not remote:
        for i in range(len(data)):
            s.feed_byte(data[i])
    return s


@cython.ccall
def crc15(can_id: cython.ulonglong, extended: cython.bint = False, remote: cython.bint = False, dlc: cython.int = 0,
          data: bytes = b"") -> cython.uint:
    """The CRC-15 of a classic frame's bits SOF .. end of data."""
    return _stream(can_id, extended, remote, dlc, data).crc


@cython.ccall
def frame_bits(can_id: cython.ulonglong, extended: cython.bint = False, remote: cython.bint = False,
               dlc: cython.int = 0, data: bytes = b"") -> cython.int:
    """Bits a classic frame occupies the bus for, interframe space included: stuffed SOF .. CRC, then 13 fixed bits."""
    s: _Stream = _stream(can_id, extended, remote, dlc, data)
    crc: cython.uint = s.crc
    s.crc_on = False
    s.feed(crc, 15)
    return s.length + s.stuffed + _TAIL


@cython.cfunc
@cython.inline
def _key(can_id: cython.ulonglong, extended: cython.bint, remote: cython.bint) -> cython.ulonglong:
    """:func:`arbitration_key` as one integer: the same order."""
    if extended:
        return ((can_id >> 18) << 21) | (1 << 20) | (1 << 19) | ((can_id & 0x3FFFF) << 1) | remote
    return (can_id << 21) | (cython.cast(cython.ulonglong, remote) << 20)


def arbitration_key(can_id: int, extended: bool, remote: bool) -> tuple[int, ...]:
    """Orders frames as the wire's arbitration does (smallest wins), bit by bit after SOF: the 11 base ID bits;
    then a standard frame's RTR against an extended frame's SRR (recessive); then IDE (dominant in a standard frame);
    then the 18 ID extension bits and the extended frame's RTR."""
    if extended:
        return can_id >> 18, 1, 1, can_id & 0x3FFFF, int(remote)
    return can_id, int(remote), 0, 0, 0


@cython.ccall
def frame_error(can_id: object, extended: cython.bint, remote: cython.bint, dlc: cython.longlong,
                data_len: cython.Py_ssize_t) -> str:
    """Why a classic frame cannot go on the wire ("" when it can): an ID that does not fit its format, a DLC
    outside 0..8, a data frame without DLC bytes of data, a remote frame with data."""
    if not 0 <= can_id < ((1 << 29) if extended else (1 << 11)):
        return (f"arbitration_id {can_id:#x} does not fit {'a 29' if extended else 'an 11'}-bit identifier "
                f"(accepted: 0..0x7FF, or 0..0x1FFFFFFF with is_extended_id=True)")
    if not 0 <= dlc <= 8 or data_len != (0 if remote else dlc):
        return (f"a classic {'remote' if remote else 'data'} frame has DLC 0..8 and "
                f"{'no data' if remote else 'DLC bytes of data'}; got DLC {dlc} with {data_len} bytes")
    return ""


@cython.cclass
class WireFrame:
    """A frame waiting in a node's queue or on the wire; ValueError (:func:`frame_error`'s words) when the wire
    cannot carry it."""


    def __init__(self, node: str, can_id: cython.longlong, extended: cython.bint = False, remote: cython.bint = False,
                 dlc: cython.int = 0, data: bytes = b"", ready: cython.double = 0.0) -> None:
        self._set(node, can_id, extended, remote, dlc, data, ready)

    @cython.cfunc
    def _set(self, node: str, can_id: cython.longlong, extended: cython.bint, remote: cython.bint, dlc: cython.int,
             data: bytes, ready: cython.double) -> cython.void:
        extended, remote = extended != 0, remote != 0  # booleans interpreted too (a flag word's bit is 1 on the wire)
        why: str = frame_error(can_id, extended, remote, dlc, len(data))
        if why:
            raise ValueError(why)
        self.node, self.can_id, self.extended, self.remote, self.dlc = node, can_id, extended, remote, dlc
        self.data, self.ready, self.attempts, self.won = data, ready, 0, 0.0
        self.bits = frame_bits(can_id, extended, remote, dlc, self.data)
        self.key, self.owner = _key(can_id, extended, remote), None


@cython.ccall
def new_frame(node: str, can_id: cython.longlong, extended: cython.bint, remote: cython.bint, dlc: cython.int,
              data: bytes, ready: cython.double) -> WireFrame:
    """``WireFrame(node, can_id, extended, remote, dlc, data, ready)``, called as C by the bus process's server (no
    argument tuple, no boxing)."""
    f: WireFrame = WireFrame.__new__(WireFrame)
    f._set(node, can_id, extended, remote, dlc, data, ready)
    return f


@cython.cclass
class WireEvent:
    """What happened on the wire: ``deliver`` (to ``to``), ``confirm`` (to the sender), ``error`` (a SocketCAN error
    frame for ``to``; ``bus_error`` for one failed attempt), ``state`` (a node's new state), ``timeline`` (one
    transmission attempt, when the wire records them)."""



@cython.cfunc
def _event(kind: str, t: cython.double, frame: object, to: tuple, error_id: cython.int, error_data: bytes,
           bus_error: cython.bint, info: object) -> WireEvent:
    e: WireEvent = WireEvent.__new__(WireEvent)
    e.kind, e.t, e.frame, e.to, e.error_id, e.error_data, e.bus_error = kind, t, frame, to, error_id, error_data, bus_error
    e.info = info
    return e


@cython.cfunc
def _attempt(t: cython.double, frame: WireFrame, end: cython.double, bits: cython.int, outcome: cython.int,
             contenders: cython.int, stub: cython.bint) -> WireEvent:
    e: WireEvent = _event("timeline", t, frame, (), 0, b"", False, None)
    e.end, e.bits, e.outcome, e.attempt, e.contenders, e.stub = end, bits, OUTCOMES[outcome], frame.attempts, contenders, stub
    return e


@cython.cclass
class NodeState:
    """One controller on the bus: its queue, error counters, state and statistics."""


    def __init__(self, name: str, listen_only: bool = False) -> None:
        self.name, self.listen_only, self.connected, self.queue = name, listen_only, True, deque()
        self.head, self.attached, self.only, self.load = None, True, (name,), False
        self.tec, self.rec, self.bus_off_at, self.stub_idle, self.flags, self.code = 0, 0, 0.0, 0.0, 0, ACTIVE
        self.n_tx = self.n_rx = self.n_tx_errors = self.n_rx_errors = self.n_ack_errors = 0
        self.n_arbitration_lost = self.n_bus_off = self.n_refused = self.n_rx_overflow = 0

    @property
    def state(self) -> str:
        """``active``, ``passive`` or ``bus_off``."""
        return STATES[self.code]

    @property
    def stats(self) -> dict[str, int]:
        return {"tx": self.n_tx, "rx": self.n_rx, "tx_errors": self.n_tx_errors, "rx_errors": self.n_rx_errors,
                "ack_errors": self.n_ack_errors, "arbitration_lost": self.n_arbitration_lost,
                "bus_off": self.n_bus_off, "refused": self.n_refused, "rx_overflow": self.n_rx_overflow}

    def overflowed(self) -> None:
        """A frame for this node was lost because its client did not read (a controller's full RX FIFO)."""
        self.n_rx_overflow += 1

    @property
    def acks(self) -> bool:
        return self.connected and not self.listen_only and self.code != BUS_OFF

    @cython.cfunc
    @cython.inline
    def hears(self) -> cython.bint:
        return self.connected and self.code != BUS_OFF


@cython.cclass
class BitErrors:
    """Bit errors on the wire: probability ``p`` per transmission or the next ``burst`` transmissions, on frames of
    ``ids`` and senders ``nodes`` (all when empty), between ``at`` and ``until`` [s]."""


    def __init__(self, p: float = 0.0, burst: int = 0, ids: frozenset[int] = frozenset(),
                 nodes: frozenset[str] = frozenset(), at: float = 0.0, until: float = math.inf,
                 enabled: bool = True) -> None:
        self.p, self.burst, self.ids, self.nodes, self.at, self.until, self.enabled = p, burst, ids, nodes, at, until, enabled

    @cython.ccall
    def hits(self, frame: WireFrame, t: cython.double, rng: object) -> cython.bint:
        if not self.enabled or not (self.at <= t < self.until) or (self.ids and frame.can_id not in self.ids) or \
                (self.nodes and frame.node not in self.nodes):
            return False
        if self.burst > 0:
            self.burst -= 1
            return True
        return self.p > 0 and rng.random() < self.p


@cython.cclass
class Load:
    """A background sender (a virtual node): a ``dlc``-byte frame of ``can_id`` every ``period`` s from ``next`` on,
    until ``until``."""


    def __init__(self, node: str, can_id: int, dlc: int, period: float, at: float, until: float) -> None:
        self.node, self.can_id, self.dlc, self.period, self.next, self.until = node, can_id, dlc, period, at, until


@cython.cclass
class Wire:
    """The bus: nodes, their queues, the frame on the wire; advanced by :meth:`advance` to a time, event by event.
    ``timeline``: also one ``timeline`` event per transmission attempt."""


    def __init__(self, bitrate: int = 1_000_000, tx_queue: int = 10, restart_ms: float = 100.0, seed: int = 0,
                 timeline: bool = True) -> None:
        if not (bitrate > 0 and tx_queue >= 1 and restart_ms >= 0 and math.isfinite(restart_ms)):
            raise ValueError(f"bitrate must be > 0, tx_queue >= 1, restart_ms >= 0; got {bitrate}, {tx_queue}, {restart_ms}")
        self.bit_time = 1.0 / bitrate
        self.tx_queue, self.restart_s, self.timeline = tx_queue, restart_ms * 1e-3, timeline
        self.nodes, self.left, self.order = {}, {}, []
        self.idle_at, self.busy_s, self.frames_ok = 0.0, 0.0, 0
        self.cur, self.cur_start, self.cur_end, self.cur_outcome = None, 0.0, 0.0, OK
        self.bit_errors, self.stuck, self.loads = [], [], []
        self.rng = random.Random(seed)

    @property
    def current(self) -> tuple[WireFrame, float, float, str] | None:
        """The frame on the wire: (frame, start, end, outcome), or None."""
        return None if self.cur is None else (self.cur, self.cur_start, self.cur_end, OUTCOMES[self.cur_outcome])

    # -- nodes ------------------------------------------------------------
    def attach(self, name: str, listen_only: bool = False) -> NodeState:
        self.detach(name)
        node = NodeState(name, listen_only)
        self.nodes[name] = node
        self.order.append(node)
        return node

    def detach(self, name: str) -> None:
        """The node leaves the wire (its counters stay in :meth:`counters`)."""
        node: NodeState
        if name in self.nodes:
            node = self.nodes.pop(name)
            node.attached = False
            self.order.remove(node)
            self.left[name] = node

    @cython.ccall
    def submit(self, frame: WireFrame) -> cython.bint:
        """Queue a frame of ``frame.node`` (its ``ready`` time set); False when the node's queue is full."""
        node: NodeState = self.nodes[frame.node]
        if len(node.queue) >= self.tx_queue:
            node.n_refused += 1
            return False
        node.queue.append(frame)
        if node.head is None:
            node.head = frame
        frame.owner = node
        return True

    def add_load(self, can_id: int, dlc: int, period_s: float, at: float = 0.0, until: float = math.inf) -> Load:
        """A background sender: a ``dlc``-byte frame of ``can_id`` every ``period_s`` from ``at`` to ``until``."""
        load = Load(f"load-{len(self.loads)}", can_id, dlc, period_s, at, until)
        node: NodeState = self.attach(load.node)
        node.load = True
        self.loads.append(load)
        return load

    # -- time -------------------------------------------------------------
    @cython.cfunc
    def _stuck_until(self, t: cython.double) -> cython.double:
        """t, or the end of the stuck-dominant interval t lies in."""
        a: cython.double
        b: cython.double
        for a, b in self.stuck:
            if a <= t < b:
                t = b
        return t

    @cython.cfunc
    def _arbitration_at(self) -> cython.double:
        """When the next arbitration starts (inf: no frame waits)."""
        n: NodeState
        f: WireFrame
        first: cython.double = INF
        for n in self.order:
            if n.head is not None and n.connected and n.code != BUS_OFF:
                f = n.head
                if f.ready < first:
                    first = f.ready
        if first == INF:
            return first
        return self._stuck_until(max(self.idle_at, first)) if self.stuck else max(self.idle_at, first)

    @cython.cfunc
    def _next(self) -> cython.double:
        """When something happens next without new input (inf: nothing pending)."""
        n: NodeState
        f: WireFrame
        ld: Load
        t: cython.double = self.cur_end if self.cur is not None else self._arbitration_at()
        for n in self.order:
            if n.code == BUS_OFF:
                if self.restart_s > 0:
                    t = min(t, n.bus_off_at + self.restart_s + _RECOVERY * self.bit_time)
            elif n.head is not None and not n.connected:
                f = n.head
                t = min(t, max(f.ready, n.stub_idle))
        for ld in self.loads:
            if ld.next < ld.until:
                t = min(t, ld.next)
        return t

    def next_event(self) -> float | None:
        """When something happens next without new input (None: nothing pending)."""
        t: cython.double = self._next()
        return None if t == INF else t

    @cython.ccall
    def advance(self, t: cython.double) -> list:
        """Everything that happens up to time t, in order (a list of :class:`WireEvent`)."""
        events: list = []
        nxt: cython.double
        while True:
            nxt = self._next()
            if nxt > t:  # inf included: nothing pending
                return events
            self._step(nxt, events)

    @cython.ccall
    def busy(self) -> cython.bint:
        """A frame is on the wire, or a node that is not background load has one queued."""
        n: NodeState
        if self.cur is not None:
            return True
        for n in self.order:
            if n.head is not None and not n.load:
                return True
        return False

    @cython.ccall
    def run(self, limit: cython.int) -> list:
        """Lockstep: up to ``limit`` event instants, as fast as they come, while a frame is on the wire or a node
        that is not background load has one queued (background load alone does not run the clock on)."""
        events: list = []
        _i: cython.int
        nxt: cython.double
        for _i in range(limit):
            if not self.busy():
                return events
            nxt = self._next()
            if nxt == INF:
                return events
            while True:  # everything at that instant
                self._step(nxt, events)
                if self._next() > nxt:
                    break
        return events

    @cython.ccall
    def finish_current(self) -> list:
        """Complete the frame on the wire now (its outcome was decided when it started): its events carry its end
        time, and the next arbitration still waits for that time. Lets a caller hand deliveries out early."""
        events: list = []
        if self.cur is not None:
            self._finish(events)
        return events

    @cython.cfunc
    def _step(self, now: cython.double, events: list) -> cython.void:
        n: NodeState
        f: WireFrame
        ld: Load
        for ld in self.loads:
            if ld.next <= now and ld.next < ld.until:
                self.submit(new_frame(ld.node, ld.can_id, False, False, ld.dlc, bytes(ld.dlc), ld.next))
                ld.next += ld.period
        for n in self.order:
            if n.code == BUS_OFF and self.restart_s > 0 and \
                    now >= n.bus_off_at + self.restart_s + _RECOVERY * self.bit_time:
                n.code, n.tec, n.rec = ACTIVE, 0, 0
                self._status(n, now, events, _E_RESTARTED)
        for n in self.order:
            if n.head is not None and n.code != BUS_OFF and not n.connected:
                f = n.head
                if max(f.ready, n.stub_idle) <= now:
                    self._alone(n, max(f.ready, n.stub_idle), events)
        if self.cur is not None and self.cur_end <= now:
            self._finish(events)
            return
        if self.cur is None:
            start: cython.double = self._arbitration_at()
            if start <= now:
                self._arbitrate(start, events)

    @cython.cfunc
    def _alone(self, n: NodeState, start: cython.double, events: list) -> cython.void:
        """A disconnected node transmits on its own stub of wire: nobody acknowledges, nobody hears it."""
        frame: WireFrame = n.head
        frame.attempts += 1
        end: cython.double = start + (frame.bits - _TAIL + 2 + _FLAG) * self.bit_time
        n.stub_idle = end
        if self.timeline:
            events.append(_attempt(start, frame, end, frame.bits, ACK_ERROR, 1, True))
        self._ack_error(n, frame, end, events)
        self._status(n, end, events, 0)

    @cython.cfunc
    def _ack_error(self, tx: NodeState, frame: WireFrame, t: cython.double, events: list) -> cython.void:
        tx.n_tx_errors += 1
        tx.n_ack_errors += 1
        if tx.code != PASSIVE:  # the error-passive transmitter's ACK-error exception
            tx.tec += 8
        events.append(_event("error", t, frame, tx.only, _E_ACK | _E_PROT | _E_BUSERROR | _E_CNT,
                             _error_data(tx, _P_TX, _P_LOC_ACK, 0), True, None))

    @cython.cfunc
    def _arbitrate(self, start: cython.double, events: list) -> cython.void:
        n: NodeState
        winner: NodeState = None
        f: WireFrame
        contenders: cython.int = 0
        for n in self.order:  # the connected nodes with a frame ready: the smallest key wins
            if n.head is not None and n.code != BUS_OFF and n.connected:
                f = n.head
                if f.ready <= start:
                    contenders += 1
                    if winner is None or f.key < winner.head.key:
                        winner = n
        for n in self.order:
            if n is not winner and n.head is not None and n.code != BUS_OFF and n.connected and n.head.ready <= start:
                n.n_arbitration_lost += 1
        frame: WireFrame = winner.head
        frame.attempts += 1
        frame.won = start
        outcome: cython.int
        bits: cython.int
        if self.stuck and self._stuck_until(start) != start:
            outcome, bits = BIT_ERROR, 1 + _FLAG
        elif self.bit_errors and self._bit_error(frame, start):
            outcome, bits = BIT_ERROR, self.rng.randrange(1, frame.bits - _TAIL) + _FLAG
        elif not self._acknowledged(winner):
            outcome, bits = ACK_ERROR, frame.bits - _TAIL + 2 + _FLAG  # up to the ACK slot
        else:
            outcome, bits = OK, frame.bits
        self.cur, self.cur_start, self.cur_end, self.cur_outcome = frame, start, start + bits * self.bit_time, outcome
        if self.timeline:
            events.append(_attempt(start, frame, self.cur_end, bits, outcome, contenders, False))

    @cython.cfunc
    def _bit_error(self, frame: WireFrame, t: cython.double) -> cython.bint:
        be: BitErrors
        for be in self.bit_errors:
            if be.hits(frame, t, self.rng):
                return True
        return False

    @cython.cfunc
    def _acknowledged(self, tx: NodeState) -> cython.bint:
        n: NodeState
        for n in self.order:
            if n is not tx and n.connected and not n.listen_only and n.code != BUS_OFF:
                return True
        return False

    @cython.cfunc
    def _finish(self, events: list) -> cython.void:
        frame: WireFrame = self.cur
        start: cython.double = self.cur_start
        end: cython.double = self.cur_end
        outcome: cython.int = self.cur_outcome
        n: NodeState
        self.cur = None
        self.idle_at = end
        self.busy_s += end - start
        tx: NodeState = frame.owner
        if not tx.attached:  # its node left while the frame was on the wire
            return
        listeners: list = [n for n in self.order if n is not tx and n.hears()]
        if outcome == OK:
            tx.queue.popleft()
            tx.head = tx.queue[0] if tx.queue else None
            self.frames_ok += 1
            tx.n_tx += 1
            tx.tec = max(0, tx.tec - 1)
            for n in listeners:
                n.n_rx += 1
                n.rec = n.rec - 1 if 0 < n.rec <= 127 else (127 if n.rec > 127 else 0)
            events.append(_event("deliver", end, frame, tuple([n.name for n in listeners]), 0, b"", False, None))
            events.append(_event("confirm", end, frame, tx.only, 0, b"", False, None))
            self._status(tx, end, events, 0)
            for n in listeners:
                self._status(n, end, events, 0)
            return
        if outcome == ACK_ERROR:
            self._ack_error(tx, frame, end, events)
            self._status(tx, end, events, 0)
            return
        tx.n_tx_errors += 1
        tx.tec += 8
        events.append(_event("error", end, frame, tx.only, _E_PROT | _E_BUSERROR | _E_CNT,
                             _error_data(tx, _P_BIT | _P_TX, 0, 0), True, None))
        for n in listeners:
            n.n_rx_errors += 1
            n.rec += 1
            events.append(_event("error", end, frame, n.only, _E_PROT | _E_BUSERROR | _E_CNT,
                                 _error_data(n, _P_STUFF, 0, 0), True, None))
        self._status(tx, end, events, 0)
        for n in listeners:
            self._status(n, end, events, 0)

    # -- fault confinement -------------------------------------------------
    @cython.cfunc
    def _status(self, n: NodeState, t: cython.double, events: list, extra: cython.int) -> cython.void:
        """Move a node between error-active, error-passive and bus-off; report changes as SocketCAN does."""
        before: cython.int = n.code
        if n.tec > 255 and n.code != BUS_OFF:
            n.code, n.bus_off_at = BUS_OFF, t
            n.n_bus_off += 1
        elif n.code != BUS_OFF:
            n.code = PASSIVE if n.tec >= 128 or n.rec >= 128 else ACTIVE
        flags: cython.int = ((_C_TX_PASSIVE if n.tec >= 128 else _C_TX_WARNING if n.tec >= 96 else 0)
                             | (_C_RX_PASSIVE if n.rec >= 128 else _C_RX_WARNING if n.rec >= 96 else 0))
        if n.code == BUS_OFF and before != BUS_OFF:
            events.append(_event("error", t, None, n.only, _E_BUSOFF | _E_CNT, _error_data(n, 0, 0, 0), False, None))
        elif flags != n.flags or extra:
            crtl: cython.int = flags or (_C_ACTIVE if n.flags else 0)
            events.append(_event("error", t, None, n.only, _E_CRTL | _E_CNT | extra, _error_data(n, 0, 0, crtl), False, None))
        n.flags = flags
        if n.code != before:
            events.append(_event("state", t, None, n.only, 0, b"", False,
                                 {"state": STATES[n.code], "tec": n.tec, "rec": n.rec}))

    def counters(self) -> dict[str, dict]:
        """Per node: state, counters and statistics."""
        return {n.name: {"state": n.state, "tec": n.tec, "rec": n.rec, "attached": n.name in self.nodes, **n.stats}
                for n in (*self.left.values(), *self.nodes.values())}


@cython.cfunc
def _error_data(n: NodeState, prot: cython.int, loc: cython.int, crtl: cython.int) -> bytes:
    """A SocketCAN error frame's data: controller status, protocol error type and location, the counters."""
    return bytes([0, crtl, prot, loc, 0, 0, min(n.tec, 255), min(n.rec, 255)])
