"""The rig's payload schedule (``robot.payload_steps``): a pick at t is the same rig as one that always carried it
from t on, in sim and over the bus, and bad schedules are refused with one line."""
import json

import numpy as np
import pytest

from delta_hil.app.cli import main
from delta_hil.app.experiment import simulate
from delta_hil.model.params import Config, ConfigError
from delta_hil.runtime.telemetry import read_rows

BASE = Config()


def _run(robot: dict, seconds: float = 2.0):
    r = simulate(BASE.replace(robot=robot), seconds)
    return r.telemetry.data["dac_code"], r.telemetry.data["theta_true"]


def test_a_payload_from_the_start_is_a_heavier_platform():
    """A step of 0.3 kg at t = 0 gives, sample for sample, the rig whose platform mass is 0.3 kg more."""
    codes, theta = _run({"payload_steps": [[0.0, 0.3]]})
    codes_heavy, theta_heavy = _run({"m_p": BASE.robot.m_p + 0.3})
    assert np.array_equal(codes, codes_heavy)
    assert np.array_equal(theta, theta_heavy)


def test_a_pick_at_one_second_changes_the_rig_from_that_sample_on():
    """Before 1 s the rig is the nominal one to the last bit; the sample that starts at 1.0 s is the first with the
    load (the state after it, row 1001, differs); a pick and its place later, the arms return to tracking."""
    codes, theta = _run({"payload_steps": [[1.0, 0.3]]})
    codes0, theta0 = _run({})
    assert np.array_equal(theta[:1001], theta0[:1001])
    assert np.array_equal(codes[:1001], codes0[:1001])
    assert not np.array_equal(theta[1001], theta0[1001])
    r = simulate(BASE.replace(robot={"payload_steps": [[1.0, 0.3], [1.5, -0.3]]}), 3.0)
    assert str(r.status) == "completed"


def test_lockstep_with_a_payload_on_the_plant_alone_equals_sim(tmp_path):
    """--plant-config carries the schedule to the plant node alone: lockstep over the loopback bus gives sim's DAC
    codes tick for tick with gpi-predictor estimating payload and friction, both reports carry the same estimates,
    and the report records the rig's schedule (the controller's model has none)."""
    rig = tmp_path / "rig.toml"
    rig.write_text("[robot]\npayload_steps = [[0.5, 0.3], [1.2, -0.1]]\n")
    args = ["--duration", "1.5", "--no-plots", "--plant-config", str(rig), "--controller", "gpi-predictor", "--delay-ms",
            "50", "--set", "predictor.estimate_payload=true", "--set", "predictor.estimate_friction=true"]
    assert main(["sim", *args, "--out", str(tmp_path / "sim")]) == 0
    assert main(["run", *args, "--mode", "lockstep", "--bus", "loopback", "--out", str(tmp_path / "hil")]) == 0
    sim = np.genfromtxt(tmp_path / "sim" / "telemetry.csv", delimiter=",", names=True)
    _, hil = read_rows(tmp_path / "hil" / "controller.rows")
    assert np.array_equal(hil["dac_code"], np.column_stack([sim[f"dac_code_{j}_code"] for j in (1, 2, 3)]))
    # the node's telemetry carries the estimates as sim's does (to the CSV's 9 digits)
    sim_est = np.column_stack([sim[n] for n in ("payload_hat_kg", "friction_scale_error_hat", "estimate_at_bound")])
    assert np.allclose(hil["estimate"], sim_est, rtol=1e-8, atol=1e-12)
    report = json.loads((tmp_path / "hil" / "report.json").read_text())
    assert report["plant_config"]["config"]["robot"]["payload_steps"] == [[0.5, 0.3], [1.2, -0.1]]
    assert report["config"]["robot"]["payload_steps"] == []
    sim_report = json.loads((tmp_path / "sim" / "report.json").read_text())
    assert report["estimates"] == sim_report["estimates"]
    assert report["estimates"]["payload_kg"] > 0.05  # it saw the pick


@pytest.mark.parametrize("steps, words", [
    ([[2.0, 0.3], [1.0, -0.3]], "times must increase"),
    ([[1.0, -0.5]], "would make the platform"),
    ([[1.0, 0.3, 4.0]], "list of [time, added mass] pairs"),
    ([0.3], "list of [time, added mass] pairs"),
    ([[-1.0, 0.3]], "time must be a finite number >= 0"),
    ([[1.0, float("nan")]], "added mass must be a finite number"),
])
def test_a_bad_schedule_is_refused_naming_it(steps, words):
    with pytest.raises(ConfigError, match="robot.payload_steps") as bad:
        BASE.replace(robot={"payload_steps": steps})
    assert words in str(bad.value)


def test_a_bad_schedule_on_the_command_line_is_one_line(capsys):
    assert main(["sim", "--set", "robot.payload_steps=[[1.0, -0.5]]", "--no-plots"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "robot.payload_steps" in err[0]


PREDICTOR = BASE.replace(controller={"law": "gpi-predictor"}, timing={"delay_s": 0.05})
BOTH = {"estimate_payload": True, "estimate_friction": True}


def _study(settings: dict, overlay: dict | None = None):
    """gpi-predictor at 50 ms over the 15 s experiment: its report, the Cartesian RMS over 10-15 s [mm] and the
    telemetry's estimate columns (payload, friction scale error, held at a bound)."""
    from delta_hil.app.experiment import summarise

    run = simulate(PREDICTOR.replace(predictor=settings), None, overlay)
    rep = summarise(run)
    e = np.linalg.norm(run.telemetry.data["p_true"] - run.telemetry.data["p_ref"], axis=1) * 1e3
    return rep, float(np.sqrt(np.mean(e[10000:15000] ** 2))), run.telemetry["estimate"]


@pytest.mark.slow
def test_estimation_leaves_a_rig_that_matches_the_model_as_it_was():
    """On the nominal rig the estimates stay within 5 % of the truth (0 kg added, friction x1), the tracking within
    10 % of the law without them, and no tick saturates or holds an estimate at a bound."""
    off, _, off_est = _study({})
    on, _, _ = _study(BOTH)
    assert str(on["status"]) == "completed"
    assert abs(on["estimates"]["payload_kg"]) <= 0.05 * BASE.robot.m_p
    assert on["estimates"]["friction_scale"] == pytest.approx(1.0, rel=0.05)
    assert on["tracking"]["cartesian_rms_mm"] <= 1.1 * off["tracking"]["cartesian_rms_mm"]
    assert on["voltage"]["saturated_fraction"] == 0.0
    assert on["estimates"]["clamped_ticks"] == 0
    assert "estimates" not in off
    assert np.isnan(off_est).all()  # no estimate made: none in the telemetry either


@pytest.mark.slow
def test_a_pick_of_0_3_kg_is_learnt_and_tracked_again():
    """+0.3 kg at 8 s: by the end the estimate is within 5 % of 0.3 kg and the tracking over 10-15 s is back
    under 0.2 mm (the issue's target); without the estimate it is far above."""
    step = {"robot": {"payload_steps": [[8.0, 0.3]]}}
    _, rms_off, _ = _study({}, step)
    on, rms_on, est = _study(BOTH, step)
    assert on["estimates"]["payload_kg"] == pytest.approx(0.3, rel=0.05)
    assert rms_on <= 0.2
    assert rms_off > 2 * rms_on
    # the telemetry: its last row is the report's estimate; its per-tick flag counts what the kernel's counter
    # counts, and every span it was held at a bound starts after the pick
    assert est[-1, 0] == pytest.approx(on["estimates"]["payload_kg"], abs=1e-6)
    assert 1.0 + est[-1, 1] == pytest.approx(on["estimates"]["friction_scale"], abs=1e-6)
    held = on["estimates"]["at_bound"]
    assert held["ticks"] == on["estimates"]["clamped_ticks"] == int((est[:, 2] == 1.0).sum()) > 0
    assert all(8.0 < a < b <= 15.0 for a, b in held["first_spans_s"])
    assert held["spans"] == len(held["first_spans_s"])


@pytest.mark.slow
def test_twice_the_friction_is_learnt_by_its_scale():
    """A rig with twice the model's friction (Coulomb, Stribeck, viscous): the friction scale's estimate comes out
    well above 1 (1.5 .. 2.5; the reference's velocity stands in for the joints' own, so it is biased low), and the
    tracking is better than with the payload alone estimated by more than a third."""
    d = BASE.drive
    rig = {"drive": {"coulomb": 2 * d.coulomb, "stribeck_peak": 2 * d.stribeck_peak, "viscous": 2 * d.viscous}}
    payload_only, _, payload_est = _study({"estimate_payload": True}, rig)
    both, _, _ = _study(BOTH, rig)
    assert 1.5 <= both["estimates"]["friction_scale"] <= 2.5
    assert "friction_scale" not in payload_only["estimates"]
    assert np.isnan(payload_est[:, 1]).all() and np.isfinite(payload_est[:, 0]).all()
    assert both["tracking"]["cartesian_rms_mm"] < 0.66 * payload_only["tracking"]["cartesian_rms_mm"]


@pytest.mark.parametrize("settings, words", [
    ({"payload_min_kg": 0.1}, "must bracket 0"),
    ({"payload_max_kg": -0.1}, "must bracket 0"),
    ({"estimate_payload": True, "input_map": "scalar"}, "needs input_map = matrix-reference"),
    ({"payload_memory_s": 0.0}, "predictor.payload_memory_s"),
    ({"friction_scale_min": 1.5}, "must bracket 1"),
    ({"estimate_friction": True}, "needs estimate_payload = true"),
])
def test_bad_estimation_settings_are_refused_naming_them(settings, words):
    with pytest.raises(ConfigError, match="predictor.") as bad:
        BASE.replace(predictor=settings)
    assert words in str(bad.value)
