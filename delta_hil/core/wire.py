"""A classic CAN bus frame by frame: bit lengths with stuffing, arbitration, ACK and fault confinement.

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
attempt: ACK, bit, stuff) are marked ``info["bus_error"]``, reported only to
clients that ask, as Linux reports them only with ``berr-reporting on``,
while state changes (warning, passive, bus-off, restarted) always are. Times are seconds on whatever
clock the caller advances (wall clock in real time, simulated time in
lockstep); the model itself knows no clock.
"""
from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, field

import anycrc

__all__ = ["frame_bits", "stuff_count", "arbitration_key", "WireFrame", "WireEvent", "NodeState", "Wire",
           "BitErrors", "ERR", "ERROR_FLAG_BITS"]

#: CRC-15 of classic CAN (polynomial 0x4599, initial value 0): leading zero bits do not change it
_CRC15 = anycrc.Model("CRC15-CAN")
#: bits after the CRC field: CRC delimiter, ACK slot, ACK delimiter, EOF, interframe space
TAIL_BITS = 1 + 1 + 1 + 7 + 3
#: an error flag (6), its echo is not counted, the error delimiter (8) and the interframe space (3)
ERROR_FLAG_BITS = 6 + 8 + 3
#: recessive bit times a bus-off node must see before it is error-active again
RECOVERY_BITS = 128 * 11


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


def _bits(can_id: int, extended: bool, remote: bool, dlc: int, data: bytes) -> tuple[int, int]:
    """The frame's bits SOF .. end of data as (value, length), most significant first (dominant = 0)."""
    if extended:
        fields = [(0, 1), (can_id >> 18, 11), (1, 1), (1, 1), (can_id & 0x3FFFF, 18), (int(remote), 1), (0, 1), (0, 1)]
    else:
        fields = [(0, 1), (can_id, 11), (int(remote), 1), (0, 1), (0, 1)]
    fields.append((dlc, 4))
    if not remote:
        fields.append((int.from_bytes(data, "big"), 8 * len(data)))
    value, length = 0, 0
    for v, n in fields:
        value, length = (value << n) | v, length + n
    return value, length


def crc15(value: int, length: int) -> int:
    """CAN's CRC-15 of a bit stream (value, length)."""
    return int(_CRC15.calc(value.to_bytes((length + 7) // 8, "big")))


def _stuff_step(state: tuple[int, int], bits: int, n: int) -> tuple[int, tuple[int, int]]:
    """Stuff bits among the n bits given (most significant first), from state (last bit, run length)."""
    last, run = state
    count = 0
    for i in range(n - 1, -1, -1):
        b = (bits >> i) & 1
        if b == last:
            run += 1
        else:
            last, run = b, 1
        if run == 5:
            count += 1
            last, run = 1 - b, 1  # the stuff bit
    return count, (last, run)


#: per state (last bit, run length) and byte: (stuff bits, state after): frames are stuffed a byte at a time
_STATES = [(-1, 0)] + [(b, r) for b in (0, 1) for r in range(1, 5)]
_STUFF = {st: [_stuff_step(st, byte, 8) for byte in range(256)] for st in _STATES}


def stuff_count(value: int, length: int) -> int:
    """Stuff bits of a bit stream: after five equal bits a complementary one is inserted (and counts in the next run)."""
    head = length % 8
    count, state = _stuff_step((-1, 0), value >> (length - head), head)
    for byte in (value & ((1 << (length - head)) - 1)).to_bytes((length - head) // 8, "big"):
        n, state = _STUFF[state][byte]
        count += n
    return count


def frame_bits(can_id: int, extended: bool = False, remote: bool = False, dlc: int = 0, data: bytes = b"") -> int:
    """Bits a classic frame occupies the bus for, interframe space included: stuffed SOF .. CRC, then 13 fixed bits."""
    value, length = _bits(can_id, extended, remote, dlc, data)
    crc = crc15(value, length)
    value, length = (value << 15) | crc, length + 15
    return length + stuff_count(value, length) + TAIL_BITS


def arbitration_key(can_id: int, extended: bool, remote: bool) -> tuple[int, ...]:
    """Orders frames as the wire's arbitration does (smallest wins), bit by bit after SOF: the 11 base ID bits;
    then a standard frame's RTR against an extended frame's SRR (recessive); then IDE (dominant in a standard frame);
    then the 18 ID extension bits and the extended frame's RTR."""
    if extended:
        return can_id >> 18, 1, 1, can_id & 0x3FFFF, int(remote)
    return can_id, int(remote), 0, 0, 0


@dataclass
class WireFrame:
    """A frame waiting in a node's queue or on the wire."""

    node: str
    can_id: int
    extended: bool = False
    remote: bool = False
    dlc: int = 0
    data: bytes = b""
    ready: float = 0.0  # when it reached the node's queue [s]
    attempts: int = 0
    bits: int = 0

    def __post_init__(self) -> None:
        self.bits = frame_bits(self.can_id, self.extended, self.remote, self.dlc, self.data)


@dataclass
class WireEvent:
    """What happened on the wire: ``deliver`` (to ``to``), ``confirm`` (to the sender), ``error`` (a SocketCAN error
    frame for ``to``), ``state`` (a node's new state), ``timeline`` (one transmission attempt)."""

    kind: str
    t: float
    frame: WireFrame | None = None
    to: tuple[str, ...] = ()
    error_id: int = 0
    error_data: bytes = b""
    info: dict = field(default_factory=dict)


@dataclass
class NodeState:
    """One controller on the bus: its queue, error counters and state."""

    name: str
    listen_only: bool = False
    connected: bool = True
    queue: deque = field(default_factory=deque)
    tec: int = 0
    rec: int = 0
    state: str = "active"  # active, passive, bus_off
    bus_off_at: float = 0.0
    stub_idle: float = 0.0  # a disconnected node's own wire stub is idle from here on
    flags: int = 0  # the controller-status bits last reported
    stats: dict = field(default_factory=lambda: {"tx": 0, "rx": 0, "tx_errors": 0, "rx_errors": 0, "ack_errors": 0,
                                                  "arbitration_lost": 0, "bus_off": 0, "refused": 0,
                                                  "rx_overflow": 0})

    @property
    def acks(self) -> bool:
        return self.connected and not self.listen_only and self.state != "bus_off"


@dataclass
class BitErrors:
    """Bit errors on the wire: probability ``p`` per transmission or the next ``burst`` transmissions, on frames of
    ``ids`` and senders ``nodes`` (all when empty), between ``at`` and ``until`` [s]."""

    p: float = 0.0
    burst: int = 0
    ids: frozenset[int] = frozenset()
    nodes: frozenset[str] = frozenset()
    at: float = 0.0
    until: float = math.inf
    enabled: bool = True  # switched by a caller whose clock is not the wire's (the bus process: simulated time)

    def hits(self, frame: WireFrame, t: float, rng: random.Random) -> bool:
        if not self.enabled or not (self.at <= t < self.until) or (self.ids and frame.can_id not in self.ids) or \
                (self.nodes and frame.node not in self.nodes):
            return False
        if self.burst > 0:
            self.burst -= 1
            return True
        return self.p > 0 and rng.random() < self.p


class Wire:
    """The bus: nodes, their queues, the frame on the wire; advanced by :meth:`advance` to a time, event by event."""

    def __init__(self, bitrate: int = 1_000_000, tx_queue: int = 10, restart_ms: float = 100.0, seed: int = 0) -> None:
        if bitrate <= 0 or tx_queue < 1 or restart_ms < 0:
            raise ValueError(f"bitrate must be > 0, tx_queue >= 1, restart_ms >= 0; got {bitrate}, {tx_queue}, {restart_ms}")
        self.bit_time = 1.0 / bitrate
        self.tx_queue, self.restart_s = tx_queue, restart_ms * 1e-3
        self.nodes: dict[str, NodeState] = {}
        self.left: dict[str, NodeState] = {}  # nodes that detached
        self.idle_at = 0.0  # the bus is idle from here on (after the last frame's interframe space)
        self.current: tuple[WireFrame, float, float, str] | None = None  # (frame, start, end, outcome)
        self.bit_errors: list[BitErrors] = []
        self.stuck: list[tuple[float, float]] = []  # stuck-dominant intervals
        self.loads: list[dict] = []  # background senders
        self.rng = random.Random(seed)
        self.busy_s = 0.0  # wire time of every transmission attempt, error flags included
        self.frames_ok = 0

    # -- nodes ------------------------------------------------------------
    def attach(self, name: str, listen_only: bool = False) -> NodeState:
        self.nodes[name] = NodeState(name, listen_only)
        return self.nodes[name]

    def detach(self, name: str) -> None:
        """The node leaves the wire (its counters stay in :meth:`counters`)."""
        if name in self.nodes:
            self.left[name] = self.nodes.pop(name)

    def submit(self, frame: WireFrame) -> bool:
        """Queue a frame of ``frame.node`` (its ``ready`` time set); False when the node's queue is full."""
        node = self.nodes[frame.node]
        if len(node.queue) >= self.tx_queue:
            node.stats["refused"] += 1
            return False
        node.queue.append(frame)
        return True

    def add_load(self, can_id: int, dlc: int, period_s: float, at: float = 0.0, until: float = math.inf) -> None:
        """A background sender: a ``dlc``-byte frame of ``can_id`` every ``period_s`` from ``at`` to ``until``."""
        name = f"load-{len(self.loads)}"
        self.attach(name)
        self.loads.append({"node": name, "id": can_id, "dlc": dlc, "period": period_s, "next": at, "until": until})

    # -- time -------------------------------------------------------------
    def _transmitting(self) -> list[NodeState]:
        return [n for n in self.nodes.values() if n.queue and n.state != "bus_off"]

    def _arbitration_instant(self) -> float | None:
        first = min((n.queue[0].ready for n in self.nodes.values() if n.queue and n.connected and n.state != "bus_off"),
                    default=None)
        if first is None:
            return None
        t = max(self.idle_at, first)
        for a, b in self.stuck:
            if a <= t < b:
                t = b
        return t

    def next_event(self) -> float | None:
        """When something happens next without new input (None: nothing pending)."""
        t = self.current[2] if self.current else self._arbitration_instant()
        for n in self.nodes.values():
            if n.state == "bus_off" and self.restart_s > 0:
                r = n.bus_off_at + self.restart_s + RECOVERY_BITS * self.bit_time
                t = r if t is None else min(t, r)
            elif n.queue and not n.connected:
                r = max(n.queue[0].ready, n.stub_idle)
                t = r if t is None else min(t, r)
        for ld in self.loads:
            if ld["next"] < ld["until"]:
                t = ld["next"] if t is None else min(t, ld["next"])
        return t

    def advance(self, t: float) -> list[WireEvent]:
        """Everything that happens up to time t, in order."""
        events: list[WireEvent] = []
        while True:
            nxt = self.next_event()
            if nxt is None or nxt > t:
                return events
            self._step(nxt, events)

    def finish_current(self) -> list[WireEvent]:
        """Complete the frame on the wire now (its outcome was decided when it started): its events carry its end
        time, and the next arbitration still waits for that time. Lets a caller hand deliveries out early."""
        events: list[WireEvent] = []
        if self.current:
            self._finish(events)
        return events

    def _step(self, now: float, events: list[WireEvent]) -> None:
        for ld in self.loads:
            if ld["next"] <= now and ld["next"] < ld["until"]:
                self.submit(WireFrame(ld["node"], ld["id"], dlc=ld["dlc"], data=bytes(ld["dlc"]), ready=ld["next"]))
                ld["next"] += ld["period"]
        for n in self.nodes.values():
            if n.state == "bus_off" and self.restart_s > 0 and now >= n.bus_off_at + self.restart_s + RECOVERY_BITS * self.bit_time:
                n.state, n.tec, n.rec = "active", 0, 0
                self._status(n, now, events, ERR.RESTARTED)
        for n in self._transmitting():
            if not n.connected and max(n.queue[0].ready, n.stub_idle) <= now:
                self._alone(n, max(n.queue[0].ready, n.stub_idle), events)
        if self.current and self.current[2] <= now:
            self._finish(events)
            return
        if self.current is None:
            start = self._arbitration_instant()
            if start is not None and start <= now:
                self._arbitrate(start, events)

    def _alone(self, n: NodeState, start: float, events: list[WireEvent]) -> None:
        """A disconnected node transmits on its own stub of wire: nobody acknowledges, nobody hears it."""
        frame = n.queue[0]
        frame.attempts += 1
        end = start + (frame.bits - TAIL_BITS + 2 + ERROR_FLAG_BITS) * self.bit_time
        n.stub_idle = end
        events.append(WireEvent("timeline", start, frame, info={"end": end, "bits": frame.bits, "outcome": "ack_error",
                                                                "attempt": frame.attempts, "contenders": 1, "stub": True}))
        self._ack_error(n, frame, end, events)
        self._status(n, end, events)

    def _ack_error(self, tx: NodeState, frame: WireFrame, t: float, events: list[WireEvent]) -> None:
        tx.stats["tx_errors"] += 1
        tx.stats["ack_errors"] += 1
        if tx.state != "passive":  # the error-passive transmitter's ACK-error exception
            tx.tec += 8
        events.append(WireEvent("error", t, frame, (tx.name,), ERR.ACK | ERR.PROT | ERR.BUSERROR | ERR.CNT,
                                self._error_data(tx, prot=ERR.PROT_TX, loc=ERR.PROT_LOC_ACK), {"bus_error": True}))

    def _arbitrate(self, start: float, events: list[WireEvent]) -> None:
        ready = [n for n in self._transmitting() if n.connected and n.queue[0].ready <= start]
        winner = min(ready, key=lambda n: arbitration_key(n.queue[0].can_id, n.queue[0].extended, n.queue[0].remote))
        for n in ready:
            if n is not winner:
                n.stats["arbitration_lost"] += 1
        frame = winner.queue[0]
        frame.attempts += 1
        tb = self.bit_time
        if any(a <= start < b for a, b in self.stuck):
            outcome, bits = "bit_error", 1 + ERROR_FLAG_BITS
        elif any(be.hits(frame, start, self.rng) for be in self.bit_errors):
            outcome, bits = "bit_error", self.rng.randrange(1, frame.bits - TAIL_BITS) + ERROR_FLAG_BITS
        elif not any(n.acks for n in self.nodes.values() if n is not winner):
            outcome, bits = "ack_error", frame.bits - TAIL_BITS + 2 + ERROR_FLAG_BITS  # up to the ACK slot
        else:
            outcome, bits = "ok", frame.bits
        self.current = (frame, start, start + bits * tb, outcome)
        events.append(WireEvent("timeline", start, frame, info={
            "end": start + bits * tb, "bits": bits, "outcome": outcome, "attempt": frame.attempts,
            "contenders": len(ready)}))

    def _finish(self, events: list[WireEvent]) -> None:
        assert self.current is not None
        frame, start, end, outcome = self.current
        self.current = None
        self.idle_at = end
        self.busy_s += end - start
        tx = self.nodes.get(frame.node)
        if tx is None:  # its node left while the frame was on the wire
            return
        listeners = [n for n in self.nodes.values() if n is not tx and n.connected and n.state != "bus_off"]
        if outcome == "ok":
            tx.queue.popleft()
            self.frames_ok += 1
            tx.stats["tx"] += 1
            tx.tec = max(0, tx.tec - 1)
            for n in listeners:
                n.stats["rx"] += 1
                n.rec = n.rec - 1 if 0 < n.rec <= 127 else (127 if n.rec > 127 else 0)
            events.append(WireEvent("deliver", end, frame, tuple(n.name for n in listeners)))
            events.append(WireEvent("confirm", end, frame, (tx.name,)))
            for n in (tx, *listeners):
                self._status(n, end, events)
            return
        if outcome == "ack_error":
            self._ack_error(tx, frame, end, events)
        else:
            tx.stats["tx_errors"] += 1
            tx.tec += 8
            events.append(WireEvent("error", end, frame, (tx.name,), ERR.PROT | ERR.BUSERROR | ERR.CNT,
                                    self._error_data(tx, prot=ERR.PROT_BIT | ERR.PROT_TX), {"bus_error": True}))
            for n in listeners:
                n.stats["rx_errors"] += 1
                n.rec += 1
                events.append(WireEvent("error", end, frame, (n.name,), ERR.PROT | ERR.BUSERROR | ERR.CNT,
                                        self._error_data(n, prot=ERR.PROT_STUFF), {"bus_error": True}))
        for n in (tx, *(listeners if outcome == "bit_error" else ())):
            self._status(n, end, events)

    # -- fault confinement -------------------------------------------------
    def _error_data(self, n: NodeState, prot: int = 0, loc: int = 0, crtl: int = 0) -> bytes:
        return bytes([0, crtl, prot, loc, 0, 0, min(n.tec, 255), min(n.rec, 255)])

    def _status(self, n: NodeState, t: float, events: list[WireEvent], extra: int = 0) -> None:
        """Move a node between error-active, error-passive and bus-off; report changes as SocketCAN does."""
        before = n.state
        if n.tec > 255 and n.state != "bus_off":
            n.state, n.bus_off_at = "bus_off", t
            n.stats["bus_off"] += 1
        elif n.state != "bus_off":
            n.state = "passive" if n.tec >= 128 or n.rec >= 128 else "active"
        flags = ((ERR.CRTL_TX_PASSIVE if n.tec >= 128 else ERR.CRTL_TX_WARNING if n.tec >= 96 else 0)
                 | (ERR.CRTL_RX_PASSIVE if n.rec >= 128 else ERR.CRTL_RX_WARNING if n.rec >= 96 else 0))
        if n.state == "bus_off" and before != "bus_off":
            events.append(WireEvent("error", t, None, (n.name,), ERR.BUSOFF | ERR.CNT, self._error_data(n)))
        elif flags != n.flags or extra:
            crtl = flags or (ERR.CRTL_ACTIVE if n.flags else 0)
            events.append(WireEvent("error", t, None, (n.name,), ERR.CRTL | ERR.CNT | extra, self._error_data(n, crtl=crtl)))
        n.flags = flags
        if n.state != before:
            events.append(WireEvent("state", t, None, (n.name,), info={"state": n.state, "tec": n.tec, "rec": n.rec}))

    def counters(self) -> dict[str, dict]:
        """Per node: state, counters and statistics."""
        return {n.name: {"state": n.state, "tec": n.tec, "rec": n.rec, "attached": n.name in self.nodes, **n.stats}
                for n in (*self.left.values(), *self.nodes.values())}

