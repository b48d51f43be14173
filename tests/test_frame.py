"""The frame path without python-can Messages (delta_hil.bus.frame): the same frames, filters, refusals and bytes as
python-can's recv() and send() on the project's two interfaces, and the same decoding by the codec."""
import os
import time
from types import SimpleNamespace

import can
import msgpack
import pytest
from can.interfaces.udp_multicast.utils import pack_message
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_emulated import _start_bus

from delta_hil.bus import frame
from delta_hil.bus.emulated import server
from delta_hil.bus.frame import FilterMatch, Frame, flags_of, recv_of, send_of, to_message
from delta_hil.bus.loopback import LoopbackBus, _pack, _sender_socket
from delta_hil.bus.protocol import Codec, load_database

STD, EXT_MAX = 0x7FF, 0x1FFFFFFF
DB = load_database()


def _fields(f: Frame | can.Message) -> tuple:
    return (f.arbitration_id, f.is_extended_id, f.is_remote_frame, f.is_error_frame, f.is_fd, f.dlc, bytes(f.data))


@st.composite
def messages(draw, remote: bool = True) -> can.Message:
    ext = draw(st.booleans())
    aid = draw(st.integers(0, EXT_MAX if ext else STD))
    if remote and draw(st.integers(0, 5)) == 0:
        return can.Message(arbitration_id=aid, is_extended_id=ext, is_remote_frame=True, dlc=draw(st.integers(0, 8)))
    return can.Message(arbitration_id=aid, is_extended_id=ext, data=draw(st.binary(max_size=8)),
                       timestamp=draw(st.floats(0, 1e6)))


filters = st.one_of(st.none(), st.lists(st.fixed_dictionaries(
    {"can_id": st.integers(0, EXT_MAX), "can_mask": st.sampled_from([0x7FF, EXT_MAX, 0x700, 0x0F0, 0, 0x1FFFFF00])},
    optional={"extended": st.booleans()}), max_size=6))


def test_the_frame_flags_are_the_emulated_bus_records_flags():
    assert (frame.EXT, frame.RTR, frame.ERR) == (server.EXT, server.RTR, server.ERR_FLAG)
    assert len({frame.EXT, frame.RTR, frame.ERR, frame.FD}) == 4


@settings(max_examples=300, deadline=None)
@given(filters, messages())
def test_the_filter_match_is_python_cans_filter_test(fs, msg):
    bus = SimpleNamespace(_filters=fs or None)  # python-can's own test, on the filters as set_filters stores them
    assert FilterMatch(fs)(msg.arbitration_id, msg.is_extended_id) == can.BusABC._matches_filters(bus, msg)


@settings(max_examples=200, deadline=None)
@given(messages())
def test_a_datagram_packed_from_fields_is_python_cans_own_packing(msg):
    assert _pack(msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame,
                 msg.channel, msg.dlc, msg.data, msg.is_fd, msg.bitrate_switch, msg.error_state_indicator) == pack_message(msg)


@settings(max_examples=200, deadline=None)
@given(messages())
def test_a_message_and_its_frame_carry_the_same_fields(msg):
    f = Frame.of(msg)
    back = to_message(f)
    assert _fields(f) == _fields(msg) == _fields(back)
    assert back.is_rx and back.timestamp == msg.timestamp
    assert flags_of(f) == flags_of(msg) == flags_of(back)


def _group(tag: int) -> str:
    return f"239.255.74.1:{46000 + (os.getpid() * 7 + tag) % 900}"


@pytest.fixture
def loopback_trio():
    """A sender and two receivers with the same filters on one loopback group: one reads Messages, one Frames."""
    channel = _group(1)
    fs = [{"can_id": 0x100, "can_mask": 0x700, "extended": False}, {"can_id": 0x1ABCDE, "can_mask": EXT_MAX}]
    buses = [LoopbackBus(channel), LoopbackBus(channel, can_filters=fs), LoopbackBus(channel, can_filters=fs)]
    yield buses, channel
    for b in buses:
        b.shutdown()


def _both(old, new, timeout: float):
    """What python-can's recv and recv_frame give for the next datagram: a frame, None or the exception's type."""
    out = []
    for f in (lambda: old.recv(timeout), lambda: new.recv_frame(timeout)):
        try:
            out.append(f())
        except can.CanOperationError as exc:
            out.append(type(exc))
    return out


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(messages(), min_size=1, max_size=12))
def test_recv_frame_gives_what_recv_gives_on_the_loopback_bus(loopback_trio, batch):
    (tx, old, new), _ = loopback_trio
    send = send_of(tx)
    for i, m in enumerate(batch):  # half through python-can's send, half through send_frame: the same datagrams
        if i % 2:
            tx.send(m)
        else:
            send(m.arbitration_id, flags_of(m), m.dlc, bytes(m.data), m.timestamp, None)
    passed = [m for m in batch if old._matches_filters(m)]
    for m in passed:
        a, b = _both(old, new, 5.0)  # it is there within microseconds; the margin is for a stalled host
        assert a is not None and b is not None
        assert _fields(a) == _fields(b) == _fields(m)
        assert abs(a.timestamp - b.timestamp) < 1.0 and abs(b.timestamp - time.time()) < 5.0  # the kernel's receive time
    assert _both(old, new, 0.0) == [None, None]


FOREIGN = [
    b"\x00\x01garbage",  # not msgpack
    msgpack.packb([1, 2, 3]),  # not a dict
    msgpack.packb({"arbitration_id": 0x100, "data": b"\x01"}),  # python-can's constructor fills the rest
    msgpack.packb({"arbitration_id": 0x800, "is_extended_id": False, "data": b""}),  # an 11-bit ID out of range
    msgpack.packb({"timestamp": 0.0, "arbitration_id": 0x100, "is_extended_id": False, "is_remote_frame": False,
                   "is_error_frame": False, "channel": None, "dlc": 3, "data": b"\x01", "is_fd": False,
                   "bitrate_switch": False, "error_state_indicator": False}),  # dlc and data disagree
    msgpack.packb({"timestamp": 0.0, "arbitration_id": 0x100, "is_extended_id": 1, "is_remote_frame": False,
                   "is_error_frame": False, "channel": "x", "dlc": 1, "data": b"\x01", "is_fd": False,
                   "bitrate_switch": False, "error_state_indicator": False}),  # an int where a bool is
    msgpack.packb({"timestamp": 0.0, "arbitration_id": 0x100, "is_extended_id": False, "is_remote_frame": False,
                   "is_error_frame": False, "channel": None, "dlc": 2, "data": [1, 2], "is_fd": False,
                   "bitrate_switch": False, "error_state_indicator": False}),  # data as a list
    msgpack.packb({"timestamp": 0.0, "arbitration_id": 0x100, "is_extended_id": False, "is_remote_frame": False,
                   "is_error_frame": False, "channel": None, "dlc": 12, "data": bytes(12), "is_fd": True,
                   "bitrate_switch": True, "error_state_indicator": False}),  # CAN FD on a classic bus
    msgpack.packb({"arbitration_id": 0x100, "bogus": 1}),  # a key python-can's Message does not take
    msgpack.packb({"timestamp": 0.0, "arbitration_id": 0x20000000, "is_extended_id": True, "is_remote_frame": False,
                   "is_error_frame": False, "channel": None, "dlc": 0, "data": b"", "is_fd": False,
                   "bitrate_switch": False, "error_state_indicator": False}),  # a 29-bit ID out of range
]


MARKER = can.Message(arbitration_id=0x101, is_extended_id=False, data=b"end")


def _until_marker(recv) -> list:
    """What one receiver reads up to the marker frame: each frame's fields, or the type of each refusal."""
    out: list = []
    while True:
        try:
            f = recv(5.0)  # the marker always comes: no receive depends on how fast it does
        except can.CanOperationError as exc:
            out.append(type(exc))
            continue
        assert f is not None, f"no marker within 5 s after {out}"
        out.append(_fields(f))
        if _fields(f) == _fields(MARKER):
            return out


@pytest.mark.parametrize("datagram", FOREIGN, ids=range(len(FOREIGN)))
def test_a_foreign_datagram_is_refused_or_read_as_recv_reads_it(loopback_trio, datagram):
    """A foreign datagram, then a marker frame from the same socket (one socket's datagrams arrive in order): both
    receivers read the same up to the marker."""
    (_, old, new), channel = loopback_trio
    group, port = channel.split(":")
    m = MARKER
    sock = _sender_socket()
    try:
        sock.sendto(datagram, (group, int(port)))
        sock.sendto(_pack(0.0, m.arbitration_id, False, False, False, None, m.dlc, m.data, False, False, False),
                    (group, int(port)))
        assert _until_marker(old.recv) == _until_marker(new.recv_frame)
    finally:
        sock.close()
    assert _both(old, new, 0.0) == [None, None]


@pytest.fixture
def emulated_trio(tmp_path):
    name = f"frame-{os.getpid()}-{time.monotonic_ns() % 10**9}"
    proc = _start_bus(name)
    fs = [{"can_id": 0x100, "can_mask": 0x700, "extended": False}, {"can_id": 0x1ABCDE, "can_mask": EXT_MAX}]
    buses = [can.Bus(interface="emulated", channel=name, node="tx"),
             can.Bus(interface="emulated", channel=name, node="old", can_filters=fs),
             can.Bus(interface="emulated", channel=name, node="new", can_filters=fs)]
    yield buses
    for b in buses:
        b.shutdown()
    proc.terminate()
    proc.wait(timeout=10)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(messages(), min_size=1, max_size=8))
def test_recv_frame_and_send_frame_are_recv_and_send_on_the_emulated_bus(emulated_trio, batch):
    tx, old, new = emulated_trio
    send = send_of(tx)
    for i, m in enumerate(batch):
        if i % 2:
            tx.send(m, timeout=1.0)
        else:
            send(m.arbitration_id, flags_of(m), m.dlc, bytes(m.data), m.timestamp, 1.0)
    for m in (m for m in batch if old._matches_filters(m)):
        a, b = _both(old, new, 5.0)
        assert a is not None and b is not None
        assert _fields(a) == _fields(b) == _fields(m)
        assert a.timestamp == b.timestamp  # the wire's end of frame, the same for every receiver
    assert _both(old, new, 0.0) == [None, None]


def test_a_bus_without_a_frame_path_is_read_and_written_through_python_can():
    with can.Bus(interface="virtual", channel="frame-path") as a, can.Bus(interface="virtual", channel="frame-path") as b:
        send_of(a)(0x123, frame.EXT, 2, b"\x01\x02", 0.5, None)
        got = recv_of(b)(1.0)
        assert isinstance(got, can.Message) and _fields(got) == (0x123, True, False, False, False, 2, b"\x01\x02")


@settings(max_examples=100, deadline=None)
@given(st.sampled_from(["Command", "Feedback1", "Feedback2", "PlantStatus", "ControllerStatus", "PlantControl"]),
       st.binary(min_size=0, max_size=8), st.booleans(), st.booleans())
def test_the_codec_decodes_a_frame_as_the_message_with_its_fields(name, payload, remote, ext):
    """Twin codecs fed the same frame, one as a Message and one as a Frame: the same values, refusals and counters."""
    db = DB
    old, new = Codec(db), Codec(db)
    fid = db.get_message_by_name(name).frame_id
    valid = old.encode(name, {s.name: s.minimum or 0 for s in db.get_message_by_name(name).signals
                              if s.name not in ("CRC", "Counter")} | _choices(db, name))
    for data in (bytes(valid.data), payload):
        msg = can.Message(arbitration_id=fid, is_extended_id=ext, is_remote_frame=remote, data=b"" if remote else data,
                          dlc=len(data))
        f = Frame.of(msg)
        assert old.decode(msg) == new.decode(f)
    assert old.stats.as_dict() == new.stats.as_dict()


def _choices(db, name: str) -> dict:
    return {s.name: str(next(iter(s.choices.values()))) for s in db.get_message_by_name(name).signals if s.choices}


def test_encode_data_is_the_payload_and_id_of_encode():
    db = load_database()
    a, b = Codec(db), Codec(db)
    for k in range(20):  # the alive counter runs on in both
        values = {"Tick": k, "V1": 0.01 * k, "V2": -1.5, "V3": 2.0}
        msg = a.encode("Command", values, strict=False)
        assert (msg.arbitration_id, bytes(msg.data)) == b.encode_data("Command", values, strict=False)
        assert msg.dlc == len(msg.data) == db.get_message_by_name("Command").length
