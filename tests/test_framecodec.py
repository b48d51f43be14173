"""The generated frame codec is cantools' encode and decode, bit for bit, over every message and random values.

Independent reference: cantools' own ``Message.encode`` (``scaling=True, padding=False``) and ``Message.decode``
on the same database objects the codec was generated from. Beside the project's DBC, a synthetic one holds what
the project's does not: big-endian signals, signed and offset scaling, an integer scale, a value table with gaps,
and messages the codec must leave to cantools (multiplexed, a float signal).
"""
from __future__ import annotations

import math

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from delta_hil.bus.framecodec import Layout, layout
from delta_hil.bus.protocol import Codec, load_database

SYNTHETIC = """VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 1 Mixed: 8 A
 SG_ BigU : 7|12@0+ (1,0) [0|4095] "" B
 SG_ BigS : 27|10@0- (0.5,-3) [-259|252.5] "" B
 SG_ LittleI : 40|9@1- (3,7) [-761|772] "" B
 SG_ Choice : 52|3@1+ (1,0) [0|7] "" B
 SG_ Off : 56|8@1+ (2,-100) [-100|410] "" B
BO_ 4 Short: 3 A
 SG_ Across : 3|13@0+ (0.25,1.5) [1.5|2049] "" B
 SG_ Low : 16|5@1- (1,0) [-16|15] "" B
BO_ 2 Mux: 8 A
 SG_ Sel M : 0|8@1+ (1,0) [0|255] "" B
 SG_ X m0 : 8|8@1+ (1,0) [0|255] "" B
BO_ 3 Flt: 8 A
 SG_ F : 0|32@1- (1,0) [0|0] "" B
SIG_VALTYPE_ 3 F : 1;
VAL_ 1 Choice 0 "zero" 3 "three" 6 "six" ;
"""


def _databases() -> list[cantools.database.can.Database]:
    return [load_database(), cantools.database.load_string(SYNTHETIC, database_format="dbc", strict=True)]


def _messages() -> list[tuple[cantools.database.can.Message, Layout]]:
    out = []
    for db in _databases():
        for m in db.messages:
            lay = layout(m)
            if isinstance(lay, Layout):
                out.append((m, lay))
    return out


MESSAGES = _messages()
IDS = [m.name for m, _ in MESSAGES]


def _reference_encode(msg, values, strict):
    try:
        return msg.encode(values, scaling=True, padding=False, strict=strict)
    except Exception as exc:
        return type(exc)


def _ours_encode(lay, values, strict):
    try:
        return lay.encode(values, strict=strict)
    except Exception as exc:
        return type(exc)


def _value(sig):
    """A physical value: a raw value in (and just past) its bits, the DBC range's edges, floats around the range,
    a choice name, NaN and infinities."""
    lo_raw = -(1 << (sig.length - 1)) if sig.is_signed else 0
    hi_raw = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    scale, offset = sig.scale, sig.offset
    raws = st.integers(lo_raw - 2, hi_raw + 2)
    edges = [x for x in (sig.minimum, sig.maximum) if x is not None]
    span_lo, span_hi = lo_raw * scale + offset, hi_raw * scale + offset
    options = [raws.map(lambda r: r * scale + offset), raws,
               st.floats(min(span_lo, span_hi) - 3 * abs(scale), max(span_lo, span_hi) + 3 * abs(scale)),
               st.sampled_from([*edges, *(e + d for e in edges for d in (-abs(scale), abs(scale), 1e-7, -1e-7)),
                                math.nan, math.inf, -math.inf, True])]
    if sig.choices:
        options.append(st.sampled_from([str(v) for v in sig.choices.values()] + ["no-such-choice"]))
        options.append(st.sampled_from(list(sig.choices.values())))  # cantools' NamedSignalValue objects
    return st.one_of(options)


@st.composite
def _case(draw, msg):
    values = {s.name: draw(_value(s)) for s in msg.signals}
    if draw(st.integers(0, 9)) == 0 and values:
        values.pop(draw(st.sampled_from(sorted(values))))  # a signal missing
    if draw(st.integers(0, 9)) == 0:
        values["NotASignal"] = 1
    return values


@pytest.mark.parametrize("msg,lay", MESSAGES, ids=IDS)
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_encode_is_cantools_encode(msg, lay, data):
    values = data.draw(_case(msg))
    for strict in (False, True):
        ref, ours = _reference_encode(msg, values, strict), _ours_encode(lay, values, strict)
        if isinstance(ref, bytes):
            assert ours == ref, (values, strict)
        else:  # cantools refused: so must the generated codec (the exception's class may differ)
            assert not isinstance(ours, bytes), (values, strict, ref)


@pytest.mark.parametrize("msg,lay", MESSAGES, ids=IDS)
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_decode_is_cantools_decode(msg, lay, data):
    payload = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    for choices in (True, False):
        ref = msg.decode(payload, decode_choices=choices, scaling=True)
        ours = lay.decode(payload, decode_choices=choices)
        assert list(ours) == list(ref)
        for name in ref:
            assert ours[name] == ref[name] and type(ours[name]) is type(ref[name]), (name, payload.hex())


@pytest.mark.parametrize("build", ["compiled", "interpreted"])
@pytest.mark.parametrize("msg,lay", [(m, lay) for m, lay in MESSAGES if lay.length <= 8], ids=[m.name for m, lay in MESSAGES if lay.length <= 8])
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_the_checkers_pass_reads_each_signal_as_cantools_decodes_it(build, msg, lay, data):
    """The passive checker's :class:`~delta_hil.app.passive.Field` (the generated codec's fields read through C
    integers and doubles), compiled and interpreted, against cantools' decode of random payloads."""
    from delta_hil.system import compiled

    passive = compiled.load(build == "compiled", "delta_hil.app.passive")
    payload = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    ref = msg.decode(payload, decode_choices=False, scaling=True)
    little, big = int.from_bytes(payload, "little"), int.from_bytes(payload, "big")
    for f in lay.fields:
        assert passive.Field(f).value(little, big) == float(ref[f.name]), (f.name, payload.hex())


def test_the_codec_takes_every_message_of_the_protocol_and_leaves_the_rest_to_cantools():
    assert all(isinstance(layout(m), Layout) for m in load_database().messages)
    synthetic = cantools.database.load_string(SYNTHETIC, database_format="dbc", strict=True)
    assert layout(synthetic.get_message_by_name("Mux")) == "multiplexed signals"
    assert layout(synthetic.get_message_by_name("Flt")) == "signal F is a float"


def test_a_codec_on_a_dbc_with_a_message_it_cannot_generate_says_so_once_and_keeps_cantools(capsys):
    db = cantools.database.load_string(SYNTHETIC, database_format="dbc", strict=True)
    codec, second = Codec(db), Codec(db)  # the second codec of the same database says nothing more
    assert second.codecs is codec.codecs
    assert codec.codecs["Mux"] is db.get_message_by_name("Mux") and isinstance(codec.codecs["Mixed"], Layout)
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["delta-hil: the DBC's Flt (signal F is a float), Mux (multiplexed signals): encoded and decoded "
                   "through cantools"]
    frame = codec.encode("Mux", {"Sel": 0, "X": 7})
    assert codec.decode(frame) == ("Mux", db.get_message_by_name("Mux").decode(bytes(frame.data)))


def test_the_nodes_codec_frames_equal_cantools_frames_with_e2e():
    """Codec.encode (generated layout, then the E2E CRC and counter) against cantools' encode of the same values
    with the CRC computed over cantools' payload; and Codec.decode returns cantools' decoding."""
    from delta_hil.bus.protocol import profile2_crc
    tx, rx = Codec(), Codec()
    db = tx.db
    m = db.get_message_by_name("Command")
    for k in range(40):
        sig = {"Tick": k * 37 % 1024, "V1": (k - 20) * 0.41, "V2": -k * 0.2, "V3": 9.99}
        frame = tx.encode("Command", sig, strict=False)
        ref = bytearray(m.encode({**sig, "CRC": 0, "Counter": k % 16}, strict=False))
        ref[0] = profile2_crc(bytes(ref), m)
        assert bytes(frame.data) == bytes(ref)
        assert rx.decode(frame) == ("Command", m.decode(bytes(ref)))
