"""The rig's payload schedule (``robot.payload_steps``): a pick at t is the same rig as one that always carried it
from t on, in sim and over the bus, and bad schedules are refused with one line."""
import json

import numpy as np
import pytest

from delta_hil.app.cli import main
from delta_hil.app.experiment import simulate
from delta_hil.core.params import Config, ConfigError
from delta_hil.core.telemetry import read_rows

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
    codes tick for tick, and the report records the rig's schedule (the controller's model has none)."""
    rig = tmp_path / "rig.toml"
    rig.write_text("[robot]\npayload_steps = [[0.5, 0.3], [1.2, -0.1]]\n")
    args = ["--duration", "1.5", "--no-plots", "--plant-config", str(rig)]
    assert main(["sim", *args, "--out", str(tmp_path / "sim")]) == 0
    assert main(["run", *args, "--mode", "lockstep", "--bus", "loopback", "--out", str(tmp_path / "hil")]) == 0
    sim = np.genfromtxt(tmp_path / "sim" / "telemetry.csv", delimiter=",", names=True)
    _, hil = read_rows(tmp_path / "hil" / "controller.rows")
    assert np.array_equal(hil["dac_code"], np.column_stack([sim[f"dac_code_{j}_code"] for j in (1, 2, 3)]))
    report = json.loads((tmp_path / "hil" / "report.json").read_text())
    assert report["plant_config"]["config"]["robot"]["payload_steps"] == [[0.5, 0.3], [1.2, -0.1]]
    assert report["config"]["robot"]["payload_steps"] == []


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
