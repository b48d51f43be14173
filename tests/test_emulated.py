"""The emulated CAN bus as python-can clients meet it: queue limits, error frames and states, timing, tools."""
import errno
import math
import json
import os
import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from delta_hil.bus.emulated.client import address
from delta_hil.bus.emulated.wire import ERR, frame_bits


def _start_bus(name: str, *options: str) -> subprocess.Popen:
    """A bus process on channel ``name``, once a client can join it."""
    proc = subprocess.Popen([sys.executable, "-m", "delta_hil.bus.emulated", "-c", name, *options], stdout=subprocess.DEVNULL)
    _wait_for_bus(name)
    return proc


def _wait_for_bus(name: str) -> None:
    for _ in range(200):
        try:
            can.Bus(interface="emulated", channel=name, listen_only=True).shutdown()
            return
        except can.CanInitializationError:
            time.sleep(0.05)


@pytest.fixture
def bus_name(tmp_path):
    """A bus process of its own (real time, 1 Mbit/s); its report is read after it stops."""
    name = f"test-{os.getpid()}-{time.monotonic_ns() % 10**9}"
    report = tmp_path / "bus.json"
    proc = _start_bus(name, "--report", str(report), "--timeline", str(tmp_path / "timeline.csv"))
    yield name
    proc.terminate()
    proc.wait(timeout=10)
    assert json.loads(report.read_text())["channel"] == name


def _frame(can_id=0x100, n=8):
    return can.Message(arbitration_id=can_id, is_extended_id=False, data=bytes(range(n)))


def test_a_received_frame_names_its_bus_as_socketcan_names_its_interface(bus_name, tmp_path):
    """A frame's ``channel`` is the bus's name, one word (as SocketCAN's is ``vcan0``), not the bus's description:
    a candump log of the emulated bus is one frame a line and reads back through python-can and cantools."""
    a = can.Bus(interface="emulated", channel=bus_name, node="a")
    b = can.Bus(interface="emulated", channel=bus_name, node="b")
    try:
        a.send(_frame(0x123), timeout=1.0)
        got = b.recv(2.0)
    finally:
        a.shutdown()
        b.shutdown()
    assert got is not None and got.channel == bus_name
    log = tmp_path / "bus.log"
    with can.CanutilsLogWriter(log) as writer:
        writer(got)
    (line,) = log.read_text().splitlines()
    assert line.split()[1] == bus_name
    (back,) = list(can.CanutilsLogReader(log))
    assert (back.channel, back.arbitration_id, bytes(back.data)) == (bus_name, 0x123, bytes(range(8)))


def test_a_client_without_a_bus_gets_one_clear_line():
    with pytest.raises(can.CanInitializationError, match="no emulated CAN bus 'nobody-here' is running"):
        can.Bus(interface="emulated", channel="nobody-here")


def test_frames_arrive_at_their_end_of_frame_with_its_timestamp(bus_name):
    a = can.Bus(interface="emulated", channel=bus_name, node="a")
    b = can.Bus(interface="emulated", channel=bus_name, node="b")
    try:
        for k in range(20):
            sent = time.time()
            a.send(_frame(0x100 + k))
            got = b.recv(2.0)
            now = time.time()
            assert got is not None
            assert got.arbitration_id == 0x100 + k
            assert bytes(got.data) == bytes(range(8))
            wire = frame_bits(0x100 + k, dlc=8, data=bytes(range(8))) * 1e-6
            assert got.timestamp >= sent + wire - 1e-4 * 0  # never before its bits could have crossed the wire
            assert now >= got.timestamp  # held until its end of frame
        assert a.state == can.BusState.ACTIVE
    finally:
        a.shutdown()
        b.shutdown()


def test_reading_the_state_keeps_the_frames_for_recv(bus_name):
    a = can.Bus(interface="emulated", channel=bus_name, node="a")
    b = can.Bus(interface="emulated", channel=bus_name, node="b")
    try:
        for k in range(3):
            a.send(_frame(0x300 + k))
        time.sleep(0.05)  # all three have crossed the wire and reached b's socket
        assert b.state == can.BusState.ACTIVE  # it reads what the bus sent, for the state
        assert [b.recv(1.0).arbitration_id for _ in range(3)] == [0x300, 0x301, 0x302]
    finally:
        a.shutdown()
        b.shutdown()


def test_a_client_that_never_calls_recv_holds_a_bounded_queue_and_counts_what_it_dropped(bus_name, monkeypatch):
    """A client that reads only for its state or its sends (never recv()) takes in every frame the bus sends it; it
    holds RX_HOLD_MAX of them for recv() (patched to 20 here) and drops and counts the newer ones, as a full receive
    queue does, instead of growing without bound."""
    from delta_hil.bus.emulated import client as emulated

    monkeypatch.setattr(emulated, "RX_HOLD_MAX", 20)
    a = can.Bus(interface="emulated", channel=bus_name, node="a")
    b = can.Bus(interface="emulated", channel=bus_name, node="b")
    try:
        for k in range(30):
            a.send(can.Message(arbitration_id=0x300, is_extended_id=False, data=[k]), timeout=1.0)
            end = time.monotonic() + 2.0
            while len(b._rx) + b.rx_overflow <= k and time.monotonic() < end:
                assert b.state == can.BusState.ACTIVE  # reading the state takes in what the bus sent
        assert b.rx_overflow == 10
        assert [b.recv(1.0).data[0] for _ in range(20)] == list(range(20))  # the oldest, in order
        assert b.recv(0.1) is None
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize("mode", ["realtime", "virtual"])
def test_a_sender_that_never_reads_counts_its_queue_from_the_confirmations(tmp_path, mode):
    """A client takes in confirmations only when its queue looks full (a send costs one system call), yet a
    sender that only sends, tx_queue frames at a time with their delivery in between, never gets ENOBUFS, and
    every one of its frames arrives in order."""
    name = f"test-confirm-{os.getpid()}-{mode}"
    proc = _start_bus(name, "--mode", mode)
    a = can.Bus(interface="emulated", channel=name, node="a")
    b = can.Bus(interface="emulated", channel=name, node="b")
    try:
        got = []
        for burst in range(20):
            for k in range(a.tx_queue):
                a.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes([burst, k]),
                                   timestamp=(burst * a.tx_queue + k) * 1e-3))  # no timeout: a full queue raises
            got += [b.recv(1.0) for _ in range(a.tx_queue)]
        assert all(m is not None for m in got)
        assert ([tuple(m.data) for m in got] ==
            [(burst, k) for burst in range(20) for k in range(a.tx_queue)])
        while a._read(0.1):  # what the bus sent it: every frame confirmed
            pass
        assert a._due() == math.inf
        assert a._pending == 0
    finally:
        a.shutdown()
        b.shutdown()
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.parametrize("compiled", ["1", "0"])
def test_the_bus_process_carries_frames_compiled_and_interpreted(tmp_path, compiled):
    """The interpreted bus server (DELTA_HIL_COMPILED=0) reaches the wire's classes through the cimports the
    compiled one is built with (delta_hil.system.compiled resolves them to the chosen build)."""
    name, report = f"test-build-{os.getpid()}-{compiled}", tmp_path / "bus.json"
    proc = subprocess.Popen([sys.executable, "-m", "delta_hil.bus.emulated", "-c", name, "--report", str(report)],
                            stdout=subprocess.DEVNULL, env={**os.environ, "DELTA_HIL_COMPILED": compiled})
    try:
        a = b = None
        for _ in range(200):
            try:
                a = can.Bus(interface="emulated", channel=name, node="a")
                break
            except can.CanInitializationError:
                time.sleep(0.05)
        b = can.Bus(interface="emulated", channel=name, node="b")
        for k in range(5):
            a.send(_frame(0x400 + k), timeout=1.0)
        assert [b.recv(2.0).arbitration_id for _ in range(5)] == [0x400 + k for k in range(5)]
    finally:
        for bus in (a, b):
            if bus is not None:
                bus.shutdown()
        proc.terminate()
        proc.wait(timeout=10)
    got = json.loads(report.read_text())
    assert got["compiled"] is (compiled == "1")
    assert got["frames"] == 5


LONG_NAME = "ñ" * 63 + "x"  # NAME_MAX characters, 127 bytes of UTF-8 in a timeline row
LONG_BURSTS = 8  # of 8 frames: 64 rows of about 175 bytes, more than two TIMELINE_BUFFERs


def _virtual_session(tmp_path, compiled: str) -> tuple[bytes, bytes, bytes, dict]:
    """One scripted lockstep session on a bus process of the given build: a hand-speaking sender's one packet of
    frames the wire cannot carry and frames of every shape, then its sync. Returns the record streams the sender
    and a receiver got (up to the sender's sync answer; packet boundaries aside), the timeline and the report."""
    from delta_hil.bus.emulated.server import RECORD, SYNC
    name, report, timeline = f"test-same-{os.getpid()}-{compiled}", tmp_path / f"bus-{compiled}.json", tmp_path / f"tl-{compiled}.csv"
    proc = subprocess.Popen([sys.executable, "-m", "delta_hil.bus.emulated", "-c", name, "--mode", "virtual",
                             "--report", str(report), "--timeline", str(timeline)],
                            stdout=subprocess.DEVNULL, env={**os.environ, "DELTA_HIL_COMPILED": compiled})
    try:
        _wait_for_bus(name)
        sender, peer = _greeted(name), _raw(name)
        peer.send(b'H{"node": "peer"}')
        assert peer.recv(8192)[:1] == b"W"
        bad = [_transmit(0.0, 0x18FF50E5), _transmit(math.nan, 0x100), _transmit(-1.0, 0x100),
               _transmit(0.0, 0x100, dlc=9), _transmit(0.0, 0x100, flags=8)]
        good = [_transmit(1e-3, 0x7FF), _transmit(1e-3, 0x100, dlc=0), _transmit(2e-3, 0x123, dlc=5),
                _transmit(2e-3, 0x1ABCDEF, flags=1), _transmit(3e-3, 0x200, flags=2, dlc=4),
                _transmit(4e-3, 0x18FF50E5, flags=3, dlc=8)]
        sender.send(b"".join(bad + good))
        sender.send(SYNC)
        mine = b""
        while not mine.endswith(SYNC) or len(mine) % RECORD != 1:
            mine += sender.recv(8192)
        theirs = b""
        while len(theirs) < RECORD * len(good):
            theirs += peer.recv(8192)
        # then more rows than the compiled server gathers in one write, from a node of the longest name, not ASCII
        long = _raw(name)
        long.send(b"H" + json.dumps({"node": LONG_NAME}).encode())
        assert long.recv(8192)[:1] == b"W"
        for burst in range(LONG_BURSTS):
            long.send(b"".join(_transmit(5e-3 + 1e-3 * burst, 0x300 + k, dlc=8) for k in range(8)))
            long.send(SYNC)
            got = b""
            while not got.endswith(SYNC) or len(got) % RECORD != 1:
                packet = long.recv(8192)
                assert packet[:1] in (b"C", SYNC), packet[:80]
                got += packet
        while len(theirs) < RECORD * (len(good) + 8 * LONG_BURSTS):
            theirs += peer.recv(8192)
        for sock in (sender, peer, long):
            sock.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    return mine, theirs, timeline.read_bytes(), json.loads(report.read_text())


def test_the_compiled_bus_process_sends_and_writes_what_the_interpreted_one_does(tmp_path):
    """Compiled, the server reads, builds and writes its packets and timeline rows with C (recv, send, rows printed
    digit by digit and gathered over passes); interpreted, with the socket and struct modules and f-strings: the same
    session gives the same bytes."""
    compiled, interpreted = _virtual_session(tmp_path, "1"), _virtual_session(tmp_path, "0")
    assert compiled[3]["compiled"] is True
    assert interpreted[3]["compiled"] is False
    from delta_hil.bus.emulated.server import RECORD
    mine, theirs, timeline, report = compiled
    assert [mine[k:k + 1] for k in range(0, len(mine) - 1, RECORD)] == [b"c"] * 5 + [b"C"] * 6  # refused, then sent
    assert [theirs[k:k + 1] for k in range(0, len(theirs), RECORD)] == [b"R"] * (6 + 8 * LONG_BURSTS)
    assert len(timeline.splitlines()) == 1 + 6 + 8 * LONG_BURSTS  # the header and one attempt per frame
    from delta_hil.bus.emulated.server import NAME_MAX, TIMELINE_BUFFER
    assert len(LONG_NAME) == NAME_MAX
    assert timeline.count(LONG_NAME.encode()) == 8 * LONG_BURSTS
    assert len(timeline) > 2 * TIMELINE_BUFFER
    assert mine == interpreted[0]
    assert theirs == interpreted[1]
    assert timeline == interpreted[2]
    assert report["nodes"] == interpreted[3]["nodes"]
    assert report["frame_latency_us"] == interpreted[3]["frame_latency_us"]


@settings(max_examples=3000, deadline=None)
@given(st.one_of(st.floats(min_value=0.0, max_value=2e9), st.floats(allow_nan=True, allow_infinity=True),
                 st.integers(0, 10**15).map(lambda k: (k + 0.5) * 1e-9),  # halves of a nanosecond, and next to them
                 st.integers(0, 10**15).map(lambda k: math.nextafter((k + 0.5) * 1e-9, 0.0))))
def test_the_compiled_timeline_prints_times_as_python_formats_them(x):
    """Compiled, a timeline row's times are printed from whole nanoseconds, not with %.9f (the bus's largest cost
    in a lockstep run): they must be the f-string's digits for every double, ties and their neighbours included."""
    from delta_hil.bus.emulated import server as hub
    if not hub.COMPILED:
        pytest.skip("the bus process is interpreted here: its rows are the f-string's own")
    assert hub.fixed9(x) == f"{x:.9f}"
    assert hub.fixed9(-x) == f"{-x:.9f}"


def test_a_lone_sender_fills_its_queue_gets_enobufs_and_goes_error_passive(bus_name):
    alone = can.Bus(interface="emulated", channel=bus_name, node="alone", berr_reporting=True)
    try:
        for _ in range(10):
            alone.send(_frame())
        with pytest.raises(can.CanOperationError) as exc:
            alone.send(_frame())  # the 11th, no timeout: at once, like SocketCAN's ENOBUFS
        assert exc.value.error_code == errno.ENOBUFS
        t0 = time.perf_counter()
        with pytest.raises(can.CanOperationError):
            alone.send(_frame(), timeout=0.2)  # waits its timeout for a free slot, then gives up
        assert time.perf_counter() - t0 >= 0.19
        errors, until = [], time.time() + 0.3  # with berr-reporting on, an error frame for every failed attempt
        while time.time() < until and (m := alone.recv(0.1)) is not None:
            errors.append(m)
        assert len(errors) > 100
        assert all(m.is_error_frame for m in errors)
        assert any(m.arbitration_id & ERR.ACK and m.data[3] == ERR.PROT_LOC_ACK for m in errors)
        assert any(m.arbitration_id & ERR.CRTL and m.data[1] & ERR.CRTL_TX_PASSIVE for m in errors)
        assert not any(m.arbitration_id & ERR.BUSOFF for m in errors)  # error-passive, never bus-off
        assert alone.state == can.BusState.PASSIVE
        peer = can.Bus(interface="emulated", channel=bus_name, node="peer")  # an acknowledging node joins
        try:
            got = [peer.recv(1.0) for _ in range(10)]
            assert all(g is not None and not g.is_error_frame for g in got)
        finally:
            peer.shutdown()
    finally:
        alone.shutdown()


def test_python_cans_own_logger_attaches_and_sees_every_frame(bus_name, tmp_path, can_logger):
    from conftest import stop_can_logger

    log = tmp_path / "log.asc"
    logger = can_logger("-i", "emulated", "-c", bus_name, "-f", str(log))
    with can.Bus(interface="emulated", channel=bus_name, node="a") as a:
        for k in range(50):
            a.send(_frame(0x200 + k % 4), timeout=1.0)
            time.sleep(0.002)
        time.sleep(0.5)
    stop_can_logger(logger)
    frames = [line for line in log.read_text().splitlines() if " Rx " in line and "d 8" in line]
    assert len(frames) == 50


def test_a_bitrate_that_cannot_carry_the_dbc_is_refused_with_the_load(tmp_path, capsys):
    from delta_hil.app.cli import main

    assert main(["run", "--bus", "emulated", "--bitrate", "250000", "--out", str(tmp_path / "r"), "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert "worst-case bus load is 173 % at 250000 bit/s" in err
    assert not (tmp_path / "r").exists()


@pytest.mark.hil
@pytest.mark.slow
def test_lockstep_over_the_emulated_wire_equals_sim_and_its_load_is_the_sum_of_its_frames(tmp_path):
    import numpy as np

    from delta_hil.app.cli import main
    from delta_hil.bus.protocol import frame_bits_worst_case, load_database, worst_case_bus_load
    from delta_hil.runtime.telemetry import read_rows

    out = tmp_path / "emu"
    assert main(["run", "--bus", "emulated", "--mode", "lockstep", "--duration", "1", "--out", str(out), "--no-plots"]) == 0
    assert main(["sim", "--duration", "1", "--out", str(tmp_path / "sim"), "--no-plots"]) == 0
    sim = np.genfromtxt(tmp_path / "sim" / "telemetry.csv", delimiter=",", names=True)
    codes = read_rows(out / "controller.rows")[1]["dac_code"]
    assert np.array_equal(codes, np.column_stack([sim[f"dac_code_{j}_code"] for j in (1, 2, 3)]))
    report = json.loads((out / "report.json").read_text())
    wire, realtime = report["bus"]["wire"], report["realtime"]
    if len(os.sched_getaffinity(0)) >= 2:  # the bus process shares the controller's CPU, the plant's stays its own
        assert realtime["bus"]["cpu"] == realtime["controller"]["cpu"] != realtime["plant"]["cpu"]
    else:
        assert realtime["bus"]["cpu"].startswith("not pinned")
    rows = np.genfromtxt(out / "bus_timeline.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert wire["load_pct"] == pytest.approx(100 * rows["bits"].sum() * 1e-6 / wire["elapsed_s"], rel=1e-3)
    assert wire["nodes"]["plant"]["tx"] >= 2000
    assert wire["nodes"]["controller"]["tx"] >= 1000
    assert all(n["state"] == "active" and n["tx_errors"] == 0 for n in wire["nodes"].values())
    db = load_database()
    unstuffed = sum((47 + 8 * m.length) * 1e3 / m.cycle_time for m in db.messages if m.cycle_time) / 1e4
    assert 0.95 * unstuffed <= wire["load_pct"] <= worst_case_bus_load(db)[0]  # within the stuffing bounds
    assert frame_bits_worst_case(8) >= rows["bits"].max()


def test_faults_on_the_wire_need_its_own_emulated_bus(tmp_path, capsys):
    from delta_hil.app.cli import main

    assert main(["run", "--bus", "loopback", "--fault", "biterror:p=0.1", "--out", str(tmp_path / "r"), "--duration", "1"]) == 2
    assert "faults on the wire need the run's own emulated bus (--bus emulated)" in capsys.readouterr().err
    assert main(["run", "--bus", "emulated", "--fault", "biterror:msg=Command", "--out", str(tmp_path / "r")]) == 2
    assert "biterror needs exactly one of p=FRACTION or burst=N" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.hil
@pytest.mark.slow
def test_bit_errors_and_background_load_on_the_wire_delay_frames_but_lose_nothing(tmp_path):
    """Lockstep: a burst of bit errors on Command and 2000 background frames per second. Each hit Command is
    retransmitted (the error counters move and recover), so the run still equals sim, tick for tick."""
    import numpy as np

    from delta_hil.app.cli import main
    from delta_hil.runtime.telemetry import read_rows

    out = tmp_path / "faulty"
    assert main(["run", "--bus", "emulated", "--mode", "lockstep", "--duration", "1", "--out", str(out), "--no-plots",
                 "--fault", "biterror:burst=20,msg=Command,at=0.3", "--fault", "busload:rate=2000,at=0.5"]) == 0
    assert main(["sim", "--duration", "1", "--out", str(tmp_path / "sim"), "--no-plots"]) == 0
    sim = np.genfromtxt(tmp_path / "sim" / "telemetry.csv", delimiter=",", names=True)
    codes = read_rows(out / "controller.rows")[1]["dac_code"]
    assert np.array_equal(codes, np.column_stack([sim[f"dac_code_{j}_code"] for j in (1, 2, 3)]))
    nodes = json.loads((out / "report.json").read_text())["bus"]["wire"]["nodes"]
    assert nodes["controller"]["tx_errors"] == 20
    assert nodes["plant"]["rx_errors"] == 20
    assert nodes["controller"]["tec"] == 0
    assert 900 <= nodes["load-0"]["tx"] <= 1100  # 2000/s for the last half second (virtual time)
    log = [json.loads(line) for line in (out / "faults-bus.jsonl").read_text().splitlines()]
    assert [e["detail"] for e in log] == ["started", "started"]
    assert log[0]["t_s"] == pytest.approx(0.3, abs=2e-3)


@pytest.mark.hil
@pytest.mark.slow
def test_a_controller_whose_interface_goes_bus_off_faults_with_the_reason(tmp_path):
    """40 bit errors in a row on the controller's frames: its transmit error counter passes 255 and its interface
    goes bus-off (recovering after restart-ms). It reads the error frames (SocketCAN's layout, through the ID
    filters as on SocketCAN), and goes to its 0 V fault with the reason and the time."""
    from delta_hil.app.cli import main

    out = tmp_path / "busoff"
    code = main(["run", "--bus", "emulated", "--mode", "lockstep", "--duration", "2", "--out", str(out), "--no-plots",
                 "--fault", "biterror:burst=40,node=controller,at=1"])
    r = json.loads((out / "report.json").read_text())
    assert code == 1
    assert r["controller_node"]["fault"].startswith("the controller's CAN interface went bus-off at t = ")
    health = r["bus"]["health"]["controller"]
    kinds = [e["error"] for e in health["first_events"]]
    assert kinds.index("error_warning") < kinds.index("error_passive") < kinds.index("bus_off") < kinds.index("restarted")
    assert health["error_frames"]["bus_off"] == 1
    assert r["bus"]["wire"]["nodes"]["controller"]["bus_off"] == 1
    assert all(abs(e["t_s"] - 1.0) < 0.01 for e in health["first_events"])  # stamped with the node's simulated time


@pytest.mark.hil
@pytest.mark.slow
def test_a_controller_whose_interface_stays_error_passive_faults_after_the_limit(tmp_path):
    """Bit errors on 15 % of the controller's transmissions: +8 per error, -1 per success (ISO 11898-1) climbs to
    error-passive long before bus-off. Frames still get through, so the controller still runs its ticks; after
    safety.error_passive_fault_s of them in error-passive it goes to its 0 V fault naming when it went passive."""
    from delta_hil.app.cli import main
    from delta_hil.runtime.telemetry import read_rows

    cfg = tmp_path / "passive.toml"
    cfg.write_text("[safety]\nerror_passive_fault_s = 0.05\n")
    out = tmp_path / "passive"
    code = main(["run", "--bus", "emulated", "--mode", "lockstep", "--duration", "1.5", "--out", str(out), "--no-plots",
                 "--config", str(cfg), "--fault", "biterror:p=0.15,node=controller"])
    r = json.loads((out / "report.json").read_text())
    fault = r["controller_node"]["fault"]
    assert code == 1, fault
    assert fault.startswith("the controller's CAN interface error-passive since t = "), fault
    since = float(fault.split("since t = ")[1].split(" s")[0])
    passive = [e["t_s"] for e in r["bus"]["health"]["controller"]["first_events"] if e["error"] == "error_passive"]
    assert any(abs(t - since) < 1e-6 for t in passive)  # the time of an error-passive error frame it read
    codes = read_rows(out / "controller.rows")[1]["dac_code"]
    running = np.flatnonzero(np.any(codes != 0, axis=1))
    zero_from = (running[-1] + 1) * 1e-3  # 0 V from the fault to the end
    assert since + 0.05 - 1e-3 <= zero_from <= since + 0.05 + 2e-3, (since, zero_from)


def test_own_frames_are_echoed_when_sent_to_a_client_that_asks(bus_name):
    """receive_own_messages=True, as SocketCAN's CAN_RAW_RECV_OWN_MSGS: the sender gets its frame back at its end
    of frame, marked is_rx=False, and the other node gets it once; without it, nothing comes back."""
    a = can.Bus(interface="emulated", channel=bus_name, node="a", receive_own_messages=True)
    b = can.Bus(interface="emulated", channel=bus_name, node="b")
    try:
        sent = time.time()
        a.send(_frame(0x123, 5))
        echo, got = a.recv(2.0), b.recv(2.0)
        assert echo is not None
        assert got is not None
        assert (echo.arbitration_id, bytes(echo.data), echo.is_rx) == (0x123, bytes(range(5)), False)
        assert got.is_rx
        assert got.timestamp == echo.timestamp >= sent + frame_bits(0x123, dlc=5, data=bytes(range(5))) * 1e-6
        b.send(_frame(0x124))
        assert b.recv(0.2) is None
        assert a.recv(2.0).arbitration_id == 0x124  # b did not ask for its own frames
    finally:
        a.shutdown()
        b.shutdown()


def _python_can_tests(tmp_path_factory):
    """python-can's own test package, from the sdist of the installed version on PyPI (imported as ``pycan_tests``:
    the standard library has a package ``test``); pytest.skip when it cannot be had here."""
    import importlib.util
    import tarfile

    version = can.__version__
    folder = tmp_path_factory.mktemp("python-can-sdist")
    got = subprocess.run([sys.executable, "-m", "pip", "download", "--no-binary", ":all:", "--no-deps", "-q", "-d",
                          str(folder), f"python-can=={version}"], capture_output=True, text=True, timeout=300)
    archives = list(folder.glob("python_can-*.tar.gz"))
    if got.returncode or not archives:
        pytest.skip(f"python-can {version}'s sdist (its tests) could not be downloaded: {got.stderr.strip()[-200:]}")
    with tarfile.open(archives[0]) as tar:
        tar.extractall(folder, filter="data")
    root = folder / f"python_can-{version}" / "test"
    spec = importlib.util.spec_from_file_location("pycan_tests", root / "__init__.py", submodule_search_locations=[str(root)])
    assert spec is not None
    assert spec.loader is not None
    package = importlib.util.module_from_spec(spec)
    sys.modules["pycan_tests"] = package
    spec.loader.exec_module(package)
    return importlib.import_module("pycan_tests.back2back_test")


@pytest.mark.slow
def test_python_cans_own_back_to_back_tests_pass_on_the_emulated_bus(tmp_path_factory, tmp_path):
    """python-can's Back2BackTestCase (two buses on one channel: standard, extended, remote and short frames,
    own-message echo, timestamps, fileno, periodic sends), run unchanged on the emulated bus at its bitrate;
    CAN FD aside (the emulated bus is classic CAN)."""
    import unittest

    b2b = _python_can_tests(tmp_path_factory)
    name = f"b2b-{os.getpid()}"
    proc = _start_bus(name, "-b", "500000")
    try:
        class OnTheEmulatedBus(b2b.Back2BackTestCase):
            INTERFACE_1 = INTERFACE_2 = "emulated"
            CHANNEL_1 = CHANNEL_2 = name
            BITRATE = 500000

        fd = {"test_fd_message", "test_fd_message_with_brs"}
        names = [n for n in unittest.TestLoader().getTestCaseNames(OnTheEmulatedBus) if n not in fd]
        suite = unittest.TestSuite(OnTheEmulatedBus(n) for n in names)
        result = unittest.TextTestRunner(stream=open(tmp_path / "b2b.txt", "w"), verbosity=2).run(suite)
        problems = [f"{t.id().rsplit('.', 1)[-1]}: {why.strip().splitlines()[-1]}" for t, why in result.failures + result.errors]
        assert not problems, problems
        assert result.testsRun >= 14, result.testsRun
        # only python-can's own skips: its TODO cases, and its timing test where the environment says CI
        assert all(why.startswith("TODO") or "timing sensitive" in why for _, why in result.skipped), result.skipped
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _raw(name: str) -> "socket.socket":
    """A connection to the bus process that speaks its packets by hand, as a foreign or broken client would."""
    import socket

    from delta_hil.bus.emulated.server import address
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    sock.connect(address(name))
    sock.settimeout(2.0)
    return sock


def _greeted(name: str) -> "socket.socket":
    """A hand-speaking connection (:func:`_raw`) that said hello as node ``raw`` and was welcomed."""
    sock = _raw(name)
    sock.send(b'H{"node": "raw"}')
    assert sock.recv(8192)[:1] == b"W"
    return sock


def _transmit(t: float, can_id: int, flags: int = 0, dlc: int = 8, sent: float = 0.0) -> bytes:
    from delta_hil.bus.emulated.server import SENT, record
    return record(b"T", t, can_id, flags, dlc, bytes(dlc)) + SENT.pack(sent)


def _exchange_works(name: str) -> None:
    a = can.Bus(interface="emulated", channel=name, node="a")
    b = can.Bus(interface="emulated", channel=name, node="b")
    try:
        a.send(_frame(0x123), timeout=1.0)
        got = b.recv(2.0)
        assert got is not None
        assert got.arbitration_id == 0x123
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize("packet, why", [
    (b"Hx", "a hello that is not"), (b"H[1]", "a hello that is not"), (b"H{}", "a hello that is not"),
    (b'H{"node": "a", "listen_only": "yes"}', "a hello that is not"),
    (b'H{"node": "' + b"n" * 5000 + b'"}', "a hello of"), (b'H{"node": "a,b"}', "node name"),
    (b"T" + bytes(30), "before the hello"), (b"Z", "before the hello"), (b"F", "before the hello"),
])
def test_a_client_that_breaks_the_protocol_is_told_why_and_closed_and_the_bus_serves_on(bus_name, packet, why):
    sock = _raw(bus_name)
    sock.send(packet)
    reply = sock.recv(8192)
    assert reply[:1] == b"E", reply
    assert why in reply.decode(), reply
    assert sock.recv(8192) == b""  # closed
    sock.close()
    _exchange_works(bus_name)


def test_after_its_hello_a_short_packet_or_a_second_hello_closes_only_that_connection(bus_name):
    for extra, why in ((b"T" + bytes(5), "a transmit packet of 6 bytes"), (b'H{"node": "again"}', "a second hello"),
                       (b"FF", "a sync packet of 2 bytes")):
        sock = _greeted(bus_name)
        sock.send(extra)
        reply = sock.recv(8192)
        assert reply[:1] == b"E", reply
        assert why in reply.decode(), reply
        sock.close()
    _exchange_works(bus_name)


def test_a_sync_packet_is_answered_after_the_records_the_bus_had_for_the_client(bus_name):
    from delta_hil.bus.emulated.server import RECORD, SYNC
    sock = _greeted(bus_name)
    peer = can.Bus(interface="emulated", channel=bus_name, node="peer")
    try:
        sock.send(_transmit(0.0, 0x123) + _transmit(0.0, 0x124))
        assert [peer.recv(2.0).arbitration_id for _ in range(2)] == [0x123, 0x124]  # both have crossed the wire
        sock.send(SYNC)
        got = []
        while (packet := sock.recv(8192)) != SYNC:
            got += [packet[at:at + 1] for at in range(0, len(packet), RECORD)]
        assert got == [b"C", b"C"]  # both confirmations before the answer
    finally:
        peer.shutdown()
        sock.close()


def test_a_senders_confirmation_alone_waits_for_its_next_frame_and_an_echoing_sender_gets_it_at_once(bus_name):
    """A send to a client that sleeps in select wakes it: the bus holds a sender's confirmations up to
    CONFIRM_HOLD_S for the next record it waits for. So a confirmation comes in the packet of the peer's answer,
    or alone no sooner than CONFIRM_HOLD_S after its frame was sent (a loaded machine only makes it later); a
    sender that echoes its own frames (receive_own_messages) gets its confirmation without waiting."""
    import time as clock

    from delta_hil.bus.emulated.server import CONFIRM_HOLD_S, RECORD
    sock, echo = _greeted(bus_name), None
    peer = can.Bus(interface="emulated", channel=bus_name, node="peer")
    try:
        for _ in range(5):
            sent = clock.time()
            sock.send(_transmit(0.0, 0x123, sent=sent))
            assert peer.recv(2.0).arbitration_id == 0x123
            peer.send(_frame(0x321), timeout=1.0)
            kinds = []
            while b"R" not in kinds:
                packet = sock.recv(8192)
                got = [packet[at:at + 1] for at in range(0, len(packet), RECORD)]
                assert b"C" not in got or b"R" in got or clock.time() - sent >= CONFIRM_HOLD_S, got
                kinds += got
            assert kinds.count(b"C") == 1  # the frame's confirmation, with or before the answer
        echo = _raw(bus_name)
        echo.send(b'H{"node": "echo", "receive_own_messages": true}')
        assert echo.recv(8192)[:1] == b"W"
        t0 = clock.time()
        echo.send(_transmit(0.0, 0x124, sent=t0))
        assert echo.recv(8192)[:1] == b"C"  # its own frame at once: nobody answers it
        assert peer.recv(2.0).arbitration_id == 0x124
    finally:
        peer.shutdown()
        sock.close()
        if echo is not None:
            echo.close()


def test_a_sender_that_only_sends_gets_its_confirmations_unasked_once_they_free_half_its_queue():
    """With the bus holding a sender's lone confirmations for an hour (its bus in this process, confirm_hold_s
    given), fewer than half a transmit queue of them stay held, half of it comes unasked, and a client whose
    queue looks full takes those in before it would ask with an ``F``: a python-can user who only sends never pays
    the bus's round trip."""
    import select
    import threading

    from delta_hil.bus.emulated import client as emulated

    name = f"test-half-{os.getpid()}"
    server = emulated.BusServer(name, confirm_hold_s=3600.0)
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    sock = _greeted(name)
    a = can.Bus(interface="emulated", channel=name, node="a")
    peer = can.Bus(interface="emulated", channel=name, node="peer")
    try:
        half = a.tx_queue // 2
        sock.send(b"".join(_transmit(0.0, 0x120 + k, sent=time.time()) for k in range(half - 1)))
        assert [peer.recv(2.0).arbitration_id for _ in range(half - 1)] == [0x120 + k for k in range(half - 1)]
        assert not select.select([sock], [], [], 0.2)[0]  # fewer than half: held
        sock.send(_transmit(0.0, 0x130, sent=time.time()))
        assert peer.recv(2.0).arbitration_id == 0x130
        packet = sock.recv(8192)
        assert [packet[at:at + 1] for at in range(0, len(packet), emulated.RECORD)] == [b"C"] * half

        def no_sync() -> None:
            raise AssertionError("the client asked the bus with an F")

        for k in range(a.tx_queue):
            a.send(_frame(0x140 + k))  # no timeout: a full queue raises
        assert [peer.recv(2.0).arbitration_id for _ in range(a.tx_queue)] == [0x140 + k for k in range(a.tx_queue)]
        assert select.select([a._sock], [], [], 10.0)[0]  # the first half's confirmations, unasked
        a._sync = no_sync
        a.send(_frame(0x150))
        assert peer.recv(2.0).arbitration_id == 0x150
    finally:
        sock.close()
        a.shutdown()
        peer.shutdown()
        server.stop()
        thread.join(10)
        server.close()


def test_frames_the_wire_cannot_carry_are_refused_and_counted_and_the_client_stays(tmp_path):
    name = f"test-refuse-{os.getpid()}"
    report = tmp_path / "bus.json"
    proc = _start_bus(name, "--mode", "virtual", "--report", str(report))
    try:
        peer = can.Bus(interface="emulated", channel=name, node="peer")
        sock = _greeted(name)
        from delta_hil.bus.emulated.server import RECORD
        bad = [_transmit(0.0, 0x18FF50E5), _transmit(math.nan, 0x100), _transmit(math.inf, 0x100),
               _transmit(-1.0, 0x100), _transmit(0.0, 0x100, dlc=9)]
        sock.send(b"".join(bad))  # several transmit requests in one packet, as a lockstep client may send them
        refused = b""
        while len(refused) < RECORD * len(bad):
            refused += sock.recv(8192)
        assert [refused[k * RECORD:k * RECORD + 1] for k in range(len(bad))] == [b"c"] * len(bad)
        sock.send(_transmit(0.001, 0x100))  # the same connection still sends
        got = peer.recv(2.0)
        assert got is not None
        assert got.arbitration_id == 0x100
        with pytest.raises(can.CanOperationError, match="does not fit an 11-bit identifier"):
            peer.send(can.Message(arbitration_id=0x18FF50E5, is_extended_id=False, data=bytes(8), check=False))
        with pytest.raises(can.CanOperationError, match="finite and >= 0"):
            peer.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(8), timestamp=math.nan))
        sock.close()
        peer.shutdown()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    rejected = json.loads(report.read_text())["nodes"]["raw"]["rejected"]
    assert sum(rejected.values()) == len(bad), rejected
    assert any("11-bit" in why for why in rejected), rejected


def test_a_client_that_never_reads_does_not_stall_the_bus_it_loses_frames_counted_then_it_is_dropped(tmp_path):
    from delta_hil.bus.emulated.server import DEAF_DROP_S

    name = f"test-deaf-{os.getpid()}"
    report = tmp_path / "bus.json"
    proc = _start_bus(name, "--report", str(report))
    try:
        deaf = _raw(name)
        deaf.send(b'H{"node": "deaf"}')
        assert deaf.recv(8192)[:1] == b"W"  # and it never reads again
        a = can.Bus(interface="emulated", channel=name, node="a")
        b = can.Bus(interface="emulated", channel=name, node="b")
        got = 0
        for k in range(3000):  # far more than a socket buffer holds for the deaf client
            a.send(_frame(0x100 + k % 16), timeout=1.0)
            got += b.recv(1.0) is not None
        assert got == 3000
        end = time.monotonic() + DEAF_DROP_S + 0.5
        while time.monotonic() < end:  # frames keep coming, the deaf client's queue stays full: it is dropped
            a.send(_frame(0x100), timeout=1.0)
            assert b.recv(1.0) is not None
            time.sleep(0.01)
        deaf.settimeout(5.0)
        while deaf.recv(65536):  # what it had queued, then the end of the connection
            pass
        for bus in (a, b):
            bus.shutdown()
        deaf.close()
        proc.terminate()
        assert proc.wait(timeout=5) == 0  # SIGTERM is obeyed: the bus never blocks on a client
    finally:
        if proc.poll() is None:
            proc.kill()
    deaf_report = json.loads(report.read_text())["nodes"]["deaf"]
    assert deaf_report["rx_overflow"] > 0
    assert deaf_report["dropped"].startswith("it read nothing for 1.")


def test_a_send_time_from_another_clock_is_replaced_by_the_bus_reading_time(bus_name):
    sock = _greeted(bus_name)
    peer = can.Bus(interface="emulated", channel=bus_name, node="peer")
    try:
        before = time.time()
        sock.send(_transmit(0.0, 0x155, sent=1.0))  # 1970: decades of retries if the wire believed it
        got = peer.recv(2.0)
        assert got is not None
        assert got.arbitration_id == 0x155
        assert got.timestamp >= before
        _exchange_works(bus_name)
    finally:
        peer.shutdown()
        sock.close()


def test_a_run_refuses_an_own_wire_channel_another_bus_already_serves(tmp_path, capsys):
    """Two runs given the same own-wire channel (-c run-...): the second would join the first one's bus."""
    from delta_hil.app.cli import main

    name = f"run-shared-{os.getpid()}"
    proc = _start_bus(name)
    try:
        code = main(["run", "--bus", "emulated", "-c", name, "--duration", "1", "--out", str(tmp_path / "r"), "--no-plots"])
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert code == 2
    assert f"the emulated bus channel '{name}' is already in use by another bus" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.hil
@pytest.mark.slow
def test_a_run_whose_bus_process_dies_names_it_as_the_reason_and_writes_its_results(tmp_path):
    """SIGKILL to the run's own emulated bus mid-run: the run ends at once, its reason names the bus and the
    signal (not the controller's misses), and the folder holds the report."""
    import signal as signals
    import threading

    from delta_hil.app.cli import main

    out = tmp_path / "killed"

    def kill_the_bus() -> None:
        marker = str(out / "bus_wire.json").encode()
        for _ in range(400):
            time.sleep(0.05)
            for pid in os.listdir("/proc"):
                try:
                    cmd = open(f"/proc/{pid}/cmdline", "rb").read() if pid.isdigit() else b""
                except OSError:
                    continue
                rows = out / "plant.rows"
                if marker in cmd and b"delta_hil.bus.emulated" in cmd and rows.exists() and rows.stat().st_size > 0:
                    time.sleep(1.0)  # the run is going: its ticks are on the disk
                    os.kill(int(pid), signals.SIGKILL)
                    return

    killer = threading.Thread(target=kill_the_bus, daemon=True)
    killer.start()
    main(["run", "--bus", "emulated", "--duration", "20", "--out", str(out), "--no-plots"])
    killer.join(timeout=1)
    report = json.loads((out / "report.json").read_text())
    assert "the emulated bus process died (signal 9)" in report["reason"], report.get("reason")
    assert report["status"] != "completed"
    # the sends that failed once it had gone are counted as failed, not as sent (nor as frames the log lacks):
    # each counted once among the plant's failures; and as the plant sends Feedback1 first at every tick, once a
    # send has failed at tick j (the bus is gone for good) it has sent Feedback1 for ticks 0..j at most, however
    # many ticks it ran before it was stopped (the first failure may also be a final status, after its last tick);
    # and for ticks 0..K at most when it completed K ticks (tick K's feedback goes out before its command comes)
    plant = json.loads((out / "plant.json").read_text())
    first = next(e["t_s"] for e in plant["bus"]["first_events"] if e["error"].startswith("tx_"))
    assert sum(plant["bus"]["tx_errors"].values()) == plant["rx"]["rejected"]["tx_error"] > 0
    assert plant["rx"]["sent"]["Feedback1"] <= min(round(first / 1e-3) + 1, plant["ticks"] + 1)


@pytest.mark.parametrize("bitrate", ["-5", "0", "2000000"])
def test_a_bitrate_outside_classic_can_is_refused_before_anything_starts(tmp_path, capsys, bitrate):
    from delta_hil.app.cli import main

    assert main(["run", "--bus", "emulated", "--bitrate", bitrate, "--out", str(tmp_path / "r"), "--duration", "1"]) == 2
    assert f"--bitrate {bitrate}: accepted 1..1000000 bit/s" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_detect_available_configs_lists_the_buses_that_run_and_only_those(tmp_path):
    name = f"test-detect-{os.getpid()}"
    assert {"interface": "emulated", "channel": name} not in can.detect_available_configs(interfaces=["emulated"])
    proc = _start_bus(name)
    try:
        with can.Bus(interface="emulated", channel=name, node="a"):  # a client's connection is not a second bus
            found = [c for c in can.detect_available_configs(interfaces=["emulated"]) if c["channel"] == name]
        assert found == [{"interface": "emulated", "channel": name}]
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert {"interface": "emulated", "channel": name} not in can.detect_available_configs(interfaces=["emulated"])


@pytest.mark.slow
def test_the_bus_process_stops_on_sigterm_whenever_it_comes(forked):
    """SIGTERM right after a client left (the bus busy with its goodbye, not waiting in select): the bus ends
    within 2 s each time. Its compiled loop runs no Python code while no client speaks, so a Python signal
    handler alone could wait there for ever: the signal reaches the loop through a wake-up socket. Each bus is
    ``delta-hil bus``'s main in a process forked from this one (conftest's ``forked``), its imports done (40
    interpreters would spend most of the test importing)."""
    from delta_hil.bus.emulated.client import main as bus_main

    for i in range(40):
        name = f"test-sigterm-{os.getpid()}-{i}"
        bus = forked(bus_main, ["-c", name])
        _wait_for_bus(name)
        can.Bus(interface="emulated", channel=name, node="a").shutdown()
        bus.terminate()
        assert bus.wait(2) == 0


#: a process of another user, as the issue's probe: it found the bus's address in /proc/net/unix and says hello (the
#: system's Python, with the standard library alone: another user need not reach the project's interpreter)
STRANGER = """
import socket, sys
s = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
s.connect(bytes.fromhex(sys.argv[1]))
try:
    s.sendall(b'H{"node": "stranger"}')
except OSError:
    pass
try:
    reply = s.recv(4096)
except ConnectionResetError:  # the bus closed with the hello unread: the error comes first, then its E packet
    reply = s.recv(4096, socket.MSG_DONTWAIT)
print("joined" if reply[:1] == b"W" else "refused " + reply[1:].decode())
"""


#: an interpreter another user can run (the project's may sit under a home folder of mode 700)
SYSTEM_PYTHON = "/usr/bin/python3"


@pytest.mark.skipif(os.geteuid() != 0 or not os.access(SYSTEM_PYTHON, os.X_OK),
                    reason="running a process as another user needs root and a system Python")
@pytest.mark.parametrize("allow, groups, joins", [
    (None, [], False),  # another user: refused
    ("65534", [], True),  # the group allowed is its primary group
    ("users", [100], True),  # ... one of its supplementary groups (SO_PEERGROUPS)
    ("users", [], False),  # ... a group it is not in
], ids=["stranger", "primary-group", "supplementary-group", "other-group"])
def test_the_bus_refuses_another_users_process_unless_its_group_is_allowed(tmp_path, allow, groups, joins):
    """Any local user could find a bus in /proc/net/unix and send on it (a second sender of Command ends a run as a
    fault): the bus accepts its own user's processes, root's and, with --allow-group, that group's members; a
    refused process gets one line saying why, the bus a line and a count by uid in its report, and its clients
    stay."""
    name = f"test-{os.getpid()}-{time.monotonic_ns() % 10**9}"
    report = tmp_path / "bus.json"
    proc = _start_bus(name, "--report", str(report), *(["--allow-group", allow] if allow else []))
    own = can.Bus(interface="emulated", channel=name, node="own")
    try:
        run = subprocess.run([SYSTEM_PYTHON, "-I", "-c", STRANGER, address(name).hex()], capture_output=True, text=True,
                             timeout=60, user=65534, group=65534, extra_groups=groups, cwd="/", env={})
        got = own.recv(0.2)
    finally:
        own.shutdown()
        proc.terminate()
        proc.wait(timeout=10)
    assert run.returncode == 0, run.stderr
    assert got is None  # the own client saw nothing of either
    if joins:
        assert run.stdout.strip() == "joined"
        assert json.loads(report.read_text())["refused_users"] == {}
    else:
        assert run.stdout.startswith("refused") and "runs as uid 65534" in run.stdout and "--allow-group" in run.stdout, run.stdout
        assert json.loads(report.read_text())["refused_users"] == {"65534": 1}


def test_a_group_that_does_not_exist_is_one_line_and_exit_2(tmp_path):
    bus = subprocess.run([sys.executable, "-m", "delta_hil.bus.emulated", "-c", "never", "--allow-group", "no-such-group-x"],
                         capture_output=True, text=True, timeout=60)
    run = subprocess.run([sys.executable, "-m", "delta_hil.app.cli", "run", "--bus", "loopback", "--bus-group", "users",
                          "--duration", "0.1", "--no-plots", "--out", str(tmp_path / "never")], capture_output=True, text=True,
                         timeout=120)
    assert (bus.returncode, bus.stderr.count("\n")) == (2, 1) and "no such group" in bus.stderr, bus.stderr
    assert (run.returncode, run.stderr.count("\n")) == (2, 1) and "only the run's own emulated bus" in run.stderr, run.stderr
    assert not (tmp_path / "never").exists()


@pytest.mark.hil
@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0 or not os.access(SYSTEM_PYTHON, os.X_OK),
                    reason="running a process as another user needs root and a system Python")
def test_another_user_cannot_join_a_runs_own_bus_and_the_run_completes(tmp_path):
    """The issue's probe: as uid nobody, find the run's bus in /proc/net/unix and say hello. The run completes (a
    second sender of Command would have ended it as a fault) and its report and summary name the refused uid."""
    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-m", "delta_hil.app.cli", "run", "--mode", "lockstep", "--duration", "3",
                            "--no-plots", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        bus_dir = f"@{address('').decode()[1:]}"  # the abstract namespace's names as /proc/net/unix lists them
        channel = None
        for _ in range(600):
            with open("/proc/net/unix") as table:
                channel = next((line.split()[-1][len(bus_dir):] for line in table
                                if line.split()[-1].startswith(f"{bus_dir}run-{run.pid}-")), None)
            if channel or run.poll() is not None:
                break
            time.sleep(0.05)
        assert channel, "the run's bus never appeared in /proc/net/unix"
        stranger = subprocess.run([SYSTEM_PYTHON, "-I", "-c", STRANGER, address(channel).hex()], capture_output=True,
                                  text=True, timeout=60, user=65534, group=65534, cwd="/", env={})
        stdout, stderr = run.communicate(timeout=300)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert stranger.stdout.startswith("refused") and "runs as uid 65534" in stranger.stdout, stranger.stdout + stranger.stderr
    assert run.returncode == 0, stderr
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "completed"
    assert report["bus"]["wire"]["refused_users"] == {"65534": 1}
    assert "REFUSED connections of other users: uid 65534 1x" in stdout


def test_a_client_the_bus_refuses_at_once_is_told_why():
    """A bus that refuses a process closes the connection with its hello unread, so the kernel reports a reset
    before the bus's E packet: the python-can client still raises CanInitializationError with the bus's reason."""
    import socket
    import threading

    name = f"test-refusing-{os.getpid()}-{time.monotonic_ns() % 10**9}"
    listen = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    listen.bind(address(name))
    listen.listen(1)

    def refuse() -> None:
        sock, _ = listen.accept()
        time.sleep(0.2)  # the client's hello is in: closing now resets the connection
        sock.send(b"Ethe reason the bus gave")
        sock.close()

    server = threading.Thread(target=refuse, daemon=True)
    server.start()
    try:
        with pytest.raises(can.CanInitializationError, match="refused this client: the reason the bus gave"):
            can.Bus(interface="emulated", channel=name, node="refused")
    finally:
        server.join(timeout=10)
        listen.close()


def test_a_flood_that_starts_late_on_a_busy_bus_is_not_dropped_as_deaf_before_or_while_it_floods(bus_name, tmp_path):
    """A CI run's forger joined the run's bus at the run's start and read nothing until its fault began: the bus
    dropped it as deaf (its queue full for a second) and the fault never happened (0 frames forged, the run
    completed). A third node now joins at its fault's start and reads what the bus sends it while it paces its
    frames: 2 s of traffic before its start, 2.5 s of flooding, every frame it meant to send sent."""
    from types import SimpleNamespace

    from delta_hil.app.launcher import third_nodes
    from delta_hil.runtime.faults import parse_fault
    from delta_hil.bus.emulated.server import DEAF_DROP_S

    spec = parse_fault("flood:rate=200,at=0.5,for=2.5", {})
    tap = SimpleNamespace(sim_time=0.0)
    log = tmp_path / "faults-flood.jsonl"
    flood = third_nodes.Flood(spec, {"interface": "emulated", "channel": bus_name}, tap, 1, log, [0x7F0])
    stop = threading.Event()

    def traffic() -> None:  # a node that sends a frame a millisecond, and one that hears them
        with can.Bus(interface="emulated", channel=bus_name, node="a") as a, \
                can.Bus(interface="emulated", channel=bus_name, node="b") as b:
            while not stop.is_set():
                a.send(_frame(0x100), timeout=1.0)
                while b.recv(0) is not None:
                    pass
                time.sleep(0.001)

    busy = threading.Thread(target=traffic)
    busy.start()
    try:
        flood.start()
        time.sleep(DEAF_DROP_S + 1.0)  # the fault has not begun: the flood reads nothing yet
        tap.sim_time = 1.0
        flood.join(timeout=30)
    finally:
        stop.set()
        flood.stop()
        busy.join(timeout=10)
    event = json.loads(log.read_text())
    assert "error" not in event, event
    assert flood.sent >= 0.9 * 200 * 2.5, event
