"""HIL over the loopback bus: two processes, the same codes as in process, a decodable log, nothing off-host."""
import argparse
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from delta_hil.bus import choose as buses
from delta_hil.app.cli import main
from delta_hil.app.experiment import simulate
from delta_hil.app.runfolder import BUS_PROCESS_LOG, LOG_SUFFIXES, RunFolderError, check_log_name
from delta_hil.runtime.telemetry import read_rows
from delta_hil.model.params import load_config
from delta_hil.bus.protocol import DBC_PATH, load_database

GROUP_HEX = "014AFFEF"  # 239.255.74.1 as /proc/net/igmp prints it


def _tx_packets_off_loopback() -> int:
    total = 0
    for line in Path("/proc/net/dev").read_text().splitlines()[2:]:
        name, data = line.split(":", 1)
        if name.strip() != "lo":
            total += int(data.split()[9])
    return total


def _igmp_devices_with_group() -> set[str]:
    devices, current = set(), None
    for line in Path("/proc/net/igmp").read_text().splitlines()[1:]:
        if not line.startswith("\t"):
            current = line.split()[1]
        elif GROUP_HEX in line:
            devices.add(current)
    return devices


def test_loopback_bus_is_a_python_can_interface_that_stays_on_lo():
    assert "udp_loopback" in can.VALID_INTERFACES
    a = can.Bus(interface="udp_loopback", channel="239.255.74.1:45210")
    b = can.Bus(interface="udp_loopback", channel="239.255.74.1:45210")
    try:
        assert _igmp_devices_with_group() == {"lo"}  # joined on loopback only
        assert socket.inet_ntoa(a._tx.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)) == "127.0.0.1"
        assert a._tx.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        got = b.recv(1.0)
        assert got.arbitration_id == 0x123
        assert bytes(got.data) == b"\x01\x02"
        assert a.recv(0.2) is None  # a node does not receive its own frames
    finally:
        a.shutdown()
        b.shutdown()
    with pytest.raises(can.CanInitializationError, match="multicast group"):
        can.Bus(interface="udp_loopback", channel="10.0.0.1:5")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="socket filters are Linux's")
def test_a_loopback_buses_own_frames_never_reach_its_socket_and_the_others_still_do():
    """The kernel drops a bus's own datagrams before they are queued (its socket filter on the source port): its raw
    socket holds only the other member's frame, in order, and the other member gets every frame of both."""
    a = can.Bus(interface="udp_loopback", channel="239.255.74.1:45212")
    b = can.Bus(interface="udp_loopback", channel="239.255.74.1:45212")
    try:
        assert a.own_frames_dropped_in_kernel and b.own_frames_dropped_in_kernel
        for i in range(20):
            a.send(can.Message(arbitration_id=0x100 + i, data=bytes([i]), is_extended_id=False))
        b.send(can.Message(arbitration_id=0x200, data=b"\x07", is_extended_id=False))
        got_b = [b.recv(1.0) for _ in range(20)]
        assert [m.arbitration_id for m in got_b] == [0x100 + i for i in range(20)]
        queued = []
        end = time.monotonic() + 1.0
        while time.monotonic() < end and not queued:
            while (datagram := a._read()) is not None:  # the raw socket, below the bus's own check of the port
                queued.append(datagram)
        assert len(queued) == 1, queued  # b's frame only: none of a's 20
        assert queued[0][1][1] == b._own_port
        assert a.recv(0.1) is None and b.recv(0.1) is None
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.hil
@pytest.mark.slow
def test_python_can_logger_listens_from_a_third_process(tmp_path, can_logger):
    from conftest import stop_can_logger

    log = tmp_path / "third.asc"
    proc = can_logger("-i", "udp_loopback", "-c", "239.255.74.1:45211", "-f", str(log))
    with can.Bus(interface="udp_loopback", channel="239.255.74.1:45211") as bus:
        for k in range(5):
            bus.send(can.Message(arbitration_id=0x110, data=bytes([k] * 8), is_extended_id=False))
        time.sleep(0.3)
    stop_can_logger(proc)  # it writes the frames it heard as it closes its file
    frames = list(can.ASCReader(str(log)))
    assert [f.data[0] for f in frames] == [0, 1, 2, 3, 4]


def _bus_args(argv):
    ap = argparse.ArgumentParser()
    buses.add_bus_options(ap)
    return ap.parse_args(argv)


def test_the_bus_log_is_written_in_receive_time_order_whatever_order_the_frames_came_in(tmp_path):
    """On the loopback bus each sender's datagrams are queued on the CPU that sent them, and a stalled CPU delivers
    late: a CI run's recorder got a Command 1.9 ms after the next Feedback1, though the Command's kernel receive
    timestamp was the earlier. The log is written in timestamp order (arrival order among equal ones and across a
    clock that stepped back), nothing lost, nothing written twice."""
    from delta_hil.bus.choose import CLOCK_STEP_S, REORDER_S, InTimeOrder

    class Keep(can.Listener):
        def __init__(self):
            self.got, self.stopped = [], False

        def on_message_received(self, msg):
            self.got.append(msg)

        def stop(self):
            self.stopped = True

    rng = np.random.default_rng(7)
    t = np.arange(3000) * 1e-3 / 3  # three frames a millisecond
    late = t + np.where(rng.random(t.size) < 0.05, rng.uniform(0, 0.8 * REORDER_S, t.size), 0.0)  # 5 % delivered late
    arrival = np.argsort(late, kind="stable")
    frames = [can.Message(timestamp=float(t[i]), arbitration_id=0x100 + i % 3, data=int(i).to_bytes(2, "little"))
              for i in arrival]
    keep = Keep()
    order = InTimeOrder(keep)
    newest, checked = -np.inf, 0
    for f in frames:
        order.on_message_received(f)
        newest = max(newest, f.timestamp)
        assert all(g.timestamp <= newest - REORDER_S for g in keep.got[checked:])  # held until REORDER_S of later traffic
        checked = len(keep.got)
    order.stop()
    assert keep.stopped
    assert [int.from_bytes(g.data, "little") for g in keep.got] == list(range(t.size))  # every frame once, in time order
    assert any(int(frames[k].data[0]) != k % 256 for k in range(len(frames)))  # (they did come out of order)

    keep = Keep()
    order = InTimeOrder(keep)
    stepped = [10.0, 10.001, 10.002, 10.002 - 2 * CLOCK_STEP_S, 10.003 - 2 * CLOCK_STEP_S]  # the clock steps back 2 s
    for k, ts in enumerate(stepped):
        order.on_message_received(can.Message(timestamp=ts, arbitration_id=0x100, data=[k]))
    order.stop()
    assert [g.data[0] for g in keep.got] == [0, 1, 2, 3, 4]


def test_only_a_bus_that_delivers_by_copy_lets_the_lockstep_plant_run_ahead(tmp_path):
    """The loopback bus and a SocketCAN interface with no device behind it (vcan) take any burst; a CAN controller
    (a SocketCAN interface with a device: its hardware FIFO), the emulated wire, other python-can interfaces and a
    channel that does not exist do not."""
    (tmp_path / "vcan0").mkdir()
    (tmp_path / "can0").mkdir()
    (tmp_path / "can0" / "device").symlink_to(tmp_path)
    by_copy = {(i, c): buses.delivered_by_copy({"interface": i, "channel": c}, sysfs=tmp_path)
               for i, c in [("udp_loopback", "239.255.74.1:1"), ("socketcan", "vcan0"), ("socketcan", "can0"),
                            ("socketcan", "nosuch"), ("emulated", "run-1"), ("pcan", "PCAN_USBBUS1"), ("virtual", "0")]}
    assert [k for k, v in by_copy.items() if v] == [("udp_loopback", "239.255.74.1:1"), ("socketcan", "vcan0")]


def test_bus_auto_picks_vcan0_when_up_else_the_runs_own_wire_or_loopback(monkeypatch):
    """Without vcan0, ``delta-hil run`` (which starts a bus process: own_wire) gets an emulated wire of its own; a
    node alone, the checker and the monitor, which start none, get the loopback bus. vcan0 and python-can's
    configuration come first for both; --bus loopback forces the loopback bus on a run."""
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.setattr(buses, "_has_config_file", lambda: False)
    monkeypatch.setattr(buses, "vcan_is_up", lambda name="vcan0": False)
    cfg, why = buses.resolve_bus(_bus_args([]))
    assert cfg["interface"] == "udp_loopback"
    assert "loopback" in why
    cfg, why = buses.resolve_bus(_bus_args([]), own_wire=True)
    assert cfg["interface"] == "emulated" and cfg["channel"].startswith("run-") and cfg["bitrate"] == 1_000_000
    assert why.startswith("auto: no vcan0")
    cfg, _ = buses.resolve_bus(_bus_args(["-b", "500000"]), own_wire=True)
    assert (cfg["interface"], cfg["bitrate"]) == ("emulated", 500_000)
    cfg, _ = buses.resolve_bus(_bus_args(["--bus", "loopback"]), own_wire=True)
    assert cfg["interface"] == "udp_loopback"
    monkeypatch.setattr(buses, "vcan_is_up", lambda name="vcan0": True)
    for own_wire in (False, True):
        cfg, why = buses.resolve_bus(_bus_args([]), own_wire=own_wire)
        assert cfg == {"interface": "socketcan", "channel": "vcan0"}
        assert "vcan0" in why
    cfg, _ = buses.resolve_bus(_bus_args(["--bus", "loopback"]))
    assert cfg["interface"] == "udp_loopback"
    cfg, why = buses.resolve_bus(_bus_args(["-i", "pcan", "-c", "PCAN_USBBUS1", "-b", "1000000"]))
    assert cfg == {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 1000000}
    assert "command line" in why
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "lab")
    assert buses.resolve_bus(_bus_args([]), own_wire=True)[0]["interface"] == "virtual"
    cfg, why = buses.resolve_bus(_bus_args([]))
    assert cfg["interface"] == "virtual"
    assert cfg["channel"] == "lab"
    assert "python-can" in why


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    """A lockstep run on the run's default bus (without vcan0: an emulated CAN wire of its own)."""
    out = tmp_path_factory.mktemp("lockstep")
    code = main(["run", "--mode", "lockstep", "--duration", "4", "--out", str(out), "--no-plots", "--preview", "--b0", "effective"])
    return code, out


@pytest.mark.hil
@pytest.mark.slow
def test_two_process_lockstep_run_equals_the_in_process_simulation(lockstep_run):
    code, out = lockstep_run
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "completed"
    assert report["mode"] == "lockstep"
    assert report["ticks"] == 4000
    cfg = load_config(out / "config.toml")
    assert cfg.controller.preview
    assert cfg.controller.b0 == "effective"
    sim = simulate(cfg, 4.0)
    hil_codes = read_rows(out / "controller.rows")[1]["dac_code"]
    assert hil_codes.shape == (4000, 3)
    assert np.array_equal(hil_codes, sim.telemetry["dac_code"])  # the same DAC codes, tick for tick
    assert np.allclose(read_rows(out / "plant.rows")[1]["theta_true"], sim.telemetry["theta_true"], atol=0, rtol=0)


@pytest.mark.hil
@pytest.mark.parametrize("frame_id, remote, refused", [(0x300, False, True), (0x110, False, True), (0x110, True, False),
                                                     (0x7FF, False, False), (0x100, False, False)])
def test_a_run_refuses_a_bus_where_a_plant_already_sends_and_not_one_with_other_traffic(tmp_path, frame_id, remote,
                                                                                          refused):
    """``delta-hil run -i socketcan -c can0`` on the robot's own bus would start a second plant beside the rig:
    PlantStatus or Feedback1 heard on the bus before the run's own plant starts refuses the run with one line that
    points at the controller-alone recipe, and leaves no folder; a foreign frame, another node's, or a remote frame on
    a plant's ID (somebody asking for it, as test_vcan's hostile frames do) does not."""
    port = 45440 + frame_id % 97 + 50 * remote
    channel = f"239.255.74.1:{port}"
    stop = threading.Event()
    frame = (can.Message(arbitration_id=frame_id, is_remote_frame=True, dlc=8, is_extended_id=False) if remote else
             can.Message(arbitration_id=frame_id, data=bytes(8), is_extended_id=False))

    def other_node() -> None:
        with can.Bus(interface="udp_loopback", channel=channel) as bus:
            while not stop.wait(0.01):
                bus.send(frame)

    sender = threading.Thread(target=other_node, daemon=True)
    sender.start()
    out = tmp_path / "run"
    try:
        err = subprocess.run([sys.executable, "-m", "delta_hil", "run", "-i", "udp_loopback", "-c", channel, "--mode",
                              "lockstep", "--duration", "0.2", "--no-plots", "--out", str(out)],
                             capture_output=True, text=True, timeout=300)
    finally:
        stop.set()
        sender.join(5)
    if refused:
        assert err.returncode == 2, err.stderr
        lines = err.stderr.strip().splitlines()
        assert len(lines) == 1, err.stderr
        assert "a plant already sends on this bus" in lines[0] and f"0x{frame_id:03X}" in lines[0]
        assert f"python -m controller -i udp_loopback -c {channel}" in lines[0]
        assert not out.exists()
    else:  # the Commands from another node are the conflict the plant itself reports, not a reason to refuse here
        assert err.returncode in (0, 1), err.stderr
        assert json.loads((out / "report.json").read_text())["status"] != "aborted"


def test_a_bus_that_fails_while_the_run_listens_for_another_plant_is_one_line_and_no_folder(tmp_path, monkeypatch,
                                                                                               capsys):
    """The 0.1 s of listening for a plant already on the bus is the run's first receive: a bus that fails there (an
    adapter unplugged, a socket error) is one line, exit 2, and nothing is started or left behind."""
    from delta_hil.app.launcher import setup as launch_setup

    opened = launch_setup.open_bus

    def failing(config, *args, **kwargs):
        bus = opened(config, *args, **kwargs)

        def recv(timeout=None):
            raise can.CanOperationError("Failed to receive: [Errno 100] Network is down")
        bus.recv = recv
        return bus

    monkeypatch.setattr(launch_setup, "open_bus", failing)
    out = tmp_path / "run"
    assert main(["run", "--bus", "loopback", "--mode", "lockstep", "--duration", "0.2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot listen on CAN bus" in err[0] and "Network is down" in err[0], err
    assert not out.exists()


@pytest.mark.hil
@pytest.mark.slow
def test_every_file_of_a_run_folder_is_named_in_the_readme(lockstep_run):
    """The README's "What a run folder holds" names each file a run writes (it once left out the bus process's
    output, the wire's timeline, figures and faults): a user who finds a file there can look it up."""
    section = (Path(__file__).parents[1] / "README.md").read_text().split("What a run folder holds:")[1].split("\n## ")[0]
    _, out = lockstep_run
    files = sorted(p.name for p in out.iterdir())
    assert "report.json" in files
    assert [f for f in files if f"`{f}`" not in section] == []


@pytest.mark.hil
@pytest.mark.slow
@pytest.mark.parametrize("delay_ms", [0, 1, 10, 100])
@pytest.mark.parametrize("law", ["gpi-smith", "adrc", "pd", "gpi-predictor"])
def test_a_plant_that_runs_ahead_of_the_commands_gives_the_dac_codes_of_sim(tmp_path, law, delay_ms):
    """Lockstep with the plant advancing up to D samples past the last command it received (D = the rig's delay
    in samples, inside the 20-sample watchdog window): the same DAC codes and true angles as the in-process
    simulation, tick for tick, for every built-in law; the report says how far ahead the plant was allowed and went
    (0 for D = 0: a serial exchange)."""
    seconds = 0.6
    out = tmp_path / "run"
    code = main(["run", "--mode", "lockstep", "--bus", "loopback", "--controller", law, "--delay-ms", str(delay_ms),
                 "--duration", str(seconds), "--out", str(out), "--no-plots"])
    report = json.loads((out / "report.json").read_text())
    assert code == 0 and report["status"] == "completed", report["reason"]
    assert report["timing"]["lookahead"] == {"limit": min(delay_ms, 32), "max": min(delay_ms, 20)}
    sim = simulate(load_config(out / "config.toml"), seconds)
    ticks = len(sim.telemetry["dac_code"])
    assert ticks == report["ticks"] == int(seconds * 1000)
    assert np.array_equal(read_rows(out / "controller.rows")[1]["dac_code"][:ticks], sim.telemetry["dac_code"])
    assert np.array_equal(read_rows(out / "plant.rows")[1]["theta_true"][:ticks], sim.telemetry["theta_true"])


@pytest.mark.hil
@pytest.mark.slow
def test_the_run_reports_bus_and_timing_figures(lockstep_run):
    _, out = lockstep_run
    r = json.loads((out / "report.json").read_text())
    frames = r["bus"]["frames"]
    assert frames["Feedback1"] == frames["Feedback2"] == frames["Command"] == 4000
    assert frames["PlantStatus"] >= 400
    assert frames["ControllerStatus"] >= 400
    assert "unknown" not in frames
    assert r["bus"]["e2e_errors"] == 0
    assert r["bus"]["interface"] == ("socketcan" if buses.vcan_is_up("vcan0") else "emulated")  # the run's default
    assert r["bus"]["not_in_log"] == {}  # every frame the nodes put on the bus is in the log
    t = r["timing"]
    assert t["ticks"] == 4000
    assert t["missed_commands"] == 0
    assert t["realtime_factor"] > 0  # its speed is a bench figure
    assert 0 < t["feedback_to_command_us"]["p50"] <= t["feedback_to_command_us"]["p99"] <= t["feedback_to_command_us"]["max"]
    for key in ("joint_rms_deg", "cartesian_rms_mm"):
        assert key in r["tracking"]


@pytest.mark.hil
@pytest.mark.slow
def test_the_recorded_log_decodes_frame_by_frame(lockstep_run):
    _, out = lockstep_run
    db = load_database()
    n = 0
    for frame in can.BLFReader(str(out / "bus.blf")):
        msg = db.get_message_by_frame_id(frame.arbitration_id)
        assert len(frame.data) == msg.length
        db.decode_message(frame.arbitration_id, bytes(frame.data))
        n += 1
    report = json.loads((out / "report.json").read_text())
    assert n == sum(report["bus"]["frames"].values())


@pytest.mark.hil
@pytest.mark.slow
def test_a_loopback_run_sends_nothing_off_the_host(tmp_path):
    """The loopback bus is IPv4 multicast pinned to lo: a run over it moves no packets through another interface."""
    before = _tx_packets_off_loopback()
    assert main(["run", "--bus", "loopback", "--mode", "lockstep", "--duration", "2", "--out", str(tmp_path / "run"),
                 "--no-plots"]) == 0
    off_host_packets = _tx_packets_off_loopback() - before
    # the run put ~10 000 frames on the bus; any leak would show as thousands of packets
    assert off_host_packets < 50


@pytest.mark.hil
@pytest.mark.slow
def test_candump_log_decodes_with_the_cantools_command(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--mode", "lockstep", "--duration", "0.5", "--out", str(out), "--no-plots", "--log", "bus.log"]) == 0
    text = (out / "bus.log").read_text().splitlines()
    assert len(text) > 1500
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(DBC_PATH)],
                             input="\n".join(text) + "\n", capture_output=True, text=True, check=True).stdout.splitlines()
    assert len(decoded) == len(text)
    assert not [line for line in decoded if "Unknown frame id" in line]
    assert sum("Command(" in line for line in decoded) == 500
    # every line is a frame (python-can reads each back): the emulated bus process writes its own output elsewhere
    assert sum(1 for _ in can.CanutilsLogReader(str(out / "bus.log"))) == len(text)
    assert (out / BUS_PROCESS_LOG).is_file()
    # no other file of the run may be named as its bus log: each one with a log format's extension is refused
    taken = [p.name for p in out.iterdir() if p.suffix in LOG_SUFFIXES and p.name != "bus.log"]
    assert {"plant.log", "controller.log", "telemetry.csv"} <= set(taken)
    for name in taken:
        with pytest.raises(RunFolderError, match="the run writes a file of that name itself"):
            check_log_name(name)


@pytest.mark.hil
@pytest.mark.slow
def test_a_short_real_time_run_has_plausible_timing(tmp_path, tolerant):
    out = tmp_path / "rt"
    assert main(["run", "--duration", "2", "--out", str(out), "--no-plots", *tolerant]) == 0
    r = json.loads((out / "report.json").read_text())
    t = r["timing"]
    assert r["mode"] == "realtime"
    assert r["status"] == "completed"
    assert 0.8 < t["realtime_factor"] < 1.1  # paced by the wall clock
    # How many commands miss depends on how loaded the machine is (a busy CI host: 11 %); the target (0.5 %) is
    # a benchmark figure. What must hold on any machine: most commands arrive in time, and every miss has a cause.
    assert t["ticks"] == 2000
    assert t["missed_commands"] < t["ticks"] / 2
    assert sum(t["misses_by_cause"].values()) == t["missed_commands"]
    for figure in ("tick_lateness_us", "feedback_to_command_us"):
        assert 0 <= t[figure]["p50"] <= t[figure]["p99"] <= t[figure]["max"]
    assert 0 < r["bus"]["load_pct"] < 100


@pytest.mark.parametrize("argv, words", [
    (["run", "--interface", "socketcan", "--channel", "vcan9", "--duration", "0.1"], "cannot open CAN bus"),
    (["run", "--log", "bus.txt"], "--log"),
    (["run", "--mode", "fast"], "--mode"),
    (["run", "--command-deadline-ms", "2"], "--command-deadline-ms"),
    (["run", "--start-timeout", "-1"], "--start-timeout"),
    (["run", "--duration", "1e9"], "below 1e6 s"),
    (["sim", "--duration", "900000"], "keeps every tick in memory"),  # 260 GB: more than this machine has
])
def test_bad_run_options_give_one_line_and_exit_2(argv, words, capsys, tmp_path):
    assert main([*argv, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err
    assert "\n" not in err
    assert "Traceback" not in err


@pytest.mark.parametrize("value", ["nan", "-1", "0", "inf"])
def test_demo_refuses_a_duration_that_is_not_a_positive_number(value, capsys):
    assert main(["demo", "--duration", value]) == 2
    err = capsys.readouterr().err.strip()
    assert "--duration" in err
    assert "\n" not in err
    assert "Traceback" not in err


def test_nodes_reject_bad_usage_with_exit_2(tmp_path):
    for module in ("plant_emulator", "controller"):
        p = subprocess.run([sys.executable, "-m", module, "--config", str(tmp_path / "none.toml")], capture_output=True, text=True)
        assert p.returncode == 2
        assert "does not exist" in p.stderr
        assert "Traceback" not in p.stderr


@pytest.mark.hil
@pytest.mark.slow
def test_while_feedback_is_missing_the_controller_keeps_its_status_cycle(tmp_path):
    """Real time, Feedback1 dropped for 0.4 s: no feedback completes, yet ControllerStatus keeps coming on its DBC
    cycle (the plant hears how the controller is within one cycle, not at the end)."""
    import can

    from delta_hil.app.cli import main
    from delta_hil.bus.protocol import load_database

    out = tmp_path / "gap"
    main(["run", "--duration", "3", "--out", str(out), "--no-plots", "--fault", "drop:msg=Feedback1,p=1,at=1,for=0.4"])
    db = load_database()
    status_id = db.get_message_by_name("ControllerStatus").frame_id
    cycle = db.get_message_by_name("ControllerStatus").cycle_time * 1e-3
    fb_id = db.get_message_by_name("Feedback1").frame_id
    frames = list(can.LogReader(str(out / "bus.blf")))
    fb = [f.timestamp for f in frames if f.arbitration_id == fb_id]
    gaps = [(a, b) for a, b in zip(fb, fb[1:]) if b - a > 0.2]
    assert len(gaps) == 1  # the dropped 0.4 s
    a, b = gaps[0]
    status = [f.timestamp for f in frames if f.arbitration_id == status_id and a < f.timestamp < b]
    assert len(status) >= 0.6 * (b - a) / cycle  # about one a cycle through the gap (before: none)
    # no silence of more than a few cycles (before: the whole 0.4 s); how few depends on how loaded the machine is
    assert max(y - x for x, y in zip([a, *status], [*status, b])) < 10 * cycle


@pytest.mark.hil
@pytest.mark.slow
def test_each_end_of_a_run_has_one_consistent_controller_mode_and_fault_code(tmp_path, tolerant):
    """The last ControllerStatus: finished/none for a completed run; aborted/none when the plant ends the run first
    (it was fault/none); fault/feedback_missing when feedback stops (it was fault/none). The real-time runs have the
    tolerant watchdog: a loaded machine's 20 ms stall tripped the plant's before the kill (fault/plant_lost)."""
    import can

    from delta_hil.app.cli import main
    from delta_hil.bus.protocol import Codec, load_database

    def last_status(out):
        codec = Codec(load_database())
        got = [codec.decode(f) for f in can.LogReader(str(out / "bus.blf"))]
        values = [v for g in got if g and g[0] == "ControllerStatus" for v in [g[1]]]
        return str(values[-1]["Mode"]), str(values[-1]["FaultCode"])

    done = tmp_path / "done"
    assert main(["run", "--mode", "lockstep", "--duration", "0.5", "--out", str(done), "--no-plots"]) == 0
    assert last_status(done) == ("finished", "none")
    killed = tmp_path / "plant-killed"  # the plant gone: the controller's feedback stops
    main(["run", "--duration", "3", "--out", str(killed), "--no-plots", "--fault", "kill:node=plant,at=0.5",
          "--set", "safety.feedback_timeout_s=0.3", *tolerant])
    assert last_status(killed) == ("fault", "feedback_missing")
    report = json.loads((killed / "report.json").read_text())
    assert "feedback stopped for 0.3 s" in report["controller_node"]["fault"]
    import signal
    import subprocess
    import sys
    import time
    stopped = tmp_path / "stopped"  # Ctrl-C: the run is aborted from outside
    proc = subprocess.Popen([sys.executable, "-m", "delta_hil", "run", "--duration", "10", "--out", str(stopped),
                             "--no-plots", *tolerant], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(200):
        time.sleep(0.05)
        if (stopped / "controller.rows").exists() and (stopped / "controller.rows").stat().st_size > 0:
            break
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    assert last_status(stopped) == ("aborted", "none")


@pytest.mark.hil
@pytest.mark.slow
def test_the_measured_bus_load_is_at_the_bitrate_the_bus_was_given(tmp_path, tolerant):
    """At 500 kbit/s the load is the run's frames' worst-case bits over 500 kbit/s (it was computed at 1 Mbit/s
    whatever the bus), over the run from its first Feedback1: what the bus log, read afterwards, gives. (How many
    frames a second the run made depends on how loaded the machine is: a plant whose schedule slips sends fewer.)"""
    import can

    from delta_hil.bus.protocol import frame_bits_worst_case, load_database

    out = tmp_path / "half"
    assert main(["run", "--bus", "loopback", "-b", "500000", "--duration", "2", "--out", str(out), "--no-plots", *tolerant]) == 0
    bus = json.loads((out / "report.json").read_text())["bus"]
    feedback = load_database().get_message_by_name("Feedback1").frame_id
    frames = list(can.BLFReader(str(out / "bus.blf")))
    start = next(i for i, f in enumerate(frames) if f.arbitration_id == feedback)
    run = frames[start:]
    bits = sum(frame_bits_worst_case(len(f.data), f.is_extended_id) for f in run)
    assert bus["load_bitrate"] == 500000
    assert bus["load_pct"] == pytest.approx(100 * bits / ((run[-1].timestamp - run[0].timestamp) * 500000), abs=0.01)


@pytest.mark.hil
@pytest.mark.slow
def test_run_json_to_stdout_is_the_report_alone_and_its_progress_goes_to_stderr(tmp_path, capsys):
    out = tmp_path / "json"
    assert main(["run", "--mode", "lockstep", "--duration", "0.3", "--out", str(out), "--no-plots", "--json", "-"]) == 0
    said, err = capsys.readouterr()
    assert json.loads(said) == json.loads((out / "report.json").read_text())
    assert "starting the controller" in err
