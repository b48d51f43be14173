"""``delta-hil sweep``: points equal ``sim`` of their configuration on every engine, resume, failures as rows, refusals."""
import os
import csv
import json
import textwrap

import numpy as np
import pytest

from delta_hil.app.cli import main
from delta_hil.app.experiment import simulate, summarise
from delta_hil.app.sweep import FIGURES, SweepError, format_table, load_spec, run_sweep
from delta_hil.model.params import Config

SPEC = """
[sweep]
duration_s = 0.6
[sweep.table]
rows = "controller.law"
columns = "timing.delay_s"
figure = "cartesian_rms_mm"
format = "{:.3f}"
[axes]
"controller.law" = ["gpi-smith", "gpi-predictor"]
"timing.delay_s" = [0.0, 0.02]
"plant.robot.m_p" = { values = [1.0, 1.5], relative = "factor" }
"""


def _spec(tmp_path, text: str = SPEC, name: str = "spec.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def _rows(out):
    with (out / "results.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def _expected(law: str, delay_s: float, mass_factor: float) -> dict:
    """The point's run written out by hand: the controller's configuration, the plant's overlay, ``simulate``."""
    cfg = Config().replace(controller={"law": law}, timing={"delay_s": delay_s})
    overlay = {"robot": {"m_p": Config().robot.m_p * mass_factor}}
    return summarise(simulate(cfg, 0.6, overlay))


def _check_against_sim(rows) -> None:
    assert len(rows) == 8
    assert {r["status"] for r in rows} == {"completed"}
    for r in rows:
        rep = _expected(r["controller.law"], float(r["timing.delay_s"]), float(r["plant.robot.m_p"]))
        for f, of in FIGURES.items():
            assert float(r[f]) == of(rep), (r, f)  # exact: the CSV holds repr of the same float


@pytest.mark.slow
def test_a_sweep_point_has_the_figures_of_sim_with_its_configuration_local_pool(tmp_path):
    out = tmp_path / "out"
    assert main(["sweep", str(_spec(tmp_path)), "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    rows = _rows(out)
    _check_against_sim(rows)
    assert [int(r["point"]) for r in rows] == list(range(8))  # in point order once the sweep is done
    assert (out / "sweep.png").stat().st_size > 0


@pytest.mark.slow
def test_the_same_sweep_on_a_dask_local_cluster_gives_the_same_rows(tmp_path):
    distributed = pytest.importorskip("distributed")
    out = tmp_path / "dask"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:  # on loopback only
        outcome = run_sweep(load_spec(_spec(tmp_path)), out, scheduler=cluster.scheduler_address, plots=False,
                            progress=False)
    assert (outcome.finished, outcome.lost) == (8, 0)
    _check_against_sim(_rows(out))


def test_a_rerun_skips_finished_runs_and_a_torn_last_line_is_run_again(tmp_path, capsys):
    spec = _spec(tmp_path)
    out = tmp_path / "out"
    first = run_sweep(load_spec(spec), out, workers=2, plots=False, progress=False)
    assert (first.finished, first.skipped) == (8, 0)
    rows = _rows(out)
    # a crash: the last two rows never written, the one before cut mid-line
    lines = (out / "results.csv").read_text().splitlines(keepends=True)
    (out / "results.csv").write_text("".join(lines[:-3]) + lines[-3][:15])
    again = run_sweep(load_spec(spec), out, workers=2, plots=False, progress=False)
    assert (again.finished, again.skipped) == (3, 5)
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in _rows(out)] == strip
    done = run_sweep(load_spec(spec), out, workers=2, plots=False, progress=False)
    assert (done.finished, done.skipped) == (0, 8)
    # another spec into the same folder is refused, and nothing is lost
    other = _spec(tmp_path, SPEC.replace("0.6", "0.7"), "other.toml")
    assert main(["sweep", str(other), "--out", str(out), "--no-progress"]) == 2
    assert "holds another sweep's results" in capsys.readouterr().err
    assert len(_rows(out)) == 8


def test_runs_that_diverge_or_cannot_start_are_rows_with_their_status(tmp_path):
    """gpi-smith at 100 ms diverges (README delay study); a start pose outside the workspace cannot start: both are
    rows, the other point completes."""
    spec = _spec(tmp_path, """
        [sweep]
        duration_s = 1.5
        figures = ["cartesian_rms_mm"]
        [axes.case]
        "fine" = { "timing.delay_s" = 0.01 }
        "diverges" = { "timing.delay_s" = 0.1 }
        "unreachable" = { "trajectory.start_m" = [0.0, 0.0, -1.0] }
        """)
    out = tmp_path / "out"
    outcome = run_sweep(load_spec(spec), out, workers=2, plots=True, progress=False)
    rows = {r["case"]: r for r in _rows(out)}
    assert outcome.failed == 2
    assert outcome.lost == 0
    assert rows["fine"]["status"] == "completed"
    assert rows["diverges"]["status"] == "diverged"
    assert 0.5 < float(rows["diverges"]["ended_at_s"]) < 1.5
    assert rows["unreachable"]["status"] == "error"
    assert "workspace" in rows["unreachable"]["reason"]
    assert rows["unreachable"]["cartesian_rms_mm"] == ""


def test_a_worker_that_dies_loses_only_runs_and_says_so(tmp_path, monkeypatch, capsys):
    """A law that kills its process (a segfault, the OOM killer): the sweep ends with exit 1 and the line that says
    a rerun resumes; what finished before is on disk."""
    (tmp_path / "killer_law.py").write_text(textwrap.dedent("""
        import os
        from controller.laws import GPISmith

        class Killer(GPISmith):
            name = "killer"

            def __init__(self, ctl):
                os._exit(3)
        """))
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = _spec(tmp_path, """
        [sweep]
        duration_s = 0.3
        runs_per_task = 1
        [axes]
        "controller.law" = ["gpi-smith", "killer_law:Killer"]
        """)
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--workers", "1", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "runs lost" in err
    assert "run the same command again to resume" in err
    rows = _rows(out)
    assert [r["controller.law"] for r in rows] == ["gpi-smith"]
    assert rows[0]["status"] == "completed"


def test_points_grid_ranges_and_seeded_random_draws(tmp_path):
    grid = load_spec(_spec(tmp_path, """
        [axes]
        "predictor.omega_c" = { range = [4.0, 10.0, 2.0] }
        "predictor.observer_omega" = { linspace = [40.0, 80.0, 3] }
        [settings]
        "controller.law" = "gpi-predictor"
        """))
    pts = grid.points()
    assert [p["predictor.omega_c"] for p in pts[::3]] == [4.0, 6.0, 8.0, 10.0]
    assert [p["predictor.observer_omega"] for p in pts[:3]] == [40.0, 60.0, 80.0]
    random_text = """
        [sweep]
        sampling = "random"
        samples = 200
        seed = {seed}
        [axes]
        "plant.robot.m_p" = {{ uniform = [1.0, 1.5], relative = "factor" }}
        "plant.timing.delay_s" = {{ choice = [-0.001, 0.0, 0.001], relative = "offset" }}
        """
    a = load_spec(_spec(tmp_path, random_text.format(seed=1), "a.toml")).points()
    assert a == load_spec(_spec(tmp_path, random_text.format(seed=1), "b.toml")).points()  # resumable: the same points
    assert a != load_spec(_spec(tmp_path, random_text.format(seed=2), "c.toml")).points()
    assert {p["plant.timing.delay_s"] for p in a} == {-0.001, 0.0, 0.001}
    named = load_spec(_spec(tmp_path, """
        [sweep]
        sampling = "random"
        samples = 50
        [axes.rig]
        "nominal" = {}
        "heavy" = { "plant.robot.m_p" = { factor = 1.5 } }
        """, "e.toml")).points()
    assert {p["rig"] for p in named} == {"nominal", "heavy"}  # a bundle axis draws one of its names
    m = np.array([p["plant.robot.m_p"] for p in a])
    assert 1.0 <= m.min()
    assert m.max() <= 1.5
    assert abs(m.mean() - 1.25) < 0.05
    spec = load_spec(_spec(tmp_path, random_text.format(seed=1), "d.toml"))
    cfg, overlay = spec.resolve(a[0])
    assert cfg == Config()  # the controller keeps the nominal model
    assert overlay["robot"]["m_p"] == Config().robot.m_p * a[0]["plant.robot.m_p"]
    assert overlay["timing"]["delay_s"] == Config().timing.delay_s + a[0]["plant.timing.delay_s"]


def test_keep_runs_writes_each_runs_report(tmp_path):
    spec = _spec(tmp_path, """
        [sweep]
        duration_s = 0.3
        [axes]
        "timing.delay_s" = [0.0, 0.01]
        """)
    out = tmp_path / "out"
    run_sweep(load_spec(spec), out, workers=1, keep_runs=True, plots=False, progress=False)
    rep = json.loads((out / "runs" / "p00001-r0" / "report.json").read_text())
    assert rep["delay_ms"] == 10.0
    assert rep["tracking"] == summarise(simulate(Config(), 0.3)).get("tracking")


def test_the_table_pivots_rows_by_axes_with_statuses_and_saturation():
    from delta_hil.app.sweep import Axis, SweepSpec

    spec = SweepSpec(path=None, text="", axes=(Axis("law", ("controller.law",), ("a", "b")),
                                                Axis("T", ("timing.delay_s",), ("0.0", "0.1"))),
                     base=Config(), base_overlay=None,
                     table={"rows": ["law"], "columns": "T", "figure": "rms", "format": "{:.1f} mm"})
    rows = [{"law": "a", "T": "0.0", "rms": "1.04", "status": "completed", "ended_at_s": "", "saturated_fraction": "0.0"},
            {"law": "a", "T": "0.1", "rms": "2.5", "status": "completed", "ended_at_s": "", "saturated_fraction": "0.5"},
            {"law": "b", "T": "0.0", "rms": "", "status": "diverged", "ended_at_s": "0.853", "saturated_fraction": ""},
            {"law": "b", "T": "0.1", "rms": "3.0", "status": "completed", "ended_at_s": "", "saturated_fraction": "0"},
            {"law": "b", "T": "0.1", "rms": "4.0", "status": "completed", "ended_at_s": "", "saturated_fraction": "0"}]
    assert format_table(rows, spec) == "\n".join([
        "| law | T = 0.0 | T = 0.1 |",
        "|---|---|---|",
        "| a | 1.0 mm | 2.5 mm, sat 50 % |",
        "| b | diverged at 0.85 s | 3.5 mm (n = 2) |",
    ])


@pytest.mark.parametrize("text, words", [
    ("[axes]\n\"timing.nope\" = [1]\n", "unknown key timing.nope"),
    ("[axes]\n\"timing.delay_s\" = []\n", "axis timing.delay_s is empty"),
    ("[axes]\n", "no axes"),
    ("[axes]\n\"timing.delay_s\" = [0.0105]\n", "point 0 (timing.delay_s = 0.0105): timing.delay_s"),
    ("[axes]\n\"plant.robot.m_p\" = { uniform = [1, 2] }\n", "needs sweep.sampling = \"random\""),
    ("[sweep]\nfigures = [\"rms\"]\n[axes]\n\"timing.delay_s\" = [0.0]\n", "unknown figure 'rms'"),
    ("[sweep]\nrepeat = 3\n[axes]\n\"timing.delay_s\" = [0.0]\n", "repeats need kind = \"lockstep\""),
    ("[sweep]\nkind = \"fast\"\n[axes]\n\"timing.delay_s\" = [0.0]\n", "sweep.kind must be one of sim, lockstep"),
    ("[axes]\n\"plant.safety.watchdog_s\" = [0.1]\n", "cannot differ between plant and controller"),
    ("[axes]\n\"controller.b0\" = [\"effective\"]\n[settings]\n\"controller.law\" = \"gpi-predictor\"\n",
     "does not apply to --controller gpi-predictor"),
    ("[axes]\n\"predictor.omega_c\" = { range = [4, 2, 1] }\n", "range = [start, stop, step]"),
    ("[axes]\n\"timing.delay_s\" = { values = [0.0], relative = \"times\" }\n", "relative must be"),
    ("[axes]\n\"controller.law\" = { values = [\"pd\"], relative = \"factor\" }\n", "needs a number acting on a number"),
    ("[axis]\n", "unknown table [axis]"),
    ("[axes]\n\"timing.delay_s\" = [0.2]\n[sweep]\nduration_s = 0.1\n", "must be shorter than the run"),
    ("[axes]\n\"predictor.omega_c\" = { range = [1, nan, 1] }\n", "range needs finite numbers"),
    ("[axes]\n\"predictor.omega_c\" = { linspace = [1, inf, 3] }\n", "linspace needs finite numbers"),
    ("[sweep]\nsampling = \"random\"\nsamples = 1\n[axes]\n\"plant.robot.m_p\" = { uniform = [1, inf] }\n",
     "uniform needs finite numbers"),
    ("[axes]\n\"predictor.omega_c\" = { range = [0, 1, 1e-9] }\n", "gives 1,000,000,000 points; a sweep takes at most 1,000,000"),
    ("[axes]\n\"predictor.omega_c\" = { linspace = [1, 2, 1000] }\n\"predictor.order\" = { linspace = [1, 2, 1001] }\n",
     "the grid gives 1,001,000 points"),
    ("[sweep]\nsampling = \"random\"\nsamples = 2000000\n[axes]\n\"plant.robot.m_p\" = { uniform = [1, 2] }\n",
     "sweep.samples gives 2,000,000 points"),
    ("[sweep]\nkind = \"lockstep\"\nfaults = [\"drop:msg=Nope,p=0.1\"]\n[axes]\n\"timing.delay_s\" = [0.0]\n", "sweep.faults:"),
])
def test_bad_specs_are_refused_with_one_line_before_any_run(tmp_path, capsys, text, words):
    out = tmp_path / "out"
    assert main(["sweep", str(_spec(tmp_path, text)), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err
    assert "\n" not in err
    assert "Traceback" not in err
    assert not out.exists()
    with pytest.raises(SweepError):
        load_spec(_spec(tmp_path, text))


@pytest.mark.slow
@pytest.mark.hil
def test_a_lockstep_sweep_over_the_loopback_bus_equals_the_sim_sweep(tmp_path):
    """kind = "lockstep": each run is two node processes over a loopback bus of its own; lockstep equals sim
    tick for tick, so the rows' figures are those of the sim sweep."""
    text = """
        [sweep]
        kind = "{kind}"
        duration_s = 0.5
        [axes]
        "controller.law" = ["gpi-smith", "gpi-predictor"]
        """
    rows = {}
    for kind in ("sim", "lockstep"):
        run_sweep(load_spec(_spec(tmp_path, text.format(kind=kind), f"{kind}.toml")), tmp_path / kind, workers=2,
                  plots=False, progress=False)
        rows[kind] = _rows(tmp_path / kind)
    assert {r["status"] for r in rows["lockstep"]} == {"completed"}
    for s, h in zip(rows["sim"], rows["lockstep"]):
        assert all(s[f] == h[f] for f in FIGURES)


def test_local_workers_get_single_threaded_blas_unless_the_user_chose(monkeypatch):
    """A sweep's spawned workers inherit the environment the pool is made in: BLAS threads 1 (OpenBLAS's threads
    would spin on the other cores), a value the user set stays, and this process's environment is restored."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from delta_hil.app.sweep.engine import WORKER_ENV, _worker_env
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    with _worker_env(), ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        seen = pool.submit(os.getenv, "OPENBLAS_NUM_THREADS").result(), pool.submit(os.getenv, "OMP_NUM_THREADS").result()
    assert seen == ("1", "3")
    assert WORKER_ENV["OPENBLAS_NUM_THREADS"] == "1"
    assert "OPENBLAS_NUM_THREADS" not in os.environ
    assert os.environ["OMP_NUM_THREADS"] == "3"


def test_a_corrupted_results_csv_is_checked_row_by_row_against_the_spec_and_bad_rows_are_run_again(tmp_path, capsys):
    spec = _spec(tmp_path)
    out = tmp_path / "out"
    run_sweep(load_spec(spec), out, workers=1, plots=False, progress=False)
    good = _rows(out)
    lines = (out / "results.csv").read_text().splitlines(keepends=True)
    header, body = lines[0], lines[1:]
    cols = header.strip().split(",")
    bad_point = body[0].split(",")
    bad_point[cols.index("point")] = "x"  # not a number
    beyond = body[1].split(",")
    beyond[cols.index("point")] = "999"  # a point the spec does not have
    (out / "results.csv").write_text(header + ",".join(bad_point) + ",".join(beyond) + body[2] + body[2] + "".join(body[3:]))
    again = run_sweep(load_spec(spec), out, workers=1, plots=False, progress=False)
    err = capsys.readouterr().err
    assert "1 row(s)" in err
    assert "not a whole number" in err
    assert "a point the spec does not have" in err
    assert "a run listed twice" in err
    assert again.finished == 3
    assert again.skipped == 5  # rows 0, 1 and the doubled 2 are run again
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in good]
    assert [{k: v for k, v in r.items() if k != "wall_s"} for r in _rows(out)] == strip


def test_a_sweep_that_cannot_start_says_so_in_one_line_and_leaves_no_folder(tmp_path, capsys):
    spec = _spec(tmp_path)
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out), "--no-progress", "--scheduler", "garbage://x"]) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err, err
    assert "\n" not in err, err
    assert not out.exists(), err
    blocker = tmp_path / "a-file"
    blocker.write_text("")  # --out under a file: the folder cannot be made (for root too)
    assert main(["sweep", str(spec), "--out", str(blocker / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert f"--out {blocker / 'o'}: cannot write there" in err
    assert "\n" not in err


CHECKED = """
[sweep]
duration_s = 0.05
[axes]
"timing.delay_s" = [0.0, 0.01, 0.02]
"plant.robot.m_p" = { values = [1.0, 1.5], relative = "factor" }
"""


def test_a_sweep_checks_each_point_once_before_its_first_run_and_says_so(tmp_path, monkeypatch, capsys):
    """A million points took minutes to check with no output, then every point was resolved again before the first
    run: the command says first how many points it checks, with a bar, and each point is resolved once in this
    process (the runs make their configuration where they run)."""
    from delta_hil.app.sweep.spec import SweepSpec

    resolved: list[dict] = []
    real = SweepSpec.resolve
    monkeypatch.setattr(SweepSpec, "resolve", lambda self, point: resolved.append(point) or real(self, point))
    out = tmp_path / "out"
    assert main(["sweep", str(_spec(tmp_path, CHECKED)), "--out", str(out), "--workers", "1", "--no-plots"]) == 0
    captured = capsys.readouterr()
    assert sorted(map(json.dumps, resolved)) == sorted(map(json.dumps, load_spec(_spec(tmp_path, CHECKED), check=False).points()))
    assert captured.out.splitlines()[0].endswith(f"6 points x 1 = 6 sim runs -> {out}/")
    bar = captured.err.split("checking:")
    assert len(bar) > 1 and "6/6" in bar[-1].split("sweep:")[0], captured.err
    assert captured.err.index("checking:") < captured.err.index("sweep:")  # checked before the first run
    assert [r["status"] for r in _rows(out)] == ["completed"] * 6


def test_a_spec_goes_to_its_workers_without_its_points(tmp_path):
    """Each task sends the spec (it makes the point's configuration): its million points stay in this process."""
    import pickle

    spec = load_spec(_spec(tmp_path, CHECKED))
    assert len(spec.points()) == spec.count == 6
    copy = pickle.loads(pickle.dumps(spec))
    assert "_points" not in copy.__dict__ and copy.points() == spec.points()
