"""The real-time engine's mechanisms: whose fault a miss was, the plant's own overruns, recovery, lockstep liveness.

These check mechanisms with injected stalls, never the machine's speed: the
margins are wide and the stalls long against this machine's jitter.
"""
import json
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from delta_hil.app.cli import main
from delta_hil.app.timing import Attribution, Distribution, attribute, dominant_cause
from delta_hil.runtime.telemetry import read_rows


def _timings(n=10):
    """A clean chain: feedback at 1 ms steps, 50 us to the controller, 20 us to wake, 20 us to compute, 50 us back."""
    fb = 1000.0 + np.arange(n) * 1e-3
    ctl = {"t_feedback_rx": fb + 50e-6, "t_wake": fb + 70e-6, "t_sent": fb + 90e-6}
    plant = {"missed": np.zeros(n), "t_feedback": fb, "t_cmd_rx": fb + 140e-6, "t_cmd_read": fb + 150e-6,
             "lateness_s": np.full(n, 5e-6), "latency_s": np.full(n, 150e-6)}
    return plant, ctl


def test_each_miss_is_blamed_on_the_part_of_the_chain_that_made_it_late():
    plant, ctl = _timings()
    plant["missed"][[1, 2, 3, 4, 5]] = 1.0
    ctl["t_wake"][1] += 2e-3  # controller woke 2 ms late
    ctl["t_sent"][1] += 2e-3
    plant["t_cmd_rx"][1] += 2e-3
    plant["t_cmd_read"][1] += 2e-3
    ctl["t_sent"][2] = np.nan  # never answered
    plant["t_cmd_rx"][3] += 1.5e-3  # the command took 1.5 ms on the way
    plant["t_cmd_read"][3] += 1.5e-3
    plant["t_cmd_read"][4] += 1.0e-3  # on time at the socket, the plant read it late
    plant["t_cmd_rx"][5] = plant["t_cmd_read"][5] = np.nan  # sent, never arrived
    found, acc = attribute(plant, ctl, 0.8e-3)
    assert found["misses_by_cause"] == {"controller": 2, "plant": 1, "bus": 2}
    blamed = {int(k): c for c, ticks in acc.miss_ticks.items() for part in ticks for k in part}
    assert [blamed[k] for k in range(1, 6)] == ["controller", "controller", "bus", "plant", "bus"]
    parts = found["components_us"]
    assert parts["feedback_transport"]["p50"] == pytest.approx(50.0, abs=0.5)
    assert parts["plant_pickup"]["p50"] == pytest.approx(10.0, abs=0.5)
    assert dominant_cause(found["misses_by_cause"]) in ("controller", "bus")
    assert dominant_cause({"controller": 0}) is None


def test_the_attribution_of_a_run_in_chunks_equals_one_chunk_and_its_percentiles_are_exact_to_the_bin():
    rng = np.random.default_rng(7)
    plant, ctl = _timings(5000)
    ctl["t_wake"] += rng.lognormal(np.log(30e-6), 0.8, 5000)
    ctl["t_sent"] = ctl["t_wake"] + 20e-6
    plant["missed"][rng.random(5000) < 0.05] = 1.0
    whole, _ = attribute(plant, ctl, 0.2e-3)
    acc = Attribution(5000, 0.2e-3)
    for a in range(0, 5000, 777):
        acc.add(a, {k: v[a:a + 777] for k, v in {**plant, **ctl}.items()})
    assert acc.result() == whole
    assert sum(whole["misses_by_cause"].values()) == int(plant["missed"].sum())
    wake = ctl["t_wake"] - ctl["t_feedback_rx"]
    d = Distribution()
    d.add(wake)
    for q in (50, 99):  # the nearest-rank order statistic, within the bin's half-width
        exact = np.sort(wake)[int(np.ceil(q / 100 * len(wake))) - 1]
        assert d.percentile(q) == pytest.approx(exact, rel=6e-4)
    assert d.percentile(100) == wake.max()
    assert d.n == 5000


#: the stall tests' watchdog: five times shorter than their 500 ms stalls, five times longer than a loaded host's own
WATCHDOG_100_MS = ("--set", "safety.watchdog_s=0.1")


def _run(tmp_path, name, *argv):
    out = tmp_path / name
    code = main(["run", "--out", str(out), "--no-plots", *argv])
    return code, json.loads((out / "report.json").read_text()), out


@pytest.mark.hil
@pytest.mark.slow
def test_a_plant_overrun_slips_its_schedule_and_trips_nothing(tmp_path):
    """The plant stalls 500 ms (five watchdog times): its schedule re-anchors, no command counts as missed for it
    and the watchdog stays armed, because simulated time did not advance while it stood still. The watchdog is
    100 ms, not 20 ms: a loaded machine's own 20 ms stall of the controller would trip it, and that is not what this
    test is about (the controller-stall tests below keep the 20 ms)."""
    code, r, _ = _run(tmp_path, "plant-stall", "--duration", "2", *WATCHDOG_100_MS,
                      "--fault", "stall:node=plant,at=1.0,ms=500")
    t = r["timing"]
    assert r["watchdog"]["trips"] == []
    assert r["status"] == "completed"
    assert code == 0
    assert t["plant_overruns"]["count"] >= 1
    assert t["plant_overruns"]["max_ms"] >= 450
    # the stall's 100 ticks are not the plant's misses (under the old policy they were); the controller's own misses
    # depend on how loaded this machine is and are not what this test is about
    assert t["misses_by_cause"].get("plant", 0) < 50


@pytest.mark.hil
@pytest.mark.slow
def test_a_stalled_controller_still_trips_the_watchdog_and_the_misses_are_its_own(tmp_path, capsys):
    """A 500 ms stall of the controller against a 100 ms watchdog (five times it, as the plant's stall above: a loaded
    machine's own 20 ms stall would trip a 20 ms watchdog before the injected one)."""
    code, r, out = _run(tmp_path, "ctl-stall", "--duration", "2", *WATCHDOG_100_MS,
                        "--fault", "stall:node=controller,at=1.0,ms=500")
    live = capsys.readouterr().err  # warned on stderr while the run went (stdout has the results)
    trip = re.search(r"warning: the plant's watchdog tripped by t = ([\d.]+) s", live)
    assert trip
    assert 1.1 <= float(trip.group(1)) <= 1.3
    assert "warning: " in live.replace(trip.group(0), "")  # and the misses
    assert code == 1
    assert r["status"] == "safe_state"
    assert len(r["watchdog"]["trips"]) == 1
    by = r["timing"]["misses_by_cause"]
    assert dominant_cause(by) == "controller"
    assert by["controller"] >= 100  # at least the watchdog's 100 ticks
    assert (out / "timing.png").stat().st_size > 10_000


@pytest.mark.hil
@pytest.mark.slow
def test_a_controller_back_from_a_long_stop_resynchronises_and_faults_with_the_reason(tmp_path, capsys):
    """Stopped for 0.5 s (five watchdog times): the queued feedback is stale, so the controller answers the current
    tick again instead of staying silent, in its 0 V fault state, and says why. The summary names the controller's
    own stall beside the plant's watchdog trip (the status), and how busy the host was meanwhile."""
    code, r, out = _run(tmp_path, "ctl-stop", "--duration", "2.5", *WATCHDOG_100_MS,
                        "--fault", "stall:node=controller,at=1.0,ms=500")
    summary = capsys.readouterr().out
    ctl = json.loads((out / "controller.json").read_text())
    assert r["status"] == "safe_state"
    assert re.search(r"^controller fault +the controller itself stalled: .* \(feedback_missing\)$", summary, re.M), summary
    assert re.search(r"^host +over [\d.]+ s", summary, re.M), summary
    host = r["host"]
    assert 2.5 <= host["wall_s"] <= r["wall_s"] + 1.0
    assert host["cpu_wait_pct"] is None or 0.0 <= host["cpu_wait_pct"] <= 100.0
    assert ctl["status"] == "fault"
    assert ctl["fault_code"] == "feedback_missing"
    assert "stalled" in ctl["fault"]
    assert "resynchronised" in ctl["fault"]
    assert ctl["ticks"] >= 2400  # it answered to the end of the run, not only up to the stop
    assert ctl["stale_feedback"] < 50


@pytest.mark.hil
@pytest.mark.slow
def test_lockstep_with_a_slow_controller_still_equals_sim(tmp_path):
    """A controller that stops for 0.6 s in the middle (longer than the old 0.25 s command wait): lockstep waits."""
    code, r, out = _run(tmp_path, "slow", "--duration", "1", "--mode", "lockstep",
                        "--fault", "stall:node=controller,at=0.5,ms=600")
    assert code == 0
    assert r["timing"]["missed_commands"] == 0
    assert main(["sim", "--duration", "1", "--out", str(tmp_path / "sim"), "--no-plots"]) == 0
    sim = np.genfromtxt(tmp_path / "sim" / "telemetry.csv", delimiter=",", names=True)
    codes = read_rows(out / "controller.rows")[1]["dac_code"]
    assert np.array_equal(codes, np.column_stack([sim[f"dac_code_{j}_code"] for j in (1, 2, 3)]))


@pytest.mark.hil
@pytest.mark.slow
def test_lockstep_ends_as_a_fault_naming_a_silent_controller(tmp_path):
    code, r, _ = _run(tmp_path, "dead", "--duration", "3", "--mode", "lockstep", "--liveness-timeout", "1",
                      "--fault", "kill:node=controller,at=0.5")
    assert code == 1
    assert r["status"] == "fault"
    assert "controller sent no command" in r["reason"]
    assert "liveness" in r["reason"]
    assert r["timing"]["missed_commands"] == 0  # a silent node is a fault, never "missed ticks"


RT_PROBE = """
import json, os, sys
from delta_hil.system.rt import enter_realtime
os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]} if sys.argv[1] == "one" else os.sched_getaffinity(0))
setup = enter_realtime("controller", 10, lockstep=sys.argv[2] == "lockstep", lock=False)
print(json.dumps({"setup": setup.as_dict(), "policy": os.sched_getscheduler(0)}))
"""


@pytest.mark.parametrize("cpus", ["one", "all"])
def test_lockstep_takes_sched_fifo_only_with_a_cpu_per_node(cpus):
    """In lockstep a FIFO node never waits for the clock: two of them on one CPU would starve the recorder. Real time
    asks for FIFO either way (it may be refused where not permitted, which the setup says)."""
    if cpus == "all" and len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one CPU here")
    got = {}
    for mode in ("lockstep", "realtime"):
        out = subprocess.run([sys.executable, "-c", RT_PROBE, cpus, mode], capture_output=True, text=True, check=True)
        got[mode] = json.loads(out.stdout)
    lock, real = got["lockstep"], got["realtime"]
    if cpus == "one":
        assert lock["setup"]["scheduling"].startswith("normal scheduling (SCHED_FIFO 10 not used in lockstep")
        assert lock["policy"] == os.SCHED_OTHER
        assert lock["setup"]["cpu"].startswith("not pinned")
    else:
        assert lock["setup"]["scheduling"] == real["setup"]["scheduling"]  # the same as real time: FIFO, or refused
        assert lock["setup"]["cpu"] == "pinned to CPU %d" % sorted(os.sched_getaffinity(0))[1]
    assert real["setup"]["scheduling"].startswith(("SCHED_FIFO priority 10", "normal scheduling (SCHED_FIFO 10 refused"))


def test_the_real_time_slot_is_one_runs_at_a_time_and_the_next_says_whom_it_waits_for(tmp_path):
    """Two holders of one slot file (each its own open file, as two processes have): the second waits, says for
    whom, and takes the slot the moment the first gives it back."""
    import threading

    from delta_hil.system.rt import RealtimeSlot

    first, second = RealtimeSlot(tmp_path / "slot"), RealtimeSlot(tmp_path / "slot")
    said: list[str] = []
    assert first.acquire("pid 1, runs/a", said.append)
    assert said == []
    got = threading.Event()
    waiter = threading.Thread(target=lambda: (second.acquire("pid 2, runs/b", said.append), got.set()))
    waiter.start()
    try:
        assert not got.wait(0.3)  # held: it waits
        assert said == ["waiting for the real-time run already on this machine to end (pid 1, runs/a); "
                        "--mode lockstep does not wait"]
    finally:
        first.release()
    assert got.wait(10)
    waiter.join()
    assert (tmp_path / "slot").read_text() == "pid 2, runs/b"
    second.release()


def test_a_killed_holder_frees_the_slot_and_a_foreign_file_is_not_used(tmp_path):
    from delta_hil.system.rt import RealtimeSlot

    slot = tmp_path / "slot"
    pid = os.fork()
    if pid == 0:  # a run that holds the slot and is killed
        try:
            RealtimeSlot(slot).acquire("pid x", lambda _: None)
            os.kill(os.getpid(), 9)
        finally:
            os._exit(1)
    os.waitpid(pid, 0)
    said: list[str] = []
    mine = RealtimeSlot(slot)
    assert mine.acquire("pid y", said.append) and said == []  # no wait: the kernel let go with the process
    mine.release()
    (tmp_path / "elsewhere").write_text("")
    (tmp_path / "link").symlink_to(tmp_path / "elsewhere")
    assert not RealtimeSlot(tmp_path / "link").acquire("pid z", said.append)
    assert said and "running without the machine's real-time slot" in said[-1]


@pytest.mark.hil
@pytest.mark.slow
def test_a_second_real_time_run_waits_for_the_first_instead_of_starving_it(tmp_path, tolerant, capsys):
    """Two real-time runs at once pinned their nodes to the same CPUs at the same SCHED_FIFO priority and tripped
    each other's watchdog (seven runs of eight): the second now starts its nodes after the first's have ended."""
    first = tmp_path / "first"
    proc = subprocess.Popen([sys.executable, "-m", "delta_hil", "run", "--duration", "1.5", "--no-plots", *tolerant,
                             "--out", str(first)], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        rows = first / "plant.rows"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (rows.exists() and rows.stat().st_size > 0):
            time.sleep(0.05)
        second = tmp_path / "second"
        assert main(["run", "--duration", "0.5", "--no-plots", *tolerant, "--out", str(second)]) == 0
        assert proc.wait(timeout=60) == 0
    finally:
        proc.kill()
        proc.wait()
    assert f"waiting for the real-time run already on this machine to end (pid {proc.pid}, {first})" in capsys.readouterr().out
    # the first's plant had written its results before the second made its folder
    assert (first / "plant.json").stat().st_mtime <= (second / "config.toml").stat().st_mtime


def test_the_summary_gives_the_realtime_factor_over_the_ticks_and_over_the_whole_wall_time_and_judges_the_start_up():
    """A lockstep run that printed "15 s, 15000 ticks in 9.31 s wall" beside "realtime factor 2.113" (15 / 9.31 is
    1.61): the factor's row says what it divides by, the ticks' own 7.10 s, and gives the whole run's 1.611 beside
    it; the start-up is judged against its < 2 s target."""
    from delta_hil.app.commands.report import timing_rows

    report = {"duration_s": 15.0, "ticks": 15000, "wall_s": 9.31,
              "timing": {"ticks": 15000, "missed_commands": 0, "realtime_factor": 2.113, "startup_s": 2.21}}
    rows = dict(timing_rows(report))
    assert rows["realtime factor"] == ("2.113 (simulated over the 7.10 s the ticks took; 1.611 over the 9.31 s wall "
                                       "with the start and stop)")
    assert rows["start-up"].endswith("(target < 2 s: NOT MET)")
    report["timing"]["startup_s"] = 1.44
    assert dict(timing_rows(report))["start-up"].endswith("(target < 2 s: met)")


def test_progress_judges_missed_commands_over_a_second_of_ticks_and_gives_lockstep_its_rate(capsys, monkeypatch):
    """A warning of "3 missed commands by t = 0.25 s" on a run that ended at 0.20 %, met: the share so far is judged
    from a second of ticks on, and said to be so far; a lockstep run's progress gives its rate, not missed commands."""
    from types import SimpleNamespace

    from delta_hil.app.launcher import supervise

    tap = SimpleNamespace(sim_time=0.25, missed=3, watchdog="", controller="running")
    progress = supervise.Progress(15.0, 1e-3, realtime=True)
    progress.update(tap)
    assert "missed" not in capsys.readouterr().err
    tap.sim_time, tap.missed = 1.0, 6
    progress.update(tap)
    assert "warning: 6 missed commands in the first 1.00 s (0.60 %): above the 0.5 % target so far" in capsys.readouterr().err
    now = [100.0]
    monkeypatch.setattr(supervise.time, "perf_counter", lambda: now[0])
    lockstep = supervise.Progress(15.0, 1e-3, realtime=False)
    tap.sim_time = 0.5
    lockstep.update(tap)  # the first ticks seen at 100 s
    now[0], tap.sim_time = 106.0, 12.5
    lockstep.update(tap)  # 12 simulated seconds in 6 wall seconds
    line = capsys.readouterr().err.strip()
    assert line == "t =  12.50 s / 15 s, 2.0x real time"


def test_the_summary_names_the_controllers_own_stall_and_blames_the_host_only_when_it_was_loaded():
    """A real-time run on a busy machine ended "safe_state: watchdog tripped" with the controller's
    "feedback_missing", while its log said it had stalled itself: the controller's own fault is a row of its own,
    and the host's share of time with a task waiting for a CPU is given; "try lockstep" only when that share is
    above what a run's own processes make, a target was missed or the run did not complete, and no fault was
    injected to cause it."""
    from delta_hil.app.commands.report import cause_rows
    from delta_hil.system.hostload import LOADED_PCT

    def report(wait_pct, missed, injected=(), mode="realtime"):
        return {"status": "safe_state", "reason": "watchdog tripped at t = 0.405 s", "mode": mode,
                "controller_node": {"fault": "the controller itself stalled: frames waited 30 ms at its socket",
                                    "fault_code": "feedback_missing"},
                "timing": {"ticks": 1000, "missed_commands": missed}, "faults": {"injected": list(injected)},
                "host": {"wall_s": 1.0, "cpu_wait_pct": wait_pct, "steal_s": 0.0, "load_average": 2.9, "cpus": 2}}

    rows = dict(cause_rows(report(LOADED_PCT + 17, 30)))
    assert rows["controller fault"] == "the controller itself stalled: frames waited 30 ms at its socket (feedback_missing)"
    assert rows["host"].startswith("over 1.0 s, some task waited for a CPU 42 % of the time")
    assert rows["host"].endswith("--mode lockstep does not depend on it")
    assert "lockstep" not in dict(cause_rows(report(LOADED_PCT - 13, 30)))["host"]  # what the run itself makes
    assert "lockstep" not in dict(cause_rows(report(LOADED_PCT + 17, 30, injected=[{"spec": "stall"}])))["host"]
    assert "host" not in dict(cause_rows(report(LOADED_PCT + 17, 30, mode="lockstep")))
    completed = report(LOADED_PCT + 17, 2) | {"status": "completed", "reason": None, "controller_node": {}}
    assert cause_rows(completed) == [("host", cause_rows(completed)[0][1])]
    assert "lockstep" not in cause_rows(completed)[0][1]  # 0.2 % missed: the target was met
