"""Running a sweep: its tasks on a local process pool or a Dask cluster, their rows into ``results.csv``."""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

from delta_hil.errors import install_hint
from delta_hil.system.startup import skip_mf4

from ..runfolder import parquet_beside
from .results import Results, fingerprint
from .runner import Job, run_seed, run_task
from .spec import TASK_S, WALL_PER_SIM_S, SweepError, SweepSpec


def _tasks(items: list, spec: SweepSpec, workers: int) -> Iterator[list]:
    n = spec.runs_per_task
    if not n:  # a few seconds of runs a task, and at least four tasks a worker while there are enough runs
        duration = spec.duration_s or spec.base.trajectory.default_duration_s
        per_run = WALL_PER_SIM_S[spec.kind] * duration
        n = max(1, min(int(TASK_S / per_run), math.ceil(len(items) / (4 * workers))))
    for i in range(0, len(items), n):
        yield items[i:i + n]


@dataclass
class Outcome:
    """How a sweep call ended."""

    runs: int  # runs of the spec
    skipped: int  # already in results.csv
    finished: int  # run by this call
    failed: int  # rows of this call whose status is not completed
    lost: int  # runs of tasks that never returned (a worker died): a rerun runs them
    lost_reason: str = ""
    wall_s: float = 0.0
    files: list[Path] = field(default_factory=list)
    rows: list[dict[str, str]] = field(default_factory=list)  # every row on disk, earlier calls' too


def run_sweep(spec: SweepSpec, out: Path, workers: int | None = None, scheduler: str = "", keep_runs: bool = False,
              plots: bool = True, progress: bool = True) -> Outcome:
    """Run every point of ``spec`` not yet in ``out``: on a local process pool of ``workers`` (default: every core)
    or, with ``scheduler`` (a Dask scheduler address), on that cluster."""
    t0 = time.perf_counter()
    fresh = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise SweepError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    try:
        return _run_sweep(spec, out, workers, scheduler, keep_runs, plots, progress, t0)
    except SweepError:  # it could not start (a scheduler that is not there): a new folder goes again
        if fresh and not _has_rows(out / "results.csv"):
            shutil.rmtree(out, ignore_errors=True)
        raise


def _has_rows(path: Path) -> bool:
    """A results.csv with a row below its header."""
    try:
        with path.open() as f:
            return sum(1 for _ in f) > 1
    except OSError:
        return False


def _run_sweep(spec: SweepSpec, out: Path, workers: int | None, scheduler: str, keep_runs: bool, plots: bool,
               progress: bool, t0: float) -> Outcome:
    meta = out / "sweep.json"
    fp = fingerprint(spec)
    if meta.exists():
        try:
            old = json.loads(meta.read_text()).get("fingerprint")
        except (OSError, ValueError):
            old = None
        if old != fp:
            raise SweepError(f"{out} holds another sweep's results (its spec or configuration differ); use another --out")
    points = spec.points()
    meta.write_text(json.dumps({"fingerprint": fp, "spec": str(spec.path), "points": len(points),
                                "runs": len(points) * spec.repeat, "kind": spec.kind}, indent=2) + "\n")
    (out / "spec.toml").write_text(spec.text)
    results = Results(out, spec, points)
    for why, n in results.redone.items():
        print(f"delta-hil sweep: warning: {n} row(s) of {results.path} run again: {why}", file=sys.stderr)
    job = Job(spec, keep_runs)
    items = [(i, r, run_seed(spec, i, r), point) for i, point in enumerate(points) for r in range(spec.repeat)
             if (i, r) not in results.done]
    outcome = Outcome(len(points) * spec.repeat, len(results.done), 0, 0, 0)
    scheduler = scheduler or spec.scheduler
    workers = workers or os.cpu_count() or 1
    bar = _progress(len(items), progress)
    try:
        for rows in _engine(scheduler, workers)(list(_tasks(items, spec, workers)), job, outcome):
            for row in rows:
                report = row.pop("report", None)
                if report is not None:
                    run_dir = out / "runs" / f"p{row['point']:05d}-r{row['repeat']}"
                    run_dir.mkdir(parents=True, exist_ok=True)
                    (run_dir / "report.json").write_text(json.dumps(report, indent=2) + "\n")
                results.add({**{a: json.dumps(v) if isinstance(v, (list, dict)) else v
                                for a, v in points[row["point"]].items()}, **row})
                outcome.finished += 1
                outcome.failed += row["status"] != "completed"
                bar.update(1)
                bar.set_postfix_str(f"{outcome.failed} not completed", refresh=False)
    finally:
        bar.close()
        results.close()
    outcome.files.append(results.path)
    outcome.rows = results.rows
    if (pq := parquet_beside(results.path)) is not None:
        outcome.files.append(pq)
    if plots and results.rows:
        from ..plots import plot_sweep

        outcome.files.append(plot_sweep(results.rows, spec, out / "sweep.png"))
    outcome.wall_s = time.perf_counter() - t0
    return outcome


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="run", file=sys.stderr, disable=not enabled or total == 0, smoothing=0.1,
                desc="sweep", dynamic_ncols=True)


def _engine(scheduler: str, workers: int):
    """A generator of finished tasks' rows: the local pool, or Dask when a scheduler address is given."""
    return _dask(scheduler) if scheduler else _local(workers)


#: the environment of a local sweep's workers: BLAS single-threaded (one run per core is the parallelism; OpenBLAS's
#: threads spin on the other cores after each of a run's small set-up solves, docs/timing.md); a value the user
#: set is kept
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@contextlib.contextmanager
def _worker_env() -> Iterator[None]:
    """Spawned workers inherit :data:`WORKER_ENV` (this process's own BLAS, already loaded, is not changed)."""
    added = {k: v for k, v in WORKER_ENV.items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


def _local(workers: int):
    def run(tasks: list, job: Job, outcome: Outcome) -> Iterator[list[dict]]:
        # spawn: a worker starts clean (no copy of this process's threads), imports once and keeps its caches; it
        # never touches a CAN log (lockstep points log BLF): python-can's MF4 libraries stay out (60 MB a worker)
        with _worker_env(), ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=skip_mf4) as pool:
            futures = {pool.submit(run_task, t, job): len(t) for t in tasks}
            for fut in as_completed(futures):
                try:
                    yield fut.result()
                except Exception as exc:  # the worker died (killed, out of memory): those runs are lost, not wrong
                    outcome.lost += futures[fut]
                    outcome.lost_reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
    return run


def _dask(address: str):
    def run(tasks: list, job: Job, outcome: Outcome) -> Iterator[list[dict]]:
        try:
            from distributed import Client
            from distributed import as_completed as dask_completed
        except ImportError:
            raise SweepError(f"--scheduler needs Dask distributed: {install_hint('cluster')}") from None
        try:
            client = Client(address, timeout="10s")
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise SweepError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
        with client:
            try:
                client.submit(_probe, pure=False).result(timeout=60)
            except Exception as exc:
                raise SweepError(f"the Dask workers cannot run a sweep ({type(exc).__name__}: {exc}); install delta-hil "
                                 "on them: pip install 'delta-hil[cluster]'") from None
            job_future = client.scatter(job, broadcast=True)
            futures = {client.submit(run_task, t, job_future, pure=False): len(t) for t in tasks}
            for fut in dask_completed(futures):
                try:
                    yield fut.result()
                except Exception as exc:  # a worker died or was lost: the runs of that task are not written
                    outcome.lost += futures[fut]
                    outcome.lost_reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
    return run


def _probe() -> str:
    import delta_hil

    return delta_hil.__version__


