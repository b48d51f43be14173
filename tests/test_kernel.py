"""The numeric kernel: the compiled build gives the interpreted source's floats, a batch of rigs gives each rig's own
run, and a kernel that cannot be loaded is a one-line notice, not a failure.

The interpreted source is the reference (:func:`delta_hil.system.compiled.load`): the same file, run by CPython. Where
the compiled build is missing these tests fail, unless DELTA_HIL_COMPILED=0 says it is meant to be."""
from __future__ import annotations

import dataclasses
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from delta_hil.system import compiled
from delta_hil.model.params import Config
from plant_emulator.plant import Plant, step_plants

INTERPRETED = compiled.load(False)


@pytest.fixture(scope="module")
def built():
    """The compiled kernel; a missing build is a failure (the README's install compiles it)."""
    if not compiled.compiled:
        if os.environ.get(compiled.ENV) == "0":
            pytest.skip(f"{compiled.ENV}=0: the compiled kernel is not used in this run")
        pytest.fail(f"the compiled kernel is missing ({compiled.why_interpreted}); pip install -e . builds it")
    return compiled.kernel


def _random_drive(seed: int, n: int):
    """Random DAC codes over the full range (the arms hit their stops), with disables and re-enables between."""
    rng = np.random.default_rng(seed)
    for k in range(n):
        yield k, tuple(int(c) for c in rng.integers(-8191, 8192, 3)), k % 97 == 5


def test_compiled_rig_is_the_interpreted_rig_bit_for_bit(built):
    """3000 random samples that drive the joints into their stops again and again, with the FIFO flushed by
    disables: the same state (every float), the same counters, stops and endings in both builds."""
    a, b = Plant(kernel=built), Plant(kernel=INTERPRETED)
    assert type(a.rig).__module__ != type(b.rig).__module__
    stops = limits = 0
    for k, codes, flush in _random_drive(3, 3000):
        if flush:
            for p in (a, b):
                p.disable()
                p.enable()
        ended = a.step_checked(codes)
        assert ended == b.step_checked(codes), f"sample {k}"
        assert dataclasses.astuple(a.state()) == dataclasses.astuple(b.state()), f"sample {k}"
        assert a.stop_hit == b.stop_hit
        assert a.max_drift_m == b.max_drift_m
        stops += bool(a.stop_hit)
        limits += ended is not None
    assert stops > 100
    assert limits > 100  # the stops' branch was met, many times


def test_the_kernels_model_functions_agree_on_random_states(built):
    """FK, the velocity terms, the rigid-body rhs and the drives, one by one, on random states: equal floats."""
    from delta_hil.model.dynamics import DeltaDynamics
    from plant_emulator.drive import Drive

    rng = np.random.default_rng(0)
    dc, di = DeltaDynamics(kernel=built), DeltaDynamics(kernel=INTERPRETED)
    mc, mi = Drive(kernel=built), Drive(kernel=INTERPRETED)
    checked = 0
    for _ in range(500):
        th, w, tau = tuple(rng.uniform(-0.6, 0.9, 3)), tuple(rng.normal(0, 3, 3)), tuple(rng.normal(0, 2, 3))
        p = di.geometry.fk(th)
        assert dc.geometry.fk(th) == p
        assert dc.geometry.velocity_terms(th, w, p) == di.geometry.velocity_terms(th, w, p)
        assert dc.rhs(th, w, p, tau, (0.1, -0.2, 0.3)) == di.rhs(th, w, p, tau, (0.1, -0.2, 0.3))
        assert dc.bias(th, w, p) == di.bias(th, w, p)
        assert mc.torques((0.3, -0.1, 0.2), th, w) == mi.torques((0.3, -0.1, 0.2), th, w)
        checked += 1
    assert checked == 500


def _rig_config(k: int) -> Config:
    """Rig k of a batch: its own payload, friction, inductance and real delay."""
    return Config().replace(robot={"m_p": 0.215 * (1.0 + 0.1 * k)},
                            drive={"coulomb": 0.03 * (0.5 + 0.3 * k), "viscous": 0.01 * (1 + k), "L": 1e-3 * (0.7 + 0.2 * k)},
                            timing={"delay_s": (8 + 2 * k) * 1e-3})


class Fragile(Plant):
    """A rig whose constraint-drift limit is tight enough for a kick to end it (the default is 1e-6 m)."""

    DRIFT_LIMIT_M = 1e-11


@pytest.mark.parametrize("kernel", ["compiled", "interpreted"])
def test_a_batch_of_rigs_is_each_rig_run_alone(kernel, request):
    """Four rigs with their own parameters in one kernel call per sample: each ends in exactly the state it has when
    stepped alone; a rig that diverges mid-batch keeps its status and state and leaves the others untouched."""
    k = request.getfixturevalue("built") if kernel == "compiled" else INTERPRETED
    n = 4
    batch = [(Fragile if r == 2 else Plant)(_rig_config(r), kernel=k) for r in range(n)]
    alone = [Plant(_rig_config(r), kernel=k) for r in range(n)]
    status = np.zeros(n, dtype=np.int32)
    rng = np.random.default_rng(7)
    broke = None
    for s in range(1500):
        codes = rng.integers(2500, 5500, (n, 3)).astype(np.int64)  # about the 4.8 V that hold the arms up
        if s == 700:  # rig 2 is thrown at 30 rad/s: its drift check must end it, and it alone
            batch[2].preset(omega=(30.0, -30.0, 30.0))
        bad = step_plants(batch, codes, status)
        if bad and broke is None:
            broke = s
        for r in range(n):
            if r == 2 and s >= 700:
                continue
            alone[r].step_codes(tuple(int(c) for c in codes[r]))
            assert dataclasses.astuple(batch[r].state()) == dataclasses.astuple(alone[r].state()), f"rig {r}, sample {s}"
    assert broke == 700
    assert status[2] != 0
    assert list(status[[0, 1, 3]]) == [0, 0, 0]
    assert status[2] == k.STATUS["drift"]
    assert "constraint drift" in str(batch[2].diverged(int(status[2])))
    assert "at t = 0.701 s" in str(batch[2].diverged(int(status[2])))
    assert batch[2].tick == 701  # not advanced after it diverged
    assert {p.delay_samples for p in batch} == {8, 10, 12, 14}


def test_preset_refuses_what_it_cannot_hold():
    plant = Plant()
    for kwargs, match in [({"codes": (1, 2)}, "3 DAC codes"), ({"codes": (0, 0, 9000)}, "outside"),
                          ({"current": (1.0, 2.0)}, "3 finite"), ({"omega": (0.0, float("inf"), 0.0)}, "3 finite")]:
        with pytest.raises(ValueError, match=match):
            plant.preset(**kwargs)


BLOCK = """
import sys
class Block:  # the extensions cannot be loaded, as on a platform they were not built for
    def find_spec(self, name, path=None, target=None):
        if name in ("delta_hil.model.kernel", "controller.tick"):
            raise ImportError("blocked by the test")
sys.meta_path.insert(0, Block())
"""


def _python(code: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env={**os.environ, **(env or {})})


def test_a_kernel_that_cannot_be_loaded_is_one_line_and_the_run_goes_on(tmp_path):
    """No traceback: ``delta-hil sim`` says in one line that it runs interpreted and how to fix it, and completes."""
    run = _python(BLOCK + f"from delta_hil.app.cli import main; sys.exit(main(['sim', '--duration', '0.3', '--no-plots', "
                          f"'--out', {str(tmp_path / 'run')!r}]))", {compiled.ENV: "1"})
    assert run.returncode == 0, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1
    assert (("compiled kernel is not available (delta_hil.model.kernel: ImportError: blocked by the test; "
                                "controller.tick: ImportError: blocked by the test)") in lines[0])
    assert "running it interpreted" in lines[0]
    assert f"{compiled.ENV}=0" in lines[0]
    assert "Traceback" not in run.stderr
    assert (tmp_path / "run" / "report.json").exists()


EXTENSIONS = compiled.EXTENSIONS


def test_setup_builds_the_extensions_the_package_loads():
    import re

    setup = (Path(__file__).resolve().parent.parent / "setup.py").read_text()
    built = re.search(r"for name in \(([^)]*)\)", setup)
    assert built and tuple(re.findall(r'"([\w.]+)"', built.group(1))) == EXTENSIONS


def _copy_of_the_package(tmp_path: Path, name: str) -> Path:
    """The installed packages copied under tmp_path (sources, extensions and their build records), with the extension
    of module ``name``; fails when the build left no record beside it."""
    import controller
    import delta_hil
    import plant_emulator

    for package in (delta_hil, controller, plant_emulator):
        shutil.copytree(Path(package.__path__[0]), tmp_path / package.__name__,
                        ignore=shutil.ignore_patterns("*.c", "__pycache__"))
    so = Path(importlib.util.find_spec(name).origin)
    assert so.with_name(so.name + compiled.RECORD).exists(), f"the build wrote no record beside {so}"
    return tmp_path / so.relative_to(Path(delta_hil.__path__[0]).parent)


def _choose_in(root: Path, name: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-P", "-c", f"from delta_hil.system.compiled import choose, interpreted; "
                           f"m = choose({name!r}); print(m.COMPILED); print(interpreted[{name!r}])"],
                          capture_output=True, text=True, timeout=120, cwd=root,
                          env={**os.environ, "PYTHONPATH": str(root), compiled.ENV: "1"})


@pytest.mark.parametrize("name", EXTENSIONS)
@pytest.mark.parametrize("damage", ["cut short", "no record", "intact"])
def test_an_extension_that_is_not_its_builds_file_is_not_loaded(built, tmp_path, name, damage):
    """A compiled module cut short (a full disk, an interrupted copy) is mapped by the dynamic loader, which ends the
    process with SIGBUS: it is detected before it is loaded and the source runs, with the reason. The hub cimports
    the wire: a damaged wire keeps the compiled hub from loading too."""
    so = _copy_of_the_package(tmp_path, "delta_hil.bus.emulated.wire" if name == "delta_hil.bus.emulated.server" and damage == "cut short" else name)
    if damage == "cut short":
        os.truncate(so, 4096)
    elif damage == "no record":
        so.with_name(so.name + compiled.RECORD).unlink()
    run = _choose_in(tmp_path, name)
    assert run.returncode == 0, run.stderr
    loaded, why = run.stdout.splitlines()
    if damage == "intact":
        assert (loaded, why) == ("True", "")
    else:
        assert loaded == "False"
        assert str(so) in why
        assert ("not the file its build wrote (4096 bytes" if damage == "cut short" else "has no readable build record") in why


def test_sim_with_a_kernel_cut_short_says_so_in_one_line_and_completes(built, tmp_path):
    so = _copy_of_the_package(tmp_path, "delta_hil.model.kernel")
    os.truncate(so, 4096)
    run = subprocess.run([sys.executable, "-P", "-m", "delta_hil.app.cli", "sim", "--duration", "0.3", "--no-plots",
                          "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=300, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(tmp_path), compiled.ENV: "1"})
    assert run.returncode == 0, run.stderr
    assert run.stderr.count("\n") == 1 and "cut short or replaced; rebuild it" in run.stderr, run.stderr
    assert (tmp_path / "run" / "report.json").exists()


def test_the_environment_variable_chooses_the_interpreted_kernel_quietly():
    run = _python("from delta_hil.system import compiled; print(compiled.compiled, repr(compiled.notice()), compiled.why_interpreted)",
                  {compiled.ENV: "0"})
    assert run.stdout.split() == ["False", "''", f"{compiled.ENV}=0"], run.stdout + run.stderr


#: a rig that differs from the controller's model (--plant-config): payload, friction, inductance, real delay
RIG = {"robot": {"m_p": 0.215 * 1.4, "payload_steps": [[8.0, 0.3]]}, "drive": {"coulomb": 0.05, "viscous": 0.015, "L": 1.3e-3}, "timing": {"delay_s": 0.011}}


INTERPRETED_RUN = """
import json, sys
import numpy as np
from delta_hil.app.experiment import simulate, summarise
from delta_hil.model.params import Config
from delta_hil.system import compiled
from controller.fast import tick
assert not compiled.compiled and not tick.COMPILED
law, overlay, out, settings = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3], json.loads(sys.argv[4])
run = simulate(Config().replace(controller={"law": law}, **settings), None, overlay)
rep = summarise(run)
np.savez(out, dac=run.telemetry.data["dac_code"], theta=run.telemetry.data["theta_true"])
print(json.dumps({"tracking": rep["tracking"], "voltage": rep["voltage"]}))
"""


@pytest.mark.slow
@pytest.mark.parametrize("overlay", [None, RIG], ids=["nominal", "plant-config"])
@pytest.mark.parametrize("law, settings", [("gpi-smith", {}), ("adrc", {}), ("pd", {}), ("gpi-predictor", {}),
                                           ("gpi-predictor", {"predictor": {"estimate_payload": True, "estimate_friction": True}})],
                         ids=["gpi-smith", "adrc", "pd", "gpi-predictor", "gpi-predictor-payload"])
def test_the_15_s_experiment_gives_the_same_dac_codes_compiled_and_interpreted(built, law, settings, overlay, tmp_path):
    """The paper's whole experiment, every built-in law (gpi-predictor also with its payload estimate), with and
    without a rig that differs from the model: the compiled kernels (rig and controller tick, this process) and
    their interpreted sources (DELTA_HIL_COMPILED=0, another process) give the same DAC codes tick for tick, the
    same true motion and the same figures."""
    import json

    from controller.fast import tick
    from delta_hil.app.experiment import simulate, summarise

    assert tick.COMPILED
    ran = subprocess.run(
        [sys.executable, "-c", INTERPRETED_RUN, law, json.dumps(overlay), str(tmp_path / "run.npz"), json.dumps(settings)],
        capture_output=True, text=True, timeout=600, env={**os.environ, compiled.ENV: "0"})
    assert ran.returncode == 0, ran.stderr
    other = np.load(tmp_path / "run.npz")
    run = simulate(Config().replace(controller={"law": law}, **settings), None, overlay)
    assert run.telemetry.n == 15000
    assert str(run.status) == "completed"
    assert np.array_equal(run.telemetry.data["dac_code"], other["dac"])
    assert np.array_equal(run.telemetry.data["theta_true"], other["theta"])
    rep = summarise(run)
    assert json.loads(ran.stdout) == {"tracking": rep["tracking"], "voltage": rep["voltage"]}


def _python_loop(cfg: Config, duration: float | None, overlay: dict | None):
    """The same run through the simulator's Python loop (the loop a law in Python runs through)."""
    from controller.loop import Controller
    from delta_hil.app import experiment
    from delta_hil.model.params import plant_config
    from delta_hil.runtime.telemetry import Telemetry

    ctl, plant = Controller(cfg, duration), Plant(plant_config(cfg, overlay))
    ticks = int(round(ctl.duration_s / ctl.Ts))
    result = experiment.RunResult(cfg, Telemetry(ticks, ctl.Ts))
    experiment._run_python(ctl, plant, ticks, result.telemetry, result, None)
    return result


@pytest.mark.parametrize("case, cfg, duration, overlay, status", [
    ("paper", Config(), None, None, "completed"),
    ("predictor on a rig unlike its model", Config().replace(controller={"law": "gpi-predictor"}, timing={"delay_s": 0.05}),
     None, {**RIG, "timing": {"delay_s": 0.051}}, "completed"),
    ("pd", Config().replace(controller={"law": "pd"}), 3.0, None, "completed"),
    ("a fault: encoder steps faster than the limit", Config().replace(safety={"max_joint_speed_rad_s": 0.05}), 2.0, None, "fault"),
    ("diverged: 4 V rails cannot hold the arms", Config().replace(amplifier={"rail_v": 4.0}), 3.0, None, "diverged"),
])
def test_the_compiled_closed_loop_is_the_python_loop(built, case, cfg, duration, overlay, status):
    """simulate's compiled loop (one call a run) and its Python loop: every telemetry group of every row, how the
    run ended, when, and in which words."""
    from delta_hil.app.experiment import simulate

    fast, slow = simulate(cfg, duration, overlay), _python_loop(cfg, duration, overlay)
    assert str(fast.status) == status == str(slow.status), (fast.reason, slow.reason)
    assert (fast.reason, fast.ended_at_s) == (slow.reason, slow.ended_at_s)
    assert fast.telemetry.n == slow.telemetry.n
    for g, rows in slow.telemetry.data.items():
        assert np.array_equal(fast.telemetry.data[g], rows, equal_nan=True), g


@pytest.mark.parametrize("law", ["gpi-smith", "adrc", "pd", "gpi-predictor"])
def test_a_kernel_law_given_row_tuples_is_the_kernel_law_reading_the_table(law):
    """A run longer than one reference chunk hands the kernel its rows tick by tick (Loop.tick) instead of the
    table's arrays (Loop.tick_table): the same DAC codes. Preview on, so gpi-smith reads row k + d too."""
    from controller.loop import Controller

    cfg = Config().replace(controller={"law": law, "preview": law == "gpi-smith"})
    table, rows = Controller(cfg, 3.0), Controller(cfg, 3.0)
    assert table.table is not None
    rows.table = None  # as for a long run: Controller._step hands the kernel the row tuples
    plants = Plant(cfg), Plant(cfg)
    for k in range(3000):
        a, b = table.step_counts(plants[0].counts), rows.step_counts(plants[1].counts)
        assert a == b, f"tick {k}"
        plants[0].step_codes(a)
        plants[1].step_codes(b)
    assert table.v_cmd == rows.v_cmd
    assert max(abs(v) for v in table.v_cmd) > 1.0  # it was driving the rig
