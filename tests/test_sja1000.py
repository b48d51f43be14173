"""Real CAN controller drivers: two emulated Kvaser PCIcan (SJA1000) cards on one QEMU CAN bus, driven by the
Debian kernel's kvaser_pci / sja1000 drivers (run inside tools/vcan-vm --sja1000; skipped elsewhere).

The plant is on can0 and the controller on can1, as a rig's I/O node and its controller are on two adapters:
every frame crosses a real driver, a real TX queue and the (emulated) wire. The guest runs Python about ten
times slower than the host, so the runs are lockstep and short.
"""
import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from controller.node import main as controller_main
from delta_hil.app.cli import main
from delta_hil.app.experiment import simulate
from delta_hil.model.params import Config
from delta_hil.runtime.telemetry import read_rows
from plant_emulator.node import main as plant_main

from conftest import nodes_said

pytestmark = pytest.mark.sja1000

SECONDS = 2.0
#: the nodes' files of a test's two-node run, for a failure's message
LAYOUT = ("controller.log", "plant.log", "controller/controller.json", "plant/plant.json")


def _node(forked, main, channel, out):
    """A node's main on ``channel``, forked (conftest's ``forked``: in the guest a process of its own spends about
    25 s importing before it ticks), its output in ``out``'s folder."""
    out.parent.mkdir(parents=True, exist_ok=True)
    return forked(main, ["-i", "socketcan", "-c", channel, "--mode", "lockstep", "--duration", str(SECONDS),
                          "--start-timeout", "600", "--out", str(out)], out.parent / f"{out.name}.log")


def _rx_overruns(device: str) -> int:
    """Frames the controller's RX FIFO had no room for, as its driver counts them (sja1000: data overrun)."""
    return int(Path(f"/sys/class/net/{device}/statistics/rx_over_errors").read_text())


def test_plant_on_can0_and_controller_on_can1_equal_sim_and_the_capture_passes_the_checker(tmp_path, forked):
    overruns_before = _rx_overruns("can1")
    dump = open(tmp_path / "candump.log", "w")
    reader = subprocess.Popen(["candump", "-L", "can1"], stdout=dump, stderr=subprocess.DEVNULL)
    time.sleep(0.5)
    try:
        plant = _node(forked, plant_main, "can0", tmp_path / "plant")
        controller = _node(forked, controller_main, "can1", tmp_path / "controller")
        assert controller.wait(timeout=1200) == 0, nodes_said(tmp_path, LAYOUT)
        assert plant.wait(timeout=60) == 0, nodes_said(tmp_path, LAYOUT)
    finally:
        time.sleep(0.5)
        reader.send_signal(signal.SIGINT)
        reader.wait(timeout=10)
        dump.close()
    codes = read_rows(tmp_path / "controller" / "controller.rows")[1]["dac_code"]
    assert codes.shape == (int(SECONDS * 1000), 3)
    assert np.array_equal(codes, simulate(Config(), SECONDS).telemetry["dac_code"])  # tick for tick
    # a burst of the plant's feedback ahead of the commands overran can1's RX FIFO (Feedback2 lost, the controller's
    # feedback_missing fault): on a CAN controller the lockstep exchange stays serial
    assert json.loads((tmp_path / "plant" / "plant.json").read_text())["lookahead"] == {"limit": 0, "max": 0}
    for node in ("plant", "controller"):
        bus = json.loads((tmp_path / node / f"{node}.json").read_text())["bus"]
        assert bus["state"] == "active"
        assert not bus["tx_errors"]
        assert bus["channel"] == ("can0" if node == "plant" else "can1")
    # candump on can1 saw both directions (the controller's own frames by SocketCAN's local echo)
    verdict = main(["check", "--log", str(tmp_path / "candump.log"), "--no-timing", "--json", str(tmp_path / "check.json")])
    report = json.loads((tmp_path / "check.json").read_text())
    assert report["frames"] > 3 * SECONDS * 1000
    if verdict != 0:
        # QEMU's SJA1000 has no bit timing: the plant's Feedback1, Feedback2 and PlantStatus of one sample reach
        # can1's 64-byte RX FIFO at once, and when the slow guest has not drained it the last of them is lost
        # (data overrun, as a real SJA1000 loses frames behind a stalled driver). The driver counts each overrun;
        # every gap in the capture must be one it counted, and nothing else may fail.
        failed = {c["name"]: c for c in report["checks"] if c["status"] == "fail" and c["name"] != "verdict"}
        overruns = _rx_overruns("can1") - overruns_before
        assert set(failed) == {"alive counters"}, f"checker failures {sorted(failed)} with {overruns} RX overruns counted by can1's driver"
        assert 0 < failed["alive counters"]["violations"] <= overruns, f"checker failures {sorted(failed)} with {overruns} RX overruns counted by can1's driver"


def test_doctor_finds_a_real_controller_ready_and_then_down(capsys):
    assert main(["doctor", "-c", "can0"]) == 0
    ready = capsys.readouterr().out
    assert "bitrate 1000000 bit/s" in ready
    assert "restart-ms 100" in ready
    assert "ERROR-ACTIVE" in ready
    subprocess.run(["ip", "link", "set", "can0", "down"], check=True)
    try:
        assert main(["doctor", "-c", "can0"]) == 1
        assert "can0 is down" in capsys.readouterr().out
    finally:
        subprocess.run(["ip", "link", "set", "can0", "up"], check=True)


HELD = 10  # frames the held TX queue takes: Linux's default txqueuelen


def _tc(*args: str) -> None:
    subprocess.run(["tc", "qdisc", *args], check=True)


def _watch(bus, codec, done, timeout=600.0):
    """PlantStatus values read on can0 until ``done(values)`` holds."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        frame = bus.recv(1.0)
        got = codec.decode(frame) if frame is not None else None
        if got and got[0] == "PlantStatus" and done(got[1]):
            return got[1]
    raise AssertionError("the plant's status never showed what the test waits for")


def test_a_held_tx_queue_bursts_stale_commands_that_the_plant_refuses_and_can1_down_is_silence(tmp_path, forked):
    """What a bus does to a controller's frames (can-utils #562, cannelloni #88), on the real driver:

    1. can1's TX queue held as a controller's is while nobody ACKs or it is bus-off (a ``plug`` qdisc of HELD
       frames, Linux's default txqueuelen): the controller's sends then fail with ENOBUFS, the plant hears no
       command and its watchdog trips; released, the held frames reach the plant as one burst of Commands for
       ticks long gone, and every one is refused by its tick.
    2. can1 taken down and brought back: the controller's next receive or send fails (ENETDOWN) and it hears
       nothing; Linux drops the queue of a device going down, so nothing old follows when it is back.
    Neither crashes a node, and the plant, tripped, applies nothing to the end of the run (no enable follows)."""
    import can

    from delta_hil.bus.protocol import Codec, load_database
    cfg = tmp_path / "rig.toml"
    cfg.write_text("[safety]\nfeedback_timeout_s = 60.0\n")  # the controller outlives the deliberate silences
    codec = Codec(load_database())
    status_id = codec.db.get_message_by_name("PlantStatus").frame_id
    observer = can.Bus(interface="socketcan", channel="can0", can_filters=[{"can_id": status_id, "can_mask": 0x7FF}])
    subprocess.run(["modprobe", "sch_plug"], check=True)
    plant = controller = None
    try:
        plant = forked(plant_main, ["-i", "socketcan", "-c", "can0", "--mode", "lockstep", "--command-timeout", "0.1",
                                         "--duration", "1.0", "--start-timeout", "600", "--config", str(cfg),
                                         "--out", str(tmp_path / "plant")], tmp_path / "plant.log")
        controller = forked(controller_main, ["-i", "socketcan", "-c", "can1", "--start-timeout", "600", "--config", str(cfg),
                                          "--out", str(tmp_path / "controller")], tmp_path / "controller.log")
        _watch(observer, codec, lambda v: v["SimTime"] >= 0.2)
        _tc("add", "dev", "can1", "root", "plug", "limit", str(16 * HELD))  # a CAN frame is 16 bytes (CAN_MTU)
        t_held = time.time()
        tripped = _watch(observer, codec, lambda v: str(v["Watchdog"]) == "tripped")
        t_release = time.time()
        _tc("change", "dev", "can1", "root", "plug", "release_indefinite")
        _watch(observer, codec, lambda v: v["SimTime"] >= tripped["SimTime"] + 0.05)
        subprocess.run(["ip", "link", "set", "can1", "down"], check=True)
        down = _watch(observer, codec, lambda v: True)
        _watch(observer, codec, lambda v: v["SimTime"] >= down["SimTime"] + 0.03)
        subprocess.run(["ip", "link", "set", "can1", "up"], check=True)
        assert plant.wait(timeout=1200) == 1
        assert controller.wait(timeout=120) == 1  # safe state / fault, no crash
    finally:
        for p in (plant, controller):
            if p is not None and p.poll() is None:
                p.kill()
        subprocess.run(["tc", "qdisc", "del", "dev", "can1", "root"], check=False, stderr=subprocess.DEVNULL)
        subprocess.run(["ip", "link", "set", "can1", "up"], check=False)
        observer.shutdown()
    p = json.loads((tmp_path / "plant" / "plant.json").read_text())
    c = json.loads((tmp_path / "controller" / "controller.json").read_text())
    ticks, rows = read_rows(tmp_path / "plant" / "plant.rows")
    rx, sent = rows["t_cmd_rx"][:, 0], rows["t_feedback"][:, 0]
    # answers that arrived after the release to feedback the plant had given up on (its 0.1 s) before it
    burst = (rx > t_release) & (sent < t_release - 0.2)
    # the held Commands (with the ControllerStatus frames of the same ticks; how many of the HELD slots are Commands
    # depends on how fast the guest ran the controller: measured 9 on a quiet host, 6 on a loaded one)
    assert burst.sum() >= 1, (int(burst.sum()), p["late_commands"])
    assert np.ptp(rx[burst]) < 0.1 * (t_release - t_held)  # at once: sent over the hold, arrived in a tenth of it
    assert np.all(rows["missed"][burst, 0] == 1.0)
    assert p["late_commands"] >= burst.sum()  # refused by tick, all
    assert p["watchdog"]["state"] == "tripped"
    assert len(p["watchdog"]["trips"]) == 1
    assert p["status"] == "safe_state"
    assert "reenabled_at_s" not in p["watchdog"]["trips"][0]  # nothing re-armed it: 0 V to the end
    health = c["bus"]
    # ENOBUFS on the held queue; can1 down sets the socket's error (ENETDOWN), which the next receive or send
    # reports, whichever comes first (both seen in CI runs): the node meets it once and goes on
    down = health["rx_errors"].get("down", 0) + health["tx_errors"].get("down", 0)
    assert health["tx_errors"].get("no_buffer", 0) >= 1, health
    assert down >= 1, health
    kinds = [e["error"] for e in health["first_events"]]
    assert "tx_no_buffer" in kinds, kinds
    assert "rx_down" in kinds or "tx_down" in kinds, kinds
    assert c["status"] == "fault", c["reason"]
    assert "plant watchdog tripped" in c["reason"], c["reason"]
    print(f"held {t_release - t_held:.2f} s wall; burst of {int(burst.sum())} Commands over {np.ptp(rx[burst]) * 1e3:.2f} ms, "
          f"late (refused by tick) {p['late_commands']}, trip at {p['watchdog']['trips'][0]['tripped_at_s']:.3f} s; "
          f"controller tx_errors {health['tx_errors']}, rx_errors {health['rx_errors']}, first events {health['first_events'][:4]}")


def _sh(fix: str) -> None:
    """Run a fix line the doctor printed (as root in the guest: without its sudo)."""
    for part in fix.split(";"):
        subprocess.run(part.replace("sudo ", "").split(), check=True)


def test_the_first_real_rig_run_checklist_step_by_step(tmp_path, capsys, forked):
    """docs/buses.md "Checklist for a first real-rig run", followed as a user would on can1, the plant emulator on
    can0 standing in for the rig's I/O node (in real time on a rig; lockstep here: the guest is ten times slower)."""
    import can

    from delta_hil.bus.protocol import Codec, load_database
    checklist = (Path(__file__).parents[1] / "docs" / "buses.md").read_text().split("Checklist for a first real-rig run")[1]
    for step in ("delta-hil doctor -c can0", "candump -L can0", "Start only `python -m controller`",
                 "unknown keys are refused", '`trajectory.kind = "hold"` first, then `"point"`', "PlantControl \"enable\""):
        assert step in " ".join(checklist.split()), step  # the test follows what the checklist says
    # 1. the interface: left at the wrong bitrate, the doctor says so with the fix; after the fix it is ready
    subprocess.run(["ip", "link", "set", "can1", "down"], check=True)
    subprocess.run(["ip", "link", "set", "can1", "type", "can", "bitrate", "125000"], check=True)
    subprocess.run(["ip", "link", "set", "can1", "up"], check=True)
    try:
        assert main(["doctor", "-c", "can1"]) == 1
        out = capsys.readouterr().out
        line = next(x for x in out.splitlines() if "bitrate 125000 bit/s" in x)
        assert "more than the wire carries" in line, out
        fix = out.split("bitrate 125000 bit/s")[1].split("sudo ", 1)[1].splitlines()[0]
        _sh("sudo " + fix)
        assert main(["doctor", "-c", "can1"]) == 0, capsys.readouterr().out
    finally:
        subprocess.run(["ip", "link", "set", "can1", "down"], check=False)
        subprocess.run(["ip", "link", "set", "can1", "up", "type", "can", "bitrate", "1000000", "restart-ms", "100"], check=False)
    # 2. the IDs: nothing on the bus sends the protocol's IDs before we start
    ids = {m.frame_id for m in load_database().messages}
    with can.Bus(interface="socketcan", channel="can1") as bus:
        end, seen = time.monotonic() + 1.0, []
        while time.monotonic() < end:
            frame = bus.recv(0.1)
            if frame is not None and frame.arbitration_id in ids:
                seen.append(frame)
    assert not seen
    # 4. the configuration: a typo is refused with one line, the rig's file is accepted
    bad = tmp_path / "typo.toml"
    bad.write_text("[trajectory]\nknd = \"hold\"\n")
    capsys.readouterr()
    # python -m controller's main, in-process (a process of its own costs the guest a minute of imports)
    assert controller_main(["-i", "socketcan", "-c", "can1", "--config", str(bad), "--out", str(tmp_path / "typo")]) == 2
    typo = capsys.readouterr().err
    assert "trajectory.knd" in typo
    assert "Traceback" not in typo
    # 3 + 5. only the controller on the rig's bus; first motion: hold, then point, then the paper's trajectory
    for kind, seconds in (("hold", 0.3), ("point", 0.5), ("paper", 0.5)):
        rig = tmp_path / f"rig-{kind}.toml"
        rig.write_text(f"[trajectory]\nkind = \"{kind}\"\nhold_s = 0.1\nline_s = 0.3\n")
        plant = _rig(forked, tmp_path / kind / "plant", seconds)
        log = tmp_path / kind / "controller.log"
        ctl = forked(controller_main, ["-i", "socketcan", "-c", "can1", "-b", "1000000", "--config", str(rig),
                                   "--duration", str(seconds), "--start-timeout", "600",
                                   "--out", str(tmp_path / kind / "controller")], log)
        assert ctl.wait(timeout=1200) == 0, (kind, log.read_text()[-500:])
        assert plant.wait(timeout=120) == 0, (kind, log.read_text()[-500:])
        c = json.loads((tmp_path / kind / "controller" / "controller.json").read_text())
        assert c["status"] == "completed"
        assert c["bus"]["state"] == "active"
        assert not c["bus"]["tx_errors"]
    # 6. the watchdog: the controller killed mid-run, the rig stops by itself and stays off without an enable
    plant = _rig(forked, tmp_path / "kill" / "plant", 1.0)
    ctl = forked(controller_main, ["-i", "socketcan", "-c", "can1", "--duration", "1.0", "--start-timeout", "600",
                               "--out", str(tmp_path / "kill" / "controller")], tmp_path / "kill" / "controller.log")
    codec = Codec(load_database())
    with can.Bus(interface="socketcan", channel="can1") as bus:  # the controller's Commands, by SocketCAN's local echo
        end = time.monotonic() + 600
        while time.monotonic() < end:
            frame = bus.recv(1.0)
            got = codec.decode(frame) if frame is not None else None
            if got and got[0] == "Command" and got[1]["Tick"] >= 100:  # 0.1 s into the run
                break
    ctl.kill()
    assert plant.wait(timeout=600) == 1
    p = json.loads((tmp_path / "kill" / "plant" / "plant.json").read_text())
    trip = p["watchdog"]["trips"][0]
    assert p["status"] == "safe_state"
    assert trip["reaction_s"] == pytest.approx(0.02)
    assert "reenabled_at_s" not in trip


def _rig(forked, out, seconds):
    """The rig's I/O node on can0: the plant emulator (a 0.1 s wall-clock command wait: a dead controller is a miss)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    return forked(plant_main, ["-i", "socketcan", "-c", "can0", "--mode", "lockstep", "--command-timeout", "0.1",
                                    "--duration", str(seconds), "--start-timeout", "600", "--out", str(out)],
                 out.parent / "plant.log")
