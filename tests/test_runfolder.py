"""Run folders you can trust: a new folder per run, nothing reused, nothing left behind by a refused run."""
import json

import pytest

from delta_hil.app.cli import main
from delta_hil.core.run import RunSpec, RunSpecError


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    return err


def test_a_folder_holding_a_run_is_refused_then_emptied_only_with_overwrite(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(out)]) == 0
    (out / "stale-fig.png").write_text("from an earlier run")
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(out)]) == 2
    assert "not empty" in _one_line(capsys) and (out / "stale-fig.png").exists()
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(out), "--overwrite"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["report.json", "telemetry.csv"]  # only this run's files


def test_overwrite_never_empties_a_folder_that_holds_no_run(tmp_path, capsys):
    (tmp_path / "thesis.tex").write_text("precious")
    assert main(["sim", "--duration", "0.2", "--no-plots", "--out", str(tmp_path), "--overwrite"]) == 2
    assert "no run" in _one_line(capsys) and (tmp_path / "thesis.tex").read_text() == "precious"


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
    assert words in err and "\n" not in err and not (tmp_path / "r").exists()
