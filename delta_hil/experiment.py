"""One closed-loop experiment: telemetry, figures of merit, the run folder.

``simulate`` runs the controller and the plant in one process, tick by tick,
exactly as the two CAN nodes exchange data: the controller sees only the
encoder counters, the plant only the DAC codes. Tick k: the plant's counters
after k samples go to the controller, whose DAC codes for tick k go back into
the plant at the sample boundary.
"""
from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .params import Config

__all__ = ["Telemetry", "RowStream", "read_rows", "RunResult", "simulate", "summarise", "write_run", "DIVERGED_ERROR_DEG"]

#: a joint tracking error beyond this ends the run as "diverged" (the real arms would hit their stops)
DIVERGED_ERROR_DEG = 45.0

# column groups: (name, unit, SI-to-unit factor, width)
_GROUPS = [
    ("theta_ref", "deg", math.degrees(1.0), 3),
    ("theta_true", "deg", math.degrees(1.0), 3),
    ("theta_meas", "deg", math.degrees(1.0), 3),
    ("theta_hat", "deg", math.degrees(1.0), 3),
    ("omega_hat", "deg_s", math.degrees(1.0), 3),
    ("psi_now", "rad_s2", 1.0, 3),
    ("psi_pred", "rad_s2", 1.0, 3),
    ("v_cmd", "V", 1.0, 3),
    ("v_applied", "V", 1.0, 3),
    ("dac_code", "code", 1.0, 3),
    ("p_true", "mm", 1e3, 3),
    ("p_ref", "mm", 1e3, 3),
]


@dataclass
class Telemetry:
    """Per-tick signals in SI units, preallocated; ``columns()`` converts to the CSV's units."""

    ticks: int
    Ts: float
    data: dict[str, np.ndarray] = field(init=False)
    n: int = 0

    def __post_init__(self) -> None:
        self.data = {name: np.full((self.ticks, w), np.nan) for name, _, _, w in _GROUPS}

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.n) * self.Ts

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name][: self.n]

    #: the groups each side of the loop knows
    PLANT_GROUPS = ("theta_true", "p_true")

    def record(self, k: int, ctl, plant_theta, plant_p) -> None:
        """Row k from the controller's last tick and the plant's true state at tick k."""
        self.record_controller(k, ctl)
        self.record_plant(k, plant_theta, plant_p)

    def record_plant(self, k: int, theta, p) -> None:
        """The rig's true joint angles and platform position at tick k."""
        self.data["theta_true"][k] = theta
        self.data["p_true"][k] = p
        self.n = max(self.n, k + 1)

    def record_controller(self, k: int, ctl) -> None:
        """The controller's view of tick k, after its step."""
        d = self.data
        i = ctl.reference.index(k)
        d["theta_ref"][k] = ctl.reference.theta[i]
        d["p_ref"][k] = ctl.reference.p[i]
        d["dac_code"][k] = ctl.codes
        d["theta_meas"][k] = ctl.theta_meas
        d["theta_hat"][k] = ctl.theta_hat
        d["omega_hat"][k] = ctl.omega_hat
        d["psi_now"][k] = ctl.psi_now
        d["psi_pred"][k] = ctl.psi_pred
        d["v_cmd"][k] = ctl.v_cmd
        d["v_applied"][k] = ctl.v_applied
        self.n = max(self.n, k + 1)

    def stream(self, path: Path, groups: tuple[str, ...], flush_every: int = 100) -> "RowStream":
        """Append these groups' rows to ``path`` as they are recorded (see :class:`RowStream`)."""
        return RowStream(self, path, groups, flush_every)

    def merge(self, path: Path) -> None:
        """Fill groups from a file written by :class:`RowStream` (see :func:`read_rows`)."""
        ticks, groups = read_rows(path)
        keep = (ticks >= 0) & (ticks < self.ticks)
        for g, rows in groups.items():
            if g in self.data:
                self.data[g][ticks[keep]] = rows[keep]
        if keep.any():
            self.n = max(self.n, int(ticks[keep].max()) + 1)

    def header(self) -> list[str]:
        cols = ["t_s"]
        for name, unit, _, w in _GROUPS:
            axes = "xyz" if name.startswith("p_") else "123"
            cols += [f"{name}_{axes[j]}_{unit}" for j in range(w)]
        return cols

    def write_csv(self, path: Path) -> None:
        """Write telemetry.csv (deg, mm, V; t in s)."""
        table = np.column_stack([self.t] + [self[name] * f for name, _, f, _ in _GROUPS])
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(self.header())
            w.writerows((f"{v:.9g}" for v in row) for row in table)


def _header(path: Path) -> Path:
    """The column layout beside a row file: plant.rows -> plant.rows.json."""
    return path.with_name(path.name + ".json")


def read_rows(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(tick numbers, rows per group) of a :class:`RowStream` file; a torn last row is ignored."""
    header = json.loads(_header(Path(path)).read_text())
    width = 1 + sum(w for _, w in header["groups"])
    flat = np.fromfile(path, dtype="<f8")
    rows = flat[: flat.size // width * width].reshape(-1, width)
    out, col = {}, 1
    for g, w in header["groups"]:
        out[g] = rows[:, col:col + w]
        col += w
    return rows[:, 0].astype(int), out


class RowStream:
    """A node's telemetry on disk while it runs: float64 rows (tick, then the groups), flushed every
    ``flush_every`` ticks, so a node killed with SIGKILL loses at most that many ticks of its data.
    The column layout is in ``<file>.json`` beside it."""

    def __init__(self, tel: Telemetry, path: Path, groups: tuple[str, ...], flush_every: int) -> None:
        self.tel, self.groups, self.flush_every = tel, groups, flush_every
        _header(path).write_text(json.dumps({"groups": [[g, tel.data[g].shape[1]] for g in groups],
                                                         "Ts": tel.Ts}))
        self._fh = open(path, "wb")
        self._pending = 0

    def write(self, k: int) -> None:
        """Append row k (after it was recorded)."""
        np.concatenate([[float(k)]] + [self.tel.data[g][k] for g in self.groups]).astype("<f8").tofile(self._fh)
        self._pending += 1
        if self._pending >= self.flush_every:
            self._fh.flush()
            self._pending = 0

    def close(self) -> None:
        self._fh.close()


@dataclass
class RunResult:
    """What a run produced: telemetry, how it ended, and timing."""

    config: Config
    telemetry: Telemetry
    status: str = "completed"
    reason: str = ""
    ended_at_s: float | None = None
    wall_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def _check_divergence(telemetry: Telemetry, k: int) -> str:
    err = np.degrees(np.abs(telemetry.data["theta_true"][k] - telemetry.data["theta_ref"][k]))
    if np.max(err) > DIVERGED_ERROR_DEG:
        return f"joint tracking error {np.max(err):.1f} deg exceeds {DIVERGED_ERROR_DEG} deg"
    return ""


def simulate(config: Config, duration_s: float | None = None) -> RunResult:
    """In-process closed loop (``delta-hil sim``)."""
    from controller.laws import Controller
    from plant_emulator.plant import Plant, PlantDiverged

    t0 = time.perf_counter()
    ctl = Controller(config, duration_s)
    plant = Plant(config)
    ticks = int(round(ctl.duration_s / ctl.Ts))
    tel = Telemetry(ticks, ctl.Ts)
    result = RunResult(config, tel)
    counts = plant.counts
    t_loop = time.perf_counter()
    for k in range(ticks):
        codes = ctl.step_counts(counts)
        tel.record(k, ctl, plant.theta, plant.p)
        if ctl.fault:
            result.status, result.reason, result.ended_at_s = "fault", ctl.fault, k * ctl.Ts
            break
        reason, status = _check_divergence(tel, k), "diverged"
        if not reason:
            try:
                counts = plant.step_codes(codes)
                if not plant.stop_hit:
                    continue
                reason, status = f"driven into a mechanical stop at t = {plant.t:.3f} s: {plant.stop_hit}", "limit"
            except PlantDiverged as exc:
                reason = str(exc)
        result.status, result.reason, result.ended_at_s = status, reason, k * ctl.Ts
        break
    result.wall_s = time.perf_counter() - t0
    result.extra["loop_wall_s"] = time.perf_counter() - t_loop
    result.extra["b0"] = list(ctl.b0)
    result.extra["max_constraint_drift_m"] = plant.max_drift_m
    result.extra["window_s"] = _window(ctl, ticks * ctl.Ts)
    return result


def _window(ctl, duration_s: float) -> list[float]:
    """Time window of the figures of merit: the constant-speed circle (paper), else the whole run."""
    if ctl.config.trajectory.kind == "paper" and duration_s > ctl.path.constant_speed_s:
        return [ctl.path.constant_speed_s, duration_s]
    return [0.0, duration_s]


def summarise(result: RunResult, mode: str = "in-process") -> dict[str, Any]:
    """report.json content; the shape is open for the HIL figures (bus, timing)."""
    cfg, tel = result.config, result.telemetry
    t = tel.t
    lo, hi = result.extra["window_s"]
    # rows both sides recorded (a node killed mid-run leaves the rest of its columns empty)
    complete = np.all(np.isfinite(tel["theta_true"]), axis=1) & np.all(np.isfinite(tel["theta_ref"]), axis=1)
    sel = (t >= lo - 1e-9) & (t <= hi + 1e-9) & complete
    report: dict[str, Any] = {
        "status": result.status,
        "mode": mode,
        "controller": cfg.controller.law,
        "preview": cfg.controller.preview,
        "b0": cfg.controller.b0,
        "b0_rad_s2_per_v": result.extra["b0"],
        "delay_ms": cfg.timing.delay_samples * cfg.timing.sample_time_s * 1e3,
        "duration_s": round(tel.n * tel.Ts, 9),
        "ticks": tel.n,
        "wall_s": round(result.wall_s, 3),
    }
    if result.status != "completed":
        report["ended_at_s"] = result.ended_at_s
        report["reason"] = result.reason
    if np.any(sel):
        je = np.degrees(tel["theta_true"][sel] - tel["theta_ref"][sel])
        ce = np.linalg.norm(tel["p_true"][sel] - tel["p_ref"][sel], axis=1) * 1e3
        report["tracking"] = {
            "window_s": [lo, hi],
            "joint_rms_deg": np.sqrt(np.mean(je**2, axis=0)).round(4).tolist(),
            "joint_max_deg": round(float(np.max(np.abs(je))), 4),
            "cartesian_rms_mm": round(float(np.sqrt(np.mean(ce**2))), 4),
            "cartesian_max_mm": round(float(np.max(ce)), 4),
        }
    v = tel["v_cmd"][np.all(np.isfinite(tel["v_cmd"]), axis=1)]
    report["voltage"] = {
        "max_abs_v": np.max(np.abs(v), axis=0).round(3).tolist() if len(v) else [0.0] * 3,
        "saturated_fraction": round(float(np.mean(np.any(np.abs(v) > cfg.amplifier.rail_v, axis=1))), 5) if len(v) else 0.0,
    }
    report["plant"] = {"max_constraint_drift_m": result.extra["max_constraint_drift_m"]}
    report["config"] = cfg.to_dict()
    return report


def write_run(out: Path, result: RunResult, report: dict[str, Any], plots: bool = True) -> list[Path]:
    """Write report.json, telemetry.csv and the figures into ``out``; returns the files written."""
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "report.json", out / "telemetry.csv"]
    files[0].write_text(json.dumps(report, indent=2) + "\n")
    result.telemetry.write_csv(files[1])
    if plots and result.telemetry.n > 1:
        from .plots import plot_run

        files += plot_run(result.telemetry, out, report)
    return files
