"""A controller written from docs/protocol.md and the DBC alone (examples/minimal_controller.py: python-can and
cantools, nothing of delta-hil) runs the rig and passes the project's own checker, passive and active."""
import ast
import json
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from delta_hil.app.cli import main
from delta_hil.bus.choose import tap_options
from delta_hil.runtime.telemetry import read_rows

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "minimal_controller.py"


def test_the_reference_controller_imports_nothing_of_the_project():
    tree = ast.parse(EXAMPLE.read_text())
    imported = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    imported |= {node.module.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
    assert imported - set(sys.stdlib_module_names) == {"can", "cantools"}, imported


def _example(channel: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(EXAMPLE), "-i", "udp_loopback", "-c", channel],
                            stdout=open(log, "w"), stderr=subprocess.STDOUT)


@pytest.mark.hil
@pytest.mark.slow
@pytest.mark.parametrize("mode, port", [("lockstep", 45610), ("realtime", 45611)])
def test_the_reference_controller_holds_the_rig_and_its_log_passes_the_checker(tmp_path, mode, port):
    """Against the plant emulator: the run completes, the arms end where they started (a PID hold), and the
    recorded bus log passes `delta-hil check` (timing not judged: a loaded test machine is not the node's fault;
    bench/third_party.py measures it beside our own controller). The test's recorder is a python-can Notifier in
    this process, given the socket room the run's own recorder takes (a lockstep run moves about 10k frames/s; the
    default 208 KiB holds 20 ms of them, less than a stall of this process on a busy machine). In real time the plant's watchdog is 0.5 s, not
    20 ms: a loaded machine's stall of 20 ms would trip it, and what trips it is not what this test is about."""
    channel = f"239.255.74.1:{port}"
    config = tmp_path / "plant.toml"
    config.write_text("[safety]\nwatchdog_s = 0.5\n")
    recorder = can.Bus(interface="udp_loopback", channel=channel, **tap_options("udp_loopback", "recorder"))
    logger = can.Logger(str(tmp_path / "bus.blf"))
    notifier = can.Notifier(recorder, [logger])
    try:
        plant = subprocess.Popen([sys.executable, "-m", "plant_emulator", "-i", "udp_loopback", "-c", channel, "--mode", mode,
                                  "--duration", "3", "--out", str(tmp_path / "plant"),
                                  *(["--config", str(config)] if mode == "realtime" else [])],
                                 stdout=open(tmp_path / "plant.log", "w"), stderr=subprocess.STDOUT)
        controller = _example(channel, tmp_path / "controller.log")
        assert controller.wait(timeout=120) == 0, (tmp_path / "controller.log").read_text()
        assert plant.wait(timeout=30) == 0
        time.sleep(0.2)
    finally:
        notifier.stop()  # stops the logger too: the file is closed whole
        recorder.shutdown()
    result = json.loads((tmp_path / "plant" / "plant.json").read_text())
    assert result["status"] == "completed"
    assert not result["rx"]["rejected"]
    _, rows = read_rows(tmp_path / "plant" / "plant.rows")
    theta = rows["theta_true"]
    assert np.max(np.abs(theta[-1] - theta[0])) < np.radians(0.5)  # held: back where it started
    assert main(["check", "--log", str(tmp_path / "bus.blf"), "--no-timing", "--json", str(tmp_path / "check.json")]) == 0
    assert json.loads((tmp_path / "check.json").read_text())["frames"] > 9000


@pytest.mark.hil
@pytest.mark.slow
@pytest.mark.parametrize("scenario, port", [("stop", 45612), ("implausible", 45613)])
def test_the_reference_controller_passes_the_active_check(tmp_path, scenario, port):
    channel = f"239.255.74.1:{port}"
    controller = _example(channel, tmp_path / "controller.log")
    try:
        code = main(["check", "--node", "controller", "--scenario", scenario, "-i", "udp_loopback", "-c", channel,
                     "--no-timing", "--json", str(tmp_path / "check.json")])
    finally:
        controller.kill()
        controller.wait()
    checks = {c["name"]: c["status"] for c in json.loads((tmp_path / "check.json").read_text())["checks"]}
    assert code == 0, checks
