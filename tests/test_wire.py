"""The emulated wire against independent expectations: a second bit-stream formulation, the standard's rules."""
import random

import pytest

from delta_hil.core.protocol import frame_bits_worst_case
from delta_hil.core.wire import ERR, RECOVERY_BITS, BitErrors, Wire, WireFrame, arbitration_key, frame_bits


def _reference_bits(can_id, extended, remote, dlc, data):
    """Written separately: the frame as a string of '0'/'1', CRC-15 bit by bit (ISO 11898-1's shift register),
    stuffing by scanning the string."""
    if extended:
        s = "0" + f"{can_id >> 18:011b}" + "11" + f"{can_id & 0x3FFFF:018b}" + str(int(remote)) + "00"
    else:
        s = "0" + f"{can_id:011b}" + str(int(remote)) + "00"
    s += f"{dlc:04b}" + ("" if remote else "".join(f"{b:08b}" for b in data))
    crc = 0
    for bit in s:
        nxt = int(bit) ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    s += f"{crc:015b}"
    out, run, last = [], 0, ""
    for bit in s:
        out.append(bit)
        run = run + 1 if bit == last else 1
        last = bit
        if run == 5:
            stuff = "1" if bit == "0" else "0"
            out.append(stuff)
            last, run = stuff, 1
    return len(out) + 13  # CRC delimiter, ACK slot and delimiter, EOF, interframe space


def test_frame_lengths_by_hand():
    # ID 0, DLC 0: 34 dominant bits SOF..CRC (the CRC of zeros is zero) take 6 stuff bits: 34 + 6 + 13
    assert frame_bits(0, dlc=0) == 53 == _reference_bits(0, False, False, 0, b"")


def test_frame_lengths_equal_a_second_formulation_and_stay_within_the_published_bounds():
    rng = random.Random(5)
    for _ in range(400):
        ext, remote, dlc = rng.random() < 0.3, rng.random() < 0.1, rng.randrange(9)
        can_id = rng.randrange(1 << (29 if ext else 11))
        data = bytes(rng.randrange(256) for _ in range(0 if remote else dlc))
        bits = frame_bits(can_id, ext, remote, dlc, data)
        assert bits == _reference_bits(can_id, ext, remote, dlc, data)
        payload = 0 if remote else dlc
        assert (67 if ext else 47) + 8 * payload <= bits <= frame_bits_worst_case(payload, ext)


def test_arbitration_lowest_id_first_standard_before_extended_data_before_remote():
    frames = [(0x300, False, False), (0x100 << 18, True, False), (0x100, False, True), (0x100, False, False), (0x0FF, False, False)]
    order = sorted(frames, key=lambda f: arbitration_key(*f))
    assert order == [(0x0FF, False, False), (0x100, False, False), (0x100, False, True), (0x100 << 18, True, False), (0x300, False, False)]
    wire = Wire()
    for i, (can_id, ext, rtr) in enumerate(frames):
        wire.attach(f"n{i}")
        wire.submit(WireFrame(f"n{i}", can_id, ext, rtr, dlc=8 if not rtr else 0, data=bytes(8) if not rtr else b"", ready=0.0))
    events = wire.advance(1.0)
    sent = [(e.frame.can_id, e.frame.extended, e.frame.remote) for e in events if e.kind == "deliver"]
    assert sent == order
    ends = [e.t for e in events if e.kind == "deliver"]
    bits = [frame_bits(i, x, r, 0 if r else 8, b"" if r else bytes(8)) for i, x, r in order]
    assert ends == pytest.approx([sum(bits[: k + 1]) * 1e-6 for k in range(5)])  # back to back at 1 Mbit/s
    assert wire.nodes["n0"].stats["arbitration_lost"] == 4  # 0x300 lost every round


def test_a_lone_node_climbs_to_error_passive_and_stays_there_never_bus_off():
    wire = Wire()
    wire.attach("alone")
    wire.attach("logger", listen_only=True)  # a listen-only tool does not acknowledge
    wire.submit(WireFrame("alone", 0x100, dlc=8, data=bytes(8)))
    events = wire.advance(0.5)  # thousands of attempts
    n = wire.nodes["alone"]
    acks = [e for e in events if e.kind == "error" and e.error_id & ERR.ACK]
    assert len(acks) > 1000 and n.state == "passive" and n.tec == 128 and n.stats["bus_off"] == 0
    assert [e.error_data[6] for e in acks[:17]] == [8 * k for k in range(1, 17)] + [128]
    assert acks[0].error_data[3] == ERR.PROT_LOC_ACK and not any(e.kind == "deliver" for e in events)
    passive = [e for e in events if e.kind == "error" and e.error_id & ERR.CRTL and e.error_data[1] & ERR.CRTL_TX_PASSIVE]
    assert len(passive) == 1 and passive[0].to == ("alone",)
    assert len(n.queue) == 1  # the frame waits for an acknowledgement
    for _ in range(9):
        assert wire.submit(WireFrame("alone", 0x100, dlc=8, data=bytes(8)))
    assert not wire.submit(WireFrame("alone", 0x100, dlc=8, data=bytes(8)))  # the 11th: the queue of 10 is full
    wire.attach("peer")  # someone to acknowledge: the queue drains, and each success counts the TEC down
    events = wire.advance(1.0)
    assert sum(e.kind == "deliver" for e in events) == 10 and n.tec == 118 and n.state == "active"


def test_a_burst_of_bit_errors_takes_the_sender_bus_off_and_it_recovers_after_the_restart_time():
    wire = Wire(restart_ms=100)
    wire.attach("tx")
    wire.attach("rx")
    wire.bit_errors.append(BitErrors(burst=40, nodes=frozenset({"tx"})))
    wire.submit(WireFrame("tx", 0x100, dlc=8, data=bytes(8)))
    events = wire.advance(0.05)
    tx, rx = wire.nodes["tx"], wire.nodes["rx"]
    off = [e for e in events if e.kind == "error" and e.error_id & ERR.BUSOFF]
    assert tx.state == "bus_off" and len(off) == 1 and tx.stats["tx_errors"] == 32  # 32 x 8 = 256 > 255
    assert rx.rec == 32 and rx.state == "active"
    t_off = tx.bus_off_at
    assert not any(e.kind == "deliver" for e in events)
    events = wire.advance(t_off + 0.1 + RECOVERY_BITS * 1e-6 - 1e-6)
    assert tx.state == "bus_off"
    events = wire.advance(1.0)
    restarted = [e for e in events if e.kind == "error" and e.error_id & ERR.RESTARTED]
    assert len(restarted) == 1 and restarted[0].t == pytest.approx(t_off + 0.1 + RECOVERY_BITS * 1e-6)
    assert tx.state == "active" and [e.kind for e in events].count("deliver") == 1  # the frame got through at last


def test_a_disconnected_node_is_heard_by_nobody_and_background_load_shares_the_wire():
    wire = Wire()
    wire.attach("a")
    wire.attach("b")
    wire.nodes["b"].connected = False
    wire.submit(WireFrame("b", 0x100, dlc=8, data=bytes(8)))
    wire.add_load(0x7F0, 8, 1e-3)
    events = wire.advance(0.1)
    assert wire.nodes["b"].stats["ack_errors"] > 100 and all(e.frame.node != "b" for e in events if e.kind == "deliver")
    loads = [e for e in events if e.kind == "deliver"]
    assert len(loads) == 100 and all("b" not in e.to for e in loads)  # the 101st, queued at 0.1 s, is still on the wire
    assert wire.busy_s == pytest.approx(100 * frame_bits(0x7F0, dlc=8, data=bytes(8)) * 1e-6)
