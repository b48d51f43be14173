"""The code's own rules: imports only downward (import-linter), ruff and mypy clean, the DBC inside the wheel."""
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("delta_hil", "controller", "plant_emulator", "dbc")


def _tool(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


def _copy_tree(dst: Path) -> Path:
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, dst / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, dst / name)
    return dst


def _lint_imports(cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([_tool("lint-imports"), "--no-cache"], cwd=cwd, capture_output=True, text=True,
                          env={"PYTHONPATH": str(cwd), "PATH": "/usr/bin:/bin"}, timeout=120)


def test_the_layer_contract_holds():
    r = _lint_imports(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "3 kept, 0 broken" in r.stdout


#: imports each module named on its command line in a child forked from this interpreter, which has imported only
#: the third-party libraries (no project module: their order cannot hide a cycle of the project's), and prints one
#: line for each module whose import failed
_FORKED_IMPORTS = """
import importlib, os, sys, traceback
for lib in ("numpy", "scipy.signal", "scipy.linalg", "cantools", "can"):
    importlib.import_module(lib)
assert not [m for m in sys.modules if m.split(".")[0] in ("delta_hil", "controller", "plant_emulator")]
for module in sys.argv[1:]:
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        try:
            importlib.import_module(module)
        except BaseException:
            os.write(w, (module + ": " + traceback.format_exc().strip().splitlines()[-1]).encode())
            os._exit(1)
        os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as fh:
        why = fh.read().decode()
    _, status = os.waitpid(pid, 0)
    if status:
        print(why or f"{module}: exit status {status}", flush=True)
"""


def test_every_module_imports_first_in_a_fresh_interpreter():
    """No import cycle that only an order of imports hides: each module of the packages, imported alone in a
    fresh interpreter (a law's module, as docs/laws.md has users import it, used to fail this way). Each is a child
    forked from an interpreter that has imported the third-party libraries only, two such parents at once."""
    modules = sorted(".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
                     for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py") if p.name != "__main__.py")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    parents = [subprocess.Popen([sys.executable, "-c", _FORKED_IMPORTS, *modules[i::2]], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=env) for i in range(2)]
    failed = []
    for proc in parents:
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        failed += out.splitlines()
    assert len(modules) > 40, failed
    assert not failed, failed


@pytest.mark.parametrize("module, upward", [
    ("delta_hil/runtime/clock.py", "from delta_hil.app import cli"),  # core importing the application
    ("delta_hil/bus/protocol.py", "import controller.laws"),  # core importing a node
    ("controller/observer.py", "import plant_emulator.plant"),  # one node importing the other
    ("plant_emulator/drive.py", "from delta_hil.app.experiment import simulate"),  # a node importing the application
    ("delta_hil/model/params.py", "import delta_hil.bus.protocol"),  # the model importing the bus side
    ("delta_hil/system/stats.py", "import delta_hil.model.params"),  # the OS helpers importing the model
    ("delta_hil/bus/emulated/client.py", "import delta_hil.bus.loopback"),  # the emulated bus beyond its own needs
])
def test_the_contract_fails_on_a_deliberate_upward_import(tmp_path, module, upward):
    tree = _copy_tree(tmp_path)
    path = tree / module
    path.write_text(path.read_text() + f"\n{upward}  # noqa: E402,F401\n")
    r = _lint_imports(tree)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "BROKEN" in r.stdout, r.stdout + r.stderr
    assert module.replace("/", ".").removesuffix(".py") in r.stdout  # the report names the offending module


@pytest.mark.parametrize("module, cycle, pair", [
    ("delta_hil/app/signals.py", "from delta_hil.app import cli", ("signals", "cli")),  # the console entry's old circle
    ("delta_hil/runtime/faults.py", "from delta_hil.runtime import node", ("faults", "node")),  # a function-level one too
])
def test_the_contract_fails_on_a_deliberate_import_cycle(tmp_path, module, cycle, pair):
    tree = _copy_tree(tmp_path)
    path = tree / module
    indent = "def _cycle() -> None:\n    " if "faults" in module else ""
    path.write_text(path.read_text() + f"\n\n{indent}{cycle}  # noqa: E402,F401\n")
    r = _lint_imports(tree)
    assert r.returncode == 1, r.stdout + r.stderr
    package = ".".join(module.split("/")[:-1])
    assert f"No cycles are allowed in {package}." in r.stdout, r.stdout
    a, b = pair  # the report names the dependencies whose removal breaks the circle: one of this pair's, either way
    assert f".{a} -> .{b}" in r.stdout or f".{b} -> .{a}" in r.stdout, r.stdout


@pytest.mark.slow
def test_ruff_and_mypy_are_clean():
    ruff = subprocess.run([_tool("ruff"), "check"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert ruff.returncode == 0, ruff.stdout + ruff.stderr
    mypy = subprocess.run([_tool("mypy")], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert mypy.returncode == 0, mypy.stdout + mypy.stderr


@pytest.mark.slow
def test_the_wheel_ships_the_dbc_and_the_type_marker(tmp_path):
    """A normal install must find the protocol: the wheel holds dbc/delta_hil.dbc as delta_hil/dbc/delta_hil.dbc."""
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path),
                    str(_copy_tree(tmp_path / "src"))], check=True, capture_output=True, timeout=600)
    wheel = next(tmp_path.glob("delta_hil-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "delta_hil/dbc/delta_hil.dbc" in names
    assert "delta_hil/py.typed" in names
    shipped = zipfile.ZipFile(wheel).read("delta_hil/dbc/delta_hil.dbc")
    assert shipped == (ROOT / "dbc" / "delta_hil.dbc").read_bytes()  # the file people edit is the file that ships
    sources = {str(f.relative_to(ROOT)) for pkg in PACKAGES[:-1] for f in (ROOT / pkg).rglob("*.py")}
    assert sources - names == set()  # every module of the tree ships: a new subpackage is in pyproject's list
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert "udp_loopback = delta_hil.bus.loopback:LoopbackBus" in zipfile.ZipFile(wheel).read(entry_points).decode()


def test_a_source_tree_that_is_not_installed_finds_its_own_dbc(tmp_path):
    """``python -m controller`` inside a checkout imports the tree, not the installed package: no resource package
    ``delta_hil.dbc`` there, so the protocol is the tree's own dbc/ file (site processing off: no editable finder)."""
    tree = _copy_tree(tmp_path)
    shutil.rmtree(tree / "dbc")
    (tree / "dbc").mkdir()
    shutil.copy(ROOT / "dbc" / "delta_hil.dbc", tree / "dbc" / "delta_hil.dbc")  # the file only, not a package
    site = next(p for p in sys.path if p.endswith("site-packages"))
    code = "from delta_hil.bus.protocol import DBC_PATH, load_database; load_database(); print(DBC_PATH)"
    r = subprocess.run([sys.executable, "-S", "-c", code], cwd=tree, capture_output=True, text=True, timeout=120,
                       env={"PYTHONPATH": f"{tree}:{site}", "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert Path(r.stdout.strip()) == tree / "dbc" / "delta_hil.dbc"


def test_every_error_the_packages_define_is_in_one_tree():
    """Each exception class defined in the packages derives from DeltaHilError (signals aside: those derive from
    BaseException, not Exception), and the bad-input ones, which the command line reports as one line with exit
    status 2, from InputError."""
    import importlib
    import inspect

    from delta_hil.errors import DeltaHilError, InputError

    modules = sorted(".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
                     for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py") if p.name != "__main__.py")
    errors = {cls for m in modules for _, cls in inspect.getmembers(importlib.import_module(m), inspect.isclass)
              if issubclass(cls, Exception) and cls.__module__ == m}
    assert len(errors) >= 12, sorted(cls.__qualname__ for cls in errors if not issubclass(cls, DeltaHilError))
    assert all(issubclass(cls, DeltaHilError) for cls in errors), sorted(cls.__qualname__ for cls in errors if not issubclass(cls, DeltaHilError))
    inputs = {cls.__name__ for cls in errors if issubclass(cls, InputError)}
    assert {"UsageError", "ConfigError", "RunSpecError", "FaultSpecError", "BusError", "ProtocolError"} <= inputs
    assert not {"WriteError", "PlantDiverged"} & inputs


def test_a_bug_in_a_command_keeps_its_traceback_and_bad_input_is_one_line(monkeypatch, capsys):
    """A ValueError that no bad input explains is not reported as bad usage (exit 2, no traceback): it propagates."""
    from delta_hil.app import cli
    from delta_hil.app.commands import demo

    def broken(_args):
        raise ValueError("an index computed wrongly")

    monkeypatch.setattr(demo, "command", broken)
    with pytest.raises(ValueError, match="computed wrongly"):
        cli.main(["demo"])
    assert cli.main(["run", "--fault", "drop:msg=Nothing"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("delta-hil: error: --fault")
    assert "Traceback" not in err[0]


def test_debug_keeps_the_traceback_of_bad_input_too_and_passes_it_on_to_the_nodes(monkeypatch):
    """``delta-hil --debug`` raises what would be one line (as cantools' --debug) and sets DELTA_HIL_DEBUG, which
    the nodes it starts inherit: a node's bad input then raises too."""
    from delta_hil.app import cli
    from delta_hil.errors import DEBUG_ENV, InputError, UsageError
    from plant_emulator.node import PlantNode

    monkeypatch.setenv(DEBUG_ENV, "0")  # recorded as unset: the --debug below sets it, and undoing this removes it
    assert cli.main(["run", "--fault", "drop:msg=Nothing"]) == 2
    assert PlantNode.main(["--no-such-option"]) == 2
    with pytest.raises(InputError, match="drop:msg=Nothing"):
        cli.main(["--debug", "run", "--fault", "drop:msg=Nothing"])
    assert os.environ[DEBUG_ENV] == "1"
    with pytest.raises(UsageError, match="no-such-option"):
        PlantNode.main(["--no-such-option"])
    monkeypatch.setenv(DEBUG_ENV, "0")
    assert cli.main(["run", "--out", "--debug"]) == 2  # an option's value is not the flag


_PROBE = """import runpy, sys
from importlib.metadata import entry_points
sys.argv = [{entry!r}, "--help"]
try:
    if {script!r}:  # as the installed command runs it: its console_scripts entry point, called
        entry_points(group="console_scripts")[{entry!r}].load()()
    else:
        runpy.run_module({entry!r}, run_name="__main__", alter_sys=True)
except SystemExit:
    pass
print(sorted(m for m in ("asammdf", "can", "pandas") if sys.modules.get(m) is not None))
"""


@pytest.mark.parametrize(("entry", "script"), [
    ("plant_emulator", False), ("controller", False), ("delta_hil.bus.emulated", False),
    ("delta-hil-plant", True), ("delta-hil-controller", True)])
def test_the_nodes_and_the_bus_process_keep_python_cans_mf4_libraries_out(entry, script):
    """Where asammdf is installed, ``import can`` imports it and pandas (python-can's MF4 reader and writer): 0.4 s
    and 80 MB. The nodes and the bus process never log MF4, and their entry points (``python -m`` and the installed
    commands) keep them out."""
    assert _last_line_of("import can, sys; print('pandas' in sys.modules)") == "True"  # the premise: python-can pulls them in
    assert _last_line_of(_PROBE.format(entry=entry, script=script)) == "['can']"


def _last_line_of(code: str) -> str:
    """What a fresh interpreter running ``code`` printed last; the test skips where asammdf is not installed."""
    import importlib.util

    if importlib.util.find_spec("asammdf") is None:
        pytest.skip("asammdf is not installed here: python-can imports nothing of it anyway")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]


_COMMAND_PROBE = """import sys
from delta_hil.app.entry import main
try:
    main({argv!r})
except SystemExit:
    pass
import can  # what the command line's process has once python-can is in, whether or not the command imported it
print(sorted(m for m in ("asammdf", "pandas") if sys.modules.get(m) is not None))
"""


@pytest.mark.parametrize(("argv", "mf4"), [
    (["sim", "--help"], False), (["--debug", "sweep", "--help"], False), (["run", "--help"], False),
    (["bus", "--help"], False), (["monitor", "--help"], False),
    (["run", "--log", "bus.MF4", "--help"], True), (["run", "--log=bus.mf4", "--help"], True),
    (["check", "--help"], True), (["doctor", "--help"], True)])
def test_the_command_line_keeps_python_cans_mf4_libraries_out_where_its_command_needs_no_mf4_log(argv, mf4):
    """sim, sweep, bus and monitor never touch a CAN log, and run writes MF4 only when its command line names an .mf4
    file: their processes stay 60 MB lighter; commands that read logs of any format keep python-can's MF4 reader."""
    assert _last_line_of(_COMMAND_PROBE.format(argv=argv)) == ("['asammdf', 'pandas']" if mf4 else "[]")


def test_scipy_linalg_is_imported_by_the_observer_that_needs_it_not_by_the_launcher_or_the_node_modules():
    """scipy.linalg (the GPI observer's discretisation) is the largest import of a node's start-up: the launcher and
    the nodes' modules leave it to the construction of an observer, which is on no process's path to its first
    tick but a GPI controller's."""
    def probe(code: str) -> str:
        return subprocess.run([sys.executable, "-c", "import sys\n" + code + "\nprint('scipy.linalg' in sys.modules)"],
                              capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]

    assert probe("import delta_hil.app.launcher, delta_hil.app.cli, controller.node, plant_emulator.node") == "False"
    assert probe("from controller.loop import Controller\nfrom delta_hil.model.params import Config\n"
                 "Controller(Config(), 0.01)") == "True"  # the gpi-smith default builds its observer


#: modules of the core's packages that never were in delta_hil.core (they have no old name)
MADE_SINCE_THE_CORE = {"delta_hil.bus.frame"}


def test_an_old_core_path_is_the_module_at_its_new_place_with_a_warning_that_names_it():
    """For one release each module that was in delta_hil.core is importable by its old name: the very module at its
    new place (one module object: a patch through either name is seen through both), with a DeprecationWarning."""
    code = """
import importlib, warnings
from delta_hil.core import MOVED
for old, new in MOVED.items():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        module = importlib.import_module(f"delta_hil.core.{old}")
    assert module is importlib.import_module(new), old
    assert [str(w.message) for w in caught if w.category is DeprecationWarning] == [f"delta_hil.core.{old} is deprecated: it is {new} now"], (old, caught)
from delta_hil.core.params import Config  # the form a user's script has
from delta_hil.model.params import Config as New
assert Config is New
print(" ".join(sorted(MOVED.values())))
"""
    r = subprocess.run([sys.executable, "-W", "ignore::DeprecationWarning", "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    # every module the core's packages hold now had its old name (none left out, none made up), but those made since
    now = {".".join(p.relative_to(ROOT).with_suffix("").parts) for pkg in ("system", "model", "bus", "runtime")
           for p in (ROOT / "delta_hil" / pkg).rglob("*.py") if p.stem not in ("__init__", "__main__")} | {"delta_hil.errors"}
    assert set(r.stdout.split()) == now - MADE_SINCE_THE_CORE
