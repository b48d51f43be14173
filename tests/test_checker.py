"""delta-hil check: our own nodes pass; every kind of violation is detected and named."""
import json
import subprocess
import sys
import threading
import time

import can
import pytest

from delta_hil.app.checker import CheckOptions, PassiveChecker
from delta_hil.app.cli import main
from delta_hil.bus.protocol import Codec, load_database


def conversation(ticks=200, skip_counter_at=None, bad_crc_at=None, status_every=10, cycle_ms=1.0, finished=False):
    """A clean hand-made exchange, optionally with one defect; timestamps follow the DBC's cycles; ``finished``:
    the plant's final status ends it, as it ends a run's log."""
    plant, ctl = Codec(), Codec()
    out = []
    for k in range(ticks):
        t = k * cycle_ms * 1e-3
        fb1 = plant.encode("Feedback1", {"Tick": k, "Count1": 100})
        fb2 = plant.encode("Feedback2", {"Count2": 100, "Count3": 100})
        cmd = ctl.encode("Command", {"Tick": k % 1024, "V1": 0.0, "V2": 0.0, "V3": 0.0})
        if skip_counter_at == k:
            ctl.encode("Command", {"Tick": 0, "V1": 0.0, "V2": 0.0, "V3": 0.0})  # a frame never sent: a skipped counter
        if bad_crc_at == k:
            cmd.data[0] ^= 0xFF
        fb1.timestamp, fb2.timestamp = t, t + 20e-6
        cmd.timestamp = t + 200e-6
        out += [fb1, fb2, cmd]
        if status_every and k % status_every == 9:
            ps = plant.encode("PlantStatus", {"Mode": "running", "TimingMode": "realtime", "Watchdog": "armed", "FaultCommandMissed": 0, "FaultDiverged": 0, "FaultRejected": 0, "FaultWatchdog": 0,
                                         "FaultConflict": 0, "Amplifiers": "enabled", "SimTime": k * 1e-3,
                                                "MissedCommands": 0})
            cs = ctl.encode("ControllerStatus", {"Mode": "running", "Law": "gpi-smith", "FaultCode": "none", "RxErrors": 0, "LastTick": k})
            ps.timestamp, cs.timestamp = t + 300e-6, t + 400e-6
            out += [ps, cs]
    if finished:
        end = plant.encode("PlantStatus", {"Mode": "finished", "TimingMode": "realtime", "Watchdog": "armed", "FaultCommandMissed": 0, "FaultDiverged": 0, "FaultRejected": 0, "FaultWatchdog": 0,
                                         "FaultConflict": 0, "Amplifiers": "enabled",
                                           "SimTime": ticks * 1e-3, "MissedCommands": 0})
        end.timestamp = ticks * cycle_ms * 1e-3
        out.append(end)
    return sorted(out, key=lambda f: f.timestamp)


def checks_of(frames, **opt):
    report = PassiveChecker(load_database(), CheckOptions(**opt)).feed_all(frames).report()
    return report, {c.name: c for c in report.checks}


def test_a_clean_conversation_passes():
    report, c = checks_of(conversation())
    assert report.passed, report.table()
    assert c["cycle Feedback1"].status == "pass"
    assert c["command answers"].status == "pass"


@pytest.mark.parametrize("joined", range(6))
def test_a_capture_that_starts_mid_tick_judges_its_commands_from_its_first_whole_tick(joined):
    """A listener that joins a running bus between a feedback pair and its Command (or inside the pair): the
    Commands that answer feedback sent before the capture are not judged; one that answers a tick of the capture
    with no feedback still is."""
    frames = conversation(ticks=60)[joined:]
    _, c = checks_of(frames, timing=False)
    assert c["command answers"].status == "pass", c["command answers"].detail
    ctl = Codec()
    stray = ctl.encode("Command", {"Tick": 40, "V1": 0.0, "V2": 0.0, "V3": 0.0})  # tick 40 was answered already
    stray.timestamp = frames[-1].timestamp + 1e-4
    _, c = checks_of([*frames, stray], timing=False)
    assert c["command answers"].status == "fail" and "tick 40" in c["command answers"].detail


def test_a_live_bus_is_judged_in_receive_time_order_and_listening_ends_at_the_final_status():
    """On the loopback bus a stalled CPU delivers its sender's frames late: a CI run's recorder got a Command after
    the next Feedback1, the Command's timestamp the earlier. ``check --listen`` takes the frames in timestamp order,
    as a run's log is written, and stops at the plant's final status after one silent wait."""
    from delta_hil.app.checker import listen

    class Bus:
        def __init__(self, frames):
            self.frames, self.silent = iter(frames), 0

        def recv(self, timeout):
            f = next(self.frames, None)
            self.silent += f is None
            return f

    frames = conversation(finished=True)
    command = load_database().get_message_by_name("Command").frame_id
    late = {id(f) for f in [f for f in frames if f.arbitration_id == command][10::40]}  # five Commands, 1.5 ms late
    arrival = sorted(frames, key=lambda f: f.timestamp + (1.5e-3 if id(f) in late else 0.0))
    assert not checks_of(arrival)[0].passed  # taken in arrival order, the conversation looks broken
    bus = Bus(arrival)
    report = listen(bus, 60.0, PassiveChecker(load_database(), CheckOptions()), until_finished=True).report()
    assert report.passed, report.table()
    assert bus.silent == 1


@pytest.mark.parametrize("defect, check, words", [
    ("unknown_id", "known IDs", "not in the DBC"),
    ("dlc", "DLC", "DLC 4"),
    ("range", "signal ranges", "outside"),
    ("skipped", "alive counters", "skipped"),
    ("repeated", "alive counters", "repeated"),
    ("crc", "E2E CRC", "bad CRC"),
    ("late", "command answers", "later than 0.8 ms"),
    ("no_status", "cycle PlantStatus", "frames in"),
    ("slow_cycle", "cycle Feedback1", "mean 1.200 ms"),
    ("backwards", "ticks", "backwards"),
    ("remote", "frame format", "remote frame"),
])
def test_each_violation_is_detected_and_named(defect, check, words):
    frames = conversation(status_every=0 if defect == "no_status" else 10, cycle_ms=1.2 if defect == "slow_cycle" else 1.0,
                          skip_counter_at=50 if defect == "skipped" else None, bad_crc_at=60 if defect == "crc" else None)
    if defect == "late":
        frames = conversation()
        for f in frames:
            if f.arbitration_id == 0x100 and (f.data[1] >> 4 | f.data[2] << 4) % 50 == 0:
                f.timestamp += 2e-3  # every 50th command 2 ms late: 2 %, beyond the 1 % tolerance
        frames.sort(key=lambda f: f.timestamp)
    extra = {
        "unknown_id": can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False),
        "dlc": can.Message(arbitration_id=0x110, data=bytes(4), is_extended_id=False),
        "remote": can.Message(arbitration_id=0x111, is_remote_frame=True, dlc=8, is_extended_id=False),
    }
    if defect in extra:
        f = extra[defect]
        f.timestamp = frames[100].timestamp + 1e-6
        frames.insert(101, f)
    if defect == "range":  # Mode 7: the 3-bit field holds it, the DBC's range [0, 4] does not
        f = Codec().encode("PlantStatus", {"Mode": 7, "TimingMode": "realtime", "Watchdog": "armed", "FaultCommandMissed": 0, "FaultDiverged": 0, "FaultRejected": 0, "FaultWatchdog": 0,
                                         "FaultConflict": 0, "Amplifiers": "enabled", "SimTime": 0.0,
                                           "MissedCommands": 0}, strict=False)
    elif defect == "repeated":  # the same Feedback2 frame twice
        f = [x for x in frames if x.arbitration_id == 0x111][-1]
        f = can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False)
    elif defect == "backwards":  # a second plant starting over at tick 3
        f = Codec().encode("Feedback1", {"Tick": 3, "Count1": 100})
    if defect in ("range", "repeated", "backwards"):
        f.timestamp = frames[-1].timestamp + 1e-4
        frames.append(f)
    report, c = checks_of(frames)
    assert not report.passed
    assert c[check].status == "fail", c[check]
    assert words in c[check].detail, c[check]


@pytest.mark.parametrize("option, value", [("--late-tolerance-pct", "nan"), ("--command-deadline-ms", "nan"),
                                           ("--cycle-tolerance-pct", "nan"), ("--gap-factor", "nan"), ("--jitter-fraction", "nan"),
                                           ("--late-tolerance-pct", "-1"), ("--command-deadline-ms", "-0.8"),
                                           ("--cycle-tolerance-pct", "-5"), ("--gap-factor", "0.5"), ("--late-tolerance-pct", "inf"),
                                           ("--seconds", "nan")])
def test_a_threshold_that_is_not_a_number_in_its_range_is_refused_not_a_pass(tmp_path, capsys, option, value):
    """A log whose every Command comes 2 ms after its feedback fails the deadline check; a NaN or out-of-range
    threshold, which used to turn that FAIL into a PASS or drop the check, is refused in one line, exit 2."""
    frames = conversation(ticks=300)
    for f in frames:
        if f.arbitration_id == 0x100:
            f.timestamp += 2e-3
    log = tmp_path / "late.blf"
    with can.Logger(str(log)) as writer:
        for f in sorted(frames, key=lambda f: f.timestamp):
            writer(f)
    assert main(["check", "--log", str(log), "--json", str(tmp_path / "c.json")]) == 1  # the deadline check fails
    capsys.readouterr()
    assert main(["check", "--log", str(log), "--json", str(tmp_path / "c.json"), option, value]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    assert option in err and value in err and ("from" in err or "above" in err or "> 0" in err)


def _clean_log(tmp_path):
    log = tmp_path / "clean.blf"
    with can.Logger(str(log)) as writer:
        for f in conversation(ticks=100, finished=True):
            writer(f)
    return log


def test_check_results_follow_a_link_and_write_a_fifo_in_place_never_replacing_either(tmp_path):
    """--json through a symbolic link writes the link's target (the link stays a link); --junit into a FIFO is
    written into the FIFO, which a reader gets whole, and the FIFO stays a FIFO."""
    import os
    import stat
    import threading

    log = _clean_log(tmp_path)
    target = tmp_path / "real.json"
    target.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    fifo = tmp_path / "junit.fifo"
    os.mkfifo(fifo)
    got: list[str] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()), daemon=True)
    reader.start()
    assert main(["check", "--log", str(log), "--json", str(link), "--junit", str(fifo)]) == 0
    reader.join(timeout=30)
    assert link.is_symlink() and link.resolve() == target
    assert json.loads(target.read_text())["passed"] is True
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert got and got[0].startswith("<?xml") and "</testsuite>" in got[0]


@pytest.mark.parametrize("where, stamp", [(150, float("inf")), (150, float("nan")), (150, -1e6)])
def test_a_log_whose_timestamps_are_not_finite_or_go_back_fails_with_finite_json(tmp_path, capsys, where, stamp):
    """One frame stamped inf, NaN or a million seconds back: the timestamps check fails naming it, the span stays
    the log's real one, and check.json is JSON (no Infinity or NaN)."""
    frames = conversation(ticks=100, finished=True)
    frames[where].timestamp = stamp
    log = tmp_path / "odd.csv"  # python-can's CSV keeps any timestamp (BLF cannot hold inf, ASC drops the frame)
    with can.Logger(str(log)) as writer:
        for f in frames:
            writer(f)
    out = tmp_path / "c.json"
    assert main(["check", "--log", str(log), "--no-timing", "--json", str(out)]) == 1
    report = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in check.json"))
    checks = {c["name"]: c for c in report["checks"]}
    assert checks["timestamps"]["status"] == "fail" and checks["timestamps"]["violations"] == 1
    assert 0 < report["seconds"] < 0.2  # 100 ticks of 1 ms, not -999999 s
    assert "timestamps" in capsys.readouterr().out


def test_check_writes_a_device_as_a_device(tmp_path, capsys):
    """A character device (a /dev/null made in the test's folder; making one needs root) is written, not replaced by
    a regular file; /dev/full's refusal is one line, exit 2 (the device written, not replaced)."""
    import os
    import stat

    null = tmp_path / "null"
    try:
        os.mknod(null, stat.S_IFCHR | 0o666, os.makedev(1, 3))
    except PermissionError:
        pytest.skip("making a device node needs root")
    log = _clean_log(tmp_path)
    assert main(["check", "--log", str(log), "--json", str(null)]) == 0
    assert stat.S_ISCHR(os.stat(null).st_mode)
    full = tmp_path / "full"
    os.mknod(full, stat.S_IFCHR | 0o666, os.makedev(1, 7))
    capsys.readouterr()
    assert main(["check", "--log", str(log), "--json", str(full)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "cannot be written (No space left on device)" in err
    assert stat.S_ISCHR(os.stat(full).st_mode)


@pytest.mark.hil
@pytest.mark.slow
def test_our_own_runs_pass_the_passive_check_in_both_modes(tmp_path, capsys, tolerant):
    for mode in ("lockstep", "realtime"):
        out = tmp_path / mode
        assert main(["run", "--mode", mode, "--duration", "2", "--out", str(out), "--no-plots", *tolerant]) == 0
        # every rule but wall-clock timing: a loaded test machine's stalls (this 2-core VM has slowed a real-time
        # run to 1.35 ms a tick) are not the nodes' fault; the timing verdicts are tested on hand-made sequences above
        assert main(["check", "--log", str(out / "bus.blf"), "--no-timing", "--json", str(out / "check.json")]) == 0, \
            capsys.readouterr().out
        result = json.loads((out / "check.json").read_text())
        assert result["passed"]
        assert result["frames"] > 6000
        # with timing on, a real-time log's cycles are judged (whatever the verdict), a lockstep log's are not
        main(["check", "--log", str(out / "bus.blf"), "--json", str(out / "timed.json")])
        judged = {c["name"]: c["status"] for c in json.loads((out / "timed.json").read_text())["checks"]}
        assert (judged["cycle Feedback1"] == "skip") == (mode == "lockstep")


@pytest.mark.hil
@pytest.mark.slow
def test_a_replayed_log_passes_when_heard_live(tmp_path, capsys, tolerant):
    """The recorded log of a real-time run, replayed through python-can's player, passes a live passive check.

    Timing is not judged: a replay's timing is the player's, not the nodes' (the log itself is checked
    with timing in the test above)."""
    out = tmp_path / "rt"
    assert main(["run", "--duration", "1.5", "--out", str(out), "--no-plots", *tolerant]) == 0
    channel = "239.255.74.1:45411"
    listener = subprocess.Popen([sys.executable, "-m", "delta_hil", "check", "--listen", "30", "--until-finished", "--no-timing",
                                 "-i", "udp_loopback", "-c", channel, "--json", str(tmp_path / "live.json")],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    time.sleep(3.0)
    subprocess.run([sys.executable, "-m", "can.player", "-i", "udp_loopback", "-c", channel, str(out / "bus.blf")],
                   check=True, capture_output=True)
    text = listener.communicate(timeout=60)[0]
    assert listener.returncode == 0, text
    assert json.loads((tmp_path / "live.json").read_text())["passed"]


def test_the_active_checker_judges_both_sides_in_time_order_when_it_reads_its_socket_late():
    """The checker plays the plant: its own frames are stamped when it sends them, the controller's when the kernel
    queued them. A checker that fell 0.2 s behind reading its socket (a CI host under load: 107 ms) read the
    controller's Commands after its own later Feedback, and its timestamps rule failed the node for it."""
    from delta_hil.app.checker.active import _Peer

    command_id = load_database().get_message_by_name("Command").frame_id
    node_side = [f for f in conversation(ticks=400, status_every=0) if f.arbitration_id == command_id]

    class LateSocket:  # answers each recv with the node's next frame, whose stamp lies 0.2 s in the past
        def send(self, frame):
            pass

        def recv(self, timeout):
            frame = node_side.pop(0)
            frame.timestamp = time.time() - 0.2
            return frame

    passive = PassiveChecker(load_database(), CheckOptions(), judge={"Controller"}, reactive=frozenset({"Command"}))
    peer = _Peer(LateSocket(), Codec(), passive)
    for k in range(400):
        peer.send("Feedback1", {"Tick": k, "Count1": 100})
        peer.send("Feedback2", {"Count2": 100, "Count3": 100})
        time.sleep(0.001)
        peer.recv(0.0)
    peer.order.flush()
    checks = {c.name: c for c in passive.report().checks}
    assert checks["timestamps"].status == "pass", checks["timestamps"].detail
    assert passive.frames == 1200


def _node(module, channel, out, *extra):
    return subprocess.Popen([sys.executable, "-m", module, "--bus", "loopback", "--channel", channel, "--out", str(out),
                             "--duration", "60", *extra], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@pytest.mark.hil
@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["stop", "implausible"])
def test_active_check_passes_against_our_controller(tmp_path, scenario):
    """Functional checks only (--no-timing): the cycle checks are covered above, and a test machine's
    stalls are not the node's fault."""
    channel = f"239.255.74.1:{45420 + (scenario == 'stop')}"
    node = _node("controller", channel, tmp_path, "--rt-priority", "10")
    try:
        # 2.5 s: past the 1024 ticks the Command's 10-bit tick wraps at (the implausible jump comes after the wrap)
        code = main(["check", "--node", "controller", "--scenario", scenario, "--bus", "loopback", "--channel", channel,
                     "--seconds", "2.5", "--no-timing", "--json", str(tmp_path / "check.json")])
    finally:
        node.kill()
        node.wait()
    result = json.loads((tmp_path / "check.json").read_text())["checks"]
    checks = {c["name"]: c["status"] for c in result}
    assert code == 0, checks
    assert checks["fault when feedback stops" if scenario == "stop" else "fault on implausible feedback"] == "pass"
    answers = next(c for c in result if c["name"] == "command timing")["answers"]
    assert answers > 1024 if scenario == "stop" else answers > 1250  # keyed by the full tick: not capped at 1024


@pytest.mark.hil
@pytest.mark.slow
def test_active_check_passes_against_our_plant_and_fails_without_its_watchdog(tmp_path):
    """The plant in lockstep with a wall-clock command timeout: the checker's commands gate its ticks, so a
    loaded machine delays the check but cannot trip the watchdog while the checker is still commanding
    (that would take 20 answers in a row each later than 0.1 s); the deliberate silence trips it in 20 ticks."""
    for watchdog, expect in ((0.02, 0), (0.0, 1)):
        channel = f"239.255.74.1:{45430 + int(watchdog == 0)}"
        cfg = tmp_path / f"wd{watchdog}.toml"
        cfg.write_text(f"[safety]\nwatchdog_s = {watchdog}\n")
        node = _node("plant_emulator", channel, tmp_path / str(watchdog), "--config", str(cfg),
                     "--mode", "lockstep", "--command-timeout", "0.1")
        heard, stop = [], threading.Event()  # what the checker says to the plant, from a third member of the bus

        def listen():
            codec = Codec()
            with can.Bus(interface="udp_loopback", channel=channel) as bus:
                while not stop.is_set():
                    got = codec.decode(f) if (f := bus.recv(0.1)) is not None else None
                    if got and got[0] in ("ControllerStatus", "PlantControl"):
                        heard.append((got[0], str(got[1].get("Mode", got[1].get("Request")))))

        listener = threading.Thread(target=listen, daemon=True)
        listener.start()
        try:
            code = main(["check", "--node", "plant", "--bus", "loopback", "--channel", channel, "--config", str(cfg),
                         "--no-timing", "--json", str(tmp_path / "plant.json")])
            time.sleep(0.3)  # the last frames reach the listener
        finally:
            stop.set()
            listener.join(timeout=5)
            node.kill()
            node.wait()
        checks = {c["name"]: c["status"] for c in json.loads((tmp_path / "plant.json").read_text())["checks"]}
        assert code == expect, checks
        assert checks["watchdog trips"] == ("pass" if watchdog else "fail")
        # pass or fail, the plant is told the check is over: amplifiers off, then the run's end
        assert heard[-2:] == [("PlantControl", "disable"), ("ControllerStatus", "finished" if watchdog else "aborted")]


def test_check_usage_errors_exit_2(capsys, tmp_path):
    assert main(["check"]) == 2
    assert main(["check", "--log", str(tmp_path / "missing.blf")]) == 2
    assert main(["check", "--node", "plant", "--hold-volts", "5", "--bus", "loopback", "-c", "239.255.74.1:45440",
                 "--json", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert "exactly one of" in err
    assert "does not exist" in err
    assert "+-2 V" in err


@pytest.mark.hil
@pytest.mark.slow
def test_an_empty_unreadable_or_cut_log_and_a_silent_bus_fail(tmp_path):
    garbage = tmp_path / "garbage.asc"
    garbage.write_text("not\na log\n")
    assert main(["check", "--log", str(garbage), "--json", str(tmp_path / "g.json")]) == 1
    g = json.loads((tmp_path / "g.json").read_text())
    assert not g["passed"]
    assert g["frames"] == 0
    assert main(["check", "--listen", "1", "--bus", "loopback", "-c", "239.255.74.1:45441", "--json", str(tmp_path / "s.json")]) == 1
    assert json.loads((tmp_path / "s.json").read_text())["frames"] == 0
    out = tmp_path / "run"  # a whole run passes; the same log cut before its final status frames does not
    assert main(["run", "--mode", "lockstep", "--duration", "1", "--out", str(out), "--no-plots"]) == 0
    frames = list(can.BLFReader(str(out / "bus.blf")))
    cut = tmp_path / "cut.asc"
    with can.ASCWriter(str(cut)) as w:
        for f in frames[: len(frames) // 2]:
            w.on_message_received(f)
    for log, code in ((out / "bus.blf", 0), (cut, 1)):
        assert main(["check", "--log", str(log), "--no-timing", "--json", str(tmp_path / "c.json")]) == code
        complete = {c["name"]: c for c in json.loads((tmp_path / "c.json").read_text())["checks"]}["complete log"]
        assert complete["status"] == ("pass" if code == 0 else "fail")
    assert "incomplete log" in complete["detail"]
    assert "running" in complete["detail"]


def test_plant_status_simtime_is_unwrapped_across_its_4_66_hour_wrap_and_a_real_step_back_still_fails():
    """SimTime is 24 bits of 1 ms: it wraps after 16777.216 s. A valid log crosses that; a status going back is a
    finding on either side of it."""
    plant = Codec()

    def status(t_frame, sim):
        f = plant.encode("PlantStatus", {"Mode": "running", "TimingMode": "realtime", "Watchdog": "armed", "FaultCommandMissed": 0, "FaultDiverged": 0, "FaultRejected": 0, "FaultWatchdog": 0,
                                         "FaultConflict": 0, "Amplifiers": "enabled",
                                         "SimTime": sim, "MissedCommands": 0})
        f.timestamp = t_frame
        return f

    wrap = 16777.216
    times = [wrap - 0.3, wrap - 0.2, wrap - 0.1, 0.0, 0.1, 0.2]
    frames = [status(k * 0.1, sim) for k, sim in enumerate(times)]
    _, c = checks_of(frames, timing=False)
    assert c["status modes"].status == "pass", c["status modes"].detail
    _, c = checks_of(frames + [status(0.7, 0.05)], timing=False)
    assert c["status modes"].status == "fail"
    assert "goes backwards" in c["status modes"].detail


def _log(path, frames):
    with can.Logger(str(path)) as log:
        for f in frames:
            log(f)
    return path


@pytest.mark.parametrize("defect", [None, 50])
def test_check_json_to_stdout_and_junit_for_ci(tmp_path, capsys, defect):
    """--json - puts the JSON alone on stdout (the table goes to stderr); --junit writes one test case per check
    and one for the traffic, the failures with their detail."""
    import xml.etree.ElementTree as ET

    log = _log(tmp_path / "run.blf", conversation(skip_counter_at=defect, finished=True))
    code = main(["check", "--log", str(log), "--no-timing", "--json", "-", "--junit", str(tmp_path / "junit.xml")])
    out, err = capsys.readouterr()
    result = json.loads(out)
    assert code == (0 if defect is None else 1)
    assert result["passed"] == (defect is None)
    assert "verdict" in err
    suite = ET.parse(tmp_path / "junit.xml").getroot()
    cases = {c.get("name"): c for c in suite.iter("testcase")}
    assert set(cases) == {c["name"] for c in result["checks"]} | {"traffic"}
    failed = {name for name, c in cases.items() if c.find("failure") is not None}
    assert failed == {c["name"] for c in result["checks"] if c["status"] == "fail"} == (set() if defect is None else {"alive counters"})
    assert int(suite.get("failures")) == len(failed)
    assert int(suite.get("tests")) == len(cases)
    assert int(suite.get("skipped")) == sum(c["status"] == "skip" for c in result["checks"])
    if defect is not None:
        assert "skipped" in cases["alive counters"].find("failure").get("message")


def test_version_names_the_package_and_the_protocol(capsys):
    from delta_hil.bus.protocol import load_database

    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith("delta-hil ")
    assert out.endswith(f"({load_database().version})")
    assert "protocol" in out


@pytest.mark.parametrize("after_fb2_us, status", [(700, "pass"), (850, "fail")])
def test_the_command_deadline_runs_from_feedback2_the_frame_that_completes_the_tick(after_fb2_us, status):
    """Feedback2 150 us after Feedback1 (a frame's time on the wire and the plant's gap): a Command 700 us after
    Feedback2 (850 us after Feedback1) is on time, as the plant counts it; 850 us after Feedback2 is late."""
    frames = conversation()
    fb1_at = {}
    for f in frames:
        if f.arbitration_id == 0x110:
            fb1_at[len(fb1_at)] = f.timestamp
    k = {"fb2": 0, "cmd": 0}
    for f in frames:
        if f.arbitration_id == 0x111:
            f.timestamp = fb1_at[k["fb2"]] + 150e-6
            k["fb2"] += 1
        elif f.arbitration_id == 0x100:
            f.timestamp = fb1_at[k["cmd"]] + 150e-6 + after_fb2_us * 1e-6
            k["cmd"] += 1
    _, c = checks_of(sorted(frames, key=lambda f: f.timestamp))
    assert c["command answers"].status == status, c["command answers"].detail
    assert c["command answers"].figures["latency_us"]["p50"] == pytest.approx(after_fb2_us, abs=1)


def _stream(first_tick, ticks, plant, ctl):
    """The frames of ticks [first_tick, first_tick + ticks) in time order, made as they are fed (not held)."""
    for k in range(first_tick, first_tick + ticks):
        t = k * 1e-3
        for f, dt in ((plant.encode("Feedback1", {"Tick": k % 65536, "Count1": 100}), 0.0),
                      (plant.encode("Feedback2", {"Count2": 100, "Count3": 100}), 20e-6),
                      (ctl.encode("Command", {"Tick": k % 1024, "V1": 0.0, "V2": 0.0, "V3": 0.0}), 200e-6)):
            f.timestamp = t + dt
            yield f


@pytest.mark.slow
def test_the_passive_checker_does_not_grow_with_the_log():
    """Memory after 16 s of per-tick traffic is what it was after 4 s, within the blocks of samples not yet counted
    into their distributions (4096 floats each, at most): a list per message, as before, grew by 1.5 MB here; the
    violations' examples are capped. A log of hours fits as one of seconds."""
    import tracemalloc

    plant, ctl = Codec(), Codec()
    checker = PassiveChecker(load_database(), CheckOptions())
    tracemalloc.start()
    checker.feed_all(_stream(0, 4_000, plant, ctl))
    after_4s = tracemalloc.get_traced_memory()[0]
    checker.feed_all(_stream(4_000, 12_000, plant, ctl))
    after_16s = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    assert checker.frames == 48_000, (after_4s, after_16s)
    assert after_16s - after_4s < 300_000, (after_4s, after_16s)
    c = {x.name: x for x in checker.report().checks}
    assert c["command answers"].figures["answered"] == 16_000
    assert c["cycle Feedback1"].figures["frames"] == 16_000


def test_the_range_check_skips_only_signals_whose_every_raw_value_is_in_range():
    """Brute force through cantools: every raw value of each signal up to 14 bits, scaled by cantools; a signal the
    checker does not range-check must never leave its DBC range, and one it checks must be able to."""
    from delta_hil.system.compiled import choose

    always_in_range = choose("delta_hil.app.passive").always_in_range

    db = load_database()
    seen = 0
    for msg in db.messages:
        for s in msg.signals:
            if s.length > 14:
                continue
            raws = range(-(1 << (s.length - 1)), 1 << (s.length - 1)) if s.is_signed else range(1 << s.length)
            zero = {x.name: 0 for x in msg.signals}
            values = [msg.decode(msg.encode({**zero, s.name: r}, scaling=False, strict=False), decode_choices=False)[s.name]
                      for r in raws]
            inside = s.minimum - 1e-9 <= min(values) and max(values) <= s.maximum + 1e-9
            assert always_in_range(s) == inside, (msg.name, s.name, min(values), max(values))
            seen += 1
    assert seen > 20


def _rules_through_cantools(db, frames):
    """The passive checker's per-frame rules written a second way: every frame decoded by cantools itself
    (``Message.decode``) and its CRC checked by cantools' ``check_profile2_crc``. Returns what the pass keeps."""
    from cantools.autosar.end_to_end import check_profile2_crc

    from delta_hil.system.compiled import load
    from delta_hil.runtime.ticks import unwrap_tick

    rules = load(False, "delta_hil.app.passive")  # the rules' constants (the pass itself is not used here)
    BACKWARDS_S, EXAMPLES_KEPT, TRANSITIONS, always_in_range = (rules.BACKWARDS_S, rules.EXAMPLES_KEPT, rules.TRANSITIONS,
                                                                 rules.always_in_range)

    count, kept = {}, {}

    def flag(check, text):
        count[check] = count.get(check, 0) + 1
        if len(kept.setdefault(check, [])) < EXAMPLES_KEPT:
            kept[check].append(text)

    by_id = {m.frame_id: m for m in db.messages}
    wrap = 1 << db.get_message_by_name("Command").get_signal_by_name("Tick").length
    sim = db.get_message_by_name("PlantStatus").get_signal_by_name("SimTime")
    first = last = fb_tick = first_fb = fb1 = sim_time = None
    counter, last_data, fb_time, mode, arrivals, latencies = {}, {}, {}, {}, {}, []
    lockstep = False
    for n, f in enumerate(frames, 1):
        t = float(f.timestamp)
        if t != t or abs(t) == float("inf"):
            flag("timestamps", f"frame {n} (0x{f.arbitration_id:X}) is stamped {t}")
            continue
        if last is not None and t < last - BACKWARDS_S:
            flag("timestamps", f"frame {n} (0x{f.arbitration_id:X}) is stamped {last - t:.6f} s before the latest frame before it")
        else:
            first, last = (t, t) if first is None else (min(first, t), max(last, t))
        where = f"0x{f.arbitration_id:X} at {t - (first or 0.0):.6f} s"
        if f.is_error_frame:
            flag("frame format", f"error frame at {t - first:.6f} s")
            continue
        msg = by_id.get(f.arbitration_id)
        if msg is None or f.is_extended_id != msg.is_extended_frame:
            flag("known IDs", f"frame {where} is not in the DBC" + (" (extended)" if f.is_extended_id else ""))
            continue
        if f.is_remote_frame:
            flag("frame format", f"remote frame {where} ({msg.name} defines none)")
            continue
        data = bytes(f.data)
        if f.dlc != msg.length or len(data) != msg.length:
            flag("DLC", f"{msg.name} {where} has DLC {f.dlc}, the DBC says {msg.length}")
            continue
        arrivals.setdefault(msg.name, []).append(t)
        if msg.autosar is not None and msg.autosar.e2e is not None:
            if not check_profile2_crc(data, msg):
                flag("E2E CRC", f"{msg.name} {where}: bad CRC")
                continue
            c, before = data[1] & 0x0F, counter.get(msg.name)
            previous, advanced = last_data.get(msg.name, (b"", False))
            counter[msg.name], last_data[msg.name] = c, (data, before is None or c == (before + 1) % 16)
            if before is not None and c == before and data != previous and advanced:
                flag("single sender", f"{msg.name} {where}: counter {c} repeated with other data right after it advanced: "
                                      "a second stream of this ID")
            elif before is not None and c != (before + 1) % 16:
                flag("alive counters", f"{msg.name} {where}: counter {before} -> {c} ({'repeated' if c == before else 'skipped'})")
        v = msg.decode(data, decode_choices=False)
        for s in msg.signals:
            if not always_in_range(s):
                lo, hi = -float("inf") if s.minimum is None else s.minimum, float("inf") if s.maximum is None else s.maximum
                if not lo - 1e-9 <= v[s.name] <= hi + 1e-9:
                    flag("signal ranges", f"{msg.name}.{s.name} = {float(v[s.name])} {s.unit or ''} outside [{lo}, {hi}] {where}")
        if msg.name == "Feedback1":
            tick = int(v["Tick"])
            if fb_tick is not None and tick != (fb_tick + 1) % 65536:
                back = (tick - fb_tick) % 65536 > 32768 or tick == fb_tick
                flag("ticks", f"Feedback1 tick {fb_tick} -> {tick} {where}" + (" goes backwards" if back else " skips"))
            fb_tick, first_fb = tick, tick if first_fb is None else first_fb
            fb_time[tick % wrap], fb1 = t, (counter.get("Feedback1", -1), tick)
        elif msg.name == "Feedback2":
            if fb1 is not None and fb1[0] == counter.get("Feedback2") and fb1[1] % wrap in fb_time:
                fb_time[fb1[1] % wrap] = t
        elif msg.name == "Command":
            k = int(v["Tick"])
            t_fb = fb_time.pop(k, None)
            behind = None if fb_tick is None else (fb_tick - k) % wrap
            if t_fb is None and (fb_tick is None or (behind < wrap // 2 and fb_tick - behind < first_fb)):
                pass
            elif t_fb is None:
                flag("command answers", f"Command for tick {k} {where} answers no pending feedback")
            else:
                latencies.append(t - t_fb)
        elif msg.name in TRANSITIONS:
            names = msg.get_signal_by_name("Mode").choices
            now, before = str(names.get(v["Mode"], v["Mode"])), mode.get(msg.name)
            if before is not None and now != before and now not in TRANSITIONS[msg.name].get(before, set()):
                flag("status modes", f"{msg.name} mode {before} -> {now} {where} is not a valid transition")
            mode[msg.name] = now
            if msg.name == "PlantStatus":
                lockstep = lockstep or str(msg.get_signal_by_name("TimingMode").choices.get(v["TimingMode"])) == "lockstep"
                raw = round(float(v["SimTime"]) / float(sim.scale))
                old = None if sim_time is None else round(sim_time / float(sim.scale))
                full = raw if old is None else unwrap_tick(raw, old, sim.length)
                if old is not None and full < old:
                    flag("status modes", f"PlantStatus SimTime {sim_time:.3f} -> {full * float(sim.scale):.3f} s {where} goes backwards")
                sim_time = full * float(sim.scale)
    return {"count": count, "kept": kept, "latencies": latencies, "mode": mode, "sim_time": sim_time, "lockstep": lockstep,
            "span": (first, last), "arrivals": {name: (len(ts), ts[0], ts[-1]) for name, ts in arrivals.items()}}


def _mutated(frames, rng):
    """A copy of a clean exchange with what logs and buses do to frames: bits flipped (a CRC recomputed or not),
    frames lost, repeated, swapped, stamped backwards or not at all, a foreign or extended ID, another DLC, a
    remote or an error frame, a mode or a tick out of place."""
    from cantools.autosar.end_to_end import apply_profile2_crc

    db = load_database()
    by_id = {m.frame_id: m for m in db.messages}
    out = []
    for f in frames:
        g = f._copy() if hasattr(f, "_copy") else can.Message(**{a: getattr(f, a) for a in (
            "timestamp", "arbitration_id", "is_extended_id", "dlc", "data")})
        g.data = bytearray(f.data)
        roll = rng.random()
        if roll < 0.04:
            g.data[rng.randrange(len(g.data))] ^= 1 << rng.randrange(8)
            if rng.random() < 0.5 and g.arbitration_id in by_id and by_id[g.arbitration_id].autosar:
                g.data = bytearray(apply_profile2_crc(bytes(g.data), by_id[g.arbitration_id]))
        elif roll < 0.06:
            continue
        elif roll < 0.08:
            out.append(g)
        elif roll < 0.09:
            g.timestamp = rng.choice([float("nan"), float("inf"), g.timestamp - rng.choice([0.05, 0.5, 3.0])])
        elif roll < 0.10:
            g.arbitration_id, g.is_extended_id = rng.choice([(0x7FF, False), (0x100, True), (0x123, False)])
        elif roll < 0.11:
            g.dlc = rng.randrange(9)
            g.data = g.data[:g.dlc]
        elif roll < 0.115:
            g.is_remote_frame = True
        elif roll < 0.12:
            g.is_error_frame = True
        out.append(g)
        if roll > 0.995 and len(out) > 2:
            out[-1], out[-2] = out[-2], out[-1]
    return out


@pytest.mark.parametrize("build", ["compiled", "interpreted"])
def test_the_pass_keeps_every_rule_as_cantools_reads_the_frames(build):
    """Clean and mangled exchanges (a seeded 6 % of the frames changed as buses and logs change them) give the same
    violations, counts, examples, command latencies, arrivals, modes and SimTime in the pass, compiled and
    interpreted, as the rules written again around cantools' own decode and CRC check."""
    import random

    from delta_hil.system import compiled

    passive = compiled.load(build == "compiled", "delta_hil.app.passive")  # a missing build fails (the install builds it)
    db = load_database()
    frames = conversation(ticks=400, finished=True)
    seen = set()
    for seed in range(25):
        log = frames if seed == 0 else _mutated(frames, random.Random(seed))
        state = passive.Pass(db, 3.0, 0.8e-3)
        state.feed_all(log)
        want = _rules_through_cantools(db, log)
        assert state.frames == len(log)
        assert dict(state.violation_count) == want["count"], seed
        assert {k: v for k, v in state.violations.items() if v} == want["kept"], seed
        got = state.cmd_latency
        assert got.n == len(want["latencies"]), seed
        if want["latencies"]:
            assert (got.min, got.max) == (min(want["latencies"]), max(want["latencies"])), seed
        assert (state.mode, state.sim_time, state.lockstep) == (want["mode"], want["sim_time"], want["lockstep"]), seed
        assert (state.first, state.last) == want["span"], seed
        assert {name: (s.n, s.first, s.last) for name, s in state.streams.items() if s.n} == want["arrivals"], seed
        seen |= set(want["count"])
    # the mangling reached every rule a frame alone can break
    assert seen >= {"timestamps", "known IDs", "frame format", "DLC", "E2E CRC", "alive counters", "ticks",
                    "command answers"}, seen


def test_a_timing_failure_says_whether_the_runs_own_report_explains_it_by_host_stalls():
    """``check --log`` on the main job's own log failed "cycle Command 4 gaps (longest 4.0 ms)" after the run said
    met, with no word on why: each timing failure now says what the run's report.json beside the log holds on the
    plant's own late wake-ups and the host's load (and when the overruns are too short to explain the longest gap),
    or that a sender which did not run makes such gaps; and that --no-timing judges the rest."""
    from delta_hil.app.checker import Check, Report, explain_timing

    def report():
        return Report([Check("cycle Command", "fail", "1 gap (longest 3.1 ms)", {"max_interval_ms": 3.1, "mean_ms": 1.0}),
                       Check("cycle PlantStatus", "pass", "no gaps", {"max_interval_ms": 10.2, "mean_ms": 10.0}),
                       Check("E2E CRC", "fail", "1 violations")], 100, 1.0)

    run = {"timing": {"plant_overruns": {"count": 2, "max_ms": 2.1}}, "host": {"cpu_wait_pct": 47.0}}
    explained = report()
    explain_timing(explained, run)
    cycle, status, crc = explained.checks
    assert cycle.detail == ("1 gap (longest 3.1 ms); the run's report.json counts 2 plant overruns (the plant itself "
                            "woke late, max 2.1 ms) and its host was loaded (some task waited for a CPU 47 % of the "
                            "time); --no-timing judges the rest")
    assert status.detail == "no gaps" and crc.detail == "1 violations"  # a pass, and a check that is not timing
    longer = report()
    longer.checks[0].figures["max_interval_ms"] = 9.0
    explain_timing(longer, {"timing": {"plant_overruns": {"count": 2, "max_ms": 2.1}}, "host": {"cpu_wait_pct": 5.0}})
    assert longer.checks[0].detail.endswith("max 2.1 ms), which do not explain a 9.0 ms gap; --no-timing judges the rest")
    bare = report()
    explain_timing(bare, None)
    assert bare.checks[0].detail.endswith("; a sender that did not run for that long makes these (a loaded machine in a "
                                          "real-time run); --no-timing judges the rest")
