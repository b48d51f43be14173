"""Reliability: watchdog and safe states under built-in fault injection, hostile frames, clean shutdown."""
import json
import re
import signal
import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from delta_hil.app.cli import main
from delta_hil.app.signals import Terminated
from delta_hil.bus.protocol import Codec, load_database, signal_wrap
from delta_hil.runtime.telemetry import read_rows
from delta_hil.runtime.ticks import CommandGate, FeedbackAssembler

# lockstep, each command waited for 20 ms of wall time: a run whose controller is dead, faulted or muted spends 20 ms a
# tick to its end, so those runs end 0.1 s after their fault
LOCKSTEP = ["--mode", "lockstep", "--no-plots", "--command-timeout", "0.02"]


def run(tmp_path, name, *argv):
    out = tmp_path / name
    code = main(["run", "--out", str(out), *argv])
    return code, json.loads((out / "report.json").read_text()), out


@pytest.mark.hil
@pytest.mark.slow
def test_killed_controller_plant_reaches_the_safe_state_within_its_watchdog_time(tmp_path):
    code, r, out = run(tmp_path, "kill", "--duration", "1.1", *LOCKSTEP, "--fault", "kill:node=controller,at=1.0")
    assert code == 1
    assert r["status"] == "safe_state"
    assert "watchdog tripped" in r["reason"]
    trip = r["watchdog"]["trips"][0]
    assert trip["last_valid_command_s"] == pytest.approx(0.999, abs=1e-9)
    assert trip["reaction_s"] == pytest.approx(0.020, abs=1e-9)  # safety.watchdog_s of simulated time
    assert r["controller_node"]["exit_status"] == -signal.SIGKILL
    # the bus log written up to that point is complete and readable; no command after the kill
    frames = list(can.BLFReader(str(out / "bus.blf")))
    commands = [f for f in frames if f.arbitration_id == 0x100]
    assert len(commands) == 1000
    assert r["bus"]["frames"]["Command"] == 1000
    db = load_database()
    status = [db.decode_message(0x300, bytes(f.data)) for f in frames if f.arbitration_id == 0x300]
    assert any(v["Watchdog"] == "tripped" for v in status)  # and reported in the status frame


@pytest.mark.hil
@pytest.mark.slow
def test_dropped_commands_trip_the_watchdog_and_partial_drops_do_not(tmp_path):
    code, r, _ = run(tmp_path, "drop-all", "--duration", "1.1", *LOCKSTEP, "--fault", "drop:msg=Command,p=1,at=1.0")
    assert r["status"] == "safe_state"
    assert r["watchdog"]["trips"][0]["tripped_at_s"] == pytest.approx(1.019, abs=1e-9)
    code, r, out = run(tmp_path, "drop-some", "--duration", "1.5", *LOCKSTEP, "--fault", "drop:msg=Command,p=0.05")
    assert code == 0
    assert r["status"] == "completed"
    assert r["watchdog"]["state"] == "armed"
    assert 30 < r["timing"]["missed_commands"] < 120  # about 5 % of 1500, each held and counted
    # every dropped command is a miss whose command never came; a miss whose command did come, later than the 20 ms
    # wall-clock timeout, is the host's (a node stalled that long), not a drop: a loaded host adds those
    _, rows = read_rows(out / "plant.rows")
    missed = rows["missed"][:, 0] > 0
    never = int((missed & np.isnan(rows["t_cmd_rx"][:, 0])).sum())
    assert int(missed.sum()) == r["timing"]["missed_commands"]
    assert never == r["faults"]["injected"][0]["events"], (f"{never} misses whose command never came, "
                                                            f"{int(missed.sum()) - never} late, for {r['faults']['injected'][0]['events']} drops")


@pytest.mark.hil
@pytest.mark.slow
def test_a_fresh_command_stream_does_not_re_enable_only_an_explicit_enable_does(tmp_path):
    """Real time: the controller stalls 100 ms, trips the watchdog, then resumes; the plant stays at 0 V
    until a PlantControl 'enable' (sent here by a test node) re-arms it."""
    channel = "239.255.74.1:45317"
    seen = {}

    def operator():
        codec = Codec()
        with can.Bus(interface="udp_loopback", channel=channel) as bus:
            end = time.time() + 60
            while time.time() < end:
                f = bus.recv(0.5)
                got = codec.decode(f) if f is not None else None
                if got and got[0] == "PlantStatus" and got[1]["Watchdog"] == "tripped" and "trip" not in seen:
                    seen["trip"] = got[1]["SimTime"]
                if got and got[0] == "PlantStatus" and "trip" in seen and got[1]["SimTime"] >= seen["trip"] + 0.3:
                    for _ in range(3):  # the first may fail the alive-counter check of a new sender
                        bus.send(codec.encode("PlantControl", {"Request": "enable"}))
                    seen["enable"] = got[1]["SimTime"]
                    return

    # a trip before the injected stall (a host that stalled a node 20 ms) leaves the plant off: another scenario, which
    # a loaded host can bring about; it is tried again, and the failure says what the host did each time
    early = []
    for attempt in range(3):
        seen.clear()
        t = threading.Thread(target=operator, daemon=True)
        t.start()
        code, r, _ = run(tmp_path, f"stall-{attempt}", "--duration", "2.5", "--no-plots", "-i", "udp_loopback", "-c",
                         channel, "--fault", "stall:node=controller,at=1.0,ms=100")
        t.join(timeout=65)
        trip = r["watchdog"]["trips"][0]
        if trip["last_valid_command_s"] >= 1.0 - 0.02:
            break
        early.append({"trip": trip, "plant_overruns": r["timing"]["plant_overruns"],
                      "tick_lateness_us": r["timing"]["tick_lateness_us"], "misses": r["timing"]["misses_by_cause"]})
    else:
        raise AssertionError(f"each of 3 tries tripped before the injected stall at 1.0 s (the host stalled a node): {early}")
    assert trip["tripped_at_s"] == pytest.approx(trip["last_valid_command_s"] + 0.02, abs=1e-9)
    assert "enable" in seen
    assert trip["reenabled_at_s"] >= seen["enable"] - 0.02  # not before the explicit enable,
    assert trip["reenabled_at_s"] - trip["tripped_at_s"] > 0.25  # although commands resumed ~80 ms after the trip
    # armed from the enable on: so at the end, unless the host stalled a node again later (a CI run with both CPUs hogged
    # tripped it at 2.45 s), a trip of its own whose last valid command came after the re-enable
    later = [t for t in r["watchdog"]["trips"][1:] if t["tripped_at_s"] > trip["reenabled_at_s"]]
    assert r["watchdog"]["state"] == "armed" or later, r["watchdog"]
    assert all(t["last_valid_command_s"] > trip["reenabled_at_s"] for t in later), r["watchdog"]
    assert "itself stalled" in r["controller_node"]["fault"]  # the controller noticed its own stall and went to 0 V


@pytest.mark.hil
@pytest.mark.slow
def test_frozen_alive_counter_and_corrupted_feedback_put_the_controller_in_its_fault_state(tmp_path):
    _, r, _ = run(tmp_path, "freeze", "--duration", "1.1", *LOCKSTEP, "--fault", "freeze_counter:msg=Feedback1,at=1.0")
    assert "E2E" in r["controller_node"]["fault"]
    assert r["bus"]["rejected"]["controller"]["counter"] >= 5
    _, r, _ = run(tmp_path, "flip", "--duration", "1.1", *LOCKSTEP, "--fault", "bitflip:msg=Feedback1,p=1,at=1.0")
    assert r["bus"]["rejected"]["controller"]["crc"] >= 5
    assert "E2E" in r["controller_node"]["fault"]
    # with the CRC fixed the corruption passes E2E; the plausibility check must catch it
    _, r, _ = run(tmp_path, "flipfix", "--duration", "1.1", *LOCKSTEP,
                  "--fault", "bitflip:msg=Feedback1,p=1,fix_crc=1,at=1.0,for=0.01", "--fault-seed", "3")
    assert "implausible encoder step" in r["controller_node"]["fault"]


@pytest.mark.hil
@pytest.mark.slow
def test_duplicates_and_reordering_are_rejected_counted_and_survived(tmp_path):
    code, r, _ = run(tmp_path, "dup", "--duration", "1.5", *LOCKSTEP, "--fault", "duplicate:msg=Command,p=0.1",
                     "--fault", "reorder:msg=Command,p=0.02")
    assert code == 0
    assert r["status"] == "completed"
    assert r["watchdog"]["state"] == "armed"
    plant = r["bus"]["rejected"]["plant"]
    assert plant.get("counter", 0) >= 100  # the repeated counters of the duplicates, the late reordered frames
    assert "interleaved" not in plant  # a duplicate carries the same bytes: no second sender


@pytest.mark.hil
@pytest.mark.slow
def test_a_flood_on_the_protocols_ids_is_rejected_by_reason_and_found_to_be_a_second_sender(tmp_path):
    code, r, out = run(tmp_path, "flood", "--duration", "1.5", *LOCKSTEP, "--fault", "flood:rate=1000,at=0.5,for=0.5")
    plant, ctl = r["bus"]["rejected"]["plant"], r["bus"]["rejected"]["controller"]
    # its frames on the protocol's IDs reach the nodes and are rejected by reason (its foreign IDs never do: the
    # receive filters keep them away); those on an ID a node sends itself are a second sender on the bus
    assert {"dlc", "crc"} <= (set(plant) | set(ctl))
    assert plant.get("own_id", 0) + ctl.get("own_id", 0) > 0
    assert code == 1
    assert r["status"] in ("safe_state", "fault")
    assert "second sender" in r["reason"]
    p = json.loads((out / "plant.json").read_text())
    assert 0.5 <= p["id_conflict"]["at_s"] < 1.1  # named, with its time, once the flood began


@pytest.mark.hil
@pytest.mark.slow
def test_a_second_sender_of_command_ends_in_the_safe_state_with_the_conflict_named(tmp_path):
    """The issue's case: well-formed Commands from a third node (valid CRC, counter one ahead, the right tick) at
    5.3 V for 2 s. Before, the plant applied them (status completed, RMS 138 mm)."""
    code, r, out = run(tmp_path, "forge", "--duration", "3", *LOCKSTEP, "--fault", "forge:v=5.3,at=1,for=2")
    assert code == 1
    assert r["status"] in ("safe_state", "fault")
    ctl = json.loads((out / "controller.json").read_text())
    plant = json.loads((out / "plant.json").read_text())
    assert ctl["fault_code"] == "id_conflict"
    assert "second sender of Command (0x100)" in ctl["id_conflict"]["reason"]
    assert "two senders of Command (0x100)" in plant["id_conflict"]["reason"]  # the plant's own finding
    # the first forged frame on the bus (the log), and the plant's tick then (the last feedback before it)
    db, tick, first = load_database(), None, None
    for frame in can.BLFReader(str(out / "bus.blf")):
        name = db.get_message_by_frame_id(frame.arbitration_id).name
        values = db.decode_message(frame.arbitration_id, bytes(frame.data))
        if name == "Feedback1":
            tick = values["Tick"]
        elif name == "Command" and all(abs(values[f"V{j}"] - 5.3) < 1e-3 for j in (1, 2, 3)):
            first = tick
            break
    assert first is not None
    assert first >= 1000
    # found and acted on within the 10 ms input delay: the controller's PlantControl "disable" flushes the plant's
    # delay FIFO, so no forged command that reached the FIFO ever reached the motors
    found = min(ctl["id_conflict"]["at_s"], plant["id_conflict"]["at_s"])
    assert 0.0 <= found - first * 1e-3 < 0.010
    # and the conformance checker finds the second sender in the log
    assert main(["check", "--log", str(out / "bus.blf"), "--no-timing", "--json", str(out / "check.json")]) == 1
    checks = {c["name"]: c for c in json.loads((out / "check.json").read_text())["checks"]}
    assert checks["single sender"]["status"] == "fail"
    assert "Command" in checks["single sender"]["examples"][0]


@pytest.mark.hil
@pytest.mark.slow
def test_reordered_feedback_is_a_missing_measurement_and_the_controller_fails_safe(tmp_path):
    _, r, _ = run(tmp_path, "reorder-fb", "--duration", "1.5", *LOCKSTEP, "--fault", "reorder:msg=Feedback2,p=0.02")
    assert "feedback missing" in r["controller_node"]["fault"]
    assert r["status"] == "fault"


@pytest.mark.hil
def test_a_feedback_frame_lost_in_lockstep_is_a_missing_measurement_still_answered_not_a_hang(tmp_path):
    """Feedback2 of tick 500 lost on the way, on the loopback bus where the lockstep plant runs ahead: the controller
    completes tick 501 first, and still answers tick 500 (protocol.md: every tick, in order; its fault state's 0 V).
    The plant, which waits for Command 500, goes on to the end: the run ends in the controller's fault, naming the
    lost tick, not at the plant's liveness limit blaming a silent controller. (The limit is long: a passing run never
    reaches it, and no stall of a loaded host may pass for the hang.)"""
    code, r, _ = run(tmp_path, "lost-feedback", "--bus", "loopback", "--duration", "0.6", "--mode", "lockstep",
                     "--no-plots", "--liveness-timeout", "120", "--fault", "drop:msg=Feedback2,p=1,at=0.5,for=0.001")
    assert r["faults"]["injected"][0]["events"] == 1
    assert r["ticks"] == 600, r["reason"]
    assert r["controller_node"]["fault"].startswith("feedback missing at tick 500"), r["controller_node"]["fault"]
    assert r["status"] == "fault"
    assert "liveness" not in r["reason"]


@pytest.mark.hil
def test_a_command_lost_in_lockstep_ends_the_run_at_the_liveness_limit_naming_the_loss_not_a_silent_controller(tmp_path):
    """Command 500 dropped on the way (the plant runs ahead on the loopback bus and the controller answers ticks 501 ..
    510 meanwhile): the lockstep plant still waits for it, as the protocol says, and its reason says that later
    ticks were answered, so the lost frame is told from a controller that went silent."""
    _, r, _ = run(tmp_path, "lost-command", "--bus", "loopback", "--duration", "0.6", "--mode", "lockstep",
                  "--no-plots", "--liveness-timeout", "2", "--fault", "drop:msg=Command,p=1,at=0.5,for=0.001")
    assert r["faults"]["injected"][0]["events"] == 1
    assert r["status"] == "fault"
    assert "no command for tick 500 within the lockstep liveness limit" in r["reason"], r["reason"]
    assert re.search(r"it answered later ticks \(up to 5(0[1-9]|10)\): Command 500 was lost", r["reason"]), r["reason"]


@pytest.mark.hil
@pytest.mark.slow
def test_delayed_commands_miss_their_deadline_in_real_time(tmp_path, tolerant):
    """The watchdog is 0.5 s (``tolerant``): with 20 ms a loaded machine's own stall before 1 s tripped it first."""
    code, r, _ = run(tmp_path, "delay", "--duration", "2", "--no-plots", *tolerant, "--fault", "delay:msg=Command,ms=2,at=1.0")
    assert r["status"] == "safe_state"  # every command after 1 s is 2 ms late: missed, then the watchdog
    # the trip comes one watchdog time after the last valid command, which is not after 1 s (a loaded machine may
    # miss the commands just before it: when exactly is not what this test is about)
    trip = r["watchdog"]["trips"][-1]
    assert 0.9 < trip["last_valid_command_s"] <= 1.0 + 1e-9
    assert trip["reaction_s"] == pytest.approx(r["config"]["safety"]["watchdog_s"], abs=1e-9)
    assert trip["tripped_at_s"] == pytest.approx(trip["last_valid_command_s"] + trip["reaction_s"], abs=1e-9)


@pytest.mark.hil
@pytest.mark.slow
@pytest.mark.parametrize(("sig", "status", "words"), [(signal.SIGTERM, 143, "SIGTERM"), (signal.SIGINT, 130, "Ctrl-C")])
def test_a_signal_to_the_launcher_aborts_cleanly_with_a_readable_log_and_the_shells_exit_status(tmp_path, sig, status, words):
    out = tmp_path / "term"
    proc = subprocess.Popen([sys.executable, "-m", "delta_hil", "run", "--duration", "30", "--out", str(out), "--no-plots"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    rows = out / "plant.rows"  # wait for the run itself (start-up time depends on the machine), then 1 s more
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (rows.exists() and rows.stat().st_size > 0):
        time.sleep(0.1)
    time.sleep(1.0)
    proc.send_signal(sig)
    assert proc.wait(timeout=30) == status  # 128 + the signal's number
    r = json.loads((out / "report.json").read_text())
    assert r["status"] == "aborted"
    assert words in r["reason"]
    assert r["stopped_by"] == sig.name
    assert json.loads((out / "plant.json").read_text())["status"] == "aborted"
    assert json.loads((out / "controller.json").read_text())["status"] == "aborted"
    frames = list(can.BLFReader(str(out / "bus.blf")))
    assert len(frames) > 300  # the run went on for a while before the SIGTERM, and its frames are in the log
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout.strip()
    assert not left  # no node left behind


@pytest.mark.parametrize("argv, words", [
    (["sim", "--config", "{tmp}/unreachable.toml"], "outside the workspace"),
    (["sim", "--config", "{tmp}/limits.toml"], "joint limits"),
    (["run", "--dbc", "{tmp}/none.dbc"], "does not exist"),
    (["sim", "--config", "{tmp}/hurwitz.toml"], "Hurwitz"),
])
def test_references_outside_the_workspace_or_limits_and_a_missing_dbc_are_one_line_errors(argv, words, capsys, tmp_path):
    (tmp_path / "unreachable.toml").write_text("[trajectory]\nradius_m = 0.6\n")
    (tmp_path / "limits.toml").write_text("[safety]\njoint_max_deg = 10.0\n")
    (tmp_path / "hurwitz.toml").write_text("[controller]\nobserver_coefficients = [1, -2, 3, 4, 5, 6, 7, 8]\n")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err
    assert "\n" not in err
    assert "Traceback" not in err


@pytest.mark.hil
@pytest.mark.slow
@pytest.mark.parametrize("spec, words", [
    ("explode:msg=Command", "unknown kind"), ("drop:msg=Nope", "msg must be one of"), ("drop:msg=Command,p=2", "p must be in"),
    ("delay:msg=Command", "needs ms"), ("stall:node=plantx,ms=5", "node must be"), ("drop:msg=Command,q=1", "unknown key"),
])
def test_bad_fault_specs_are_one_line_errors(spec, words, capsys, tmp_path):
    assert main(["run", "--fault", spec, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err
    assert "\n" not in err


frames = st.builds(
    lambda ext, rid, dlc, data, remote, error: can.Message(
        arbitration_id=rid & (0x1FFFFFFF if ext else 0x7FF), is_extended_id=ext, dlc=dlc,
        data=b"" if remote else data[:dlc], is_remote_frame=remote, is_error_frame=error),
    st.booleans(), st.integers(0, 0x1FFFFFFF), st.integers(0, 8), st.binary(min_size=8, max_size=8), st.booleans(),
    st.booleans())


@pytest.mark.slow
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames, max_size=40))
def test_any_frames_on_the_receive_path_never_crash_and_are_counted(garbage):
    rx, tx = Codec(), Codec()
    for f in garbage:
        rx.decode(f)  # never raises
    accepted = sum(rx.stats.accepted.values())
    assert accepted + sum(rx.stats.rejected.values()) == len(garbage)
    # state is not corrupted: a fresh valid stream is accepted after at most one counter resynchronisation
    good = [tx.encode("Command", {"Tick": k, "V1": 1.0, "V2": -1.0, "V3": 0.0}) for k in range(3)]
    results = [rx.decode(g) for g in good]
    assert results[1] is not None
    assert results[2] is not None
    assert results[2][1]["V1"] == pytest.approx(1.0, abs=1e-3)


@settings(max_examples=200, deadline=None)
@given(st.lists(frames, max_size=30), st.integers(0, 5000))
def test_only_a_valid_command_for_its_tick_becomes_dac_codes_through_garbage(garbage, tick):
    """The plant's receive path (Codec, then CommandGate): nothing but Command k (valid E2E, right tick) gives codes."""
    tx, rx = Codec(), Codec()
    lsb = 10 / 8192
    late = tx.encode("Command", {"Tick": (tick - 1) % 1024, "V1": 5.0, "V2": 5.0, "V3": 5.0})
    good = tx.encode("Command", {"Tick": tick % 1024, "V1": 819 * lsb, "V2": -1638 * lsb, "V3": 410 * lsb})
    foreign = [f for f in garbage if f.is_extended_id or f.arbitration_id not in (0x100, 0x120, 0x301)]
    gate, applied = CommandGate(lsb, signal_wrap(rx.db, "Command", "Tick")), []
    for frame in [*foreign, late, good]:
        got = rx.decode(frame)
        if got and got[0] == "Command" and (codes := gate.accept(got[1], tick)) is not None:
            applied.append(codes)
    assert applied == [(819, -1638, 410)]
    assert gate.late == 1
    assert sum(rx.stats.accepted.values()) + sum(rx.stats.rejected.values()) == len(foreign) + 2  # every frame accounted for


@settings(max_examples=200, deadline=None)
@given(st.lists(frames, max_size=30), st.integers(0, 65535), st.integers(0, 2**24 - 1), st.integers(-40, 40))
def test_feedback_pairs_correctly_through_garbage(garbage, tick, count, offset):
    """The controller's receive path (Codec, then FeedbackAssembler): foreign garbage before a valid feedback pair
    changes nothing, and the 16-bit tick resolves to the full tick nearest the one expected."""
    tx, rx = Codec(), Codec()
    valid = [tx.encode("Feedback1", {"Tick": tick, "Count1": count}), tx.encode("Feedback2", {"Count2": 7, "Count3": count})]
    foreign = [f for f in garbage if f.is_extended_id or f.arbitration_id not in (0x110, 0x111, 0x300)]
    asm, done = FeedbackAssembler(), []
    expected = 65536 * 3 + tick + offset  # the controller's own tick count, a few ticks off
    for frame in [*foreign, *valid]:
        got = rx.decode(frame)
        if got and (pair := asm.feed(got[0], got[1], frame.data[1] & 0x0F, expected)) is not None:
            done.append(pair)
    assert done == [(65536 * 3 + tick, (count, 7, count))]
    assert asm.pending == 0


@pytest.mark.hil
@pytest.mark.slow
def test_nodes_whose_launcher_was_killed_stop_with_the_amplifiers_off(tmp_path):
    """SIGKILL to the launcher: its nodes get SIGHUP from the kernel (PR_SET_PDEATHSIG) and end as aborted,
    amplifiers off and results written, instead of running on under SCHED_FIFO to the end of the run."""
    out = tmp_path / "orphans"
    proc = subprocess.Popen([sys.executable, "-m", "delta_hil", "run", "--duration", "60", "--out", str(out), "--no-plots"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rows = out / "plant.rows"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (rows.exists() and rows.stat().st_size > 0):
        time.sleep(0.1)
    time.sleep(1.0)
    proc.kill()
    proc.wait(timeout=10)
    deadline = time.monotonic() + 20  # "within a second" on a quiet machine; the margin is for a loaded one
    while time.monotonic() < deadline and subprocess.run(["pgrep", "-f", str(out)], capture_output=True).returncode == 0:
        time.sleep(0.1)
    assert subprocess.run(["pgrep", "-f", str(out)], capture_output=True).returncode == 1  # no node left behind
    for node in ("plant", "controller"):
        result = json.loads((out / f"{node}.json").read_text())
        assert result["status"] == "aborted", node
        assert "launcher is gone" in result["reason"], node
    assert json.loads((out / "plant.json").read_text())["ticks"] < 30000  # it did not run to the end


@pytest.mark.hil
@pytest.mark.slow
def test_a_command_corrupted_with_a_valid_crc_is_held_not_applied(tmp_path):
    """bitflip with the E2E CRC recomputed: the plant's plausibility check rejects the jumps (the three top bits of
    a 14-bit code are 2.5 V and more), holds the last command, and the run tracks as a clean one; with the check
    off the same corrupted commands are applied."""
    flip = ["--duration", "6", *LOCKSTEP, "--fault", "bitflip:msg=Command,p=0.02,fix_crc=1"]
    code, r, out = run(tmp_path, "checked", *flip)
    assert code == 0
    assert r["status"] == "completed"
    held = json.loads((out / "plant.json").read_text())["implausible_commands"]
    assert held["count"] >= 5
    assert r["bus"]["rejected"]["plant"]["implausible"] == held["count"]
    assert "in one sample (safety.max_command_step_v 2.5 V)" in held["first"][0]["reason"]
    off = tmp_path / "off.toml"
    off.write_text("[safety]\nmax_command_step_v = 0\n")
    _, unchecked, _ = run(tmp_path, "unchecked", *flip, "--config", str(off))
    assert main(["sim", "--duration", "6", "--out", str(tmp_path / "sim"), "--no-plots"]) == 0
    clean = json.loads((tmp_path / "sim" / "report.json").read_text())["tracking"]
    assert r["tracking"]["cartesian_rms_mm"] <= 1.05 * clean["cartesian_rms_mm"]
    assert r["tracking"]["cartesian_max_mm"] < unchecked["tracking"]["cartesian_max_mm"]


@pytest.mark.hil
@pytest.mark.slow
def test_a_dead_controller_is_never_completed_even_without_a_watchdog(tmp_path):
    """The issue's case: watchdog off, the controller killed at 1 s (lockstep): the plant held the last command to
    the end and said "completed", exit 0. A controller that died or wrote no results is a fault."""
    off = tmp_path / "nowatchdog.toml"
    off.write_text("[safety]\nwatchdog_s = 0\n")
    code, r, _ = run(tmp_path, "dead", "--duration", "1.1", *LOCKSTEP, "--config", str(off), "--fault", "kill:node=controller,at=1.0")
    assert code == 1
    assert r["status"] == "fault"
    assert "the controller exited with status -9 and wrote no results" in r["reason"]


def test_failed_sends_and_receives_are_counted_by_kind_and_timed_when_they_start():
    """python-can's socketcan raises CanOperationError(text, errno) for a failed sendto/recv (ENOBUFS: a full TX
    queue; ENETDOWN: `ip link set can1 down`); a failure that goes on is one event, a new episode another."""
    import errno

    from delta_hil.runtime.node import BusHealth
    health = BusHealth()
    full = can.CanOperationError("Failed to transmit: [Errno 105] No buffer space available", errno.ENOBUFS)
    down = can.CanOperationError("Failed to transmit: [Errno 100] Network is down", errno.ENETDOWN)
    for t in (0.300, 0.301, 0.302):
        health.send_failed(full, t)
    health.sent()
    health.send_failed(full, 0.500)
    health.send_failed(down, 0.600)
    health.receive_failed(can.CanOperationError("Failed to receive: Network is down", errno.ENETDOWN), 0.600)
    health.send_failed(can.CanOperationError("Transmit buffer full"), 0.7)  # python-can: no room within the timeout
    health.send_failed(can.CanOperationError("Failed to transmit: [Errno 22] Invalid argument", errno.EINVAL), 0.8)
    d = health.as_dict()
    assert d["tx_errors"] == {"no_buffer": 4, "down": 1, "timeout": 1, "other": 1}
    assert d["rx_errors"] == {"down": 1}
    assert [(e["t_s"], e["error"]) for e in d["first_events"]] == [
        (0.3, "tx_no_buffer"), (0.5, "tx_no_buffer"), (0.6, "tx_down"), (0.6, "rx_down"), (0.7, "tx_timeout"),
        (0.8, "tx_other")]


class _QueueBus(can.BusABC):
    """A bus whose TX queue is full for the first ``full`` sends (ENOBUFS, as python-can's socketcan raises it)."""

    def __init__(self, full: int, error: int = 105) -> None:
        super().__init__(channel="test")
        self.full, self.error, self.attempts, self.sent = full, error, 0, []

    def send(self, msg, timeout=None):
        self.attempts += 1
        if self.attempts <= self.full:
            raise can.CanOperationError("Failed to transmit: No buffer space available" if self.error == 105 else
                                        "Failed to transmit: Network is down", self.error)
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        return None, False


def test_a_full_queue_is_retried_within_one_sample_and_only_when_the_failure_is_new():
    """The frame goes out when room comes within its useful time; a queue that stays full costs one sample once,
    then each send fails at once (the node's loop goes on); a down interface is never retried."""
    import errno

    from delta_hil.runtime.node import BusHealth, send_while_useful
    frame = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False)
    bus, health = _QueueBus(full=3), BusHealth()
    assert send_while_useful(bus, frame, health, 1.0, 0.5)
    assert bus.sent == [frame]
    assert bus.attempts == 4
    assert health.tx_retries == 3
    assert not health.tx_errors  # room came in time: not a failure
    bus, health = _QueueBus(full=10**9), BusHealth()
    assert not send_while_useful(bus, frame, health, 0.001, 0.5)  # full for the whole sample: lost, counted
    first = bus.attempts
    assert first >= 2
    assert health.tx_errors == {"no_buffer": 1}
    assert not send_while_useful(bus, frame, health, 1.0, 0.501)
    assert bus.attempts == first + 1  # still full: at once
    assert health.tx_errors == {"no_buffer": 2}
    assert [e["error"] for e in health.events] == ["tx_no_buffer"]
    bus, health = _QueueBus(full=1, error=errno.ENETDOWN), BusHealth()
    assert not send_while_useful(bus, frame, health, 1.0, 0.5)
    assert bus.attempts == 1
    assert health.tx_errors == {"down": 1}
    bus_after = _QueueBus(full=0)
    assert send_while_useful(bus_after, frame, health, 1.0, 0.6)  # the episode ends with a send that went through
    assert not health.failing("tx")


@pytest.mark.hil
@pytest.mark.slow
def test_a_stuck_encoder_on_the_rig_is_the_controllers_fault_and_the_plant_hears_it_within_a_status_cycle(tmp_path):
    """The rig's joint-1 encoder stops counting at 1.6 s (the arm moves on): the controller faults encoder_stuck,
    no sooner than the input delay plus safety.stuck_time_s after it, and its ControllerStatus says so at its
    10 ms cycle from then on."""
    code, r, out = run(tmp_path, "stuck", "--duration", "2.5", *LOCKSTEP, "--fault", "encoder:joint=1,at=1.6")
    assert code == 1
    assert r["status"] == "fault"
    assert "joint 1 did not move" in r["controller_node"]["fault"]
    db = load_database()
    status = [(f.timestamp, db.decode_message(0x301, bytes(f.data))) for f in can.BLFReader(str(out / "bus.blf"))
              if f.arbitration_id == 0x301]
    faulted = [v["LastTick"] for _, v in status if str(v["Mode"]) == "fault"]
    assert faulted
    assert all(str(v["FaultCode"]) == "encoder_stuck" for _, v in status if str(v["Mode"]) == "fault")
    assert 1.6 + 0.01 + 0.1 - 0.002 <= faulted[0] * 1e-3 <= 1.6 + 0.3
    assert len(faulted) > 50
    assert max(b - a for a, b in zip(faulted, faulted[1:])) <= 10  # every status cycle
    events = [json.loads(line) for line in (out / "faults-plant.jsonl").read_text().splitlines()]
    assert events[0]["t_s"] == pytest.approx(1.6, abs=1e-3)
    assert "stopped" in events[0]["detail"]


@pytest.mark.parametrize("spec, words", [("encoder", "encoder needs joint=1, 2 or 3"),
                                         ("encoder:joint=4", "joint must be in [1, 3], got 4"),
                                         ("encoder:joint=1.5", "joint must be 1, 2 or 3, got '1.5'"),
                                         ("encoder:joint=2,msg=Command", "unknown key 'msg' for encoder")])
def test_a_bad_encoder_fault_is_one_line_before_anything_starts(spec, words, tmp_path, capsys):
    assert main(["run", "--fault", spec, "--out", str(tmp_path / "r"), "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert words in err
    assert "Traceback" not in err
    assert not (tmp_path / "r").exists()


@pytest.mark.hil
@pytest.mark.slow
@pytest.mark.parametrize("sig, bus, after_s", [
    (signal.SIGINT, "loopback", 0.15), (signal.SIGINT, "loopback", 0.3), (signal.SIGINT, "loopback", 0.7),
    (signal.SIGINT, "loopback", 1.2), (signal.SIGINT, "loopback", 2.0), (signal.SIGINT, "emulated", 0.6),
    (signal.SIGINT, "emulated", 1.0), (signal.SIGINT, "emulated", 1.6),
    (signal.SIGTERM, "loopback", 0.15), (signal.SIGTERM, "loopback", 0.7), (signal.SIGTERM, "emulated", 0.8),
    (signal.SIGTERM, "emulated", 1.3)])
def test_a_signal_at_any_moment_of_the_start_exits_128_plus_it_and_leaves_no_folder_or_a_whole_aborted_run(
        tmp_path, sig, bus, after_s):
    """Ctrl-C or SIGTERM while Python imports, the run folder is made, the bus and the nodes start, or the handshake
    runs (which of these ``after_s`` meets depends on the machine; the outcome may not): one line, exit 130 or 143,
    and either no folder or a run folder whose report says aborted; a new run takes the folder with --overwrite; no
    process is left. (The interpreter's own start, about the first 50 ms here, comes before any of delta-hil's
    code can catch a signal.)"""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "delta_hil", "run", "--bus", bus, "--duration", "5", "--out", str(out),
                             "--no-plots"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(after_s)
    proc.send_signal(sig)
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err, err
    if out.exists():
        assert json.loads((out / "report.json").read_text())["status"] == "aborted"
    assert not subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout.strip()
    # lockstep: what this asks is whether the folder is taken, not whether a loaded host meets the first 20 ms
    assert main(["run", "--bus", bus, "--mode", "lockstep", "--duration", "0.2", "--out", str(out), "--no-plots",
                 "--overwrite"]) == 0


@pytest.mark.hil
@pytest.mark.parametrize("bus", ["loopback", "emulated"])
@pytest.mark.parametrize("where, interruption, code", [
    ("Tap", Terminated, 143),  # between the set-up (folder, files, wire) and the nodes' supervision
    ("Recorder.start", KeyboardInterrupt, 130)])  # the supervision's first step
def test_an_interruption_on_either_side_of_the_supervision_leaves_no_folder_or_an_aborted_run(
        tmp_path, monkeypatch, bus, where, interruption, code):
    """A signal that lands once the run folder holds its files but before the nodes' supervision took over used to
    leave a folder with config.toml and run.json and no report (a CI run, SIGTERM 0.7 s after the launch): it is
    removed, the run's own wire stopped; from the supervision's first step on, the run is aborted with its report."""
    from delta_hil.app.launcher import run as launch_run

    def interrupt(*_args, **_kwargs):
        raise interruption()

    owner, name = (launch_run.Recorder, "start") if "." in where else (launch_run, where)
    monkeypatch.setattr(owner, name, interrupt)
    out = tmp_path / "run"
    assert main(["run", "--bus", bus, "--mode", "lockstep", "--duration", "0.2", "--out", str(out), "--no-plots"]) == code
    if where == "Tap":
        assert not out.exists()
    else:
        assert json.loads((out / "report.json").read_text())["status"] == "aborted"
    assert not subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True).stdout.strip()


@pytest.mark.hil
@pytest.mark.parametrize("bus, module", [("emulated", "delta_hil.bus.emulated"), ("emulated", "controller"),
                                         ("emulated", "plant_emulator"), ("loopback", "controller"),
                                         ("loopback", "plant_emulator")])
def test_a_signal_while_a_process_of_the_run_starts_leaves_it_stopped_not_orphaned(tmp_path, monkeypatch, bus, module):
    """Ctrl-C that lands inside ``subprocess.Popen`` once the child exists (Popen waits for its exec) used to raise
    before the launcher held the child's handle: the run ended with 130 and the wire or a node ran on (a CI run,
    SIGTERM 1.3 s after an emulated launch). Raised there on purpose, it reaches the launcher after the handle is
    kept: the wire's start leaves no folder, a node's an aborted run; no process is left either way."""
    from delta_hil.app.launcher import supervise

    class InterruptedAtExec(subprocess.Popen):
        def _execute_child(self, args, *rest):
            super()._execute_child(args, *rest)
            if module in args:
                signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(supervise.subprocess, "Popen", InterruptedAtExec)
    out = tmp_path / "run"
    code = main(["run", "--bus", bus, "--mode", "lockstep", "--duration", "0.2", "--out", str(out), "--no-plots"])
    monkeypatch.undo()
    left = subprocess.run(["pgrep", "-af", str(out)], capture_output=True, text=True).stdout.strip()
    subprocess.run(["pkill", "-KILL", "-f", str(out)])  # reaped here if the launcher lost them
    assert code == 130
    assert not left
    if module == "delta_hil.bus.emulated":
        assert not out.exists()
    else:
        assert json.loads((out / "report.json").read_text())["status"] == "aborted"


@pytest.mark.hil
def test_a_ctrl_c_while_the_run_is_collected_comes_after_its_report(tmp_path, monkeypatch):
    """Ctrl-C as the run's files are being written (a user to whom the collection of a long run seems slow) used to
    leave the folder without report.json or telemetry: the collection finishes, then the command exits 130."""
    from delta_hil.app.launcher import run as launch_run

    write_run = launch_run.write_run

    def ctrl_c_then_write(*args, **kwargs):
        signal.raise_signal(signal.SIGINT)
        return write_run(*args, **kwargs)

    monkeypatch.setattr(launch_run, "write_run", ctrl_c_then_write)
    out = tmp_path / "run"
    code = main(["run", "--bus", "loopback", "--mode", "lockstep", "--duration", "0.2", "--out", str(out), "--no-plots"])
    monkeypatch.undo()
    assert code == 130
    assert json.loads((out / "report.json").read_text())["status"] == "completed"
    assert len((out / "telemetry.csv").read_text().splitlines()) == 201


@pytest.mark.hil
def test_a_second_ctrl_c_while_the_run_stops_cannot_cut_its_stop_short(tmp_path, monkeypatch):
    """Ctrl-C again while the launcher stops the nodes after a first one (a user to whom the stop seems slow) used to
    raise inside the stop: the nodes ran on and no report was written. The stop finishes: exit 130, the aborted
    run's report, no process left."""
    from delta_hil.app.launcher import run as launch_run

    stop_all = launch_run.stop_all

    def first_ctrl_c(*_args, **_kwargs):
        raise KeyboardInterrupt()

    def ctrl_c_again(procs):
        signal.raise_signal(signal.SIGINT)
        stop_all(procs)

    monkeypatch.setattr(launch_run, "supervise", first_ctrl_c)
    monkeypatch.setattr(launch_run, "stop_all", ctrl_c_again)
    out = tmp_path / "run"
    code = main(["run", "--bus", "loopback", "--mode", "lockstep", "--duration", "0.2", "--out", str(out), "--no-plots"])
    monkeypatch.undo()
    left = subprocess.run(["pgrep", "-af", str(out)], capture_output=True, text=True).stdout.strip()
    subprocess.run(["pkill", "-KILL", "-f", str(out)])  # reaped here if the launcher lost them
    assert code == 130
    assert not left
    assert json.loads((out / "report.json").read_text())["status"] == "aborted"


@pytest.mark.hil
@pytest.mark.slow
def test_plant_status_says_when_the_amplifiers_are_on_and_each_fault_flag_by_name(tmp_path):
    """Amplifiers: disabled while waiting, enabled once the controller's enable is heard, disabled from the watchdog
    trip on; FaultWatchdog and FaultCommandMissed set from then on (latched), FaultConflict never."""
    _, r, out = run(tmp_path, "flags", "--duration", "1.1", *LOCKSTEP, "--fault", "drop:msg=Command,p=1,at=1.0")
    trip = r["watchdog"]["trips"][0]["tripped_at_s"]
    db = load_database()
    status = [db.decode_message(0x300, bytes(f.data)) for f in can.BLFReader(str(out / "bus.blf")) if f.arbitration_id == 0x300]
    waiting = [v for v in status if str(v["Mode"]) == "waiting"]
    running = [v for v in status if str(v["Mode"]) == "running"]
    assert waiting
    assert all(str(v["Amplifiers"]) == "disabled" for v in waiting)
    before = [v for v in running if v["SimTime"] < 0.99]
    after = [v for v in running if v["SimTime"] >= trip]
    assert before
    assert all(str(v["Amplifiers"]) == "enabled" and str(v["FaultWatchdog"]) == "clear" for v in before)
    assert after
    assert (all(str(v["Amplifiers"]) == "disabled" and str(v["FaultWatchdog"]) == "set"
                         and str(v["FaultCommandMissed"]) == "set" for v in after))
    assert all(str(v["FaultConflict"]) == "clear" for v in status)


def test_a_signal_whose_exception_was_lost_is_raised_where_the_program_looks():
    """A handler's KeyboardInterrupt raised inside C code that clears errors never reaches Python (on a loaded
    machine a Ctrl-C during the import once let a whole run complete): the handlers record the signal, and
    check_interrupted raises what it asked for; once an interrupt is handled, nothing is raised again."""
    from delta_hil.app import signals

    with pytest.raises(KeyboardInterrupt):
        signals.interrupt(signal.SIGINT, None)  # delivered: raised at once, and recorded
    signals.handled()
    signals.check_interrupted()  # handled: nothing more
    signals._received.append(signal.SIGINT)  # as the handler records a signal whose exception C code then lost
    with pytest.raises(KeyboardInterrupt) as got:
        signals.check_interrupted()
    assert not isinstance(got.value, signals.Terminated)
    signals._received.append(signal.SIGTERM)
    with pytest.raises(signals.Terminated):
        signals.check_interrupted()
    signals.check_interrupted()  # raised once, then forgotten


def test_signals_held_in_a_block_reach_the_handler_in_place_once_it_ends_or_are_left_to_the_caller():
    """Inside ``signals_held`` a SIGINT or SIGTERM is recorded, not raised; at the block's end the handler that was
    in place gets it (SIGTERM alone when both came), or the caller reads them; the handlers are restored."""
    from delta_hil.app import signals

    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        with signals.signals_held() as came:
            signal.raise_signal(signal.SIGINT)
            reached = True  # the signal did not cut the block short
    assert reached and came == [signal.SIGINT]
    with signals.signals_held(deliver=False) as came:
        signal.raise_signal(signal.SIGINT)
        signal.raise_signal(signal.SIGINT)
    assert came == [signal.SIGINT, signal.SIGINT]
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    seen: list[int] = []
    previous = signal.signal(signal.SIGTERM, lambda signum, _frame: seen.append(signum))
    try:
        with signals.signals_held():
            signal.raise_signal(signal.SIGINT)
            signal.raise_signal(signal.SIGTERM)
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert seen == [signal.SIGTERM]  # one stop was asked for, the stronger of the two (exit 143)


def test_a_signal_whose_exception_python_dropped_in_a_weakref_callback_prints_no_traceback():
    """A CI run's SIGTERM, 0.7 s into `delta-hil run`, landed in the import system's module-lock weakref callback:
    Python dropped the handler's Terminated there and printed "Exception ignored" with its traceback before the
    command's one line. Here the signal arrives inside such a callback: nothing is printed, and the recorded
    signal is raised where the program looks."""
    code = """
import signal, weakref
from delta_hil.app import signals
signals.install_handlers()
class Held:
    pass
held = Held()
ref = weakref.ref(held, lambda _: signal.raise_signal(signal.SIGTERM))  # its handler runs inside the callback
del held
try:
    signals.check_interrupted()
except signals.Terminated:
    print("raised")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert (r.returncode, r.stdout.strip(), r.stderr) == (0, "raised", "")


@pytest.mark.parametrize("terminated", [False, True])
def test_a_handled_signal_exits_128_plus_it_even_when_cpython_kept_an_unhandled_interrupt_flag(tmp_path, terminated):
    """A CI run of `python -m delta_hil run` interrupted during its start printed its one line and then died by
    SIGINT (-2), not 130: an interrupt that lands inside an extension module's code run (a lazy import) leaves
    CPython's "unhandled KeyboardInterrupt" flag set, and `python -m` turns the exit into a SIGINT. The command
    here handles an interrupt raised where that flag was set (as such an import sets it) and still exits 130 or
    143 with its one line."""
    import ctypes

    try:
        ctypes.c_int.in_dll(ctypes.pythonapi, "_Py_UnhandledKeyboardInterrupt")
    except (ValueError, AttributeError):
        pytest.skip("this Python does not export the flag")
    (tmp_path / "interrupted_cli.py").write_text(f'''
import ctypes, sys
from delta_hil.app import cli, entry, signals

def parser():
    ctypes.c_int.in_dll(ctypes.pythonapi, "_Py_UnhandledKeyboardInterrupt").value = 1
    raise {"signals.Terminated" if terminated else "KeyboardInterrupt"}()

cli.build_parser = parser
sys.exit(entry.main(["sim"]))
''')
    r = subprocess.run([sys.executable, "-m", "interrupted_cli"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == (143 if terminated else 130), r.stderr
    assert r.stderr.strip() == ("delta-hil: terminated (SIGTERM)" if terminated else "delta-hil: interrupted")
