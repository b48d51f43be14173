import dataclasses
import math
import subprocess
import sys

import pytest

from delta_hil.model.params import Config, ConfigError, DriveParams, RobotParams, load_config


def test_defaults_are_the_papers_values(cfg):
    assert (cfg.robot.a, cfg.robot.b, cfg.robot.r, cfg.robot.h) == (0.25, 0.50, 0.10, 0.045)
    assert (cfg.robot.m_a, cfg.robot.m_b, cfg.robot.m_p) == (0.168, 0.3, 0.215)
    assert (cfg.drive.K1, cfg.drive.Ra, cfg.drive.K2, cfg.drive.N) == (0.0724, 2.983, 0.0687, 16.0)
    assert cfg.timing.sample_time_s == 1e-3
    assert cfg.timing.delay_samples == 10
    assert cfg.daq.dac_lsb_v == pytest.approx(20 / 2**14)
    # b0 of the paper's eq. (16): N K1 / (Ra (m_a/3 + m_b) a^2) = 17.45 rad/s^2/V
    assert cfg.drive.N * cfg.drive.K1 / (cfg.drive.Ra * cfg.robot.I_a) == pytest.approx(17.45, abs=0.01)


def test_toml_round_trip(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text("[drive]\nL = 2e-3\n[timing]\ndelay_s = 0.02\n[robot]\narm_angles_deg = [0, 120, 240]\n")
    cfg = load_config(path)
    assert cfg.drive.L == 2e-3
    assert cfg.timing.delay_samples == 20
    assert cfg.robot.phi[1] == pytest.approx(2 * math.pi / 3)


@pytest.mark.parametrize(
    "text, key",
    [
        ("[drive]\nLL = 1\n", "drive.LL"),
        ("[motor]\nL = 1\n", "[motor]"),
        ("[drive]\nRa = 0\n", "drive.Ra"),
        ("[robot]\nm_b = -0.3\n", "robot.m_b"),
        ("[robot]\nm_b = 'heavy'\n", "robot.m_b"),
        ("[robot]\nb = 0.05\n", "robot.b"),
        ("[daq]\ndac_bits = 14.5\n", "daq.dac_bits"),
        ("[daq]\ndecoding = 3\n", "daq.decoding"),
        ("[daq]\nencoder_location = 'wrist'\n", "daq.encoder_location"),
        ("[timing]\ndelay_s = 0.0105\n", "timing.delay_s"),
        ("[drive]\neta = 1.5\n", "drive.eta"),
        ("[trajectory]\nstart_m = [0, 0]\n", "trajectory.start_m"),
        ("[drive]\nRa = nan\n", "drive.Ra"),
        ("[drive]\nRa = inf\n", "drive.Ra"),
    ],
)
def test_bad_values_name_the_key(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert key in str(info.value)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("text, key, span", [
    ("[robot]\nm_p = 1e308\n", "robot.m_p", "[0, 100] kg"),  # made the dynamics singular, without the key
    ("[timing]\nsample_time_s = 1e-9\n", "timing.sample_time_s", "[1e-05, 0.1] s"),  # a run that never ended
    ("[drive]\nL = 1e-30\n", "drive.L", "[1e-07, 10] H"),
    ("[controller]\nomega_o = [20, 1e9, 20]\n", "controller.omega_o", "[0.001, 10000] rad/s"),
    ("[daq]\ndac_range_v = 1000\n", "daq.dac_range_v", "[0.1, 100] V"),  # its span sat inside its doc string
])
def test_a_value_no_rig_has_is_refused_naming_the_key_and_the_span(tmp_path, text, key, span):
    path = tmp_path / "absurd.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert key in str(info.value)
    assert span in str(info.value)
    assert "\n" not in str(info.value)


def test_every_default_lies_inside_its_span():
    for section in dataclasses.fields(Config()):
        values = getattr(Config(), section.name)
        for f in dataclasses.fields(values):
            span = f.metadata.get("span")
            if span is not None:
                v = getattr(values, f.name)
                assert all(span[0] <= x <= span[1] for x in (v if isinstance(v, tuple) else (v,))), f"{section.name}.{f.name}"


def test_unreadable_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "corrupt.toml"
    bad.write_text("[drive\nL=")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_direct_construction_is_validated():
    with pytest.raises(ConfigError, match="drive.stribeck_peak"):
        DriveParams(coulomb=0.1, stribeck_peak=0.05)
    with pytest.raises(ConfigError, match="robot.g"):
        RobotParams(g=True)
    with pytest.raises(ConfigError, match="unknown key timing.dt"):
        Config().replace(timing={"dt": 1})


@pytest.mark.parametrize("watchdog", [0.0004, 0.0205])
def test_a_watchdog_that_is_not_a_whole_number_of_samples_is_refused_naming_the_key(watchdog):
    """0.4 ms used to round to 0 ticks and disable the watchdog without a word."""
    with pytest.raises(ConfigError, match=r"safety\.watchdog_s must be 0 \(off\) or a positive whole number of samples"):
        Config().replace(safety={"watchdog_s": watchdog})
    assert Config().replace(safety={"watchdog_s": 0.0}).safety.watchdog_s == 0.0
    assert Config().replace(safety={"watchdog_s": 0.003}).safety.watchdog_s == 0.003


def test_a_watchdog_as_long_as_the_command_tick_wrap_is_refused_by_the_run_and_by_the_plant(tmp_path, capsys):
    """Command k carries k mod 2**len(Command.Tick) (the DBC's 10 bits: 1024 samples). A command held on the way for a
    whole wrap would pass for the current tick unless the watchdog, shorter than the wrap, has tripped first."""
    from delta_hil.app.cli import main
    from delta_hil.bus.protocol import ProtocolError, check_config_against_dbc, load_database, signal_wrap
    db = load_database()
    wrap = signal_wrap(db, "Command", "Tick")
    assert wrap == 1 << db.get_message_by_name("Command").get_signal_by_name("Tick").length == 1024
    Ts = Config().timing.sample_time_s
    check_config_against_dbc(Config().replace(safety={"watchdog_s": (wrap - 1) * Ts}), db)  # the longest accepted
    with pytest.raises(ProtocolError, match=r"safety\.watchdog_s = 1\.024 s is not below the Command tick's wrap"):
        check_config_against_dbc(Config().replace(safety={"watchdog_s": wrap * Ts}), db)
    cfg = tmp_path / "wd.toml"
    cfg.write_text("[safety]\nwatchdog_s = 2.0\n")
    assert main(["run", "--config", str(cfg), "--duration", "1", "--out", str(tmp_path / "run")]) == 2
    assert not (tmp_path / "run").exists()  # refused before anything started
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "accepted: 0 (off) to 1.023 s" in err[0]
    node = subprocess.run([sys.executable, "-m", "plant_emulator", "--bus", "loopback", "--config", str(cfg),
                           "--out", str(tmp_path / "p")], capture_output=True, text=True, timeout=60)
    assert node.returncode == 2
    assert "Command tick's wrap" in node.stderr
    assert "Traceback" not in node.stderr


def test_a_config_with_a_byte_order_mark_is_named_as_such(tmp_path):
    from delta_hil.model.params import ConfigError, read_toml
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf[controller]\nlaw = \"pd\"\n")
    with pytest.raises(ConfigError, match="byte-order mark"):
        read_toml(path, "configuration")
    path.write_bytes(b"[controller]\nlaw = \"pd\"\n")
    assert read_toml(path, "configuration") == {"controller": {"law": "pd"}}


def test_a_free_text_setting_of_another_type_says_it_must_be_a_string():
    from delta_hil.model.params import Config, ConfigError
    with pytest.raises(ConfigError, match=r"^controller.law must be a string, got 1$"):
        Config().replace(controller={"law": 1})
