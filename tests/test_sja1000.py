"""Real CAN controller drivers: two emulated Kvaser PCIcan (SJA1000) cards on one QEMU CAN bus, driven by the
Debian kernel's kvaser_pci / sja1000 drivers (run inside tools/vcan-vm --sja1000; skipped elsewhere).

The plant is on can0 and the controller on can1, as a rig's I/O node and its controller are on two adapters:
every frame crosses a real driver, a real TX queue and the (emulated) wire. The guest runs Python about ten
times slower than the host, so the runs are lockstep and short.
"""
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from delta_hil.app.cli import main
from delta_hil.app.experiment import simulate
from delta_hil.core.params import Config
from delta_hil.core.telemetry import read_rows

pytestmark = pytest.mark.sja1000

SECONDS = 2.0


def _node(module, channel, out):
    return subprocess.Popen([sys.executable, "-m", module, "-i", "socketcan", "-c", channel, "--mode", "lockstep",
                             "--duration", str(SECONDS), "--start-timeout", "600", "--out", str(out)],
                            stdout=open(out.parent / f"{module}.log", "w"), stderr=subprocess.STDOUT)


def test_plant_on_can0_and_controller_on_can1_equal_sim_and_the_capture_passes_the_checker(tmp_path):
    dump = open(tmp_path / "candump.log", "w")
    reader = subprocess.Popen(["candump", "-L", "can1"], stdout=dump, stderr=subprocess.DEVNULL)
    time.sleep(0.5)
    try:
        plant = _node("plant_emulator", "can0", tmp_path / "plant")
        controller = _node("controller", "can1", tmp_path / "controller")
        assert controller.wait(timeout=1200) == 0 and plant.wait(timeout=60) == 0
    finally:
        time.sleep(0.5)
        reader.send_signal(signal.SIGINT)
        reader.wait(timeout=10)
        dump.close()
    codes = read_rows(tmp_path / "controller" / "controller.rows")[1]["dac_code"]
    assert codes.shape == (int(SECONDS * 1000), 3)
    assert np.array_equal(codes, simulate(Config(), SECONDS).telemetry["dac_code"])  # tick for tick
    for node in ("plant", "controller"):
        bus = json.loads((tmp_path / node / f"{node}.json").read_text())["bus"]
        assert bus["state"] == "active" and not bus["tx_errors"] and bus["channel"] == ("can0" if node == "plant" else "can1")
    # candump on can1 saw both directions (the controller's own frames by SocketCAN's local echo)
    assert main(["check", "--log", str(tmp_path / "candump.log"), "--no-timing", "--json", str(tmp_path / "check.json")]) == 0
    assert json.loads((tmp_path / "check.json").read_text())["frames"] > 3 * SECONDS * 1000


def test_doctor_finds_a_real_controller_ready_and_then_down(capsys):
    assert main(["doctor", "-c", "can0"]) == 0
    ready = capsys.readouterr().out
    assert "bitrate 1000000 bit/s" in ready and "restart-ms 100" in ready and "ERROR-ACTIVE" in ready
    subprocess.run(["ip", "link", "set", "can0", "down"], check=True)
    try:
        assert main(["doctor", "-c", "can0"]) == 1
        assert "can0 is down" in capsys.readouterr().out
    finally:
        subprocess.run(["ip", "link", "set", "can0", "up"], check=True)
