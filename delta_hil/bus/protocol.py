"""The CAN protocol: the DBC in ``dbc/`` is the model; frames are encoded and decoded only through it.

End-to-end protection: AUTOSAR E2E profile 2 (cantools' ``autosar.end_to_end``)
on every frame: the control frames (Command, Feedback1, Feedback2, PlantControl) and the status frames, whose
watchdog state and final modes matter as much. Profile 2 was chosen over
profile 5 because it costs 12 bits of an 8-byte classic frame (CRC8-H2F in
byte 0, 4-bit alive counter in byte 1) where profile 5 costs 24 (CRC16 + 8-bit
counter), and the per-tick data (3 x 24-bit counters, 3 x 14-bit DAC codes and
a tick number) would no longer fit two plus one frames; CRC8-H2F keeps a Hamming
distance of 4 over the 56 protected bits. The data ID changes with the counter
(profile 2's DataIDList): ``E2EDataID`` of the message (a DBC attribute) plus
the counter value, so no two frames of different messages share one. The list
is attached to each cantools message once, when the database loads
(``message.autosar.e2e``), and cantools' profile-2 helpers are called with the
message's list and layout. The CRC itself (CRC8-H2F, the AUTOSAR CRC-8 of
polynomial 0x2F) is computed by anycrc's table-driven C code instead of
cantools' path through crccheck, which computes it bit by bit in Python
(docs/timing.md has the figures). :func:`profile2_crc` is cantools'
``compute_profile2_crc`` with that engine (same protected bytes, same data ID
per counter) and a test checks it against cantools bit for bit on every
counter of every E2E message. Enumerations (modes, requests, fault codes, the
law) are the DBC's value tables: frames are encoded and decoded by choice name.

The DBC ships inside the package (``importlib.resources``, resource
``delta_hil.dbc/delta_hil.dbc``, which is the source tree's ``dbc/`` folder);
``DELTA_HIL_DBC`` or ``--dbc`` point to another file.

Receivers check, in this order and counting each rejection by reason: error
frame, remote frame, extended or unknown ID, DLC, E2E CRC, alive counter. As
profile 2's MaxDeltaCounter, the counter may advance by 1 to ``max_delta_counter``
(3 by default): a gap is frames lost on the way, counted under ``lost`` but the
frame that arrives is good data; a repeated counter (a duplicate or stale frame)
or a larger jump (a reordered or long-lost stream) is rejected. The first frame
of a stream is accepted. (The conformance checker is stricter: any gap is a
finding there.) A valid frame that repeats the counter of the frame before but
carries other data, right after an accepted frame, is neither a duplicate nor
a frozen counter: it is rejected as ``interleaved``, and three of them within
16 frames of the message set :attr:`Codec.conflict`, a second sender of that
message on the bus (the nodes go to their safe state).
"""
from __future__ import annotations

import os
import sys
from collections import Counter, deque
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any, cast
from weakref import WeakKeyDictionary

import anycrc
import can
import cantools
from cantools.database.can import Database, Message
from cantools.database.can.formats.arxml import AutosarEnd2EndProperties, AutosarMessageSpecifics

from delta_hil.bus.frame import Received
from delta_hil.bus.framecodec import Layout, layout
from delta_hil.errors import InputError

__all__ = ["alive_counter",
    "DBC_PATH",
    "ProtocolError",
    "dbc_path",
    "load_database",
    "is_e2e",
    "profile2_crc",
    "choices",
    "signal_wrap", "signal_wrap_value",
    "check_config_against_dbc",
    "Codec",
    "codecs",
    "RxStats",
    "frame_bits_worst_case",
    "worst_case_bus_load",
]

def _packaged_dbc() -> Path:
    """The DBC as installed (resource package ``delta_hil.dbc``), or, imported from a source tree that is not
    installed (``python -m controller`` inside a checkout), that tree's own ``dbc/delta_hil.dbc``."""
    try:
        return Path(str(files("delta_hil.dbc").joinpath("delta_hil.dbc")))
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[2] / "dbc" / "delta_hil.dbc"


#: the protocol's DBC file as installed with the package (override with the DELTA_HIL_DBC environment variable or --dbc)
DBC_PATH = _packaged_dbc()

#: the messages the nodes need
MESSAGES = ("Command", "Feedback1", "Feedback2", "PlantControl", "PlantStatus", "ControllerStatus")


class ProtocolError(InputError):
    """The DBC is missing or corrupt, or a value cannot be encoded."""


def dbc_path(path: str | Path | None = None) -> Path:
    """The DBC file a run uses: ``path``, else ``DELTA_HIL_DBC``, else the packaged one."""
    return Path(path or os.environ.get("DELTA_HIL_DBC") or DBC_PATH)


def load_database(path: str | Path | None = None) -> Database:
    """Load and check the protocol DBC (strict: overlapping signals or bad sizes are refused).

    Messages with the attribute ``E2EProfile = "P02"`` get their profile-2 data ID
    list (``E2EDataID`` + counter, 16 entries) as ``message.autosar.e2e``.
    """
    p = dbc_path(path)
    try:
        db = cast(Database, cantools.database.load_file(str(p), database_format="dbc", strict=True))
    except FileNotFoundError:
        raise ProtocolError(f"DBC file {p} does not exist") from None
    except Exception as exc:  # cantools raises several parser errors
        raise ProtocolError(f"DBC file {p} is not a valid DBC: {str(exc).splitlines()[0]}") from None
    for name in MESSAGES:
        try:
            db.get_message_by_name(name)
        except KeyError:
            raise ProtocolError(f"DBC file {p} lacks message {name}") from None
    for msg in db.messages:
        attrs = msg.dbc.attributes if msg.dbc else {}
        if "E2EProfile" in attrs and attrs["E2EProfile"].value == "P02":
            e2e = AutosarEnd2EndProperties()
            e2e.category, e2e.payload_length = "Profile2", msg.length
            e2e.data_ids = [(int(attrs["E2EDataID"].value) + c) & 0xFF for c in range(16)]
            msg.autosar = AutosarMessageSpecifics()
            msg.autosar.e2e = e2e
    return db


def is_e2e(msg: Message) -> bool:
    """True when the message carries E2E profile 2 (see :func:`load_database`)."""
    return msg.autosar is not None and msg.autosar.e2e is not None


def alive_counter(payload: bytes | bytearray) -> int:
    """An E2E profile-2 frame's alive counter: the low nibble of byte 1, after the CRC (the DBC's ``Counter``
    signal of every E2E message; a test checks it against cantools' decoding)."""
    return payload[1] & 0x0F


#: CRC8-H2F (AUTOSAR CRC-8: polynomial 0x2F, initial and final XOR 0xFF), table-driven in C
_CRC8_H2F = anycrc.Model("CRC8-AUTOSAR")


def profile2_crc(payload: bytes, msg: Message) -> int:
    """The E2E profile-2 CRC of an encoded payload (byte 0 excluded, the counter's data ID appended), as cantools'
    ``compute_profile2_crc(payload, msg)`` computes it."""
    return _profile2(payload, *_crc_input(msg))


def _crc_input(msg: Message) -> tuple[int, tuple[bytes, ...]]:
    """What an E2E message's CRC covers: the payload up to its E2E length, then the data ID of the alive counter (as
    one byte, per counter value)."""
    e2e = msg.autosar.e2e if msg.autosar else None
    assert e2e is not None and e2e.data_ids is not None, f"{msg.name} carries no E2E profile 2"
    return e2e.payload_length, tuple(bytes((i,)) for i in e2e.data_ids)


def _profile2(payload: bytes, length: int, data_ids: tuple[bytes, ...]) -> int:
    return int(_CRC8_H2F.calc(payload[1:length] + data_ids[payload[1] & 0x0F]))


def senders(db: Database) -> dict[str, str]:
    """Each message's sending node by message name, as the DBC names them (the first sender of each)."""
    return {m.name: m.senders[0] for m in db.messages if m.senders}


def choices(db: Database, message: str, signal: str) -> tuple[str, ...]:
    """The names of a signal's value table, in the order of their values."""
    table: dict[int, Any] = dict(db.get_message_by_name(message).get_signal_by_name(signal).choices or {})
    return tuple(str(table[v]) for v in sorted(table))


def signal_wrap(db: Database, message: str, signal: str) -> int:
    """Where an unsigned counter signal wraps: 2 ** its DBC length (Command.Tick: 1024)."""
    return 1 << db.get_message_by_name(message).get_signal_by_name(signal).length


def signal_wrap_value(db: Database, message: str, signal: str) -> float:
    """The same in the signal's unit: 2 ** length x scale (PlantStatus.SimTime: 16777.216 s)."""
    return signal_wrap(db, message, signal) * float(db.get_message_by_name(message).get_signal_by_name(signal).scale)


def check_config_against_dbc(config: Any, db: Database) -> None:
    """ProtocolError (one line) when the configuration (a :class:`delta_hil.model.params.Config`) does not fit the DBC:
    Command.V1 must span the DAC's codes at its LSB, and the plant's watchdog must be shorter than the Command tick's
    wrap (Command k carries k modulo the wrap, so a command held on the way for a whole wrap, in a stopped TX queue
    or a gateway's buffer, would pass for the current tick; a watchdog shorter than that has tripped by then, and a
    tripped plant applies nothing until PlantControl "enable")."""
    sig = db.get_message_by_name("Command").get_signal_by_name("V1")
    lsb, (lo, hi) = config.daq.dac_lsb_v, config.daq.dac_code_range
    if sig.minimum is None or sig.maximum is None:
        raise ProtocolError("the DBC's Command.V1 has no range; it must span the DAC's codes")
    if abs(sig.scale - lsb) > 1e-12 or round(sig.minimum / sig.scale) != lo or round(sig.maximum / sig.scale) != hi:
        raise ProtocolError(f"the DBC's Command.V1 ({sig.scale} V per code, [{sig.minimum}, {sig.maximum}] V) does not "
                            f"match daq.dac_bits / daq.dac_range_v ({lsb} V per code, codes {lo}..{hi})")
    wrap, Ts = signal_wrap(db, "Command", "Tick"), config.timing.sample_time_s
    if round(config.safety.watchdog_s / Ts) >= wrap:
        raise ProtocolError(f"safety.watchdog_s = {config.safety.watchdog_s:g} s is not below the Command tick's wrap of "
                            f"{wrap} samples ({wrap * Ts:g} s): a command held that long on the way would pass for the "
                            f"current tick; accepted: 0 (off) to {(wrap - 1) * Ts:g} s")


@dataclass
class RxStats:
    """Frames sent (put on the bus by the node) and accepted per message name, rejected frames per reason."""

    accepted: Counter = field(default_factory=Counter)
    rejected: Counter = field(default_factory=Counter)
    sent: Counter = field(default_factory=Counter)
    lost: Counter = field(default_factory=Counter)

    @property
    def e2e_errors(self) -> int:
        return self.rejected["crc"] + self.rejected["counter"] + self.rejected["interleaved"]

    def as_dict(self) -> dict[str, Any]:
        return {"sent": dict(self.sent), "accepted": dict(self.accepted),
                "rejected": {r: n for r, n in self.rejected.items() if n}, "lost": dict(self.lost)}


#: each database's message codecs, built once (the nodes, the recorder and the checker share a database object)
_CODECS: WeakKeyDictionary[Database, dict[str, Layout | Message]] = WeakKeyDictionary()


def codecs(db: Database) -> dict[str, Layout | Message]:
    """Each message's codec by name: the one generated from its cantools objects (:mod:`delta_hil.bus.framecodec`),
    or the cantools message itself where none can be (one line on stderr, once per database, says which and why).
    Both encode with ``.encode(values, strict=...)`` (scaled, no padding) and decode with
    ``.decode(data, decode_choices=...)`` (scaled)."""
    got = _CODECS.get(db)
    if got is None:
        got, slow = {}, {}
        for m in db.messages:
            fast = layout(m)
            got[m.name] = m if isinstance(fast, str) else fast
            if isinstance(fast, str):
                slow[m.name] = fast
        if slow:
            print("delta-hil: the DBC's " + ", ".join(f"{n} ({why})" for n, why in sorted(slow.items()))
                  + ": encoded and decoded through cantools", file=sys.stderr, flush=True)
        _CODECS[db] = got
    return got


class Codec:
    """Encode and decode this protocol's frames through the DBC, with E2E on the control frames.

    One Codec per node: it owns the node's transmit alive counters and its
    receive counters and statistics. Each message goes through the codec
    generated from its cantools objects (:func:`codecs`).
    """

    def __init__(self, db: Database | None = None, max_delta_counter: int = 3) -> None:
        self.db = db or load_database()
        self.max_delta = max_delta_counter
        self.by_id = {m.frame_id: m for m in self.db.messages}
        self.codecs = codecs(self.db)
        self._e2e = {m.name: is_e2e(m) for m in self.db.messages}
        self._crc_in = {m.name: _crc_input(m) for m in self.db.messages if self._e2e[m.name]}
        self._tx_counter: dict[str, int] = {}
        self._rx_counter: dict[str, int] = {}
        self._rx_data: dict[str, bytes] = {}  # the last frame seen per E2E message
        self._rx_ok: dict[str, bool] = {}  # ... and whether it was accepted
        self._rx_frames: Counter = Counter()  # per E2E message: frames with a valid CRC
        self._interleaved: dict[str, deque[int]] = {}  # ... and the numbers of those that were "interleaved"
        self.stats = RxStats()
        self.conflict = ""  # the first sign of a second sender of a message this codec receives

    # -- transmit ----------------------------------------------------------
    def encode(self, name: str, signals: dict[str, Any], counter: int | None = None, strict: bool = True) -> can.Message:
        """A frame of message ``name``; E2E messages get the next alive counter and their CRC.

        Enumerated signals take their DBC choice names (``{"Mode": "ready"}``).
        ``strict=False`` skips cantools' range check, for the per-tick frames whose values
        are in range by construction (DAC codes, 24-bit counters) and must be cheap.
        """
        frame_id, data = self.encode_data(name, signals, counter, strict)
        return can.Message(arbitration_id=frame_id, is_extended_id=False, data=data, dlc=len(data))

    def encode_data(self, name: str, signals: dict[str, Any], counter: int | None = None,
                    strict: bool = True) -> tuple[int, bytes]:
        """:meth:`encode` as (standard frame ID, payload), without a Message (:mod:`delta_hil.bus.frame`)."""
        msg = self.db.get_message_by_name(name)
        crc_in = self._crc_in.get(name)
        if crc_in is not None:
            c = (self._tx_counter.get(name, -1) + 1) % 16 if counter is None else counter
            self._tx_counter[name] = c
            signals = {**signals, "CRC": 0, "Counter": c}
        try:
            data = self.codecs[name].encode(signals, strict=strict)
        except Exception as exc:
            raise ProtocolError(f"cannot encode {name}: {exc}") from None
        if crc_in is not None:
            data = bytes((_profile2(data, *crc_in),)) + data[1:]
        return msg.frame_id, data

    # -- receive -----------------------------------------------------------
    def decode(self, frame: Received) -> tuple[str, dict[str, Any]] | None:
        """(message name, physical signal values, enumerations as their DBC choice) of a valid frame;
        None (and counted) otherwise."""
        reason = self._check(frame)
        if reason is not None:
            self.stats.rejected[reason] += 1
            return None
        msg = self.by_id[frame.arbitration_id]
        values = cast(dict[str, Any], self.codecs[msg.name].decode(bytes(frame.data), decode_choices=True))
        self.stats.accepted[msg.name] += 1
        return msg.name, values

    def _check(self, frame: Received) -> str | None:
        if frame.is_error_frame:
            return "error_frame"
        if frame.is_remote_frame:
            return "remote_frame"
        msg = self.by_id.get(frame.arbitration_id)
        if frame.is_extended_id or msg is None:
            return "unknown_id"
        if frame.dlc != msg.length or len(frame.data) != msg.length or frame.is_fd:
            return "dlc"
        crc_in = self._crc_in.get(msg.name)
        if crc_in is not None:
            data = bytes(frame.data)
            c = alive_counter(data)
            if _profile2(data, *crc_in) != data[0]:
                return "crc"
            self._rx_frames[msg.name] += 1
            last, last_data = self._rx_counter.get(msg.name), self._rx_data.get(msg.name)
            last_ok = self._rx_ok.get(msg.name, False)
            self._rx_counter[msg.name], self._rx_data[msg.name], self._rx_ok[msg.name] = c, data, False
            if last is not None:
                delta = (c - last) % 16
                if delta == 0 and data != last_data and last_ok:
                    return self._interleaving(msg)
                if delta == 0 or delta > self.max_delta:
                    return "counter"
                if delta > 1:
                    self.stats.lost[msg.name] += delta - 1
            self._rx_ok[msg.name] = True
        return None

    def _interleaving(self, msg: Message) -> str:
        """A valid frame with the counter of the accepted frame before it but other data: not a duplicate (a repeated
        frame carries the same bytes) nor a frozen counter (its repeats follow repeats) but a second stream whose
        counter runs one ahead. Three within 16 frames of the message are a second sender (one can be a stream that
        lost exactly 15 frames, its counter come round again, or the first frame of a frozen counter)."""
        seen = self._interleaved.setdefault(msg.name, deque(maxlen=3))
        seen.append(self._rx_frames[msg.name])
        if len(seen) == 3 and seen[-1] - seen[0] < 16 and not self.conflict:
            self.conflict = (f"two senders of {msg.name} (0x{msg.frame_id:03X}): valid frames repeating the counter "
                             "of the frame before with other data, 3 within 16 frames")
        return "interleaved"

    def cycle_ticks(self, name: str, sample_time_s: float) -> int:
        """The DBC cycle time of message ``name`` in whole samples (at least 1)."""
        cycle = self.db.get_message_by_name(name).cycle_time
        if not cycle:
            raise ProtocolError(f"the DBC gives {name} no cycle time (GenMsgCycleTime)")
        return max(1, round(cycle * 1e-3 / sample_time_s))

    def can_filters(self, receiver: str) -> list[dict[str, int]]:
        """python-can ``can_filters`` that pass exactly the messages ``receiver`` consumes."""
        return [{"can_id": m.frame_id, "can_mask": 0x7FF, "extended": False}
                for m in self.db.messages if receiver in m.receivers]


def frame_bits_worst_case(data_bytes: int, extended: bool = False) -> int:
    """Bits on the wire of a classic CAN frame with worst-case bit stuffing, including the 3-bit interframe space.

    Standard frame: 47 + 8 n + floor((34 + 8 n - 1) / 4); extended: 67 + 8 n + floor((54 + 8 n - 1) / 4)
    (Davis, Burns, Bril, Lukkien 2007).
    """
    if extended:
        return 67 + 8 * data_bytes + (54 + 8 * data_bytes - 1) // 4
    return 47 + 8 * data_bytes + (34 + 8 * data_bytes - 1) // 4


def worst_case_bus_load(db: Database, bitrate: int = 1_000_000) -> tuple[float, list[tuple[str, float]]]:
    """Worst-case load [%] of the DBC's periodic messages at ``bitrate``, total and per message."""
    rows = []
    for m in db.messages:
        if m.cycle_time:
            bits_per_s = frame_bits_worst_case(m.length, m.is_extended_frame) * 1000.0 / m.cycle_time
            rows.append((m.name, 100.0 * bits_per_s / bitrate))
    return sum(r[1] for r in rows), rows
