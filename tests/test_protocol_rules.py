"""docs/protocol.md's rules, one test each, on one lockstep run's bus log: what the plant and the controller sent
follows the rule, and the passive checker passes that log and fails it once the rule is broken in it.

The rules' other sides are tested where they live: the nodes' reactions to foreign, stale and second-sender frames
(rules 10-13) in test_protocol.py and test_reliability.py, the fault state and the watchdog (rules 7-8) in
test_hil.py and by the active checker against both nodes (test_checker.py, test_third_party.py); here rules 10-13
are the log's side: our nodes never send such a frame, and the checker names the one put into the log.
"""
import json

import can
import pytest

from delta_hil.app.checker import PassiveChecker
from delta_hil.app.cli import main
from delta_hil.bus.protocol import Codec, alive_counter, load_database

pytestmark = pytest.mark.hil


@pytest.fixture(scope="module", params=["emulated", "loopback"])
def log(request, tmp_path_factory):
    """(frames, decoded) of a 1.5 s lockstep run, on the default emulated wire (a serial exchange) and on the loopback
    bus (the plant runs ahead of the commands): decoded[i] = (message name, signals with value-table names)."""
    out = tmp_path_factory.mktemp("rules") / "run"
    assert main(["run", "--mode", "lockstep", "--bus", request.param, "--duration", "1.5", "--out", str(out), "--no-plots"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "completed"
    assert report["timing"]["lookahead"]["max"] == (0 if request.param == "emulated" else 10)
    frames = list(can.LogReader(str(out / "bus.blf")))
    db = Codec().db
    decoded = [(db.get_message_by_frame_id(f.arbitration_id).name,
                {k: str(v) if hasattr(v, "name") else v for k, v in db.decode_message(f.arbitration_id, f.data).items()})
               for f in frames]
    return frames, decoded


def verdicts(frames):
    checker = PassiveChecker(load_database()).feed_all(frames)
    return {c.name: c.status for c in [*checker.report().checks, checker.complete_run()]}


def first(decoded, name):
    return next(i for i, (n, _) in enumerate(decoded) if n == name)


def test_rules_1_to_3_the_start(log):
    """The plant waits with its amplifiers off until it has heard ready and enable; the controller sends both
    before the first feedback; the first running PlantStatus confirms the amplifiers on. The checker's mode
    transitions pass, and fail for a plant that goes back to waiting."""
    frames, decoded = log
    fb = first(decoded, "Feedback1")
    before = [v for n, v in decoded[:fb] if n == "PlantStatus"]
    assert before
    assert all(v["Mode"] == "waiting" and v["Amplifiers"] == "disabled" for v in before)
    sent = {(n, v.get("Mode", v.get("Request"))) for n, v in decoded[:fb]}
    assert ("ControllerStatus", "ready") in sent
    assert ("PlantControl", "enable") in sent
    running = next(v for n, v in decoded if n == "PlantStatus" and v["Mode"] == "running")
    assert running["Amplifiers"] == "enabled"
    assert verdicts(frames)["status modes"] == "pass"
    back = next(f for f, (n, v) in zip(frames, decoded) if n == "PlantStatus" and v["Mode"] == "waiting")
    late = can.Message(arbitration_id=back.arbitration_id, data=back.data, is_extended_id=False,
                       timestamp=frames[fb + 100].timestamp)  # a waiting status while running: not a transition
    assert verdicts([*frames[:fb + 100], late, *frames[fb + 100:]])["status modes"] == "fail"


def test_rule_4_a_tick_is_a_feedback_pair_sharing_one_alive_counter(log):
    """Each Feedback1 is followed by its Feedback2 with the same alive counter, and the controller answers each
    tick once (lockstep). The checker passes, and flags a Feedback2 that went missing."""
    frames, decoded = log
    fb1 = [i for i, (n, _) in enumerate(decoded) if n == "Feedback1"]
    assert len(fb1) == 1500
    for i in fb1:
        j = next(j for j in range(i + 1, len(decoded)) if decoded[j][0] == "Feedback2")
        assert alive_counter(frames[j].data) == alive_counter(frames[i].data)
    ticks = [v["Tick"] for n, v in decoded if n == "Command"]
    assert ticks == [k % 1024 for k in range(1500)]
    assert verdicts(frames)["alive counters"] == "pass"
    drop = next(j for j in range(fb1[700], len(decoded)) if decoded[j][0] == "Feedback2")
    assert verdicts(frames[:drop] + frames[drop + 1:])["alive counters"] == "fail"


def test_rule_6_status_every_ten_ticks(log):
    """While running, PlantStatus comes every 10 ticks of simulated time and ControllerStatus every 10 ticks of
    feedback. The checker counts a status message that stops as a gap (its cycle check in a real-time log is
    tested on hand-made sequences in test_checker.py)."""
    _, decoded = log
    sim = [round(v["SimTime"] * 1000) for n, v in decoded if n == "PlantStatus" and v["Mode"] == "running"]
    assert len(sim) >= 140
    assert all(b - a == 10 for a, b in zip(sim, sim[1:]))
    last = [v["LastTick"] for n, v in decoded if n == "ControllerStatus" and v["Mode"] == "running"]
    assert len(last) >= 140
    assert all(b - a == 10 for a, b in zip(last, last[1:]))


def test_rule_9_a_run_ends_with_the_final_statuses(log):
    """The plant ends with three PlantStatus of its final mode, amplifiers off; the controller with
    ControllerStatus finished. The checker's complete-log check passes, and fails for a log cut before them."""
    frames, decoded = log
    plant = [v for n, v in decoded if n == "PlantStatus"][-3:]
    assert [v["Mode"] for v in plant] == ["finished"] * 3
    assert all(v["Amplifiers"] == "disabled" for v in plant)
    assert [v["Mode"] for n, v in decoded if n == "ControllerStatus"][-1] == "finished"
    assert verdicts(frames)["complete log"] == "pass"
    cut = first(decoded[::-1], "Command")  # frames after the last command: the final statuses
    assert verdicts(frames[:len(frames) - cut])["complete log"] == "fail"


def _at(frame: can.Message, data: bytes, t: float, can_id: int | None = None, dlc: int | None = None,
        remote: bool = False) -> can.Message:
    """A copy of ``frame`` with other data (and ID, DLC, remote flag), stamped ``t``."""
    return can.Message(arbitration_id=frame.arbitration_id if can_id is None else can_id, data=data, is_extended_id=False,
                       dlc=len(data) if dlc is None else dlc, is_remote_frame=remote, timestamp=t)


def _pairs(decoded, name):
    """Indices of the frames of message ``name``."""
    return [i for i, (n, _) in enumerate(decoded) if n == name]


def test_rule_5_each_command_answers_the_tick_just_sent(log, request):
    """Lockstep: Command k comes after Feedback2 of tick k, in order, and before Feedback1 of tick k + L + 1: on the
    loopback bus the plant runs at most L = 10 ticks ahead of the last command it received (the rig's 10 samples of
    delay, inside the 20-sample watchdog window: the fixture checks that it went that far); on the emulated wire it
    does not (L = 0). The checker's command answers pass, and fail for a Command for a tick whose feedback was never sent."""
    frames, decoded = log
    fb1, cmd = _pairs(decoded, "Feedback1"), _pairs(decoded, "Command")
    assert len(fb1) == len(cmd) == 1500
    ahead = 10 if request.node.callspec.params["log"] == "loopback" else 0
    for k, (i, j) in enumerate(zip(fb1, cmd)):
        limit = fb1[k + ahead + 1] if k + ahead + 1 < len(fb1) else len(decoded)
        assert decoded[i][1]["Tick"] == k
        assert i < j < limit
        assert decoded[j][1]["Tick"] == k % 1024
        assert any(decoded[m][0] == "Feedback2" for m in range(i + 1, j))
    assert verdicts(frames)["command answers"] == "pass"
    j = cmd[600]
    ahead = Codec().encode("Command", {**decoded[j][1], "Tick": (600 + 200) % 1024},
                           counter=alive_counter(frames[j].data))  # its tick's feedback comes 200 ms later
    assert verdicts([*frames[:j], _at(frames[j], ahead.data, frames[j].timestamp), *frames[j + 1:]])["command answers"] == "fail"


@pytest.mark.parametrize("breach, check", [
    ("unknown ID", "known IDs"), ("remote frame", "frame format"), ("short frame", "DLC"), ("bit flipped", "E2E CRC"),
])
def test_rule_10_no_frame_a_receiver_must_reject(log, breach, check):
    """Every frame our nodes sent has a DBC ID, its DLC, no remote or error flag and a valid profile-2 CRC; the
    checker passes the log and fails it with one such frame put in."""
    frames, decoded = log
    assert all(verdicts(frames)[c] == "pass" for c in ("known IDs", "frame format", "DLC", "E2E CRC"))
    j = _pairs(decoded, "Command")[300]
    f, t = frames[j], frames[j].timestamp
    bad = {"unknown ID": _at(f, bytes(f.data), t, can_id=0x7F5), "remote frame": _at(f, b"", t, dlc=8, remote=True),
           "short frame": _at(f, bytes(f.data[:7]), t), "bit flipped": _at(f, bytes([f.data[0], *f.data[1:7], f.data[7] ^ 0x10]), t)}
    assert verdicts([*frames[:j], bad[breach], *frames[j + 1:]])[check] == "fail"


def test_rule_11_alive_counters_never_repeat(log):
    """Each message's alive counter advances by one per frame, wrap included; a duplicated Command is a repeat."""
    frames, decoded = log
    for name in ("Command", "Feedback1", "PlantStatus", "ControllerStatus"):
        c = [alive_counter(frames[i].data) for i in _pairs(decoded, name)]
        assert all(b == (a + 1) % 16 for a, b in zip(c, c[1:])), name
    j = _pairs(decoded, "Command")[400]
    assert verdicts([*frames[:j + 1], _at(frames[j], bytes(frames[j].data), frames[j].timestamp + 1e-5), *frames[j + 1:]])[
        "alive counters"] == "fail"


def test_rule_12_one_sender_per_id(log):
    """Every frame of an ID comes from one E2E stream; a frame with the counter just used and other data (a
    second sender's) fails the checker's single sender."""
    frames, decoded = log
    assert verdicts(frames)["single sender"] == "pass"
    j = _pairs(decoded, "Command")[500]
    other = Codec().encode("Command", {**decoded[j][1], "V1": 5.0}, counter=alive_counter(frames[j].data))
    assert other.data != frames[j].data
    forged = _at(frames[j], bytes(other.data), frames[j].timestamp + 1e-5)
    assert verdicts([*frames[:j + 1], forged, *frames[j + 1:]])["single sender"] == "fail"


def test_rule_13_feedback_ticks_advance_by_one(log):
    """Feedback1 ticks go 0, 1, 2, ... without a gap; an old Feedback1 again later (with a fresh counter) is a
    tick going backwards."""
    frames, decoded = log
    fb1 = _pairs(decoded, "Feedback1")
    assert [decoded[i][1]["Tick"] for i in fb1] == list(range(1500))
    assert verdicts(frames)["ticks"] == "pass"
    j = fb1[800]
    stale = Codec().encode("Feedback1", {**decoded[fb1[100]][1]}, counter=alive_counter(frames[j].data))
    assert verdicts([*frames[:j], _at(frames[j], bytes(stale.data), frames[j].timestamp), *frames[j + 1:]])["ticks"] == "fail"
