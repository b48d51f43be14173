"""The emulated wire against independent expectations: a second bit-stream formulation, the standard's rules."""
import random

import pytest

from delta_hil.bus.protocol import frame_bits_worst_case
from delta_hil.bus.emulated.wire import ERR, RECOVERY_BITS, BitErrors, Wire, WireFrame, arbitration_key, frame_bits


def _frame_string(can_id, extended, remote, dlc, data):
    """Written separately: the frame SOF .. end of data as a string of '0'/'1'."""
    if extended:
        s = "0" + f"{can_id >> 18:011b}" + "11" + f"{can_id & 0x3FFFF:018b}" + str(int(remote)) + "00"
    else:
        s = "0" + f"{can_id:011b}" + str(int(remote)) + "00"
    return s + f"{dlc:04b}" + ("" if remote else "".join(f"{b:08b}" for b in data))


def _reference_bits(can_id, extended, remote, dlc, data):
    """The frame's length from its bit string: CRC-15 bit by bit (ISO 11898-1's shift register), stuffing by
    scanning the string."""
    s = _frame_string(can_id, extended, remote, dlc, data)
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


def _random_frames(seed, n, extended=0.3):
    """n random classic frames (ID, extended, remote, DLC, data)."""
    rng = random.Random(seed)
    for _ in range(n):
        ext, remote, dlc = rng.random() < extended, rng.random() < 0.1, rng.randrange(9)
        yield rng.randrange(1 << (29 if ext else 11)), ext, remote, dlc, bytes(rng.randrange(256) for _ in range(0 if remote else dlc))


def test_frame_lengths_by_hand():
    # ID 0, DLC 0: 34 dominant bits SOF..CRC (the CRC of zeros is zero) take 6 stuff bits: 34 + 6 + 13
    assert frame_bits(0, dlc=0) == 53 == _reference_bits(0, False, False, 0, b"")


def test_frame_lengths_equal_a_second_formulation_and_stay_within_the_published_bounds():
    for can_id, ext, remote, dlc, data in _random_frames(5, 400):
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
    assert len(acks) > 1000
    assert n.state == "passive"
    assert n.tec == 128
    assert n.stats["bus_off"] == 0
    assert [e.error_data[6] for e in acks[:17]] == [8 * k for k in range(1, 17)] + [128]
    assert acks[0].error_data[3] == ERR.PROT_LOC_ACK
    assert not any(e.kind == "deliver" for e in events)
    passive = [e for e in events if e.kind == "error" and e.error_id & ERR.CRTL and e.error_data[1] & ERR.CRTL_TX_PASSIVE]
    assert len(passive) == 1
    assert passive[0].to == ("alone",)
    assert len(n.queue) == 1  # the frame waits for an acknowledgement
    for _ in range(9):
        assert wire.submit(WireFrame("alone", 0x100, dlc=8, data=bytes(8)))
    assert not wire.submit(WireFrame("alone", 0x100, dlc=8, data=bytes(8)))  # the 11th: the queue of 10 is full
    wire.attach("peer")  # someone to acknowledge: the queue drains, and each success counts the TEC down
    events = wire.advance(1.0)
    assert sum(e.kind == "deliver" for e in events) == 10
    assert n.tec == 118
    assert n.state == "active"


def test_a_burst_of_bit_errors_takes_the_sender_bus_off_and_it_recovers_after_the_restart_time():
    wire = Wire(restart_ms=100)
    wire.attach("tx")
    wire.attach("rx")
    wire.bit_errors.append(BitErrors(burst=40, nodes=frozenset({"tx"})))
    wire.submit(WireFrame("tx", 0x100, dlc=8, data=bytes(8)))
    events = wire.advance(0.05)
    tx, rx = wire.nodes["tx"], wire.nodes["rx"]
    off = [e for e in events if e.kind == "error" and e.error_id & ERR.BUSOFF]
    assert tx.state == "bus_off"
    assert len(off) == 1
    assert tx.stats["tx_errors"] == 32  # 32 x 8 = 256 > 255
    assert rx.rec == 32
    assert rx.state == "active"
    t_off = tx.bus_off_at
    assert not any(e.kind == "deliver" for e in events)
    events = wire.advance(t_off + 0.1 + RECOVERY_BITS * 1e-6 - 1e-6)
    assert tx.state == "bus_off"
    events = wire.advance(1.0)
    restarted = [e for e in events if e.kind == "error" and e.error_id & ERR.RESTARTED]
    assert len(restarted) == 1
    assert restarted[0].t == pytest.approx(t_off + 0.1 + RECOVERY_BITS * 1e-6)
    assert tx.state == "active"
    assert [e.kind for e in events].count("deliver") == 1  # the frame got through at last


def test_a_disconnected_node_is_heard_by_nobody_and_background_load_shares_the_wire():
    wire = Wire()
    wire.attach("a")
    wire.attach("b")
    wire.nodes["b"].connected = False
    wire.submit(WireFrame("b", 0x100, dlc=8, data=bytes(8)))
    wire.add_load(0x7F0, 8, 1e-3)
    events = wire.advance(0.1)
    assert wire.nodes["b"].stats["ack_errors"] > 100
    assert all(e.frame.node != "b" for e in events if e.kind == "deliver")
    loads = [e for e in events if e.kind == "deliver"]
    assert len(loads) == 100
    assert all("b" not in e.to for e in loads)  # the 101st, queued at 0.1 s, is still on the wire
    assert wire.busy_s == pytest.approx(100 * frame_bits(0x7F0, dlc=8, data=bytes(8)) * 1e-6)


@pytest.fixture(params=[True, False], ids=["compiled", "interpreted"])
def build(request):
    """The wire module as compiled at install, and the same source interpreted."""
    from delta_hil.system.compiled import load
    return load(request.param, "delta_hil.bus.emulated.wire")


def test_crc15_equals_anycrc_and_frame_lengths_the_reference_in_both_builds(build):
    import anycrc
    engine = anycrc.Model("CRC15-CAN")
    for can_id, ext, remote, dlc, data in _random_frames(11, 500, extended=0.4):
        bits = _frame_string(can_id, ext, remote, dlc, data)
        value = int(bits, 2)  # leading zero bits do not change a CRC that starts from 0
        assert build.crc15(can_id, ext, remote, dlc, data) == engine.calc(value.to_bytes((len(bits) + 7) // 8, "big"))
        assert build.frame_bits(can_id, ext, remote, dlc, data) == _reference_bits(can_id, ext, remote, dlc, data)


def _scenario(wire_module, seed):
    """A busy, faulty wire: four nodes (one listen-only), random frames, bit errors, a disconnect, background load."""
    rng = random.Random(seed)
    wire = wire_module.Wire(seed=seed)
    for name in ("a", "b", "c"):
        wire.attach(name)
    wire.attach("log", listen_only=True)
    wire.bit_errors.append(wire_module.BitErrors(p=0.05))
    wire.add_load(0x7F0, 8, 2.5e-4, at=0.01, until=0.03)
    trace, t = [], 0.0
    for _ in range(400):
        t += rng.uniform(0, 2e-4)
        node = rng.choice("abc")
        ext = rng.random() < 0.3
        can_id = rng.randrange(1 << (29 if ext else 11))
        dlc = rng.randrange(9)
        wire.submit(wire_module.WireFrame(node, can_id, ext, False, dlc, bytes(rng.randrange(256) for _ in range(dlc)), t))
        wire.nodes["c"].connected = not (0.02 <= t < 0.03)
        for e in wire.advance(t):
            f = e.frame
            trace.append((e.kind, e.t, e.to, e.error_id, e.error_data, e.bus_error, e.info,
                          None if f is None else (f.node, f.can_id, f.extended, f.dlc, f.data, f.attempts),
                          (e.end, e.bits, e.outcome, e.attempt, e.contenders, e.stub) if e.kind == "timeline" else None))
    return trace, wire.counters(), wire.busy_s, wire.frames_ok


def test_the_compiled_wire_gives_the_interpreted_wires_events_bit_errors_and_counters():
    from delta_hil.system.compiled import load
    fast, slow = (_scenario(load(c, "delta_hil.bus.emulated.wire"), 3) for c in (True, False))
    assert fast == slow
    kinds = {e[0] for e in fast[0]}
    assert {"deliver", "confirm", "error", "timeline"} <= kinds
    assert fast[3] > 100  # the scenario exercised them


def test_lockstep_run_takes_every_instant_while_a_client_frame_waits_and_not_for_background_load_alone(build):
    wire = build.Wire()
    wire.attach("a")
    wire.attach("b")
    wire.add_load(0x7F0, 8, 1e-3)
    assert not wire.busy()
    assert wire.run(64) == []  # the load alone does not run the clock on
    wire.submit(build.WireFrame("a", 0x100, dlc=8, data=bytes(8), ready=0.005))
    events = wire.run(64)
    delivered = [e.frame.can_id for e in events if e.kind == "deliver"]
    # the load's frames of 0, 1 .. 4 ms went first; at 5 ms both were ready and 0x100 won; the load's frame lost
    # arbitration and was on the wire when 0x100 was done, so it went out; then only load is left: the run ends
    assert delivered == [0x7F0] * 5 + [0x100, 0x7F0]
    assert not wire.busy()
