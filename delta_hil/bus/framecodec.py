"""A table-driven frame codec generated from cantools' database objects when the DBC loads.

cantools stays the only reader of the DBC: every layout here (start bit, length,
byte order, sign, scale, offset, range and value table of each signal) is taken
from its :class:`~cantools.database.can.Message` and
:class:`~cantools.database.can.Signal` objects, nothing is retyped. What this
adds is speed: a frame becomes one integer (``int.from_bytes``) and each signal
a shift and a mask, where cantools goes through bitstruct and a conversion
object per signal (about 4 us a frame against 1 here; ``bench/codec.py``).

:func:`layout` builds a :class:`Layout` for a message it can express exactly:
integer signals (signed or not, either byte order) with cantools' identity,
integer-linear or linear scaling and an optional value table. For any other
message (multiplexed, a container, a float signal) it returns the reason
instead, and :class:`delta_hil.bus.protocol.Codec` keeps cantools for that
message (saying so in one line at load time). The encode and decode rules are
cantools' own (``cantools.database.conversion`` and ``Message.encode`` with
``scaling=True, padding=False``; ``Message.decode`` with ``scaling=True``):
the same rounding (Python's ``round``), the same refusals of a raw value that
does not fit its bits, the same range check under ``strict`` (a tolerance of
1e-6 of the scale, values of the value table exempt), the same
:class:`~cantools.database.namedsignalvalue.NamedSignalValue` objects for
choices. A property test holds both to each other over every message of the
DBC, random values and the edges of each signal's range.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from cantools.database.can import Message
from cantools.database.conversion import IdentityConversion, LinearConversion, LinearIntegerConversion, NamedSignalConversion

from delta_hil.errors import DeltaHilError

__all__ = ["Layout", "layout", "EncodeFailure"]

#: how a signal's raw value becomes its physical one (cantools' conversion classes)
IDENTITY, LINEAR_INT, LINEAR = 0, 1, 2


class EncodeFailure(DeltaHilError, ValueError):
    """A value the message cannot carry (the caller names the message: :class:`delta_hil.bus.protocol.Codec` raises
    its ProtocolError)."""


@dataclass(frozen=True)
class _Field:
    """One signal: its bits in the payload read as one little- or big-endian integer, and its conversion."""

    name: str
    shift: int  # the raw value's lowest bit in the payload integer
    mask: int  # (1 << length) - 1
    big_endian: bool
    signed: bool
    kind: int  # IDENTITY, LINEAR_INT or LINEAR
    scale: Any  # int for IDENTITY and LINEAR_INT, float for LINEAR
    offset: Any
    minimum: float | None
    maximum: float | None
    tolerance: float  # cantools' strict range check allows abs(scale) * 1e-6
    choices: Mapping[int, Any] | None  # raw -> NamedSignalValue (cantools' own objects)
    inverse: Mapping[str, int] | None  # choice name -> raw


def _field(sig: Any, length_bytes: int) -> _Field | str:
    conv = sig.conversion
    base = conv._conversion if isinstance(conv, NamedSignalConversion) else conv
    if conv.is_float:
        return f"signal {sig.name} is a float"
    if isinstance(base, IdentityConversion):
        kind = IDENTITY
    elif isinstance(base, LinearIntegerConversion):
        kind = LINEAR_INT
    elif isinstance(base, LinearConversion):
        kind = LINEAR
    else:
        return f"signal {sig.name} has a conversion this codec does not know ({type(base).__name__})"
    if sig.byte_order == "little_endian":
        shift, big = sig.start, False
    else:  # Motorola: DBC start bit is the MSB in sawtooth numbering; the payload read as one big-endian integer
        msb = 8 * (sig.start // 8) + (7 - sig.start % 8)  # bit index from the first bit of the first byte
        shift, big = 8 * length_bytes - (msb + sig.length), True
    if shift < 0 or shift + sig.length > 8 * length_bytes:
        return f"signal {sig.name} does not fit the message's {length_bytes} bytes"
    choices = dict(conv.choices) if conv.choices else None
    return _Field(sig.name, shift, (1 << sig.length) - 1, big, bool(sig.is_signed), kind, base.scale, base.offset,
                  sig.minimum, sig.maximum, abs(conv.scale) * 1e-6, choices,
                  {str(v): int(k) for k, v in choices.items()} if choices else None)


def layout(msg: Message) -> Layout | str:
    """The generated codec of ``msg``, or why it cannot be generated (the caller keeps cantools for it)."""
    if msg.is_container:
        return "a container message"
    if msg.is_multiplexed():
        return "multiplexed signals"
    fields = []
    for sig in msg.signals:
        f = _field(sig, msg.length)
        if isinstance(f, str):
            return f
        fields.append(f)
    return Layout(msg.name, msg.length, tuple(fields))


class Layout:
    """Encode and decode one message's payload as cantools does (``scaling=True``, ``padding=False``)."""

    __slots__ = ("name", "length", "fields", "names", "_big")

    def __init__(self, name: str, length: int, fields: tuple[_Field, ...]) -> None:
        self.name, self.length, self.fields = name, length, fields
        self.names = frozenset(f.name for f in fields)
        self._big = any(f.big_endian for f in fields)

    def encode(self, values: Mapping[str, Any], strict: bool = True) -> bytes:
        """The payload of ``values`` (physical values, or choice names); EncodeFailure or KeyError (a signal missing)
        where cantools refuses. ``strict``: exactly the message's signals, each within its DBC range."""
        if strict and not self.names.issuperset(values):
            raise EncodeFailure(f"signals that are not in the message: {sorted(set(values) - self.names)}")
        little = big = 0
        for f in self.fields:
            value = values[f.name]
            if isinstance(value, str):  # a choice name (NamedSignalValue is not a str: it takes the same path by value)
                if f.inverse is None or value not in f.inverse:
                    raise EncodeFailure(f"{f.name} has no choice {value!r}")
                raw = f.inverse[value]
            elif isinstance(value, (int, float)):
                raw = _to_raw(f, value)
                if strict and not (f.choices and raw in f.choices):
                    if f.minimum is not None and value < f.minimum - f.tolerance:
                        raise EncodeFailure(f"{f.name} = {value} is below its minimum {f.minimum}")
                    if f.maximum is not None and value > f.maximum + f.tolerance:
                        raise EncodeFailure(f"{f.name} = {value} is above its maximum {f.maximum}")
            elif hasattr(value, "value") and f.choices is not None and f.choices.get(value.value) == value:
                raw = int(value.value)
            else:
                raise EncodeFailure(f"{f.name} cannot be encoded from a {type(value).__name__}")
            if f.signed:
                if not -(f.mask >> 1) - 1 <= raw <= f.mask >> 1:
                    raise EncodeFailure(f"{f.name}: signed raw value {raw} out of range")
                raw &= f.mask
            elif not 0 <= raw <= f.mask:
                raise EncodeFailure(f"{f.name}: unsigned raw value {raw} out of range")
            if f.big_endian:
                big |= raw << f.shift
            else:
                little |= raw << f.shift
        if self._big:
            little |= int.from_bytes(big.to_bytes(self.length, "big"), "little")
        return little.to_bytes(self.length, "little")

    def decode(self, data: bytes, decode_choices: bool = True) -> dict[str, Any]:
        """The physical values of a payload of exactly :attr:`length` bytes (choices as cantools' NamedSignalValue)."""
        little = int.from_bytes(data, "little")
        big = int.from_bytes(data, "big") if self._big else 0
        out: dict[str, Any] = {}
        for f in self.fields:
            raw = ((big if f.big_endian else little) >> f.shift) & f.mask
            if f.signed and raw > f.mask >> 1:
                raw -= f.mask + 1
            if decode_choices and f.choices is not None and (choice := f.choices.get(raw)) is not None:
                out[f.name] = choice
            else:
                out[f.name] = raw if f.kind == IDENTITY else raw * f.scale + f.offset
        return out


def _to_raw(f: _Field, value: float) -> int:
    """cantools' ``numeric_scaled_to_raw`` of the signal's conversion."""
    if f.kind == IDENTITY:
        return round(value)
    if f.kind == LINEAR_INT:
        raw = value - f.offset
        quotient, remainder = divmod(raw, f.scale)
        return round(quotient if remainder == 0 else raw / f.scale)
    return round((value - f.offset) / f.scale)
