"""The DBC protocol: loads, fits, covers the rig's values; E2E produced, checked and counted."""
import can
import cantools
import numpy as np
import pytest

from delta_hil.bus.protocol import (
    Codec, ProtocolError, choices, frame_bits_worst_case, load_database, worst_case_bus_load,
)


@pytest.fixture
def pair():
    return Codec(), Codec()


def test_dbc_loads_strictly_and_every_message_fits():
    db = load_database()
    assert {m.name for m in db.messages} == {"Command", "Feedback1", "Feedback2", "PlantControl", "PlantStatus", "ControllerStatus"}
    assert set(db.dbc.attributes) >= {"BusType", "Baudrate"}
    assert db.dbc.attributes["Baudrate"].value == 1_000_000
    for m in db.messages:
        assert m.length == 8
        assert not m.is_extended_frame
        assert not m.is_fd
        assert sum(s.length for s in m.signals) <= 64
        periodic = m.dbc.attributes.get("GenMsgSendType") is None or m.dbc.attributes["GenMsgSendType"].value == "Cyclic"
        assert (m.cycle_time in (1, 10)) if periodic else not m.cycle_time
        assert len(m.senders) == 1
        assert m.receivers
        for s in m.signals:
            assert s.minimum is not None
            assert s.maximum is not None
    # control frames win arbitration over status frames
    control = [db.get_message_by_name(n).frame_id for n in ("Command", "Feedback1", "Feedback2", "PlantControl")]
    status = [db.get_message_by_name(n).frame_id for n in ("PlantStatus", "ControllerStatus")]
    assert max(control) < min(status)


def test_signal_ranges_cover_what_the_rig_produces(pair):
    tx, rx = pair
    for count in (0, 1, 2**23, 2**24 - 1):  # the whole 24-bit counter, wrap included
        name, v = rx.decode(tx.encode("Feedback1", {"Tick": 65535, "Count1": count}))
        assert v["Count1"] == count
        assert v["Tick"] == 65535
    lsb = 10 / 8192
    for code in (-8192, -1, 0, 1, 4365, 8191):  # the DAC's codes: -10 V .. +10 V - 1 LSB
        _, v = rx.decode(tx.encode("Command", {"Tick": 1023, "V1": code * lsb, "V2": -code * lsb if code > -8192 else 0, "V3": 0}))
        assert round(v["V1"] / lsb) == code
    with pytest.raises(ProtocolError):
        tx.encode("Command", {"Tick": 0, "V1": 10.0, "V2": 0, "V3": 0})  # +10 V is one LSB beyond the DAC


def test_e2e_counter_and_crc_are_produced_and_checked(pair):
    tx, rx = pair
    frames = [tx.encode("Feedback2", {"Count2": k, "Count3": 7}) for k in range(40)]
    assert [f.data[1] & 0xF for f in frames[:18]] == list(range(16)) + [0, 1]
    assert len({f.data[0] for f in frames[:16]}) > 8  # the CRC covers counter and data id
    for f in frames:
        assert rx.decode(f) is not None
    assert rx.stats.accepted["Feedback2"] == 40
    assert not rx.stats.rejected


def test_bad_crc_and_stale_or_skipped_counters_are_rejected_and_counted(pair):
    tx, rx = pair
    good = [tx.encode("Command", {"Tick": k, "V1": 0.0, "V2": 0.0, "V3": 0.0}) for k in range(12)]
    assert rx.decode(good[0]) is not None
    corrupt = can.Message(arbitration_id=good[1].arbitration_id, data=bytes([good[1].data[0] ^ 0x01]) + bytes(good[1].data[1:]),
                          is_extended_id=False)
    assert rx.decode(corrupt) is None
    assert rx.stats.rejected["crc"] == 1
    flipped = bytearray(good[1].data)
    flipped[5] ^= 0x10  # a data bit: caught by the CRC as well
    assert rx.decode(can.Message(arbitration_id=0x100, data=flipped, is_extended_id=False)) is None
    assert rx.stats.rejected["crc"] == 2
    assert rx.decode(good[1]) is not None
    assert rx.decode(good[1]) is None
    assert rx.stats.rejected["counter"] == 1  # repeated (stale) counter
    assert rx.decode(good[3]) is not None
    assert rx.stats.lost["Command"] == 1  # one frame lost: the next is still good
    assert rx.decode(good[2]) is None
    assert rx.stats.rejected["counter"] == 2  # a late (reordered) frame
    assert rx.decode(good[8]) is None
    assert rx.stats.rejected["counter"] == 3  # a jump beyond MaxDeltaCounter
    assert rx.decode(good[9]) is not None  # the stream resynchronises
    assert rx.stats.e2e_errors == 5


def test_foreign_and_malformed_frames_are_rejected_by_reason():
    rx = Codec()
    cases = [
        (can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False), "unknown_id"),
        (can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=True), "unknown_id"),
        (can.Message(arbitration_id=0x110, data=bytes(6), is_extended_id=False), "dlc"),
        (can.Message(arbitration_id=0x110, is_remote_frame=True, dlc=8, is_extended_id=False), "remote_frame"),
        (can.Message(arbitration_id=0x0, is_error_frame=True), "error_frame"),
    ]
    for frame, reason in cases:
        assert rx.decode(frame) is None
        assert rx.stats.rejected[reason] >= 1, reason


def test_status_frames_are_e2e_protected_too(pair):
    tx, rx = pair
    name, v = rx.decode(tx.encode("PlantStatus", {"Mode": "running", "TimingMode": "realtime", "Watchdog": "armed", "FaultCommandMissed": 0, "FaultDiverged": 0, "FaultRejected": 0, "FaultWatchdog": 0,
                                         "FaultConflict": 0, "Amplifiers": "enabled",
                                                   "SimTime": 12.345, "MissedCommands": 3}))
    assert name == "PlantStatus"
    assert v["SimTime"] == pytest.approx(12.345)
    assert v["MissedCommands"] == 3
    assert v["Mode"] == "running"
    assert v["Watchdog"] == "armed"
    assert v["Watchdog"].value == 0  # choices by name, from the DBC
    spoof = can.Message(arbitration_id=0x300, data=bytes([0, 1, 0, 1, 0, 0, 0, 0]), is_extended_id=False)
    assert rx.decode(spoof) is None
    assert rx.stats.rejected["crc"] == 1  # a garbage "watchdog tripped" is refused


def test_worst_case_bus_load_from_the_dbc_is_below_60_percent():
    total, rows = worst_case_bus_load(load_database(), 1_000_000)
    assert frame_bits_worst_case(8) == 135  # 8-byte standard frame, worst-case stuffing, with interframe space
    # 3 control frames per ms and 2 status frames per 10 ms (PlantControl is sent on events only)
    assert total == pytest.approx(3.2 * 135 / 10, rel=1e-9)
    assert total <= 60.0
    assert frame_bits_worst_case(8, extended=True) == 160


def test_filters_pass_only_what_a_node_consumes():
    codec = Codec()
    plant = {f["can_id"] for f in codec.can_filters("Plant")}
    ctl = {f["can_id"] for f in codec.can_filters("Controller")}
    assert plant == {0x100, 0x120, 0x301}
    assert ctl == {0x110, 0x111, 0x300}


def test_missing_or_corrupt_dbc_is_one_clear_error(tmp_path):
    with pytest.raises(ProtocolError, match="does not exist"):
        load_database(tmp_path / "none.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ 256 Command: 8 Controller\n SG_ X : 0|80@1+ (1,0) [0|1] \"\" Plant\n")
    with pytest.raises(ProtocolError, match="not a valid DBC|lacks message"):
        load_database(bad)
    assert cantools.database.load_file(str(load_database.__globals__["DBC_PATH"]))


def test_e2e_data_ids_are_attached_to_the_messages_and_match_profile_2_by_hand(pair):
    """The data ID list on each cantools message is E2EDataID + counter (profile 2's DataIDList), and the CRC the
    codec writes equals CRC8-H2F (poly 0x2F, init 0xFF, xor-out 0xFF) over bytes 1..7 and the data ID, by hand."""
    tx, _ = pair
    db = tx.db
    for m in db.messages:
        base = int(m.dbc.attributes["E2EDataID"].value)
        assert m.autosar.e2e.data_ids == [(base + c) & 0xFF for c in range(16)]

    def crc8_h2f(data: bytes) -> int:
        crc = 0xFF
        for byte in data:
            crc ^= byte
            for _ in range(8):
                crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        return crc ^ 0xFF

    for k in range(20):
        f = tx.encode("Command", {"Tick": k, "V1": 0.5, "V2": -0.5, "V3": 0.0})
        data = bytes(f.data)
        assert data[0] == crc8_h2f(data[1:] + bytes([(16 + (data[1] & 0x0F)) & 0xFF]))


def test_the_fast_profile_2_crc_equals_cantools_bit_for_bit(pair):
    """profile2_crc (anycrc's C engine) against cantools' compute_profile2_crc / check_profile2_crc (crccheck), on
    every counter of every E2E message and random payloads, and a frame the codec writes passes cantools' check."""
    from cantools.autosar.end_to_end import check_profile2_crc, compute_profile2_crc

    from delta_hil.bus.protocol import is_e2e, profile2_crc

    tx, _ = pair
    rng = np.random.default_rng(3)
    e2e = [m for m in tx.db.messages if is_e2e(m)]
    assert {m.name for m in e2e} >= {"Command", "Feedback1", "Feedback2"}
    for m in e2e:
        for counter in range(16):
            for _ in range(40):
                payload = bytearray(rng.integers(0, 256, m.length, dtype=np.uint8).tobytes())
                payload[1] = (payload[1] & 0xF0) | counter
                assert profile2_crc(bytes(payload), m) == compute_profile2_crc(bytes(payload), m)
    for k in range(40):
        f = tx.encode("Command", {"Tick": k, "V1": 0.5 * k / 40, "V2": -0.5, "V3": 0.0})
        assert check_profile2_crc(bytes(f.data), tx.db.get_message_by_name("Command"))


def test_value_tables_come_from_the_dbc():
    db = load_database()
    assert choices(db, "ControllerStatus", "Law") == ("gpi-smith", "adrc", "pd", "custom", "gpi-predictor")
    assert choices(db, "ControllerStatus", "FaultCode") == ("none", "feedback_missing", "measurement_invalid", "e2e", "plant_lost",
                                                            "id_conflict", "bus_error", "law_error", "encoder_stuck")
    from controller.loop import FAULT_CODES

    assert choices(db, "ControllerStatus", "FaultCode")[1:] == FAULT_CODES  # every fault the controller latches is in the DBC
    assert choices(db, "PlantStatus", "Watchdog") == ("armed", "tripped", "disabled")


def test_two_interleaved_streams_are_a_second_sender_but_a_duplicate_or_a_long_gap_is_not():
    """The forged-command case: a second sender whose counter runs one ahead of the genuine stream. Each genuine
    frame then repeats the counter of the forged one before it, with other data."""
    genuine, forger = Codec(), Codec()
    forged = [forger.encode("Command", {"Tick": k, "V1": 5.3, "V2": 5.3, "V3": 5.3}, counter=(k + 1) % 16) for k in range(8)]
    rx = Codec()
    for k in range(8):
        rx.decode(genuine.encode("Command", {"Tick": k, "V1": 0.1, "V2": 0.0, "V3": 0.0}, counter=k % 16))
        rx.decode(forged[k])
    assert rx.stats.rejected["interleaved"] >= 3
    assert "two senders of Command (0x100)" in rx.conflict
    assert rx.stats.e2e_errors == rx.stats.rejected["interleaved"]

    # one stream: a duplicate (the same bytes) is "counter"; a gap of exactly 15 frames brings the counter round to
    # the last one seen, with other data: one "interleaved", and no conflict
    alone = Codec()
    frames = [genuine.encode("Command", {"Tick": k, "V1": 0.1, "V2": 0.0, "V3": 0.0}) for k in range(40)]
    for f in frames[:5] + [frames[4]] + frames[5:10] + frames[25:40]:
        alone.decode(f)
    assert alone.stats.rejected["counter"] == 1
    assert alone.stats.rejected["interleaved"] == 1
    assert not alone.conflict


def test_a_frozen_alive_counter_is_a_counter_failure_not_a_second_sender():
    tx, rx = Codec(), Codec()
    for k in range(20):
        rx.decode(tx.encode("Command", {"Tick": k, "V1": 0.01 * k, "V2": 0.0, "V3": 0.0}, counter=3 if k >= 5 else k))
    assert rx.stats.rejected["counter"] >= 13
    assert rx.stats.rejected["interleaved"] <= 1
    assert not rx.conflict


def test_the_alive_counter_is_the_dbc_counter_signal_of_every_e2e_message():
    """alive_counter reads the counter where cantools decodes each E2E message's Counter signal, on random payloads."""
    from delta_hil.bus.protocol import alive_counter, is_e2e

    db = load_database()
    rng = np.random.default_rng(5)
    e2e = [m for m in db.messages if is_e2e(m)]
    assert len(e2e) == len(db.messages) >= 6
    for m in e2e:
        for _ in range(200):
            payload = rng.integers(0, 256, m.length, dtype=np.uint8).tobytes()
            assert alive_counter(payload) == m.decode(payload, decode_choices=False, scaling=False,
                                                      allow_truncated=True)["Counter"]


def test_the_message_table_of_docs_protocol_is_the_dbc():
    """docs/protocol.md's table of messages against the DBC: each message's ID, sender and receiver, cycle, every
    signal named, and every value table in value order (``Signal (a, b, c)``, or a group ``A, B (each a, b``)."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    rows = {r[1]: r for r in (line.strip("|").split("|") for line in text.splitlines()
                              if re.match(r"\| 0x[0-9A-F]{3} \|", line))}
    rows = {k.strip(): [c.strip() for c in r] for k, r in rows.items()}
    db = load_database()
    assert set(rows) == {m.name for m in db.messages}
    for m in db.messages:
        ident, _, route, cycle, signals = rows[m.name]
        assert int(ident, 16) == m.frame_id
        assert route == f"{m.senders[0]} -> {' '.join(sorted(m.receivers))}"
        assert cycle == (f"{m.cycle_time} ms" if m.cycle_time else "on events"), m.name
        for s in m.signals:
            named = re.search(rf"\b{s.name}\b", signals) or (re.match(r"V\d$", s.name) and "V1..V3" in signals)
            assert named, f"{m.name}.{s.name} is not in the table"
            if s.choices:
                values = ", ".join(str(v) for _, v in sorted(s.choices.items()))
                group = re.search(rf"\b{s.name}\b[A-Za-z, ]*\(each {re.escape(values)}\b", signals)
                assert f"{s.name} ({values})" in signals or group, f"{m.name}.{s.name}: the DBC's table is ({values})"


def test_the_e2e_recipes_of_protocol_md_give_the_frames_the_nodes_send():
    """docs/protocol.md tells an engineer writing the rig side how to attach the E2E data IDs with plain cantools
    (which reads neither attribute from a DBC): both of its recipes, run as written on a database loaded by cantools
    alone, give the bytes the project's codec sends, for every E2E message and every counter."""
    import re
    from pathlib import Path

    from cantools.autosar.end_to_end import check_profile2_crc, compute_profile2_crc

    from delta_hil.bus.protocol import DBC_PATH, Codec

    text = (Path(__file__).resolve().parent.parent / "docs" / "protocol.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    short = next(b for b in blocks if "compute_profile2_crc(bytes(data), data_id)" in b)
    attach = next(b for b in blocks if "AutosarEnd2EndProperties()" in b)
    db = cantools.database.load_file(str(DBC_PATH))
    codec = Codec()
    for msg in db.messages:
        assert "E2EDataID" in msg.dbc.attributes, msg.name
        signals = {s.name: s.minimum or 0 for s in msg.signals if s.name not in ("CRC", "Counter")}
        for counter in range(16):
            sent = bytes(codec.encode(msg.name, signals, counter=counter).data)
            ns = {"msg": msg, "counter": counter, "signals": signals}
            exec(short, ns)
            assert bytes(ns["data"]) == sent and check_profile2_crc(sent, ns["data_id"]), (msg.name, counter)
            exec(attach, {"msg": msg})
            assert compute_profile2_crc(sent, msg) == sent[0], (msg.name, counter)
