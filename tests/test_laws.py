"""Laws as strategies: the registry, a user's law from a package of its own, in sim and over the loopback bus."""
import json
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from controller.laws import ControlLaw
from controller.registry import BUILTIN_LAWS, law_names, resolve_law
from delta_hil.app.cli import main
from delta_hil.model.params import Config, ConfigError
from delta_hil.bus.protocol import Codec, choices, load_database
from delta_hil.runtime.telemetry import read_rows

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "my_adrc.py"


@pytest.fixture
def user_law(tmp_path, monkeypatch):
    """examples/my_adrc.py installed as the distribution 'my-laws' (package my_laws, entry point my-adrc)."""
    site = tmp_path / "site"
    (site / "my_laws").mkdir(parents=True)
    (site / "my_laws" / "__init__.py").write_text(EXAMPLE.read_text())
    dist = site / "my_laws-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-laws\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[delta_hil.laws]\nmy-adrc = my_laws:MyADRC\n")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("PYTHONPATH", str(site))  # the node processes see it too
    yield site
    sys.modules.pop("my_laws", None)


def test_the_registry_supplies_the_names_and_the_dbc_table_has_each():
    table = choices(load_database(), "ControllerStatus", "Law")
    assert list(BUILTIN_LAWS) == ["gpi-smith", "adrc", "pd", "gpi-predictor"]
    assert law_names()[:4] == list(BUILTIN_LAWS)
    for name, target in BUILTIN_LAWS.items():
        cls = resolve_law(name)
        assert cls.name == name
        assert f"{cls.__module__}:{cls.__qualname__}" == target
        assert cls.dbc_name in table
    assert ControlLaw.dbc_name == "custom"
    assert "custom" in table


@pytest.mark.parametrize("spec, words", [
    ("lqr", "unknown law 'lqr'"), ("no_such_module:Law", "cannot load"), ("json:dumps", "not a subclass"),
])
def test_bad_laws_are_refused_naming_what_is_accepted(spec, words):
    with pytest.raises(ConfigError, match=words) as err:
        resolve_law(spec)
    assert "controller.law" in str(err.value)


def test_the_readme_shows_the_example_law_verbatim():
    code = EXAMPLE.read_text()
    body = code[code.index("from controller.laws"):].strip().splitlines()
    as_code_block = "\n".join(("    " + line) if line else "" for line in body)
    assert as_code_block in (ROOT / "README.md").read_text()
    assert len(body) <= 30


@pytest.mark.slow
def test_a_user_law_registered_by_entry_point_equals_the_builtin_it_reimplements(user_law, tmp_path):
    """examples/my_adrc.py is ADRC written again from the paper's equations, outside the package: run through the
    entry point it must give the built-in adrc's DAC codes tick for tick (a second formulation of the same law)."""
    assert "my-adrc" in law_names()
    for law in ("my-adrc", "adrc"):
        assert main(["sim", "--controller", law, "--duration", "6", "--out", str(tmp_path / law), "--no-plots"]) == 0
    mine, builtin = (np.genfromtxt(tmp_path / law / "telemetry.csv", delimiter=",", names=True) for law in ("my-adrc", "adrc"))
    for j in (1, 2, 3):
        assert np.array_equal(mine[f"dac_code_{j}_code"], builtin[f"dac_code_{j}_code"])
    assert json.loads((tmp_path / "my-adrc" / "report.json").read_text())["controller"] == "my-adrc"


@pytest.mark.hil
@pytest.mark.slow
def test_a_user_law_runs_over_the_loopback_bus_and_equals_sim(user_law, tmp_path):
    args = ["--controller", "my_laws:MyADRC", "--duration", "1", "--no-plots"]
    assert main(["sim", *args, "--out", str(tmp_path / "sim")]) == 0
    assert main(["run", *args, "--mode", "lockstep", "--bus", "loopback", "--out", str(tmp_path / "hil")]) == 0
    sim = np.genfromtxt(tmp_path / "sim" / "telemetry.csv", delimiter=",", names=True)
    _, hil = read_rows(tmp_path / "hil" / "controller.rows")
    codes_sim = np.column_stack([sim[f"dac_code_{j}_code"] for j in (1, 2, 3)])
    assert np.array_equal(hil["dac_code"], codes_sim)  # tick for tick, the same DAC codes
    codec = Codec()
    laws = {str(got[1]["Law"]) for f in can.BLFReader(str(tmp_path / "hil" / "bus.blf"))
            if (got := codec.decode(f)) and got[0] == "ControllerStatus"}
    assert laws == {"custom"}


class _Broken(ControlLaw):
    """A user's law that fails at tick 50 in the way ``how`` says."""

    name = "broken"
    how = "raise"

    def volts(self, k, theta, est):
        if k < 50:
            return [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        if self.how == "raise":
            raise RuntimeError("division by zero in my law")
        if self.how in ("nan", "inf"):
            return [float(self.how), 0.0, 0.0], [0.0, 0.0, 0.0]
        return [1.0, 2.0], [0.0, 0.0]


@pytest.mark.parametrize("how, words", [("raise", "RuntimeError: division by zero in my law"),
                                        ("nan", "commanded volts that are not finite at tick 50"),
                                        ("shape", "returned 2 volts and 2 psi values")])
def test_a_law_that_fails_is_the_controllers_fault_not_a_crash(how, words, monkeypatch):
    """The run ends as a controller fault at the tick it failed, 0 V from then on, with the law and tick named."""
    from delta_hil.app.experiment import simulate

    monkeypatch.setattr(_Broken, "how", how)
    monkeypatch.setitem(BUILTIN_LAWS, "broken", f"{__name__}:_Broken")
    run = simulate(Config().replace(controller={"law": "broken"}), 0.2)
    assert str(run.status) == "fault"
    assert run.ended_at_s == pytest.approx(0.05)
    assert words in run.reason
    assert "tick 50" in run.reason
    assert "broken" in run.reason
    codes = run.telemetry.data["dac_code"]
    assert np.all(codes[50] == 0)


@pytest.mark.parametrize("how", ["nan", "inf"])
def test_the_report_counts_a_non_finite_command_and_its_figures_stay_finite(how, monkeypatch):
    """The tick a law returned NaN or inf is one of the report's ticks, named as non-finite, and its command is on
    record; it was not clipped to the rail (0 V went out), and the maximum volts are those of the finite commands,
    which a law at rest keeps at 0 V."""
    from delta_hil.app.experiment import simulate, summarise

    monkeypatch.setattr(_Broken, "how", how)
    monkeypatch.setitem(BUILTIN_LAWS, "broken", f"{__name__}:_Broken")
    run = simulate(Config().replace(controller={"law": "broken"}), 0.2)
    v = summarise(run)["voltage"]
    assert v["non_finite_ticks"] == 1
    assert v["max_abs_v"] == [0.0, 0.0, 0.0]
    assert v["saturated_fraction"] == 0.0
    assert str(run.telemetry.data["v_cmd"][50, 0]) == how
    assert f"({how}, 0.0, 0.0)" in run.reason
    assert np.all(run.telemetry.data["v_applied"][50] == 0)


def test_the_registry_imports_a_law_only_when_it_is_chosen():
    """Like python-can's interface table: listing the laws imports none of their modules."""
    import subprocess

    code = ("import sys; from controller.registry import law_names, resolve_law; law_names(); "
            "assert 'controller.predictor' not in sys.modules; resolve_law('gpi-predictor'); "
            "assert 'controller.predictor' in sys.modules")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


class _Inspector(ControlLaw):
    """A law that keeps what it was given and holds 0 V."""

    name = "inspector"

    def volts(self, k, theta, est):
        return [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]


def test_a_law_sees_the_documented_context_and_not_the_controller(monkeypatch):
    """The law's context has exactly the fields docs/laws.md's table lists, with the controller's values, and none
    of the loop's state (a law cannot come to depend on it)."""
    import dataclasses
    import re

    from controller.laws import LawContext
    from controller.loop import Controller

    monkeypatch.setitem(BUILTIN_LAWS, "inspector", f"{__name__}:_Inspector")
    cfg = Config().replace(controller={"law": "inspector"})
    ctl = Controller(cfg, 0.1)
    ctx = ctl.law.ctx
    assert type(ctx) is LawContext
    doc = (ROOT / "docs" / "laws.md").read_text().split("| field | what |", 1)[1].split("\n\n", 1)[0]
    documented = {name for cell in re.findall(r"^\| ([^|]+) \|", doc, re.M) for name in re.findall(r"`(\w+)`", cell)}
    assert documented == {f.name for f in dataclasses.fields(LawContext)}
    assert ctx.k0 == tuple(ctl.k0)
    assert ctx.b0 == tuple(ctl.b0)
    assert ctx.d == cfg.timing.delay_samples
    assert ctx.theta_start == ctl.reference.row(0)[0]
    assert ctx.config is cfg
    assert not hasattr(ctx, "loop")
    with pytest.raises(dataclasses.FrozenInstanceError):
        ctx.d = 0


@pytest.mark.hil
def test_the_controller_node_alone_takes_controller_as_run_and_sim_do(tmp_path, forked, monkeypatch, capsys):
    """``python -m controller`` is what drives the real robot, and it took no ``--controller``: a law of one's own
    needed a configuration file. It takes the option as ``sim`` and ``run`` do (the same names, ``module:Class``),
    records the law it ran, and a law it cannot load is one line, exit 2, before any frame."""
    from controller.node import main as controller_main
    from plant_emulator.node import main as plant_main

    monkeypatch.syspath_prepend(str(EXAMPLE.parent))
    assert controller_main(["--controller", "no_such_module:Law", "--bus", "loopback", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("controller: error: --controller: cannot load 'no_such_module:Law'"), err
    channel = f"239.255.74.1:{45461}"
    common = ["-i", "udp_loopback", "-c", channel, "--mode", "lockstep", "--duration", "0.3", "--start-timeout", "120"]
    plant = forked(plant_main, [*common, "--out", str(tmp_path / "plant")], tmp_path / "plant.log")
    ctl = forked(controller_main, [*common, "--controller", "my_adrc:MyADRC", "--out", str(tmp_path / "controller")],
                 tmp_path / "controller.log")
    assert ctl.wait(timeout=300) == 0, (tmp_path / "controller.log").read_text()
    assert plant.wait(timeout=300) == 0, (tmp_path / "plant.log").read_text()
    result = json.loads((tmp_path / "controller" / "controller.json").read_text())
    assert result["status"] == "completed"
    assert result["law"] == "my_adrc:MyADRC"  # as it was named
