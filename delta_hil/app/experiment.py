"""One closed-loop experiment: telemetry, figures of merit, the run folder.

``simulate`` runs the controller and the plant in one process, tick by tick,
exactly as the two CAN nodes exchange data: the controller sees only the
encoder counters, the plant only the DAC codes. Tick k: the plant's counters
after k samples go to the controller, whose DAC codes for tick k go back into
the plant at the sample boundary.
"""
from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.fast import tick
from controller.loop import Controller
from controller.registry import resolve_law
from delta_hil.model.params import Config, ConfigError, plant_config
from delta_hil.runtime.spec import RunStatus
from delta_hil.runtime.telemetry import Telemetry, TelemetrySource, write_csv
from delta_hil.system.compiled import choose, kernel
from plant_emulator.plant import Plant

from .runfolder import WriteError, parquet_beside, write_atomic

__all__ = ["RunResult", "simulate", "summarise", "write_run", "DIVERGED_ERROR_DEG", "FIGURE_GROUPS", "check_delay", "figures_window"]

#: a joint tracking error beyond this ends the run as "diverged" (the real arms would hit their stops)
DIVERGED_ERROR_DEG = 45.0
#: the compiled closed loop (one call a run) and where each telemetry group comes from in it
_closedloop = choose("delta_hil.app.closedloop")


@dataclass
class RunResult:
    """What a run produced: telemetry, how it ended, and timing."""

    config: Config  # the controller's (and, without a plant overlay, the plant's)
    telemetry: TelemetrySource
    status: RunStatus = RunStatus.COMPLETED
    reason: str = ""
    ended_at_s: float | None = None
    wall_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)
    plant_overlay: dict[str, dict[str, Any]] | None = None  # what the plant's configuration changed (--plant-config)


def _divergence(theta: Sequence[float], ref: Sequence[float]) -> str:
    """Why the run has diverged (a joint's tracking error past :data:`DIVERGED_ERROR_DEG`), or "" (floats: per tick)."""
    err = math.degrees(max(abs(theta[0] - ref[0]), abs(theta[1] - ref[1]), abs(theta[2] - ref[2])))
    return f"joint tracking error {err:.1f} deg exceeds {DIVERGED_ERROR_DEG} deg" if err > DIVERGED_ERROR_DEG else ""


def check_delay(cfg: Config, duration_s: float, what: str) -> None:
    """ConfigError (one line) when the delay of ``cfg`` is not shorter than the run: only the FIFO's 0 V would
    ever reach the rig. ``what`` names the delay ("the input delay", "the plant's input delay")."""
    t = cfg.timing
    if t.delay_samples * t.sample_time_s >= duration_s:
        raise ConfigError(f"{what} ({t.delay_samples * t.sample_time_s * 1e3:g} ms) must be shorter than the run "
                          f"({duration_s:g} s): no command would reach the rig")


#: the telemetry groups the figures of merit (:func:`summarise`) read: all a sweep point records
FIGURE_GROUPS = ("theta_ref", "theta_true", "p_ref", "p_true", "v_cmd")


def simulate(config: Config, duration_s: float | None = None,
             plant_overlay: dict[str, dict[str, Any]] | None = None, groups: tuple[str, ...] | None = None) -> RunResult:
    """In-process closed loop (``delta-hil sim``); ends by the plant's own rule (:meth:`Plant.step_checked`), a
    controller fault, or a tracking error past :data:`DIVERGED_ERROR_DEG` (a rule of the simulator: the plant
    node does not know the reference). ``plant_overlay`` (``--plant-config``): what the rig has that the controller's
    nominal model (``config``) does not know (its masses, friction, real delay, ...; see :func:`plant_config`).
    ``groups``: the telemetry groups to keep (default all; :data:`FIGURE_GROUPS` for the figures alone)."""
    t0 = time.perf_counter()
    ctl = Controller(config, duration_s)
    plant = Plant(plant_config(config, plant_overlay))
    ticks = int(round(ctl.duration_s / ctl.Ts))
    tel = Telemetry(ticks, ctl.Ts) if groups is None else Telemetry(ticks, ctl.Ts, groups=groups)
    result = RunResult(config, tel, plant_overlay=plant_overlay or None)
    t_loop = time.perf_counter()
    if ctl.table is not None:  # a built-in law and a run within one reference chunk: the compiled loop
        _run_compiled(ctl, plant, ticks, tel, result)
    else:
        _run_python(ctl, plant, ticks, tel, result, groups)
    result.wall_s = time.perf_counter() - t0
    result.extra["loop_wall_s"] = time.perf_counter() - t_loop
    result.extra["b0"] = list(ctl.b0)
    result.extra["estimates"] = ctl.law.estimates()
    result.extra["max_constraint_drift_m"] = plant.max_drift_m
    result.extra["window_s"] = figures_window(ctl.config, ticks * ctl.Ts)
    return result


def _run_python(ctl: Controller, plant: Plant, ticks: int, tel: Telemetry, result: RunResult,
                groups: tuple[str, ...] | None) -> None:
    """The closed loop tick by tick in Python (a law in Python, a run longer than one reference chunk)."""
    for k in range(ticks):
        codes = ctl.step_counts(plant.counts)
        signals = ctl.signals(k)
        signals["theta_true"], signals["p_true"] = plant.theta, plant.p
        tel.record(k, signals if groups is None else {g: signals[g] for g in groups})
        ended: tuple[RunStatus, str] | None = None
        if ctl.fault:
            ended = RunStatus.FAULT, ctl.fault
        elif why := _divergence(plant.theta, signals["theta_ref"]):
            ended = RunStatus.DIVERGED, why
        else:
            ended = plant.step_checked(codes)
        if ended is not None:
            result.status, result.reason = ended
            result.ended_at_s = k * ctl.Ts
            return


def _sources() -> dict[str, tuple[int, str]]:
    """Where each telemetry group is in the compiled loop: (source, name of its index there)."""
    S = _closedloop.SOURCES
    loop = {g: (S["loop_x"], g) for g in ("theta_meas", "theta_hat", "omega_hat", "psi_now", "psi_pred", "v_cmd",
                                           "v_applied", "estimate")}
    return {**loop, "dac_code": (S["loop_n"], "codes"), "theta_true": (S["rig_x"], "theta"), "p_true": (S["rig_x"], "p"),
            "theta_ref": (S["ref_theta"], ""), "p_ref": (S["ref_p"], "")}


def _run_compiled(ctl: Controller, plant: Plant, ticks: int, tel: Telemetry, result: RunResult) -> None:
    """The closed loop as one compiled call (:mod:`delta_hil.app.closedloop`); the same rows, endings and words as
    :func:`_run_python` (a test runs both)."""
    assert ctl.table is not None
    names, S = list(tel.data), _closedloop.SOURCES
    where = _sources()
    index = {S["loop_x"]: tick.X_INDEX, S["loop_n"]: tick.N_INDEX, S["rig_x"]: kernel.X_INDEX}
    sources = np.array([where[g][0] for g in names], dtype=np.int_)
    offsets = np.array([index[where[g][0]][where[g][1]] if where[g][1] else 0 for g in names], dtype=np.int_)
    out = np.empty((ticks, 3 * len(names)))
    X, N = kernel.X_INDEX, kernel.N_INDEX
    th_ref, p_ref = ctl.table.theta, ctl.table.p
    k, how, status = _closedloop.run(ctl.loop, plant.rig, ticks, th_ref, p_ref, ctl.reference.ticks, sources, offsets,
                                     out, (X["theta"], X["p"], N["counts"], N["hit"], N["enabled"], tick.N_INDEX["codes"],
                                           tick.N_INDEX["fault"]), DIVERGED_ERROR_DEG)
    for i, g in enumerate(names):
        tel.data[g][:k + 1] = out[:k + 1, 3 * i:3 * i + 3]
    tel.n = k + 1
    E = _closedloop.ENDINGS
    ended: tuple[RunStatus, str] | None = None
    if how == E["fault"]:
        ctl._latched(k, status, (math.nan,) * 3)
        ended = RunStatus.FAULT, str(ctl.fault)
    elif how == E["diverged"]:
        ended = RunStatus.DIVERGED, _divergence(plant.theta, tuple(th_ref[min(k, len(th_ref) - 1)].tolist()))
    elif how == E["plant"]:
        ended = RunStatus.DIVERGED, str(plant.diverged(status))
    elif how == E["limit"]:
        ended = plant.ended(ctl.codes)
    if ended is not None:
        result.status, result.reason = ended
        result.ended_at_s = k * ctl.Ts


def figures_window(cfg: Config, duration_s: float) -> list[float]:
    """The time window of the figures of merit [s]: the constant-speed circle (the paper's trajectory, once the
    run reaches it), else the whole run."""
    if cfg.trajectory.kind == "paper" and duration_s > cfg.trajectory.constant_speed_s:
        return [cfg.trajectory.constant_speed_s, duration_s]
    return [0.0, duration_s]


def summarise(result: RunResult, mode: str = "in-process") -> dict[str, Any]:
    """report.json content, accumulated chunk by chunk (a long run is never in memory at once); the shape is open
    for the HIL figures (bus, timing)."""
    cfg, tel = result.config, result.telemetry
    lo, hi = result.extra["window_s"]
    ignored = resolve_law(cfg.controller.law).ignores  # what the law does not read is null, not a default
    report: dict[str, Any] = {
        "status": str(result.status),
        "mode": mode,
        "controller": cfg.controller.law,
        "preview": None if "controller.preview" in ignored else cfg.controller.preview,
        "b0": None if "controller.b0" in ignored else cfg.controller.b0,
        "b0_rad_s2_per_v": None if "controller.b0" in ignored else result.extra["b0"],
        "delay_ms": cfg.timing.delay_samples * cfg.timing.sample_time_s * 1e3,
        "duration_s": round(tel.n * tel.Ts, 9),
        "ticks": tel.n,
        "wall_s": round(result.wall_s, 3),
    }
    if "loop_wall_s" in result.extra:  # the tick loop alone, without building the models
        report["loop_wall_s"] = round(result.extra["loop_wall_s"], 3)
    if result.status != "completed":
        report["ended_at_s"] = result.ended_at_s
        report["reason"] = result.reason
    n_err, je2, je_max, ce2, ce_max = 0, np.zeros(3), 0.0, 0.0, 0.0
    n_v, v_max, saturated, non_finite = 0, np.zeros(3), 0, 0
    bounds = _AtBound(tel.Ts)
    for part in tel.chunks():
        if "estimate" in part.data:
            bounds.add(part.t, part["estimate"][:, 2])
        t = part.t
        # rows both sides recorded (a node killed mid-run leaves the rest of its columns empty)
        complete = np.all(np.isfinite(part["theta_true"]), axis=1) & np.all(np.isfinite(part["theta_ref"]), axis=1)
        sel = (t >= lo - 1e-9) & (t <= hi + 1e-9) & complete
        if np.any(sel):
            je = np.degrees(part["theta_true"][sel] - part["theta_ref"][sel])
            ce = np.linalg.norm(part["p_true"][sel] - part["p_ref"][sel], axis=1) * 1e3
            n_err += int(sel.sum())
            je2 += np.sum(je**2, axis=0)
            je_max, ce2, ce_max = max(je_max, float(np.max(np.abs(je)))), ce2 + float(np.sum(ce**2)), max(ce_max, float(np.max(ce)))
        # every tick the controller recorded counts, a non-finite command (a law's NaN or inf) as its own figure
        ran = np.all(np.isfinite(part["theta_ref"]), axis=1)
        finite = np.all(np.isfinite(part["v_cmd"]), axis=1)
        v = part["v_cmd"][ran & finite]
        n_v += int(ran.sum())
        non_finite += int((ran & ~finite).sum())
        if len(v):
            v_max = np.maximum(v_max, np.max(np.abs(v), axis=0))
            saturated += int(np.sum(np.any(np.abs(v) > cfg.amplifier.rail_v, axis=1)))
    if n_err:
        report["tracking"] = {
            "window_s": [lo, hi],
            "joint_rms_deg": np.sqrt(je2 / n_err).round(4).tolist(),
            "joint_max_deg": round(je_max, 4),
            "cartesian_rms_mm": round(float(np.sqrt(ce2 / n_err)), 4),
            "cartesian_max_mm": round(ce_max, 4),
        }
    report["voltage"] = {
        "max_abs_v": v_max.round(3).tolist(),
        "saturated_fraction": round(saturated / n_v, 5) if n_v else 0.0,
        "non_finite_ticks": non_finite,
    }
    report["plant"] = {"max_constraint_drift_m": result.extra["max_constraint_drift_m"]}
    if result.extra.get("estimates"):  # what the law estimated on line (gpi-predictor's payload)
        report["estimates"] = {**result.extra["estimates"], "at_bound": bounds.summary()}
    report["config"] = cfg.to_dict()
    if result.plant_overlay:  # the plant is not the controller's nominal model: what differs, and the real delay
        plant_cfg = plant_config(cfg, result.plant_overlay)
        report["plant_config"] = {"overlay": result.plant_overlay, "config": plant_cfg.to_dict(),
                                  "delay_ms": plant_cfg.timing.delay_samples * plant_cfg.timing.sample_time_s * 1e3}
    return report


class _AtBound:
    """The spans of ticks in which the law held an on-line estimate at one of its bounds (the telemetry's
    ``estimate_at_bound``), accumulated chunk by chunk: their count, the ticks and the first :data:`SPANS` spans."""

    SPANS = 20

    def __init__(self, Ts: float) -> None:
        self.Ts = Ts
        self.ticks, self.count = 0, 0
        self.spans: list[list[float]] = []
        self.open: float | None = None  # the start of a span still running at the end of the last chunk [s]
        self.end = 0.0  # one tick past the last row seen [s]
        self.seen = False  # whether the telemetry had the group (a sweep point's keeps only what its figures read)

    def add(self, t: np.ndarray, flag: np.ndarray) -> None:
        self.seen = True
        held = flag == 1.0
        self.ticks += int(held.sum())
        edges = np.flatnonzero(np.diff(np.concatenate(([self.open is not None], held)).astype(np.int8)))
        for i in edges:
            if held[i]:
                self.open = float(t[i])
            else:
                self._close(float(t[i]))
        if len(t):
            self.end = float(t[-1]) + self.Ts

    def _close(self, end: float) -> None:
        assert self.open is not None
        self.count += 1
        if len(self.spans) < self.SPANS:
            self.spans.append([round(self.open, 6), round(end, 6)])
        self.open = None

    def summary(self) -> dict[str, Any] | None:
        """ticks held, spans (their count; the first ones as [from, to) in s; a span open at the end ends there);
        None without the telemetry's estimate group."""
        if not self.seen:
            return None
        if self.open is not None:
            self._close(self.end)
        return {"ticks": self.ticks, "spans": self.count, "first_spans_s": self.spans}


def unwritten(report: dict[str, Any], what: list[str]) -> None:
    """Files of the run that a full disk cut short: the report's status becomes ``write_error`` (how the run itself
    ended stays in ``run_status``) and its reason names them."""
    if not what:
        return
    if report["status"] != "write_error":
        report["run_status"], report["status"] = report["status"], "write_error"
        report["reason"] = "not written: " + "; ".join(what) + (f" (the run: {report['reason']})" if report.get("reason") else "")
    else:
        report["reason"] = report["reason"].replace("not written: ", "not written: " + "; ".join(what) + "; ", 1)


def write_run(out: Path, result: RunResult, report: dict[str, Any], plots: bool = True) -> list[Path]:
    """Write telemetry.csv, the figures and, last, report.json into ``out``; returns the files written.

    Each file appears whole or not at all (written beside, then renamed). A file that cannot be written (a full
    disk) is named in the report, whose status becomes ``write_error`` (the run's own status kept in
    ``run_status``); WriteError (one line) when the report itself cannot be written."""
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    failed: dict[str, str] = {}
    csv_path, tmp = out / "telemetry.csv", out / ".telemetry.csv.tmp"
    try:
        write_csv(result.telemetry, tmp)
        os.replace(tmp, csv_path)
        files.append(csv_path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        failed[csv_path.name] = exc.strerror or str(exc)
    if not failed:
        try:  # the same table for pandas, polars and PlotJuggler, when pyarrow is installed
            files += [p for p in (parquet_beside(csv_path, numbers=True),) if p is not None]
        except OSError as exc:
            failed["telemetry.parquet"] = exc.strerror or str(exc)
    if plots and result.telemetry.n > 1 and not failed:
        from .plots import plot_run  # matplotlib only when figures are wanted

        try:
            files += plot_run(result.telemetry, out, report)
        except OSError as exc:
            failed["figures"] = exc.strerror or str(exc)
    unwritten(report, [f"{name} ({why})" for name, why in failed.items()])
    try:
        write_atomic(out / "report.json", json.dumps(report, indent=2) + "\n")
    except OSError as exc:
        raise WriteError(f"{out / 'report.json'} could not be written ({exc.strerror or exc}); "
                         f"{', '.join(failed) or 'nothing else'} failed before it") from None
    return [out / "report.json", *files]
