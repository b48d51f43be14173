"""Model mismatch (--plant-config): the plant is a rig that differs from the controller's nominal model."""
import json

import numpy as np
import pytest

from controller.loop import Controller
from delta_hil.app.cli import main
from delta_hil.app.experiment import simulate
from delta_hil.model.params import Config, ConfigError, load_plant_overlay, plant_config
from delta_hil.runtime.telemetry import read_rows
from plant_emulator.plant import Plant

#: a heavier platform, twice the friction, five times the inductance and a delay two samples longer than known
RIG = {"robot": {"m_p": 0.215 * 1.5}, "drive": {"coulomb": 0.06, "stribeck_peak": 0.10, "viscous": 0.02, "L": 5e-3},
       "timing": {"delay_s": 0.012}}
SECONDS = 2.0


def _by_hand(cfg: Config, rig: Config, seconds: float) -> np.ndarray:
    """A second formulation of the closed loop: the controller on the nominal model, the plant on the rig's."""
    ctl, plant = Controller(cfg, seconds), Plant(rig)
    codes = []
    for _ in range(int(round(seconds / cfg.timing.sample_time_s))):
        c = ctl.step_counts(plant.counts)
        codes.append(c)
        plant.step_checked(c)
    return np.array(codes)


@pytest.mark.parametrize("law", ["gpi-smith", "adrc", "pd"])
def test_each_law_against_a_rig_that_differs_from_its_model(law):
    cfg = Config().replace(controller={"law": law})
    rig = plant_config(cfg, RIG)
    assert rig.robot.m_p == pytest.approx(0.3225)
    assert rig.timing.delay_samples == 12
    assert cfg.timing.delay_samples == 10
    nominal, mismatched = simulate(cfg, SECONDS), simulate(cfg, SECONDS, RIG)
    codes = mismatched.telemetry.data["dac_code"]
    assert np.array_equal(codes, _by_hand(cfg, rig, SECONDS))  # the overlay reaches the plant and only the plant
    assert mismatched.extra["b0"] == nominal.extra["b0"]  # the controller's model is the nominal one
    assert not np.array_equal(codes, nominal.telemetry.data["dac_code"])  # and the rig is not


def test_a_plant_overlay_may_change_the_rigs_physics_only(tmp_path, capsys):
    with pytest.raises(ConfigError, match=r"\[safety\] cannot differ between plant and controller; accepted: \[robot\]"):
        plant_config(Config(), {"safety": {"watchdog_s": 0.05}})
    with pytest.raises(ConfigError, match=r"timing\.sample_time_s cannot differ .* accepted in \[timing\]: delay_s, substeps"):
        plant_config(Config(), {"timing": {"sample_time_s": 2e-3}})
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot]\nm_p = -1\n")
    with pytest.raises(ConfigError, match=rf"plant configuration {bad}: robot\.m_p"):
        load_plant_overlay(bad, Config())
    for text, words in (("[daq]\nencoder_lines = 500\n", "[daq] cannot differ"), ("[robot]\nmass = 1\n", "unknown key robot.mass"),
                        ("[timing]\ndelay_s = 20.0\n", "timing.delay_s")):
        bad.write_text(text)
        assert main(["sim", "--plant-config", str(bad), "--duration", "0.1", "--out", str(tmp_path / "x"), "--overwrite"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
        assert words in err[0], err


@pytest.mark.hil
@pytest.mark.slow
def test_a_lockstep_run_with_a_plant_overlay_equals_sim_and_reports_both(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text("[robot]\nm_p = 0.3225\n[drive]\ncoulomb = 0.06\nstribeck_peak = 0.10\nviscous = 0.02\nL = 0.005\n"
                   "[timing]\ndelay_s = 0.012\n")
    assert load_plant_overlay(rig, Config()) == RIG
    for cmd in ("sim", "run"):
        extra = ["--mode", "lockstep", "--bus", "loopback"] if cmd == "run" else []  # loopback: the plant runs ahead
        assert main([cmd, *extra, "--plant-config", str(rig), "--duration", str(SECONDS), "--out", str(tmp_path / cmd),
                     "--no-plots"]) == 0
    ran = read_rows(tmp_path / "run" / "controller.rows")[1]["dac_code"]
    assert np.array_equal(ran, simulate(Config(), SECONDS, RIG).telemetry.data["dac_code"])  # tick for tick
    for cmd in ("sim", "run"):
        r = json.loads((tmp_path / cmd / "report.json").read_text())
        assert r["delay_ms"] == 10
        assert r["plant_config"]["delay_ms"] == 12
        assert r["plant_config"]["overlay"] == RIG
        if cmd == "run":  # the plant ran ahead of the commands by its own delay, not the controller's
            assert r["timing"]["lookahead"] == {"limit": 12, "max": 12}
        assert r["config"]["robot"]["m_p"] == 0.215
        assert r["plant_config"]["config"]["robot"]["m_p"] == 0.3225
    assert "m_p = 0.3225" in (tmp_path / "run" / "plant_config.toml").read_text()
    assert "m_p = 0.215" in (tmp_path / "run" / "config.toml").read_text()
