"""A sweep's spec: its TOML read and checked (:func:`load_spec`), its axes and points, the figures a row keeps."""
from __future__ import annotations

import itertools
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from controller.registry import check_settings, resolve_law
from delta_hil.bus.protocol import load_database, senders
from delta_hil.errors import InputError
from delta_hil.model.params import Config, ConfigError, load_config, load_plant_overlay, nest, plant_config, read_toml
from delta_hil.runtime.spec import RunSpec, RunSpecError

from ..experiment import check_delay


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

    @property
    def count(self) -> int:
        """How many points (without making them)."""
        return _count(self.axes, self.sampling, self.samples)

    def points(self) -> list[dict[str, Any]]:
        """Every point, {axis name: value}, in a fixed order (grid: the product in spec order; random: drawn with
        ``seed``): the same spec gives the same points, which is what lets a sweep resume. Made once (the list is
        shared: do not change it); not pickled with the spec (a worker gets its points in its task)."""
        if "_points" not in self.__dict__:
            if self.sampling == "grid":
                made = [dict(zip((a.name for a in self.axes), combo)) for combo in
                        itertools.product(*(tuple(a.bundles) if a.bundles else a.values for a in self.axes))]
            else:
                rng = np.random.default_rng(self.seed)
                made = [{a.name: a.draw(rng) for a in self.axes} for _ in range(self.samples)]
            self.__dict__["_points"] = made  # a frozen dataclass: its cache goes around __setattr__
        return self.__dict__["_points"]

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "_points"}

    def check(self, progress: bool = False) -> None:
        """Resolve every point once (:meth:`resolve`): SweepError naming the first impossible one. ``progress``: a
        bar on stderr, since a million points take minutes."""
        from tqdm import tqdm

        points = self.points()
        with tqdm(total=len(points), unit="point", file=sys.stderr, disable=not progress, desc="checking",
                  dynamic_ncols=True, mininterval=0.5) as bar:
            for i, point in enumerate(points):
                try:
                    self.resolve(point)
                except ConfigError as exc:
                    raise SweepError(f"point {i} ({_describe(point)}): {exc}") from None
                if i % 256 == 255:
                    bar.update(256)
            bar.update(len(points) - bar.n)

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


def load_spec(path: str | Path, check: bool = True, progress: bool = False) -> SweepSpec:
    """Read and check a spec; SweepError (one line) for anything that would fail later: unknown keys and figures,
    empty axes, a distribution in a grid and, with ``check`` (:meth:`SweepSpec.check`, ``progress`` its bar), a
    point whose configuration is impossible."""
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
    _check_count("the grid" if sampling == "grid" else "sweep.samples", _count(axes, sampling, samples))
    if faults:  # every run would be an error row: check them once, here
        try:
            RunSpec(mode="lockstep", faults=faults).validate(base, senders(load_database()))
        except (RunSpecError, ConfigError) as exc:
            raise SweepError(f"sweep.faults: {exc}") from None
    spec = SweepSpec(p, text, axes, base, overlay, kind, sampling, samples, seed, repeat, float(duration), figures,
                     faults, per_task, str(sw.get("scheduler", "")), _table(sw.get("table", {}), axes, figures))
    if check:
        spec.check(progress)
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


def _count(axes: tuple[Axis, ...], sampling: str, samples: int) -> int:
    """The points of a grid (the product of its axes' lengths) or of a random sampling."""
    return math.prod(len(a.bundles) if a.bundles else len(a.values) for a in axes) if sampling == "grid" else samples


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


