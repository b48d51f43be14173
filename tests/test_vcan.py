"""Conformance over a genuine SocketCAN vcan0 (run inside tools/vcan-vm; skipped elsewhere).

The emulated guest runs Python about ten times slower than the host, so the runs
are lockstep and 4 s of simulated time: the hold, the line and the start of the circle.
"""
import argparse
import json
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from delta_hil.bus import choose as buses
from delta_hil.app.cli import main
from delta_hil.app.experiment import simulate
from delta_hil.runtime.telemetry import read_rows
from delta_hil.model.params import load_config
from delta_hil.bus.protocol import Codec, load_database

from conftest import nodes_said

pytestmark = pytest.mark.vcan

SECONDS = 2.0  # 2000 ticks: the 10-bit tick wraps once
# default lockstep options: the guest is ~70x slower (10 s of its time are about 0.15 s of the host's, and a CI run's
# controller once took longer than the default 10 s liveness limit to answer its first tick there)
SLOW = ["--start-timeout", "600", "--liveness-timeout", "300", "--no-plots", "--mode", "lockstep"]
CANDUMP = re.compile(r"^\((?P<t>[\d.]+)\)\s+(?P<ch>\S+)\s+(?P<id>[0-9A-F]+)#(?P<rest>\S*)")


@pytest.fixture(scope="module")
def vcan_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("vcan")
    out = base / "run"  # a new run folder; the capture lies beside it
    dump = open(base / "candump.log", "w")
    reader = subprocess.Popen(["candump", "-L", "vcan0"], stdout=dump, stderr=subprocess.DEVNULL)
    time.sleep(0.5)
    try:
        code = main(["run", "--interface", "socketcan", "--channel", "vcan0", "--duration", str(SECONDS), "--out", str(out), *SLOW])
    finally:
        time.sleep(0.5)
        reader.send_signal(signal.SIGINT)
        reader.wait(timeout=10)
        dump.close()
    return code, out


def test_lockstep_over_vcan0_equals_sim(vcan_run):
    """vcan0 gives sim's DAC codes tick for tick, as the loopback bus does (test_hil, on the host: the guest would
    spend two minutes on that run's node start-ups)."""
    code, out = vcan_run
    assert code == 0, nodes_said(out)
    report = json.loads((out / "report.json").read_text())
    assert report["bus"]["interface"] == "socketcan"
    assert report["bus"]["channel"] == "vcan0"
    assert report["status"] == "completed"
    assert report["ticks"] == int(SECONDS * 1000)
    assert report["timing"]["lookahead"]["limit"] == 10  # vcan0 copies each frame: the plant runs ahead, as on loopback
    codes_vcan = read_rows(out / "controller.rows")[1]["dac_code"]
    codes_sim = simulate(load_config(out / "config.toml"), SECONDS).telemetry["dac_code"]
    assert codes_vcan.shape == (int(SECONDS * 1000), 3)
    assert np.array_equal(codes_vcan, codes_sim)


def test_candump_capture_decodes_and_every_frame_is_in_the_dbc(vcan_run):
    code, out = vcan_run
    assert code == 0
    db = load_database()
    checker = Codec(db)  # an independent receiver: E2E CRCs and alive counters must all hold
    seen = {}
    for line in (out.parent / "candump.log").read_text().splitlines():
        m = CANDUMP.match(line)
        assert m, line
        assert m["ch"] == "vcan0", line
        assert len(m["id"]) == 3, f"extended frame on the bus: {line}"
        assert not m["rest"].startswith("R"), f"remote frame on the bus: {line}"
        frame = can.Message(arbitration_id=int(m["id"], 16), data=bytes.fromhex(m["rest"]), is_extended_id=False)
        msg = db.get_message_by_frame_id(frame.arbitration_id)  # KeyError: a frame outside the DBC
        assert len(frame.data) == msg.length
        assert checker.decode(frame) is not None, line
        seen[msg.name] = seen.get(msg.name, 0) + 1
    assert not checker.stats.rejected
    assert seen["Feedback1"] == seen["Feedback2"] == seen["Command"] == int(SECONDS * 1000)
    # each message came from the node the DBC names as its sender: the counts match what that node sent
    plant = json.loads((out / "plant.json").read_text())["rx"]["sent"]
    controller = json.loads((out / "controller.json").read_text())["rx"]["sent"]
    for name, count in seen.items():
        sender = db.get_message_by_name(name).senders[0]
        assert (plant if sender == "Plant" else controller).get(name) == count, name
        assert name not in (controller if sender == "Plant" else plant)


@pytest.mark.parametrize("receiver, wanted, foreign", [("Plant", 0x100, 0x555), ("Controller", 0x300, 0x101)])
def test_kernel_filters_keep_foreign_ids_away(receiver, wanted, foreign):
    codec = Codec()
    bus = can.Bus(interface="socketcan", channel="vcan0", can_filters=codec.can_filters(receiver))
    try:
        assert bus._is_filtered  # python-can: the filters are installed in the kernel (CAN_RAW_FILTER)
        subprocess.run(["cansend", "vcan0", f"{foreign:03X}#1122334455667788"], check=True)
        subprocess.run(["cansend", "vcan0", f"{wanted:03X}#0000000000000000"], check=True)
        got = [bus.recv(2.0), bus.recv(0.5)]
        assert got[0] is not None
        assert got[0].arbitration_id == wanted
        assert got[1] is None
    finally:
        bus.shutdown()


def test_bus_auto_picks_vcan0(monkeypatch):
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.setattr(buses, "_has_config_file", lambda: False)
    ap = argparse.ArgumentParser()
    buses.add_bus_options(ap)
    config, why = buses.resolve_bus(ap.parse_args([]))
    assert config == {"interface": "socketcan", "channel": "vcan0"}
    assert "vcan0" in why


def test_malformed_frames_are_rejected_and_counted_and_the_run_goes_on(tmp_path):
    """Remote frames (on a node's own ID too: another node asking for it is no second sender) and error frames are
    rejected and counted; the run goes on. (A data frame of a wrong DLC on a protocol ID is on the ID one of the two
    nodes sends: a second sender, which ends the run in the safe state, see test_reliability.py; the DLC check
    itself is tested in test_protocol.py.)"""
    out = tmp_path / "hostile"
    done = threading.Event()

    def inject():
        with can.Bus(interface="socketcan", channel="vcan0") as bus:
            while not done.wait(0.3):
                subprocess.run(["cansend", "vcan0", "110#R"], check=False)  # remote frame on a feedback ID (the plant's)
                subprocess.run(["cansend", "vcan0", "100#R"], check=False)  # ... and on Command (the controller's)
                # an error frame of class CAN_ERR_BUSERROR (an error frame with no class bit reaches no socket)
                bus.send(can.Message(arbitration_id=0x80, is_error_frame=True, data=bytes(8)))

    t = threading.Thread(target=inject, daemon=True)
    t.start()
    try:
        code = main(["run", "--interface", "socketcan", "--channel", "vcan0", "--duration", "2", "--out", str(out), *SLOW])
    finally:
        done.set()
        t.join(timeout=10)
    report = json.loads((out / "report.json").read_text())
    assert code == 0, nodes_said(out)
    assert report["status"] == "completed"
    assert report["ticks"] == 2000
    rejected = report["bus"]["rejected"]
    assert rejected["controller"].get("remote_frame", 0) >= 1
    assert rejected["plant"].get("remote_frame", 0) >= 1
    assert rejected["plant"].get("error_frame", 0) + rejected["controller"].get("error_frame", 0) >= 1
    assert report["bus"]["e2e_errors"] == 0


def test_passive_check_of_the_vcan0_conformance_run_passes(vcan_run, tmp_path):
    """The checker over what candump heard on vcan0 during the run (lockstep: timing not judged)."""
    code, out = vcan_run
    assert code == 0
    assert main(["check", "--log", str(out.parent / "candump.log"), "--json", str(tmp_path / "check.json")]) == 0
    result = json.loads((tmp_path / "check.json").read_text())
    assert result["passed"]
    assert result["frames"] >= 3 * int(SECONDS * 1000)


def test_doctor_reads_vcan0_and_says_it_has_no_wire(capsys):
    assert main(["doctor", "-c", "vcan0"]) == 0
    out = capsys.readouterr().out
    assert "virtual CAN interface: no wire" in out
    assert "txqueuelen" in out
    assert "vcan0: ready" in out


def test_the_tutorials_real_robot_recipe_completes_on_vcan0(tmp_path, forked):
    """docs/tutorial.md's last step without the robot, as the page gives it: the plant emulator alone on vcan0
    standing in for the rig, the controller alone on it with the rig's configuration (a copy of examples/rig.toml
    with the first motion's hold trajectory). Here both run in lockstep for a short time (the guest is ~70x slower
    than real time) and as forked processes (a process of its own spends a minute of the guest's on imports)."""
    from controller.node import main as controller_main
    from plant_emulator.node import main as plant_main

    root = Path(__file__).resolve().parents[1]
    page = " ".join((root / "docs" / "tutorial.md").read_text().split())
    assert "python -m plant_emulator -i socketcan -c vcan0" in page
    assert "python -m controller -i socketcan -c can0 -b 1000000 --config rig.toml --out runs/rig-1" in page
    rig = tmp_path / "rig.toml"
    rig.write_text((root / "examples" / "rig.toml").read_text() + '\n[trajectory]\nkind = "hold"\n')
    short = ["--mode", "lockstep", "--duration", "0.3", "--start-timeout", "600", "--liveness-timeout", "300"]
    plant = forked(plant_main, ["-i", "socketcan", "-c", "vcan0", *short, "--out", str(tmp_path / "plant")],
                   tmp_path / "plant.log")
    ctl = forked(controller_main, ["-i", "socketcan", "-c", "vcan0", "-b", "1000000", "--config", str(rig), *short,
                                   "--out", str(tmp_path / "runs" / "rig-1")], tmp_path / "controller.log")
    assert ctl.wait(timeout=1200) == 0, (tmp_path / "controller.log").read_text()[-800:]
    assert plant.wait(timeout=600) == 0, (tmp_path / "plant.log").read_text()[-800:]
    result = json.loads((tmp_path / "runs" / "rig-1" / "controller.json").read_text())
    assert result["status"] == "completed"
