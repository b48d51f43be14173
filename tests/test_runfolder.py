"""Run folders you can trust: a new folder per run, nothing reused, nothing left behind by a refused run."""
import json
import os

import pytest

from delta_hil.app.cli import main
from delta_hil.runtime.spec import RunSpec, RunSpecError


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err
    assert "Traceback" not in err
    return err


def test_a_folder_holding_a_run_is_refused_then_emptied_only_with_overwrite(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(out)]) == 0
    (out / "stale-fig.png").write_text("from an earlier run")
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(out)]) == 2
    assert "not empty" in _one_line(capsys)
    assert (out / "stale-fig.png").exists()
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(out), "--overwrite"]) == 0
    kept = sorted(p.name for p in out.iterdir())
    assert "stale-fig.png" not in kept  # only this run's files
    assert set(kept) - {"telemetry.parquet"} == {".delta-hil-run", "report.json", "telemetry.csv"}  # Parquet with pyarrow
    marker = json.loads((out / ".delta-hil-run").read_text())
    assert marker["command"] == "sim" and marker["delta_hil"]


def test_overwrite_takes_the_folders_marker_not_a_report_json(tmp_path, capsys):
    """A folder of someone else's that holds a report.json and regular files alone is no run (the marker written
    at the folder's creation makes one); a run folder whose run was cut short before its report still is."""
    other = tmp_path / "other"
    other.mkdir()
    (other / "report.json").write_text("{}")
    (other / "paper.tex").write_text("precious")
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(other), "--overwrite"]) == 2
    assert "no .delta-hil-run" in _one_line(capsys)
    assert sorted(p.name for p in other.iterdir()) == ["paper.tex", "report.json"]
    cut = tmp_path / "cut"
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(cut)]) == 0
    (cut / "report.json").unlink()
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(cut), "--overwrite"]) == 0
    assert (cut / "report.json").exists()


def test_overwrite_never_empties_a_folder_that_holds_no_run(tmp_path, capsys):
    (tmp_path / "thesis.tex").write_text("precious")
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(tmp_path), "--overwrite"]) == 2
    assert "no run" in _one_line(capsys)
    assert (tmp_path / "thesis.tex").read_text() == "precious"


def test_overwrite_never_empties_a_project_that_holds_a_config_toml(tmp_path, capsys):
    """A project's folder with a config.toml, a source folder and a .git: no run marker, nothing deleted."""
    proj = tmp_path / "proj"
    (proj / "src").mkdir(parents=True)
    (proj / ".git").mkdir()
    (proj / "config.toml").write_text("[tool]\n")
    (proj / "src" / "main.py").write_text("x\n")
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(proj), "--overwrite"]) == 2
    assert "no run" in _one_line(capsys)
    assert sorted(p.name for p in proj.iterdir()) == [".git", "config.toml", "src"]
    assert (proj / "src" / "main.py").read_text() == "x\n"


def test_overwrite_refuses_a_run_folder_that_also_holds_a_folder_or_a_link(tmp_path, capsys):
    """A report.json beside what no run writes (a folder, a link to a file elsewhere): refused, all of it kept."""
    out = tmp_path / "r"
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(out)]) == 0
    (out / "notes").mkdir()
    (out / "notes" / "n.txt").write_text("mine")
    outside = tmp_path / "elsewhere.txt"
    outside.write_text("kept")
    (out / "link.txt").symlink_to(outside)
    before = sorted(p.name for p in out.iterdir())
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(out), "--overwrite"]) == 2
    err = _one_line(capsys)
    assert "what no run writes (link.txt, notes/)" in err and "regular files alone" in err
    assert sorted(p.name for p in out.iterdir()) == before
    assert (out / "notes" / "n.txt").read_text() == "mine" and outside.read_text() == "kept"


@pytest.mark.parametrize("make, argv_tail, words", [
    (lambda t: (t / "file").write_text("x"), ["--out", "{t}/file"], "not a folder"),
    (lambda t: None, ["--out", "{t}/ok", "--log", "sub/dir/bus.blf"], "file name inside the run folder"),
    (lambda t: None, ["--out", "{t}/ok", "--log", "bus.txt"], "--log must end in"),
    (lambda t: (t / "file").write_text("x"), ["--out", "{t}/file/sub"], "not a writable folder"),
    (lambda t: None, ["--out", "{t}/ok", "--command-timeout", "0"], "--command-timeout"),
    (lambda t: None, ["--out", "{t}/ok", "--start-timeout", "-1"], "--start-timeout"),
    (lambda t: None, ["--out", "{t}/ok", "--command-deadline-ms", "1.5"], "--command-deadline-ms"),
    (lambda t: None, ["--out", "{t}/ok", "-i", "socketcan", "-c", "nosuchcan9"], "cannot open CAN bus"),
])
def test_bad_run_paths_and_options_are_one_line_exit_2_and_leave_nothing(tmp_path, capsys, make, argv_tail, words):
    make(tmp_path)
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    argv = ["run", "--duration", "0.5", "--no-plots", *(a.format(t=tmp_path) for a in argv_tail)]
    assert main(argv) == 2
    assert words in _one_line(capsys)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_the_run_spec_round_trips_and_refuses_unknown_keys(tmp_path, cfg):
    spec = RunSpec(mode="lockstep", duration_s=2.0, faults=("drop:msg=Command,p=0.1",), bus={"interface": "udp_loopback"})
    path = tmp_path / "run.json"
    path.write_text(spec.to_json())
    assert RunSpec.load(path) == spec
    assert [f.kind for f in spec.validate(cfg, {"Command": "Controller"})] == ["drop"]
    path.write_text(json.dumps({**json.loads(spec.to_json()), "mdoe": "x"}))
    with pytest.raises(RunSpecError, match="unknown keys mdoe"):
        RunSpec.load(path)


@pytest.mark.parametrize("argv, words", [
    (["sim", "--duration", "0.0001"], "--duration must be at least one sample (1 ms), got 0.0001 s"),
    (["sim", "--duration", "1", "--delay-ms", "2000"], "the input delay (2000 ms) must be shorter than the run (1 s)"),
    (["run", "--duration", "0.0005"], "--duration must be at least one sample"),
])
def test_a_run_that_cannot_produce_a_figure_is_refused(argv, words, tmp_path, capsys):
    assert main([*argv, "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err
    assert "\n" not in err
    assert not (tmp_path / "r").exists()


def test_a_run_that_would_not_fit_on_its_disk_is_refused_with_the_figures(tmp_path, monkeypatch, capsys):
    import shutil as shutil_module

    from delta_hil.app.cli import main

    real = shutil_module.disk_usage
    monkeypatch.setattr(shutil_module, "disk_usage", lambda p: real(p)._replace(free=5_000_000))
    assert main(["sim", "--duration", "15", "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert "a 15 s sim needs about 32 MB" in err
    assert "and 5 MB are free there" in err
    assert main(["run", "--duration", "999999", "--out", str(tmp_path / "r")]) == 2
    assert "a 999999 s run needs about 2000018 MB" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
    assert not (tmp_path / "r").exists()


def test_a_full_disk_while_writing_gives_a_report_that_says_so_and_no_torn_file(tmp_path, monkeypatch):
    """telemetry.csv fails half way (ENOSPC): no telemetry.csv and no temporary file are left, report.json is
    whole and its status says what was not written; when report.json itself cannot be written, one line."""
    import errno

    from delta_hil.app import experiment
    from delta_hil.app.runfolder import WriteError
    from delta_hil.model.params import Config

    result = experiment.simulate(Config(), 0.2)
    report = experiment.summarise(result)

    def full(source, path):
        path.write_text("t_s,theta")  # the part that fitted
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(experiment, "write_csv", full)
    files = experiment.write_run(tmp_path / "a", result, dict(report), plots=False)
    written = json.loads((tmp_path / "a" / "report.json").read_text())
    assert written["status"] == "write_error"
    assert written["run_status"] == "completed"
    assert written["reason"] == "not written: telemetry.csv (No space left on device)"
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["report.json"]
    assert files == [tmp_path / "a" / "report.json"]

    def no_report(path, text):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(experiment, "write_atomic", no_report)
    with pytest.raises(WriteError, match=r"report.json could not be written \(No space left on device\); telemetry.csv failed"):
        experiment.write_run(tmp_path / "b", result, dict(report), plots=False)


def test_write_atomic_leaves_the_old_file_when_the_new_one_does_not_fit(tmp_path, monkeypatch):
    import errno
    import os as os_module

    from delta_hil.app.runfolder import write_atomic
    target = tmp_path / "report.json"
    write_atomic(target, "old")

    def fail(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os_module, "fsync", fail)
    with pytest.raises(OSError):
        write_atomic(target, "new")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]


@pytest.fixture
def small_disk(tmp_path, request):
    """A small tmpfs of the test's own, of the size the test asks (needs the right to mount: root in CI and here;
    skipped elsewhere)."""
    import subprocess
    mnt = tmp_path / "disk"
    mnt.mkdir()
    size = getattr(request, "param", "1m")
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.hil
@pytest.mark.slow
@pytest.mark.parametrize("small_disk", ["1m", "1500k", "2m"], indirect=True)  # the disk fills at different files
def test_a_run_that_fills_its_disk_ends_with_one_line_and_no_torn_result_files(small_disk, monkeypatch, capsys):
    """The issue's case: a disk of 1-2 MB, the space check bypassed, a lockstep run. The nodes' row writers stop (the
    run goes on to its end), no result file is left torn: each is whole or absent, and the command says in one
    line what could not be written."""
    from delta_hil.app.cli import main
    from delta_hil.app.runfolder import RunFolder

    monkeypatch.setattr(RunFolder, "check_space", lambda self, command, duration: None)
    out = small_disk / "r"
    code = main(["run", "--mode", "lockstep", "--duration", "3", "--out", str(out), "--no-plots"])
    err = capsys.readouterr().err
    assert code == 1
    assert "Traceback" not in err
    for name in ("plant.json", "controller.json", "report.json"):
        path = out / name
        if path.exists():  # whole: it parses
            data = json.loads(path.read_text())
            if name == "report.json":
                assert data["status"] == "write_error"
                assert "No space left on device" in data["reason"]
        else:
            assert name != "plant.json" or "could not be written" in err or "No space" in err
    if not (out / "report.json").exists():
        assert "report.json could not be written (No space left on device)" in err
    assert not list(out.glob(".*.tmp"))


def test_ctrl_c_while_the_command_is_still_importing_exits_130_with_one_line():
    """A KeyboardInterrupt raised while delta-hil imports its application (made to happen there: a finder that
    raises it for delta_hil.app.cli) ends with exit status 130 and one line, not a traceback."""
    import subprocess
    import sys
    code = ("import sys\n"
            "class Interrupt:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name == 'delta_hil.app.cli':\n"
            "            raise KeyboardInterrupt\n"
            "sys.meta_path.insert(0, Interrupt())\n"
            "from delta_hil.app.entry import main\n"
            "sys.exit(main(['--help']))\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 130
    assert done.stderr == "delta-hil: interrupted\n"
    assert not done.stdout


def test_the_memory_sim_may_use_is_memavailable_not_memfree(tmp_path):
    """A machine with a warm page cache has little MemFree and much MemAvailable: the latter is what a run can have."""
    from delta_hil.app.commands.sim import available_memory

    info = tmp_path / "meminfo"
    info.write_text("MemTotal:        8000000 kB\nMemFree:          100000 kB\nMemAvailable:    3000000 kB\nBuffers: 1 kB\n")
    assert available_memory(str(info)) == 3000000 * 1024
    info.write_text("MemTotal:        8000000 kB\nMemFree:          100000 kB\n")  # an old kernel: the free pages
    free = available_memory(str(info))
    assert isinstance(free, int)
    assert 0 < free <= os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
