"""The gpi-predictor law: its input map, its prediction on a perfect model, T = 0, the bus, the published figures."""
import json

import numpy as np
import pytest

from controller.loop import Controller
from delta_hil.app.cli import main
from delta_hil.app.experiment import simulate
from delta_hil.model.dynamics import DeltaDynamics, friction_torque
from delta_hil.model.params import Config
from delta_hil.runtime.telemetry import read_rows

LAW = Config().replace(controller={"law": "gpi-predictor"})
SHORT = {"hold_s": 0.2, "line_s": 1.0, "ramp_s": 1.0}


def _nominal(cfg: Config):
    d = cfg.drive
    return DeltaDynamics(cfg.robot, rotor_inertia=d.N**2 * d.J_m), d.eta * d.N * d.K1 / d.Ra, d.K2 * d.N


def test_the_input_map_gives_the_nominal_model_the_commanded_accelerations():
    """v = K2 N w* + (M u + tau_bias + tau_fric) / kt, applied to the nominal rigid-body model at the reference state
    (its forward dynamics, not the law's bias terms), accelerates the joints by exactly u."""
    ctl = Controller(LAW, 3.0)
    dyn, kt, emf = _nominal(LAW)
    rng = np.random.default_rng(3)
    for k in (0, 900, 1700, 2600):  # hold, line, circle start, circle
        th, w, _, _ = ctl.reference.row(k)
        cols = ctl.reference.columns(k)  # what the law's kernel reads: M (9), M^-1 (9), the volts offset (3)
        M, off = np.reshape(cols[0:9], (3, 3)), cols[18:21]
        u = rng.normal(0.0, 20.0, 3)
        v = np.asarray(off) + np.asarray(M) @ u / kt
        tau = [kt * (v[j] - emf * w[j]) - friction_torque(LAW.drive, w[j]) for j in range(3)]
        acc, _ = dyn.accelerations(th, w, tau)
        assert np.max(np.abs(acc - u)) < 1e-9 * max(1.0, np.max(np.abs(u)))


@pytest.mark.parametrize("form", ["reanchored", "smith"])
@pytest.mark.parametrize("delay_ms", [0, 10, 37])
def test_on_a_perfect_model_the_prediction_is_the_true_future_state(delay_ms, form):
    """The plant is the law's own model without damping: theta'' = u_app, u_app what the nominal model makes of the
    volts the DAC really sent (exact ZOH). The observer then knows the state exactly and the re-anchored
    prediction over the d - 1 inputs already sent is the state d samples later, to rounding, and so is the Smith
    form's forward model corrected by the estimate; with T = 0 the command just computed is what the observer
    must be fed for that to hold."""
    cfg = LAW.replace(timing={"delay_s": delay_ms * 1e-3}, predictor={"damping": False, "form": form}, trajectory=SHORT)
    ctl = Controller(cfg, 3.0)
    d, Ts = ctl.d, ctl.Ts
    dyn, kt, emf = _nominal(cfg)
    th, om = np.array(ctl.theta_start), np.zeros(3)
    fifo = [0.0 * th] * d
    predicted, true = {}, []
    for k in range(3000):
        true.append(th.copy())
        ctl.step(th)
        predicted[k + d] = np.array(ctl.law.predicted[:3])
        fifo.append(np.array(ctl.v_applied))
        v = fifo.pop(0)
        r_th, r_w, _, r_p = ctl.reference.row(k)
        M, bias = dyn.bias(r_th, r_w, r_p)
        u = np.linalg.solve(np.array(M), [kt * (v[j] - emf * r_w[j]) - bias[j] - friction_torque(cfg.drive, r_w[j])
                                          for j in range(3)])
        th, om = th + Ts * om + 0.5 * Ts**2 * u, om + Ts * u
    true = np.array(true)
    moved = np.max(np.abs(true - true[0]))
    assert moved > 0.3
    err = max(np.max(np.abs(predicted[k] - true[k])) for k in range(d, 3000))
    assert err < 1e-9 * moved, err


@pytest.mark.slow
@pytest.mark.parametrize("delay_ms, rms_mm, joint_deg", [(20, 0.1, 0.015), (50, 0.2, 0.03), (100, 0.3, 0.05)])
def test_it_meets_the_published_targets_on_the_paper_experiment(delay_ms, rms_mm, joint_deg):
    """The issue's targets on the constant-speed circle (measured 0.080 / 0.127 / 0.220 mm), no saturation and
    |V| <= 10 V after the first 0.5 s."""
    r = simulate(LAW.replace(timing={"delay_s": delay_ms * 1e-3}))
    from delta_hil.app.experiment import summarise
    rep = summarise(r)
    assert rep["status"] == "completed"
    assert rep["tracking"]["cartesian_rms_mm"] <= rms_mm
    assert max(rep["tracking"]["joint_rms_deg"]) <= joint_deg
    v = r.telemetry.data["v_cmd"][500:]
    assert np.max(np.abs(v)) <= 10.0
    assert rep["voltage"]["saturated_fraction"] == 0.0


@pytest.mark.hil
@pytest.mark.slow
def test_over_the_loopback_bus_in_lockstep_it_equals_sim_tick_for_tick(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--mode", "lockstep", "--controller", "gpi-predictor", "--delay-ms", "50", "--duration", "2",
                 "--out", str(out), "--no-plots"]) == 0
    codes = read_rows(out / "controller.rows")[1]["dac_code"]
    cfg = LAW.replace(timing={"delay_s": 0.05})
    assert np.array_equal(codes, simulate(cfg, 2.0).telemetry.data["dac_code"])
    assert json.loads((out / "report.json").read_text())["controller"] == "gpi-predictor"


def test_an_ablation_row_from_the_command_line_is_the_configured_one(tmp_path):
    """``--set predictor.KEY=VALUE`` gives the run of that configuration: the same DAC codes as ``simulate`` of it."""
    out = tmp_path / "row"
    assert main(["sim", "--controller", "gpi-predictor", "--delay-ms", "20", "--duration", "1", "--no-plots",
                 "--set", "predictor.input_map=scalar", "--set", "predictor.feedforward=false", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["config"]["predictor"]["input_map"] == "scalar"
    assert report["config"]["predictor"]["feedforward"] is False
    cfg = LAW.replace(timing={"delay_s": 0.02}, predictor={"input_map": "scalar", "feedforward": False})
    default = simulate(LAW.replace(timing={"delay_s": 0.02}), 1.0).telemetry.data["dac_code"]
    row = simulate(cfg, 1.0).telemetry.data["dac_code"]
    written = np.loadtxt(out / "telemetry.csv", delimiter=",", skiprows=1,
                         usecols=[_column(out, f"dac_code_{j}_code") for j in (1, 2, 3)])
    assert np.array_equal(written, row)
    assert not np.array_equal(row, default)  # the options did change the law


def _column(out, name: str) -> int:
    return (out / "telemetry.csv").read_text().split("\n", 1)[0].split(",").index(name)


@pytest.mark.parametrize("argv, words", [
    (["--controller", "gpi-predictor", "--b0", "effective"], "controller.b0 = 'effective' does not apply to --controller gpi-predictor"),
    (["--controller", "gpi-predictor", "--preview"], "controller.preview = True does not apply"),
    (["--controller", "gpi-predictor", "--set", "controller.omega_c=[9,9,9]"], "its input map, observer and gains are in [predictor]"),
    (["--controller", "gpi-smith", "--set", "predictor.damping=false"], "predictor.damping = False does not apply to --controller gpi-smith"),
    (["--controller", "adrc", "--preview"], "adrc has no predictor"),
    (["--set", "predictor.form=ahead"], "predictor.form must be one of reanchored, smith"),
    (["--set", "predictor.omega_c"], "a setting is section.key=value"),
    (["--set", "nosuch.key=1"], "unknown section [nosuch]"),
])
def test_settings_a_law_does_not_read_and_bad_settings_are_refused_with_one_line(argv, words, capsys, tmp_path):
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(tmp_path / "x"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err
    assert "\n" not in err
    assert "Traceback" not in err
    assert not (tmp_path / "x").exists()
