"""The passive checker's pass over frames (``delta-hil check --log``, ``check --listen``, the live page's warnings).

Written in Cython's pure Python mode and compiled at install like the kernels (:mod:`delta_hil.system.compiled`
chooses the build; the same file runs interpreted): a log's frames come in at the speed python-can reads them,
and the pass costs a fraction of that read. :class:`Pass` keeps, per DBC message, a :class:`Stream` (its arrival
figures, its E2E state and the signals the rules read) and applies every per-frame rule of
:class:`delta_hil.app.checker.PassiveChecker` in one place; the report is assembled from its state there.

Signals are read as cantools defines them: for a message whose codec is generated from its cantools objects
(:mod:`delta_hil.bus.framecodec`) and whose payload fits 64 bits, straight from the payload's integer with each
signal's shift, mask, sign, scale and offset (the generated codec's own fields, nothing retyped); for any other
message through its codec's ``decode``. A test holds the pass to the same rules written with cantools' decode.
"""
from __future__ import annotations

import math
from collections import defaultdict
from typing import Any

import can
import cython
from cantools.database.can import Database

from delta_hil.bus.framecodec import IDENTITY, Layout
from delta_hil.bus.protocol import _CRC8_H2F, codecs, is_e2e, signal_wrap
from delta_hil.runtime.ticks import unwrap_tick
from delta_hil.system.stats import Distribution

#: True in the extension module, False where this source is interpreted
COMPILED: bool = cython.compiled

__all__ = ["Pass", "Stream", "TRANSITIONS", "EXAMPLES_KEPT", "BACKWARDS_S", "always_in_range"]

#: allowed transitions of each status frame's Mode (a mode may always repeat)
TRANSITIONS: dict[str, dict[str, set[str]]] = {
    "PlantStatus": {"waiting": {"running", "finished", "fault", "aborted"}, "running": {"finished", "fault", "aborted"},
                    "finished": set(), "fault": {"aborted"}, "aborted": set()},
    "ControllerStatus": {"starting": {"ready", "running", "fault", "finished", "aborted"},
                         "ready": {"running", "fault", "finished", "aborted"}, "running": {"fault", "finished", "aborted"},
                         "fault": {"finished", "aborted"}, "finished": set(), "aborted": set()},
}
EXAMPLES_KEPT = 20  #: violations of each check kept as examples (all of them are counted)
#: a frame stamped more than this before the latest frame so far goes back in time (a log's own order may wobble
#: by less: receivers stamp frames on their own clocks) [s]
BACKWARDS_S = 0.1
#: the values of a frame no rule decodes (never written)
_NOTHING: dict = {}
#: the largest magnitude a signal read through C doubles may take and stay exact (2^53)
EXACT = 9007199254740992.0


def _crc_table() -> list[int]:
    """The byte table of the E2E profile-2 CRC (CRC8-H2F: not reflected, initial and final XOR 0xFF), read from the
    CRC library's own model: the register after byte ``j`` from 0 is the CRC of byte ``j ^ 0xFF`` from 0xFF, XOR 0xFF."""
    return [_CRC8_H2F.calc(bytes((j ^ 0xFF,))) ^ 0xFF for j in range(256)]


CRC_TABLE = cython.declare(list, _crc_table())

# what a message's frames take part in beyond the per-frame rules
OTHER = cython.declare(cython.int, 0)
FEEDBACK1 = cython.declare(cython.int, 1)
FEEDBACK2 = cython.declare(cython.int, 2)
COMMAND = cython.declare(cython.int, 3)
STATUS = cython.declare(cython.int, 4)  # a status frame with a Mode (TRANSITIONS)


@cython.cfunc
def _finite(x: cython.double) -> cython.bint:
    return x - x == 0.0  # NaN and +-inf give NaN


@cython.ccall
def profile2_crc(data: bytearray, length: cython.int, data_id: cython.int) -> cython.int:
    """The E2E profile-2 CRC of a payload: bytes 1 to ``length`` - 1, then the alive counter's ``data_id``."""
    crc: cython.int = 0xFF
    i: cython.Py_ssize_t
    for i in range(1, length):
        crc = CRC_TABLE[crc ^ data[i]]
    return CRC_TABLE[crc ^ data_id] ^ 0xFF


def always_in_range(s: Any) -> bool:
    """Whether every raw value of integer signal ``s`` scales into its DBC range (no frame can break it)."""
    if s.is_float or s.minimum is None or s.maximum is None:
        return s.minimum is None and s.maximum is None
    raw = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
    ends = [s.offset + s.scale * r for r in raw]
    return s.minimum - 1e-9 <= min(ends) and max(ends) <= s.maximum + 1e-9


@cython.final
@cython.cclass
class Field:
    """One signal read from a payload's 64-bit integers: its value is ``raw * scale + offset`` in doubles, exact
    where the generated codec's integer arithmetic is (every value within 2^53)."""

    name = cython.declare(str, visibility="readonly")
    shift = cython.declare(cython.int, visibility="readonly")
    mask = cython.declare(cython.ulonglong, visibility="readonly")
    big = cython.declare(cython.bint, visibility="readonly")
    signed = cython.declare(cython.bint, visibility="readonly")
    scale = cython.declare(cython.double, visibility="readonly")
    offset = cython.declare(cython.double, visibility="readonly")

    def __init__(self, f: Any) -> None:
        self.name, self.shift, self.mask, self.big, self.signed = f.name, f.shift, f.mask, f.big_endian, f.signed
        self.scale, self.offset = (1.0, 0.0) if f.kind == IDENTITY else (float(f.scale), float(f.offset))

    @cython.ccall
    def value(self, little: cython.ulonglong, big: cython.ulonglong) -> cython.double:
        """The physical value in the payload whose little- and big-endian integers are ``little`` and ``big``."""
        raw: cython.ulonglong = ((big if self.big else little) >> self.shift) & self.mask
        if self.signed and raw > self.mask >> 1:
            return -cython.cast(cython.double, self.mask - raw + 1) * self.scale + self.offset
        return cython.cast(cython.double, raw) * self.scale + self.offset


@cython.final
@cython.cclass
class Durations:
    """Durations [s] gathered in C and handed to a :class:`~delta_hil.system.stats.Distribution` in blocks of its
    ``BLOCK`` (a Python call per value would cost as much as the rest of a frame's rules)."""

    pending = cython.declare(list)
    binned = cython.declare(object)

    def __init__(self) -> None:
        self.pending, self.binned = [], Distribution()

    @cython.cfunc
    def push(self, x: cython.double) -> cython.void:
        self.pending.append(x)
        if len(self.pending) >= Distribution.BLOCK:
            self.flush()

    @cython.ccall
    def flush(self) -> cython.void:
        """Bin what was gathered."""
        if self.pending:
            self.binned.add(self.pending)
            self.pending = []

    @property
    def distribution(self) -> Distribution:
        """Every duration pushed, binned."""
        self.flush()
        return self.binned


def _exact(f: Any) -> bool:
    """Whether the generated codec's field ``f`` reads the same through :class:`Field`'s doubles: at most 53 bits,
    and every scaled value within 2^53 (an integer scaling's values are exact integers)."""
    top = float(f.mask) * abs(float(f.scale if f.kind != IDENTITY else 1)) + abs(float(f.offset if f.kind != IDENTITY else 0))
    return f.mask < (1 << 53) and top < EXACT


@cython.final
@cython.cclass
class Stream:
    """One DBC message in the pass: its layout, its arrival figures (count, first and last, longest interval,
    intervals longer than ``gap`` [s], and how much later than its ``cycle`` [s] each frame came after the one
    before), its E2E state and the signals the rules read."""

    name = cython.declare(str, visibility="readonly")
    extended = cython.declare(cython.bint, visibility="readonly")
    length = cython.declare(cython.int, visibility="readonly")
    e2e = cython.declare(cython.bint, visibility="readonly")
    role = cython.declare(cython.int, visibility="readonly")
    cycle = cython.declare(cython.double, visibility="readonly")
    gap = cython.declare(cython.double, visibility="readonly")
    n = cython.declare(cython.longlong, visibility="readonly")
    first = cython.declare(cython.double, visibility="readonly")
    last = cython.declare(cython.double, visibility="readonly")
    longest = cython.declare(cython.double, visibility="readonly")
    gaps = cython.declare(cython.longlong, visibility="readonly")
    durations = cython.declare(Durations)  # how much later than its cycle each frame came
    counter = cython.declare(cython.int, visibility="readonly")  # the last alive counter, -1 before the first
    last_data = cython.declare(object)  # the last frame's payload (a frame is not changed once fed)
    advanced = cython.declare(cython.bint)
    e2e_length = cython.declare(cython.int)
    data_ids = cython.declare(list)  # the data ID appended to the CRC's input, per alive counter
    codec = cython.declare(object)  # the generated Layout or the cantools Message (decode(data, decode_choices=False))
    fields = cython.declare(dict)  # name -> Field, where the payload is read through C integers
    big = cython.declare(cython.bint)  # a field reads the big-endian integer
    ranges = cython.declare(list)  # (name, lo, hi, unit) of the signals whose raw values can leave their DBC range
    tick = cython.declare(object)  # the Tick signal's Field (Feedback1, Command), None where it is decoded
    named = cython.declare(list)  # (signal, raw -> name) of the value-table names the status rules read
    decoded = cython.declare(cython.bint)  # a rule reads a signal it has no Field for: each frame is decoded

    def __init__(self, msg: Any, codec: Any, gap_factor: float) -> None:
        self.name, self.extended, self.length = msg.name, msg.is_extended_frame, msg.length
        self.cycle = msg.cycle_time * 1e-3 if msg.cycle_time else 0.0
        self.gap = gap_factor * msg.cycle_time * 1e-3 if msg.cycle_time else math.inf
        self.n, self.first, self.last, self.longest, self.gaps = 0, 0.0, 0.0, 0.0, 0
        self.durations = Durations()
        self.e2e, self.counter, self.last_data, self.advanced = is_e2e(msg), -1, b"", False
        if self.e2e:
            e2e = msg.autosar.e2e
            self.e2e_length, self.data_ids = e2e.payload_length, list(e2e.data_ids)
        self.role = {"Feedback1": FEEDBACK1, "Feedback2": FEEDBACK2, "Command": COMMAND}.get(
            msg.name, STATUS if msg.name in TRANSITIONS else OTHER)
        self.codec = codec
        fast = isinstance(codec, Layout) and codec.length <= 8
        self.fields = {f.name: Field(f) for f in codec.fields if _exact(f)} if fast else {}
        self.big = any(f.big for f in self.fields.values())
        self.ranges = [(s.name, -math.inf if s.minimum is None else s.minimum, math.inf if s.maximum is None else s.maximum,
                        s.unit or "") for s in msg.signals if not always_in_range(s)]
        self.tick = self.fields.get("Tick") if self.role in (FEEDBACK1, COMMAND) else None
        self.named = [(s.name, {int(k): str(v) for k, v in s.choices.items()}) for s in msg.signals
                      if s.choices and s.name in ("Mode", "TimingMode")]
        self.decoded = (self.role == STATUS or (self.role in (FEEDBACK1, COMMAND) and self.tick is None)
                        or any(name not in self.fields for name, *_ in self.ranges))

    @cython.cfunc
    def arrive(self, t: cython.double) -> cython.void:
        if self.n:
            dt: cython.double = t - self.last
            self.longest = max(self.longest, dt)
            self.gaps += dt > self.gap
            self.durations.push(max(dt - self.cycle, 0.0))
        else:
            self.first = t
        self.n += 1
        self.last = t

    @property
    def late(self) -> Distribution:
        """How much later than its cycle [s] each frame came after the one before."""
        return self.durations.distribution

    @property
    def mean(self) -> float:
        """The mean interval [s] (at least two frames)."""
        return (self.last - self.first) / (self.n - 1)


@cython.final
@cython.cclass
class Pass:
    """Every frame's per-frame rules, in arrival order: :meth:`feed` one python-can message (timestamp in seconds),
    or :meth:`feed_all`. The violations of each rule are counted and the first :data:`EXAMPLES_KEPT` kept."""

    frames = cython.declare(cython.longlong, visibility="readonly")
    has_span = cython.declare(cython.bint)
    first_t = cython.declare(cython.double)
    last_t = cython.declare(cython.double)
    violations = cython.declare(object, visibility="readonly")  # check -> the first EXAMPLES_KEPT texts
    violation_count = cython.declare(object, visibility="readonly")  # check -> count
    by_id = cython.declare(dict)
    streams = cython.declare(dict, visibility="readonly")  # by message name
    tick_wrap = cython.declare(cython.longlong, visibility="readonly")  # Command carries the feedback tick modulo this
    # tick mod tick_wrap -> when its feedback was complete: its Feedback2 (the pair's second frame, the one the
    # deadline runs from), or its Feedback1 until that comes
    fb_time = cython.declare(dict)
    has_fb1 = cython.declare(cython.bint)  # the last Feedback1's alive counter and tick: its Feedback2 shares the counter
    fb1_counter = cython.declare(cython.int)
    fb1_tick = cython.declare(cython.longlong)
    has_fb_tick = cython.declare(cython.bint)
    fb_tick = cython.declare(cython.longlong)
    first_fb_tick = cython.declare(cython.longlong)  # the capture's first Feedback1 tick: its streams start there
    latencies = cython.declare(Durations)  # each command's, from its feedback [s]
    deadline = cython.declare(cython.double)  # [s]
    cmd_late = cython.declare(cython.longlong, visibility="readonly")  # commands later than the deadline after their Feedback2
    mode = cython.declare(dict, visibility="readonly")  # status message -> its last Mode
    sim_time = cython.declare(object, visibility="readonly")  # PlantStatus.SimTime, unwrapped [s], None before the first
    sim_bits = cython.declare(cython.int)
    sim_lsb = cython.declare(cython.double)
    lockstep = cython.declare(cython.bint, visibility="readonly")

    def __init__(self, db: Database, gap_factor: float, command_deadline_s: float) -> None:
        cods = codecs(db)
        self.streams = {m.name: Stream(m, cods[m.name], gap_factor) for m in db.messages}
        self.by_id = {m.frame_id: self.streams[m.name] for m in db.messages}
        self.frames, self.has_span, self.first_t, self.last_t = 0, False, 0.0, 0.0
        self.violations, self.violation_count = defaultdict(list), defaultdict(int)
        self.tick_wrap = signal_wrap(db, "Command", "Tick")
        self.fb_time = {}
        self.has_fb1, self.fb1_counter, self.fb1_tick = False, -1, 0
        self.has_fb_tick, self.fb_tick, self.first_fb_tick = False, 0, 0
        self.latencies, self.deadline, self.cmd_late = Durations(), command_deadline_s, 0
        self.mode, self.sim_time, self.lockstep = {}, None, False
        sim = db.get_message_by_name("PlantStatus").get_signal_by_name("SimTime")
        self.sim_bits, self.sim_lsb = sim.length, float(sim.scale)  # it wraps at 2^bits LSB (4.66 h)

    @property
    def cmd_latency(self) -> Distribution:
        """Each command's latency from its feedback [s]."""
        return self.latencies.distribution

    @property
    def first(self) -> float | None:
        """The earliest frame's timestamp [s] (frames stamped backwards excluded), None before any."""
        return self.first_t if self.has_span else None

    @property
    def last(self) -> float | None:
        """The latest frame's timestamp [s], None before any."""
        return self.last_t if self.has_span else None

    @cython.ccall
    def flag(self, check: str, text: str) -> cython.void:
        """Count a violation of ``check``; keep its text among the first :data:`EXAMPLES_KEPT`."""
        self.violation_count[check] += 1
        kept: list = self.violations[check]
        if len(kept) < EXAMPLES_KEPT:
            kept.append(text)

    def _where(self, f: Any) -> str:
        """A frame's ID and time since the first frame, for a violation's text (written only for violations)."""
        return f"0x{f.arbitration_id:X} at {float(f.timestamp) - (self.first_t if self.has_span else 0.0):.6f} s"

    def feed_all(self, frames: Any) -> None:
        """:meth:`feed` every frame of an iterable (a python-can reader)."""
        for f in frames:
            self.feed(f)

    @cython.ccall
    def feed(self, f: can.Message) -> cython.void:
        """Apply the per-frame rules to one frame."""
        t: cython.double = float(f.timestamp)
        self.frames += 1
        if not _finite(t):  # nothing to time it by: counted and named, not judged further
            self.flag("timestamps", f"frame {self.frames} (0x{f.arbitration_id:X}) is stamped {t}")
            return
        if self.has_span and t < self.last_t - BACKWARDS_S:  # named; the log's span stays that of the others
            self.flag("timestamps", f"frame {self.frames} (0x{f.arbitration_id:X}) is stamped {self.last_t - t:.6f} s "
                                    "before the latest frame before it")
        elif self.has_span:
            self.first_t, self.last_t = min(self.first_t, t), max(self.last_t, t)
        else:
            self.has_span, self.first_t, self.last_t = True, t, t
        if f.is_error_frame:
            self.flag("frame format", f"error frame at {t - (self.first_t if self.has_span else t):.6f} s")
            return
        s: Stream = self.by_id.get(f.arbitration_id)
        if s is None or f.is_extended_id != s.extended:
            self.flag("known IDs", f"frame {self._where(f)} is not in the DBC" + (" (extended)" if f.is_extended_id else ""))
            return
        if f.is_remote_frame:
            self.flag("frame format", f"remote frame {self._where(f)} ({s.name} defines none)")
            return
        payload = f.data  # python-can's Message holds a bytearray; any other payload is copied into one
        data: bytearray = payload if type(payload) is bytearray else bytearray(payload)
        if f.dlc != s.length or len(data) != s.length:
            self.flag("DLC", f"{s.name} {self._where(f)} has DLC {f.dlc}, the DBC says {s.length}")
            return
        s.arrive(t)
        if s.e2e and not self._e2e(s, data, f):
            return
        # the payload decoded by its codec where a rule reads a signal the stream has no Field for
        values: dict = s.codec.decode(bytes(data), decode_choices=False) if s.decoded else _NOTHING
        little: cython.ulonglong = 0
        big: cython.ulonglong = 0
        i: cython.Py_ssize_t
        if s.fields:  # the payload as one integer each way (at most 8 bytes: a stream reads Fields only then)
            for i in range(s.length):
                little |= cython.cast(cython.ulonglong, data[i]) << (8 * i)
            if s.big:
                for i in range(s.length):
                    big = (big << 8) | data[i]
        for name, lo, hi, unit in s.ranges:  # the signals that can leave their range (status and control frames)
            fl: Field = s.fields.get(name)
            v = fl.value(little, big) if fl is not None else values[name]
            if not lo - 1e-9 <= v <= hi + 1e-9:
                self.flag("signal ranges", f"{s.name}.{name} = {float(v)} {unit} outside [{lo}, {hi}] {self._where(f)}")
        if s.role == FEEDBACK1 or s.role == COMMAND:
            tick: cython.longlong = (cython.cast(cython.longlong, cython.cast(Field, s.tick).value(little, big))
                                     if s.tick is not None else int(values["Tick"]))
            if s.role == FEEDBACK1:
                self._feedback1(s, tick, t, f)
            else:
                self._command(tick, t, f)
        elif s.role == FEEDBACK2:
            if self.has_fb1 and s.counter >= 0 and self.fb1_counter == s.counter and self.fb1_tick % self.tick_wrap in self.fb_time:
                self.fb_time[self.fb1_tick % self.tick_wrap] = t
        elif s.role == STATUS:
            self._status(s, values, f)

    @cython.cfunc
    def _e2e(self, s: Stream, data: bytearray, f: can.Message) -> cython.bint:
        """The E2E profile-2 rules (CRC, alive counter, one sender); False when the frame's CRC is bad (not judged
        further)."""
        if profile2_crc(data, s.e2e_length, s.data_ids[data[1] & 0x0F]) != data[0]:
            self.flag("E2E CRC", f"{s.name} {self._where(f)}: bad CRC")
            return False
        c: cython.int = data[1] & 0x0F
        last: cython.int = s.counter
        before = s.last_data
        advanced: cython.bint = s.advanced
        s.counter, s.last_data, s.advanced = c, data, last < 0 or c == (last + 1) % 16
        if last >= 0 and c == last and data != before and advanced:  # no duplicate, no frozen counter
            self.flag("single sender", f"{s.name} {self._where(f)}: counter {c} repeated with other data right after "
                                       "it advanced: a second stream of this ID")
        elif last >= 0 and c != (last + 1) % 16:
            self.flag("alive counters", f"{s.name} {self._where(f)}: counter {last} -> {c} "
                                        f"({'repeated' if c == last else 'skipped'})")
        return True

    @cython.cfunc
    def _feedback1(self, s: Stream, tick: cython.longlong, t: cython.double, f: can.Message) -> cython.void:
        if self.has_fb_tick and tick != (self.fb_tick + 1) % 65536:
            backwards: cython.bint = (tick - self.fb_tick) % 65536 > 32768 or tick == self.fb_tick
            self.flag("ticks", f"Feedback1 tick {self.fb_tick} -> {tick} {self._where(f)}"
                      + (" goes backwards" if backwards else " skips"))
        if not self.has_fb_tick:
            self.first_fb_tick = tick
        self.has_fb_tick, self.fb_tick = True, tick
        self.fb_time[tick % self.tick_wrap] = t
        self.has_fb1, self.fb1_counter, self.fb1_tick = True, s.counter, tick

    @cython.cfunc
    def _command(self, k: cython.longlong, t: cython.double, f: can.Message) -> cython.void:
        t_fb = self.fb_time.pop(k, None)
        if t_fb is None and self.before_capture(k):
            pass  # it answers a feedback sent before the capture began (a listener joining a run): not judged
        elif t_fb is None:
            self.flag("command answers", f"Command for tick {k} {self._where(f)} answers no pending feedback")
        else:
            latency: cython.double = t - cython.cast(cython.double, t_fb)
            self.latencies.push(latency)
            self.cmd_late += latency > self.deadline

    @cython.ccall
    def before_capture(self, k: cython.longlong) -> cython.bint:
        """Whether a Command's tick ``k`` (modulo the Command's wrap) answers a feedback sent before the capture began:
        no Feedback1 seen yet, or ``k`` unwrapped behind the latest feedback tick lands before the first one (a
        Command ahead of the latest feedback never does). A capture's streams start at its first whole tick."""
        if not self.has_fb_tick:
            return True
        behind: cython.longlong = (self.fb_tick - k) % self.tick_wrap
        return behind < self.tick_wrap // 2 and self.fb_tick - behind < self.first_fb_tick

    def _status(self, s: Stream, v: dict, f: Any) -> None:
        for name, table in s.named:  # the value-table names the status rules read (modes)
            v[name] = table.get(v[name], v[name])
        mode = str(v["Mode"])
        last = self.mode.get(s.name)
        if last is not None and mode != last and mode not in TRANSITIONS[s.name].get(last, set()):
            self.flag("status modes", f"{s.name} mode {last} -> {mode} {self._where(f)} is not a valid transition")
        self.mode[s.name] = mode
        if s.name == "PlantStatus":
            self.lockstep = self.lockstep or v["TimingMode"] == "lockstep"
            raw = round(float(v["SimTime"]) / self.sim_lsb)
            before = None if self.sim_time is None else round(self.sim_time / self.sim_lsb)
            full = raw if before is None else unwrap_tick(raw, before, self.sim_bits)  # the nearest, across its wrap
            if before is not None and full < before:
                self.flag("status modes", f"PlantStatus SimTime {self.sim_time:.3f} -> {full * self.sim_lsb:.3f} s "
                                          f"{self._where(f)} goes backwards")
            self.sim_time = full * self.sim_lsb
