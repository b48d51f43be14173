"""Closed-loop runs on the full coupled rig (quantisation, friction, back EMF), asserted against the targets."""
import json
import math

import numpy as np
import pytest

from controller.loop import Controller
from delta_hil.app.cli import main
from delta_hil.app.experiment import simulate, summarise
from delta_hil.app.plots import run_events
from delta_hil.model.params import Config
from plant_emulator.plant import Plant


def run(**controller) -> dict:
    delay = controller.pop("delay_s", 0.01)
    return summarise(simulate(Config().replace(controller=controller, timing={"delay_s": delay})))


def test_paper_settings_meet_the_targets():
    rep = run(law="gpi-smith")
    assert rep["status"] == "completed"
    assert rep["ticks"] == 15000
    tr = rep["tracking"]
    assert tr["window_s"] == [5.0, 15.0]
    assert max(tr["joint_rms_deg"]) <= 0.6
    assert tr["cartesian_rms_mm"] <= 3.0
    assert max(rep["voltage"]["max_abs_v"]) <= 10.0
    assert rep["voltage"]["saturated_fraction"] < 0.01


def test_preview_and_effective_b0_meet_the_targets():
    rep = run(law="gpi-smith", preview=True, b0="effective")
    tr = rep["tracking"]
    assert max(tr["joint_rms_deg"]) <= 0.2
    assert tr["cartesian_rms_mm"] <= 1.0
    # regression margin below the target: with the predictor disabled this run gives 0.99 mm / 0.17 deg
    assert tr["cartesian_rms_mm"] <= 0.6
    assert max(tr["joint_rms_deg"]) <= 0.1


def test_the_predictor_matters(monkeypatch):
    """Breaking the Taylor predictor (psi_hat(t+T) := psi_hat(t)) fails the paper-settings targets."""
    init = Controller.__init__

    def no_prediction(self, *a, **k):
        init(self, *a, **k)
        self.prediction_weights[:] = self.weights_list[0]  # the weights of psi_hat(t + 0)

    monkeypatch.setattr(Controller, "__init__", no_prediction)
    rep = run(law="gpi-smith")
    assert rep["tracking"]["cartesian_rms_mm"] > 3.0 or max(rep["tracking"]["joint_rms_deg"]) > 0.6


def test_an_unstable_run_ends_diverged_not_with_an_exception():
    rep = run(law="gpi-smith", delay_s=0.1)
    assert rep["status"] == "diverged"
    assert 0 < rep["ended_at_s"] < 15
    assert rep["reason"]
    assert rep["ticks"] < 15000


def test_nan_or_missing_feedback_latches_a_zero_volt_fault():
    ctl = Controller(Config(), 1.0)
    plant = Plant(Config())
    for _ in range(50):
        codes = ctl.step_counts(plant.step_codes(ctl.step_counts(plant.counts)))
    assert codes != (0, 0, 0)
    assert ctl.step([0.0, math.nan, 0.0]) == (0, 0, 0)
    assert "non-finite" in ctl.fault
    assert ctl.step(list(plant.theta)) == (0, 0, 0)  # latched
    assert all(np.isfinite(ctl.v_cmd))
    assert ctl.v_applied == (0.0, 0.0, 0.0)
    ctl.reset()
    assert ctl.fault is None
    ctl.step_counts(plant.counts)
    assert ctl.step_counts(None) == (0, 0, 0)
    assert "missing" in ctl.fault


def test_observer_is_fed_the_limited_command_the_plant_applies():
    """With 4 V rails the arms cannot be held: the commands saturate, the observer sees 4 V, not more."""
    cfg = Config().replace(amplifier={"rail_v": 4.0}, timing={"delay_s": 0.01})
    ctl, plant = Controller(cfg, 1.0), Plant(cfg)
    d = ctl.d
    applied_ctl, applied_plant, cmd = [], [], []
    for _ in range(300):
        codes = ctl.step_counts(plant.counts)
        applied_ctl.append(ctl.v_applied)
        cmd.append(ctl.v_cmd)
        plant.step_codes(codes)
        applied_plant.append(plant.v_applied)
        # what the observer is fed this tick: the controller's own history, delayed by T
        fed = ctl.observer_input[:3]
        assert np.allclose(fed, applied_plant[-1])
    assert np.max(np.abs(cmd)) > 4.0  # the law asked for more
    assert np.max(np.abs(applied_ctl)) <= 4.0 + 1e-9
    assert np.allclose(np.array(applied_ctl)[: -d], np.array(applied_plant)[d:])


@pytest.mark.slow
def test_sim_command_writes_the_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["sim", "--duration", "2", "--out", str(out), "--controller", "adrc", "--delay-ms", "5"]) == 0
    rep = json.loads((out / "report.json").read_text())
    for key in ("status", "mode", "controller", "delay_ms", "duration_s", "ticks", "wall_s", "tracking", "voltage"):
        assert key in rep
    assert rep["controller"] == "adrc"
    assert rep["delay_ms"] == 5
    assert rep["ticks"] == 2000
    assert len(rep["tracking"]["joint_rms_deg"]) == 3
    assert len(rep["voltage"]["max_abs_v"]) == 3
    header = (out / "telemetry.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "t_s"
    assert "theta_ref_1_deg" in header
    assert "psi_pred_3_rad_s2" in header
    assert "p_true_z_mm" in header
    assert len((out / "telemetry.csv").read_text().splitlines()) == 2001
    for fig in ("fig4_cartesian", "fig5_joints", "fig6_voltages", "fig7_disturbance"):
        assert (out / f"{fig}.png").stat().st_size > 10_000
    assert "Cartesian RMS" in capsys.readouterr().out


@pytest.mark.parametrize("argv, words", [
    (["sim", "--delay-ms", "10.5"], "--delay-ms"),
    (["sim", "--delay-ms", "-3"], "--delay-ms"),
    (["sim", "--controller", "lqr"], "--controller"),
    (["sim", "--duration", "-1"], "--duration"),
    (["sim", "--config", "/nonexistent.toml"], "does not exist"),
    (["frobnicate"], "invalid choice"),
])
def test_bad_command_lines_give_one_line_and_exit_2(argv, words, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert words in err
    assert "\n" not in err
    assert "Traceback" not in err


def test_every_time_plot_marks_the_trips_a_conflict_and_an_early_end():
    report = {"status": "safe_state", "ended_at_s": 3.0, "duration_s": 3.0,
              "watchdog": {"trips": [{"tripped_at_s": 1.02}, {"tripped_at_s": 2.5}]},
              "id_conflict": {"plant": {"at_s": 1.5, "reason": "x"}, "controller": None}}
    assert run_events(report) == [(1.02, "watchdog trip"), (2.5, "watchdog trip"), (1.5, "ID conflict")]  # went on to its end
    stopped = {"status": "aborted", "ended_at_s": 0.8, "duration_s": 3.0}
    assert run_events(stopped) == [(0.8, "aborted")]
    assert run_events({"status": "completed"}) == []


def _run_with_joint1_counter_held_from(cfg: Config, frozen_at: int, ticks: int) -> tuple[Controller, int | None]:
    """In-process closed loop whose joint-1 counter stops at tick ``frozen_at``; the controller and its trip tick."""
    ctl, plant = Controller(cfg, ticks * cfg.timing.sample_time_s), Plant(cfg)
    held = None
    for k in range(ticks):
        counts = plant.counts
        if k >= frozen_at:
            held = counts[0] if held is None else held
            counts = (held, counts[1], counts[2])
        plant.step_codes(ctl.step_counts(counts))
        if ctl.fault is not None:
            return ctl, k
    return ctl, None


def test_a_stuck_encoder_is_the_controllers_fault_no_sooner_than_its_time_and_soon_after():
    """Joint 1's counter stops at 1.6 s, as the trajectory starts to move: the arm moves on, the controller sees it
    still and its command winds away. The check cannot trip before the input delay plus safety.stuck_time_s after
    the counter stopped (before that the joint moved), and it trips well before the arm is far off."""
    cfg = Config()
    ctl, k = _run_with_joint1_counter_held_from(cfg, 1600, 3000)
    assert k is not None
    assert ctl.fault_code == "encoder_stuck"
    assert ctl.fault.startswith("joint 1 did not move")
    assert 1600 + ctl.d + 100 - 1 <= k <= 1600 + 300
    assert ctl.codes == (0, 0, 0)
    off, k_off = _run_with_joint1_counter_held_from(cfg.replace(safety={"stuck_time_s": 0.0}), 1600, 3000)
    assert off.fault_code != "encoder_stuck"  # the check, and only the check, named it


def test_the_stuck_encoder_defaults_sit_far_below_the_motion_the_rig_model_gives_their_effort():
    """safety.stuck_effort_v more on joint 1, from rest at the start pose, for the input delay plus
    safety.stuck_time_s: the rig's joint moves by five times safety.stuck_motion_rad and more against the same run
    without it (a healthy joint cannot meet the check's condition)."""
    cfg = Config()
    sp, d = cfg.safety, round(cfg.timing.delay_s / cfg.timing.sample_time_s)
    moved = []
    for extra in (0.0, sp.stuck_effort_v):
        plant = Plant(cfg)
        for _ in range(d + round(sp.stuck_time_s / cfg.timing.sample_time_s)):
            plant.step_volts([extra, 0.0, 0.0])
        moved.append(plant.theta[0])
    assert abs(moved[1] - moved[0]) > 5 * sp.stuck_motion_rad


def test_sim_json_to_stdout_is_the_report_it_wrote_and_stderr_says_where(tmp_path, capsys):
    import json

    out = tmp_path / "sim"
    assert main(["sim", "--duration", "0.3", "--out", str(out), "--no-plots", "--json", "-"]) == 0
    said, err = capsys.readouterr()
    printed = json.loads(said)
    assert printed == json.loads((out / "report.json").read_text())
    assert printed["ticks"] == 300
    assert err.strip().splitlines()[-1] == f"written: {out}/"
