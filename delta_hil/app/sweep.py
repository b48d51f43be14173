"""``delta-hil sweep SPEC.toml``: one configuration over many points, on this machine's cores or a Dask cluster.

A spec (TOML; every key optional but one axis, see ``docs/sweeps.md`` and ``examples/*.toml``)::

    [sweep]
    config = "base.toml"        # base configuration (relative to the spec); default: the defaults
    plant_config = "rig.toml"   # base plant overlay (as --plant-config); the plant alone
    kind = "sim"                # or "lockstep": a HIL run over the loopback bus (two node processes a run)
    sampling = "grid"           # or "random": ``samples`` points drawn with ``seed``
    repeat = 1                  # runs per point (lockstep with ``faults``: each its own fault seed)
    duration_s = 15.0           # default: the whole experiment
    figures = ["cartesian_rms_mm", "joint_rms_deg_max"]      # default: all of FIGURES
    faults = ["drop:FeedbackAngles:0.01"]                    # lockstep: --fault specs of every run

    [sweep.table]               # the Markdown table printed at the end
    rows = ["controller.law"]; columns = "timing.delay_s"; figure = "cartesian_rms_mm"

    [settings]                  # fixed for every point
    "controller.law" = "gpi-predictor"

    [axes]
    "timing.delay_s" = [0.0, 0.01, 0.05]                     # values
    "predictor.omega_c" = { range = [4.0, 12.0, 2.0] }        # start, stop (inclusive), step
    "plant.robot.m_p" = { values = [1.0, 1.5], relative = "factor" }    # the plant alone, times its value
    friction = { keys = ["plant.drive.coulomb", "plant.drive.stribeck_peak"], uniform = [0.5, 2.0], relative = "factor" }
    [axes.variant]              # an axis of named bundles of settings
    "gpi-smith (paper)" = { "controller.law" = "gpi-smith" }

``section.key`` changes the configuration (the controller's nominal model and,
unless the plant overrides it, the rig); ``plant.section.key`` the rig alone
(what ``--plant-config`` may change). ``relative`` values act on the value
before the axis: the base configuration's for a setting, the plant's (after
this point's settings) for a plant key. Every point is resolved and checked
before any run starts. Results: ``DIR/results.csv`` (a row a run, written as
runs end: a rerun skips the rows there, a crash loses only the runs in flight),
``results.parquet`` when pyarrow is installed, ``sweep.png``, and with
``--keep-runs`` each run's ``report.json`` under ``DIR/runs/``.
"""
from __future__ import annotations

import contextlib
import csv
import hashlib
import itertools
import json
import math
import os
import shutil
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from controller.registry import check_settings, resolve_law
from delta_hil.core.errors import InputError
from delta_hil.core.params import Config, ConfigError, dump_config, load_config, load_plant_overlay, nest, plant_config, read_toml
from delta_hil.core.protocol import load_database, senders
from delta_hil.core.run import RunSpec, RunSpecError

from .experiment import FIGURE_GROUPS, check_delay, simulate, summarise

__all__ = ["SweepError", "SweepSpec", "Axis", "FIGURES", "load_spec", "run_sweep", "run_task", "format_table", "format_summary"]


class SweepError(InputError):
    """A spec or a sweep folder cannot be used: one line naming what is wrong and what is accepted."""


def _worst(values: Any) -> float:
    return max(values) if isinstance(values, list) else values


#: figures of merit a row can keep, from a run's report.json (None when the run ended before the window)
FIGURES: dict[str, Callable[[dict[str, Any]], Any]] = {
    "cartesian_rms_mm": lambda r: r.get("tracking", {}).get("cartesian_rms_mm"),
    "cartesian_max_mm": lambda r: r.get("tracking", {}).get("cartesian_max_mm"),
    "joint_rms_deg_max": lambda r: _worst(r.get("tracking", {}).get("joint_rms_deg")),
    "joint_max_deg": lambda r: r.get("tracking", {}).get("joint_max_deg"),
    "max_abs_v": lambda r: _worst(r["voltage"]["max_abs_v"]),
    "saturated_fraction": lambda r: r["voltage"]["saturated_fraction"],
}
#: the columns every row has besides the axes and the figures
HEAD = ("point", "repeat", "seed")
TAIL = ("status", "reason", "ended_at_s", "wall_s")
DISTRIBUTIONS = ("uniform", "normal", "choice")
KINDS = ("sim", "lockstep")
#: wall seconds a run takes per simulated second, roughly (only to size the tasks)
WALL_PER_SIM_S = {"sim": 0.01, "lockstep": 1.0}
#: a task runs several short runs, so that the scheduler's overhead (about 1 ms a task in Dask) stays negligible
TASK_S = 2.0
#: the most points a sweep takes (grid combinations or random samples): a results.csv of some 100 MB
MAX_POINTS = 1_000_000


@dataclass(frozen=True)
class Axis:
    """One axis: the settings it changes (``keys``) or named bundles of settings (``bundles``), and its values
    (grid) or distribution (random)."""

    name: str
    keys: tuple[str, ...] = ()
    values: tuple = ()
    bundles: dict[str, dict[str, Any]] = field(default_factory=dict)
    distribution: tuple[str, tuple] | None = None  # ("uniform", (lo, hi)), ("normal", (mean, std)), ("choice", values)
    relative: str | None = None  # "factor" or "offset"

    def settings(self, value: Any) -> dict[str, Any]:
        """{key: (value, relative)} this axis sets for one of its values."""
        if self.bundles:
            return {k: _relative_spec(self.name, k, v) for k, v in self.bundles[value].items()}
        return {k: (value, self.relative) for k in self.keys}

    def draw(self, rng: np.random.Generator) -> Any:
        """A random value (random sampling)."""
        kind, args = self.distribution or ("choice", tuple(self.bundles) or self.values)
        if kind == "uniform":
            return float(rng.uniform(*args))
        if kind == "normal":
            return float(rng.normal(*args))
        return args[int(rng.integers(len(args)))]


@dataclass(frozen=True)
class SweepSpec:
    """A parsed and checked spec (:func:`load_spec`)."""

    path: Path
    text: str
    axes: tuple[Axis, ...]
    base: Config
    base_overlay: dict[str, dict[str, Any]] | None
    kind: str = "sim"
    sampling: str = "grid"
    samples: int = 0
    seed: int = 0
    repeat: int = 1
    duration_s: float = 0.0
    figures: tuple[str, ...] = tuple(FIGURES)
    faults: tuple[str, ...] = ()
    runs_per_task: int = 0
    scheduler: str = ""
    table: dict[str, Any] = field(default_factory=dict)

    @property
    def columns(self) -> list[str]:
        """The header of results.csv."""
        return [*HEAD, *(a.name for a in self.axes), *self.figures, *TAIL]

    def points(self) -> list[dict[str, Any]]:
        """Every point, {axis name: value}, in a fixed order (grid: the product in spec order; random: drawn with
        ``seed``): the same spec gives the same points, which is what lets a sweep resume."""
        if self.sampling == "grid":
            return [dict(zip((a.name for a in self.axes), combo)) for combo in
                    itertools.product(*(tuple(a.bundles) if a.bundles else a.values for a in self.axes))]
        rng = np.random.default_rng(self.seed)
        return [{a.name: a.draw(rng) for a in self.axes} for _ in range(self.samples)]

    def resolve(self, point: dict[str, Any]) -> tuple[Config, dict[str, dict[str, Any]] | None]:
        """The controller's configuration and the plant overlay of one point; ConfigError (one line) if impossible."""
        own: dict[str, tuple[Any, str | None]] = {}
        for axis in self.axes:
            own.update(axis.settings(point[axis.name]))
        cfg_keys = {k: v for k, v in own.items() if not k.startswith("plant.")}
        plant_keys = {k[len("plant."):]: v for k, v in own.items() if k.startswith("plant.")}
        cfg = self.base.replace(**nest({k: _apply(k, self.base, v) for k, v in cfg_keys.items()})) if cfg_keys else self.base
        overlay = self.base_overlay
        if plant_keys:
            before = plant_config(cfg, overlay)
            overlay = _merged(overlay, nest({k: _apply(k, before, v) for k, v in plant_keys.items()}))
        rig = plant_config(cfg, overlay)  # checks what the plant may change and the values
        check_settings(resolve_law(cfg.controller.law), cfg)
        duration = self.duration_s or cfg.trajectory.default_duration_s
        check_delay(cfg, duration, "the input delay")
        check_delay(rig, duration, "the plant's input delay")
        return cfg, overlay or None


def _merged(overlay: dict[str, dict[str, Any]] | None, more: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """A plant overlay with ``more`` laid over it (a new dict; the sections copied)."""
    out = {s: dict(v) for s, v in (overlay or {}).items()}
    for section, values in more.items():
        out.setdefault(section, {}).update(values)
    return out


def _relative_spec(axis: str, key: str, v: Any) -> tuple[Any, str | None]:
    """A bundle's value: plain, or {factor = x} / {offset = x}."""
    if isinstance(v, dict):
        if len(v) != 1 or next(iter(v)) not in ("factor", "offset"):
            raise ConfigError(f"axis {axis}: {key} = {v!r}; a bundle's value is a value, {{factor = x}} or {{offset = x}}")
        (rel, x), = v.items()
        return x, rel
    return v, None


def _apply(key: str, before: Config, spec: tuple[Any, str | None]) -> Any:
    """A setting's value: as given, or times / plus its value in ``before``."""
    value, rel = spec
    if rel is None:
        return value
    section, _, name = key.partition(".")
    try:
        now = getattr(getattr(before, section), name)
    except AttributeError:
        raise ConfigError(f"unknown setting {key}") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or isinstance(now, (bool, str)):
        raise ConfigError(f"{key}: relative = \"{rel}\" needs a number acting on a number, got {value!r} on {now!r}")
    one = (lambda x: x * value) if rel == "factor" else (lambda x: x + value)
    return tuple(one(x) for x in now) if isinstance(now, tuple) else one(now)


# -- the spec --------------------------------------------------------------------------------------------------
SWEEP_KEYS = ("config", "plant_config", "kind", "sampling", "samples", "seed", "repeat", "duration_s", "figures",
              "faults", "runs_per_task", "scheduler", "table")
TABLE_KEYS = ("rows", "columns", "figure", "format")


def load_spec(path: str | Path) -> SweepSpec:
    """Read and check a spec; SweepError (one line) for anything that would fail later: unknown keys and figures,
    empty axes, a distribution in a grid, a point whose configuration is impossible."""
    p = Path(path)
    try:
        data = read_toml(p, "sweep spec")
    except ConfigError as exc:
        raise SweepError(str(exc)) from None
    text = p.read_text()
    if bad := sorted(set(data) - {"sweep", "settings", "axes"}):
        raise SweepError(f"sweep spec: unknown table [{bad[0]}]; accepted: [sweep], [settings], [axes]")
    sw = data.get("sweep", {})
    if bad := sorted(set(sw) - set(SWEEP_KEYS)):
        raise SweepError(f"sweep spec: unknown key sweep.{bad[0]}; accepted: {', '.join(SWEEP_KEYS)}")
    here = p.parent
    try:
        base = load_config(here / sw["config"]) if "config" in sw else Config()
        overlay = load_plant_overlay(here / sw["plant_config"], base) if "plant_config" in sw else None
        base, overlay = _settings(data.get("settings", {}), base, overlay)
    except ConfigError as exc:
        raise SweepError(f"sweep spec: {exc}") from None
    kind, sampling = sw.get("kind", "sim"), sw.get("sampling", "grid")
    if kind not in KINDS:
        raise SweepError(f"sweep.kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if sampling not in ("grid", "random"):
        raise SweepError(f"sweep.sampling must be grid or random, got {sampling!r}")
    samples, seed, repeat, per_task = (_int(sw, k, d, lo) for k, d, lo in
                                       (("samples", 0, 0), ("seed", 0, 0), ("repeat", 1, 1), ("runs_per_task", 0, 0)))
    if sampling == "random" and samples < 1:
        raise SweepError("sweep.samples must be a whole number >= 1 with sampling = \"random\"")
    if sampling == "grid" and "samples" in sw:
        raise SweepError("sweep.samples is for sampling = \"random\"; a grid has one point per combination of values")
    faults = tuple(_strings(sw, "faults"))
    if faults and kind != "lockstep":
        raise SweepError("sweep.faults needs kind = \"lockstep\" (a sim run has no bus to fault)")
    if repeat > 1 and not faults:
        raise SweepError(f"sweep.repeat = {repeat}: a run without faults is deterministic (every repeat gives the same "
                         "figures); repeats need kind = \"lockstep\" with sweep.faults")
    duration = sw.get("duration_s", 0.0)
    if duration != 0.0 and not (isinstance(duration, (int, float)) and not isinstance(duration, bool) and 0 < duration < 1e6):
        raise SweepError(f"sweep.duration_s must be > 0 s and below 1e6 s, got {duration!r}")
    figures = tuple(_strings(sw, "figures")) or tuple(FIGURES)
    if bad := [f for f in figures if f not in FIGURES]:
        raise SweepError(f"sweep.figures: unknown figure {bad[0]!r}; accepted: {', '.join(FIGURES)}")
    axes = _axes(data.get("axes", {}), sampling)
    if sampling == "grid":
        _check_count("the grid", math.prod(len(a.bundles) if a.bundles else len(a.values) for a in axes))
    else:
        _check_count("sweep.samples", samples)
    if faults:  # every run would be an error row: check them once, here
        try:
            RunSpec(mode="lockstep", faults=faults).validate(base, senders(load_database()))
        except (RunSpecError, ConfigError) as exc:
            raise SweepError(f"sweep.faults: {exc}") from None
    spec = SweepSpec(p, text, axes, base, overlay, kind, sampling, samples, seed, repeat, float(duration), figures,
                     faults, per_task, str(sw.get("scheduler", "")), _table(sw.get("table", {}), axes, figures))
    for i, point in enumerate(spec.points()):
        try:
            spec.resolve(point)
        except ConfigError as exc:
            raise SweepError(f"point {i} ({_describe(point)}): {exc}") from None
    return spec


def _settings(table: dict[str, Any], base: Config, overlay: dict | None) -> tuple[Config, dict | None]:
    """[settings]: fixed values for every point ("section.key" the configuration, "plant.section.key" the plant)."""
    for key in table:
        _check_key("[settings]", key)
    own = {k: v for k, v in table.items() if not k.startswith("plant.")}
    plant = {k[len("plant."):]: v for k, v in table.items() if k.startswith("plant.")}
    base = base.replace(**nest(own)) if own else base
    if plant:
        overlay = _merged(overlay, nest(plant))
        plant_config(base, overlay)
    return base, overlay


def _int(sw: dict, key: str, default: int, lo: int) -> int:
    v = sw.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise SweepError(f"sweep.{key} must be a whole number >= {lo}, got {v!r}")
    return v


def _strings(sw: dict, key: str) -> list[str]:
    v = sw.get(key, [])
    if not (isinstance(v, list) and all(isinstance(x, str) for x in v)):
        raise SweepError(f"sweep.{key} must be a list of strings, got {v!r}")
    return v


def _axes(data: dict[str, Any], sampling: str) -> tuple[Axis, ...]:
    if not data:
        raise SweepError("sweep spec: no axes; give at least one in [axes], e.g. \"timing.delay_s\" = [0.0, 0.01]")
    return tuple(_axis(name, v, sampling) for name, v in data.items())


def _axis(name: str, v: Any, sampling: str) -> Axis:
    if "." not in name and isinstance(v, dict) and "keys" in v:  # a named axis of several settings: one value, each
        v = dict(v)
        keys = v.pop("keys")
        if not (isinstance(keys, list) and keys and all(isinstance(k, str) for k in keys)):
            raise SweepError(f"axis {name}: keys must be a non-empty list of settings, got {keys!r}")
        return replace(_axis(",".join(keys), v, sampling), name=name)
    if "." not in name:  # named bundles
        if not isinstance(v, dict) or not v or not all(isinstance(b, dict) for b in v.values()):
            raise SweepError(f"axis {name}: an axis without a dotted key is a table of named bundles of settings "
                             f"(an empty one changes nothing), e.g. [axes.{name}] \"paper\" = {{ \"controller.law\" = \"gpi-smith\" }}")
        for label, bundle in v.items():
            for key, x in bundle.items():
                _check_key(f"axis {name}, {label!r}", key)
                try:
                    _relative_spec(name, key, x)
                except ConfigError as exc:
                    raise SweepError(str(exc)) from None
        return Axis(name, bundles=v)
    keys = tuple(k.strip() for k in name.split(","))
    for k in keys:
        _check_key(f"axis {name}", k)
    relative = None
    if isinstance(v, dict):
        v = dict(v)
        relative = v.pop("relative", None)
        if relative not in (None, "factor", "offset"):
            raise SweepError(f"axis {name}: relative must be \"factor\" or \"offset\", got {relative!r}")
        if len(v) != 1:
            raise SweepError(f"axis {name}: give one of values, range, linspace, {', '.join(DISTRIBUTIONS)} (and relative)")
        (form, args), = v.items()
        values, distribution = _values(name, form, args, sampling)
    elif isinstance(v, list):
        values, distribution = tuple(v), None
    else:
        raise SweepError(f"axis {name}: expected a list of values or a table (values, range, linspace, "
                         f"{', '.join(DISTRIBUTIONS)}), got {v!r}")
    if distribution is None and not values:
        raise SweepError(f"axis {name} is empty; give at least one value")
    return Axis(name, keys, values, distribution=distribution, relative=relative)


def _values(name: str, form: str, args: Any, sampling: str) -> tuple[tuple, tuple[str, tuple] | None]:
    if form == "values" or form == "choice":
        if not isinstance(args, list) or not args:
            raise SweepError(f"axis {name}: {form} must be a non-empty list, got {args!r}")
        return tuple(args), (("choice", tuple(args)) if form == "choice" else None)
    nums = args if isinstance(args, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in args) else None
    if nums is not None and not all(math.isfinite(x) for x in nums):
        raise SweepError(f"axis {name}: {form} needs finite numbers, got {args!r}")
    if form == "range":
        if nums is None or len(nums) != 3 or not nums[2] > 0 or nums[1] < nums[0]:
            raise SweepError(f"axis {name}: range = [start, stop, step] with stop >= start and step > 0, got {args!r}")
        n = int(math.floor((nums[1] - nums[0]) / nums[2] + 1e-9)) + 1
        _check_count(f"axis {name}: range {args!r}", n)
        return tuple(float(nums[0] + i * nums[2]) for i in range(n)), None
    if form == "linspace":
        if nums is None or len(nums) != 3 or int(nums[2]) != nums[2] or nums[2] < 1:
            raise SweepError(f"axis {name}: linspace = [start, stop, count] with a whole count >= 1, got {args!r}")
        _check_count(f"axis {name}: linspace {args!r}", int(nums[2]))
        return tuple(float(x) for x in np.linspace(nums[0], nums[1], int(nums[2]))), None
    if form in ("uniform", "normal"):
        if sampling != "random":
            raise SweepError(f"axis {name}: {form} draws values, which needs sweep.sampling = \"random\"")
        if nums is None or len(nums) != 2 or not (nums[1] > nums[0] if form == "uniform" else nums[1] >= 0):
            raise SweepError(f"axis {name}: {form} = {'[low, high] with high > low' if form == 'uniform' else '[mean, std] with std >= 0'}, "
                             f"got {args!r}")
        return (), (form, tuple(float(x) for x in nums))
    raise SweepError(f"axis {name}: unknown form {form!r}; accepted: values, range, linspace, {', '.join(DISTRIBUTIONS)}")


def _check_count(what: str, n: int) -> None:
    """Refuse more than MAX_POINTS points (or values on one axis) before any is built, with the count."""
    if n > MAX_POINTS:
        raise SweepError(f"{what} gives {n:,} points; a sweep takes at most {MAX_POINTS:,} (split it into several "
                         "specs, or sample it: sampling = \"random\")")


def _check_key(where: str, key: str) -> None:
    parts = key.split(".")
    if not (len(parts) == 2 or (len(parts) == 3 and parts[0] == "plant")) or not all(parts):
        raise SweepError(f"{where}: {key!r} is not a setting; give section.key (the configuration) or "
                         "plant.section.key (the plant alone)")


def _table(t: dict[str, Any], axes: tuple[Axis, ...], figures: tuple[str, ...]) -> dict[str, Any]:
    if not t:
        return {}
    if bad := sorted(set(t) - set(TABLE_KEYS)):
        raise SweepError(f"sweep.table: unknown key {bad[0]}; accepted: {', '.join(TABLE_KEYS)}")
    names = [a.name for a in axes]
    rows = t.get("rows", [])
    rows = [rows] if isinstance(rows, str) else rows
    cols = t.get("columns")
    for n in [*rows, cols]:
        if n not in names:
            raise SweepError(f"sweep.table: {n!r} is not an axis; axes: {', '.join(names)}")
    figure = t.get("figure", figures[0])
    if figure not in figures:
        raise SweepError(f"sweep.table.figure must be one of the kept figures ({', '.join(figures)}), got {figure!r}")
    fmt = t.get("format", "{:.2f}")
    try:
        fmt.format(1.0)
    except (ValueError, IndexError, AttributeError) as exc:
        raise SweepError(f"sweep.table.format {fmt!r} is not a format for one number: {exc}") from None
    return {"rows": rows, "columns": cols, "figure": figure, "format": fmt}


def _describe(point: dict[str, Any]) -> str:
    return ", ".join(f"{k} = {v!r}" for k, v in point.items())


# -- running ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Job:
    """What every run of a sweep shares (sent once with each task)."""

    kind: str
    duration_s: float | None
    figures: tuple[str, ...]
    faults: tuple[str, ...] = ()
    keep_reports: bool = False


def run_task(items: list[tuple[int, int, int, Config, dict | None]], job: Job) -> list[dict[str, Any]]:
    """Run (point, repeat, seed, config, plant overlay) items one after another; a row for each, never an
    exception for a run (a run that cannot start is a row with status ``error``). The unit a pool or a Dask
    worker runs: import-level state (the reference rows) is shared between its runs."""
    return [_run_one(*item, job) for item in items]


def _run_one(point: int, repeat: int, seed: int, cfg: Config, overlay: dict | None, job: Job) -> dict[str, Any]:
    t0 = time.perf_counter()
    row: dict[str, Any] = {"point": point, "repeat": repeat, "seed": seed}
    try:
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

    from delta_hil.core.buses import choose_bus

    from .launcher import launch
    from .runfolder import RunFolder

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


class Results:
    """``DIR/results.csv``: read what is there (a torn last line dropped), then append a row per finished run."""

    def __init__(self, folder: Path, spec: SweepSpec, points: list[dict[str, Any]] | None = None) -> None:
        self.path, self.columns = folder / "results.csv", spec.columns
        self.rows: list[dict[str, str]] = []
        self.redone: Counter[str] = Counter()  # rows of the file that are run again, by why
        if self.path.exists():
            with self.path.open(newline="") as f:
                reader = csv.DictReader(f)
                if reader.fieldnames != self.columns:
                    raise SweepError(f"{self.path} has other columns than this spec's: a different sweep; "
                                     "use another --out")
                rows = [r for r in reader if None not in r.values() and None not in r and r["status"]]
            self.rows = self._checked(rows, spec, points if points is not None else spec.points())
        with self.path.open("w", newline="") as f:  # rewritten whole: a run cut short mid-line leaves nothing behind
            w = csv.DictWriter(f, self.columns)
            w.writeheader()
            w.writerows(self.rows)
        self.done = {(int(r["point"]), int(r["repeat"])) for r in self.rows}
        self._file = self.path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, self.columns)

    def _checked(self, rows: list[dict[str, str]], spec: SweepSpec, points: list[dict[str, Any]]) -> list[dict[str, str]]:
        """The rows that belong to this spec's runs, once each (a hand-edited or corrupted file's others are run
        again, counted in :attr:`redone`)."""
        kept: dict[tuple[int, int], dict[str, str]] = {}
        for r in rows:
            try:
                key = (int(r["point"]), int(r["repeat"]))
            except ValueError:
                self.redone["a point or repeat that is not a whole number"] += 1
                continue
            if not (0 <= key[0] < len(points) and 0 <= key[1] < spec.repeat):
                self.redone["a point the spec does not have"] += 1
            elif key in kept:
                self.redone["a run listed twice"] += 1
                del kept[key]  # which of the two is right cannot be told: both are run again
            elif any(r.get(a.name) != _cell(json.dumps(v) if isinstance(v, (list, dict)) else v)
                     for a, v in ((a, points[key[0]][a.name]) for a in spec.axes)):
                self.redone["axis values other than the spec's point"] += 1
            else:
                kept[key] = r
        return list(kept.values())

    def add(self, row: dict[str, Any]) -> None:
        """One finished run, on disk at once."""
        out = {k: _cell(row.get(k)) for k in self.columns}
        self._writer.writerow(out)
        self._file.flush()
        self.rows.append(out)

    def close(self) -> None:
        """Closed, the rows in point order (they are written in the order runs end)."""
        self._file.close()
        self.rows.sort(key=lambda r: (int(r["point"]), int(r["repeat"])))
        tmp = self.path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, self.columns)
            w.writeheader()
            w.writerows(self.rows)
        tmp.replace(self.path)  # atomic: a crash here leaves the unsorted file, never half of one


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)  # exact: a figure read back is the figure written
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return str(v)


def fingerprint(spec: SweepSpec) -> str:
    """What makes two sweeps the same: the spec's text and the configurations it loaded."""
    h = hashlib.sha256(spec.text.encode())
    h.update(dump_config(spec.base).encode())
    h.update(json.dumps(spec.base_overlay, sort_keys=True).encode())
    return h.hexdigest()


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
    job = Job(spec.kind, spec.duration_s or None, spec.figures, spec.faults, keep_runs)
    items, axis_values = [], {}
    for i, point in enumerate(points):
        axis_values[i] = point
        for r in range(spec.repeat):
            if (i, r) not in results.done:
                cfg, overlay = spec.resolve(point)
                items.append((i, r, run_seed(spec, i, r), cfg, overlay))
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
                                for a, v in axis_values[row["point"]].items()}, **row})
                outcome.finished += 1
                outcome.failed += row["status"] != "completed"
                bar.update(1)
                bar.set_postfix_str(f"{outcome.failed} not completed", refresh=False)
    finally:
        bar.close()
        results.close()
    outcome.files.append(results.path)
    outcome.rows = results.rows
    if (pq := _parquet(results.path)) is not None:
        outcome.files.append(pq)
    if plots and results.rows:
        from .plots import plot_sweep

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
        # spawn: a worker starts clean (no copy of this process's threads), imports once and keeps its caches
        with _worker_env(), ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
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
            raise SweepError("--scheduler needs Dask distributed: pip install 'delta-hil[cluster]'") from None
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


def _parquet(csv_path: Path) -> Path | None:
    """results.parquet beside the CSV when pyarrow is installed (the CSV stays the record)."""
    try:
        import pyarrow.csv as pacsv
        import pyarrow.parquet as pq
    except ImportError:
        return None
    out = csv_path.with_suffix(".parquet")
    pq.write_table(pacsv.read_csv(csv_path), out)
    return out


def format_summary(rows: list[dict[str, str]], spec: SweepSpec) -> str:
    """Per kept figure over the completed runs: p5, median, p95 and max (a Markdown table), and the statuses."""
    done = [r for r in rows if r["status"] == "completed"]
    statuses = ", ".join(f"{n} {s}" for s, n in sorted(Counter(r["status"] for r in rows).items()))
    lines = ["| figure | runs | p5 | median | p95 | max |", "|---|---|---|---|---|---|"]
    for f in spec.figures:
        v = np.array([float(r[f]) for r in done if r[f] != ""])
        if v.size:
            p5, p50, p95 = np.percentile(v, [5, 50, 95])
            lines.append(f"| {f} | {v.size} | {p5:.4g} | {p50:.4g} | {p95:.4g} | {v.max():.4g} |")
    return "\n".join(lines) + f"\n\n{len(rows)} runs: {statuses}"


def format_table(rows: list[dict[str, str]], spec: SweepSpec) -> str:
    """The spec's Markdown table (``[sweep.table]``): rows by the row axes, a column per value of the column
    axis, the figure in its format (the status where a run did not complete; the mean where several runs share a
    cell, with their count; ", sat N %" where more than 1 % of a run's ticks saturated the rails)."""
    t = spec.table
    if not t:
        return ""
    col_values = list(dict.fromkeys(r[t["columns"]] for r in rows))
    cells: dict[tuple, dict[str, list[dict]]] = {}
    for r in rows:
        cells.setdefault(tuple(r[a] for a in t["rows"]), {}).setdefault(r[t["columns"]], []).append(r)
    head = [*t["rows"], *(f"{t['columns']} = {v}" for v in col_values)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, by_col in cells.items():
        out = []
        for v in col_values:
            runs = by_col.get(v, [])
            done = [float(r[t["figure"]]) for r in runs if r["status"] == "completed" and r[t["figure"]] != ""]
            if not runs:
                out.append("")
            elif len(done) == len(runs):
                mean = sum(done) / len(done)
                sat = max((float(r["saturated_fraction"]) for r in runs if r.get("saturated_fraction")), default=0.0)
                out.append(t["format"].format(mean) + (f" (n = {len(done)})" if len(done) > 1 else "")
                           + (f", sat {100 * sat:.0f} %" if sat > 0.01 else ""))
            else:
                bad = next(r for r in runs if r["status"] != "completed")
                at = f" at {float(bad['ended_at_s']):.2f} s" if bad["ended_at_s"] else ""
                out.append(f"{bad['status']}{at}" + (f" ({len(runs) - len(done)} of {len(runs)})" if len(runs) > 1 else ""))
        lines.append("| " + " | ".join([*key, *out]) + " |")
    return "\n".join(lines)

