"""docs/protocol.md's rules, one test each, on one lockstep run's bus log: what the plant and the controller sent
follows the rule, and the passive checker passes that log and fails it once the rule is broken in it.

The rules' other sides are tested where they live: the nodes' reactions to foreign, stale and second-sender frames
(rules 10-13) in test_protocol.py and test_reliability.py, the fault state and the watchdog (rules 7-8) in
test_hil.py and by the active checker against both nodes (test_checker.py, test_third_party.py).
"""
import json

import can
import pytest

from delta_hil.app.checker import PassiveChecker
from delta_hil.app.cli import main
from delta_hil.core.protocol import Codec, alive_counter, load_database

pytestmark = pytest.mark.hil


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    """(frames, decoded) of a 1.5 s lockstep run: decoded[i] = (message name, signals with value-table names)."""
    out = tmp_path_factory.mktemp("rules") / "run"
    assert main(["run", "--mode", "lockstep", "--duration", "1.5", "--out", str(out), "--no-plots"]) == 0
    assert json.loads((out / "report.json").read_text())["status"] == "completed"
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
    assert before and all(v["Mode"] == "waiting" and v["Amplifiers"] == "disabled" for v in before)
    sent = {(n, v.get("Mode", v.get("Request"))) for n, v in decoded[:fb]}
    assert ("ControllerStatus", "ready") in sent and ("PlantControl", "enable") in sent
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
    assert len(sim) >= 140 and all(b - a == 10 for a, b in zip(sim, sim[1:]))
    last = [v["LastTick"] for n, v in decoded if n == "ControllerStatus" and v["Mode"] == "running"]
    assert len(last) >= 140 and all(b - a == 10 for a, b in zip(last, last[1:]))


def test_rule_9_a_run_ends_with_the_final_statuses(log):
    """The plant ends with three PlantStatus of its final mode, amplifiers off; the controller with
    ControllerStatus finished. The checker's complete-log check passes, and fails for a log cut before them."""
    frames, decoded = log
    plant = [v for n, v in decoded if n == "PlantStatus"][-3:]
    assert [v["Mode"] for v in plant] == ["finished"] * 3 and all(v["Amplifiers"] == "disabled" for v in plant)
    assert [v["Mode"] for n, v in decoded if n == "ControllerStatus"][-1] == "finished"
    assert verdicts(frames)["complete log"] == "pass"
    cut = first(decoded[::-1], "Command")  # frames after the last command: the final statuses
    assert verdicts(frames[:len(frames) - cut])["complete log"] == "fail"
