"""A sweep's runs: the unit a pool or a Dask worker runs (:func:`run_task`), a row per run, never an exception."""
from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from delta_hil.bus.protocol import load_database, senders
from delta_hil.model.params import Config
from delta_hil.runtime.spec import RunSpec

from ..experiment import FIGURE_GROUPS, simulate, summarise
from .spec import FIGURES, SweepSpec


@dataclass(frozen=True)
class Job:
    """What every run of a sweep shares (sent once with each task)."""

    spec: SweepSpec  # what makes a point's configuration (:meth:`SweepSpec.resolve`; its points stay behind)
    keep_reports: bool = False

    @property
    def kind(self) -> str:
        return self.spec.kind

    @property
    def duration_s(self) -> float | None:
        """Simulated seconds of each run; None: the whole experiment."""
        return self.spec.duration_s or None

    @property
    def figures(self) -> tuple[str, ...]:
        return self.spec.figures

    @property
    def faults(self) -> tuple[str, ...]:
        return self.spec.faults


def run_task(items: list[tuple[int, int, int, dict[str, Any]]], job: Job) -> list[dict[str, Any]]:
    """Run (point, repeat, seed, the point's axis values) items one after another; a row for each, never an
    exception for a run (a run that cannot start is a row with status ``error``). The unit a pool or a Dask
    worker runs: import-level state (the reference rows) is shared between its runs. Each point's configuration
    is made here, where it runs (the sweep checked them all before the first run)."""
    return [_run_one(*item, job) for item in items]


def _run_one(point: int, repeat: int, seed: int, values: dict[str, Any], job: Job) -> dict[str, Any]:
    t0 = time.perf_counter()
    row: dict[str, Any] = {"point": point, "repeat": repeat, "seed": seed}
    try:
        cfg, overlay = job.spec.resolve(values)
        report = _lockstep(cfg, overlay, job, seed) if job.kind == "lockstep" else \
            summarise(simulate(cfg, job.duration_s, overlay, groups=FIGURE_GROUPS))
    except Exception as exc:  # a run's failure is its row, never the sweep's end
        row.update(status="error", reason=f"{type(exc).__name__}: {exc}".splitlines()[0])
        return row | {"wall_s": round(time.perf_counter() - t0, 3)}
    row.update({f: FIGURES[f](report) for f in job.figures})
    row.update(status=report["status"], reason=report.get("reason", ""), ended_at_s=report.get("ended_at_s"),
               wall_s=round(time.perf_counter() - t0, 3))
    if job.keep_reports:
        row["report"] = report
    return row


def _lockstep(cfg: Config, overlay: dict | None, job: Job, seed: int) -> dict[str, Any]:
    """A HIL run in lockstep over a loopback bus of its own; its report."""
    import tempfile

    from delta_hil.bus.choose import choose_bus

    from ..launcher import launch
    from ..runfolder import RunFolder

    spec = RunSpec(mode="lockstep", duration_s=job.duration_s, faults=job.faults, fault_seed=seed)
    db = load_database(spec.dbc)
    faults = spec.validate(cfg, senders(db))
    bus, choice = choose_bus("loopback", fresh_loopback_port=True)
    with tempfile.TemporaryDirectory(prefix="delta-hil-sweep-") as tmp, open(os.devnull, "w") as quiet, \
            contextlib.redirect_stdout(quiet):  # the launcher's progress lines: a sweep has its own display
        report, _ = launch(cfg, replace(spec, bus=bus), faults, RunFolder(str(Path(tmp) / "run"), "run", False),
                           "bus.blf", choice, plots=False, plant_overlay=overlay)
    return report


def run_seed(spec: SweepSpec, point: int, repeat: int) -> int:
    """The seed of one run (its faults' seed): fixed by the spec's seed, the point and the repeat."""
    return int(np.random.SeedSequence([spec.seed, point, repeat]).generate_state(1)[0])


