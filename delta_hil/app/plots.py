"""Figures like the paper's 4 to 8: Cartesian and joint tracking, voltages, disturbance predictions."""
from __future__ import annotations

import gc
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from delta_hil.runtime.telemetry import TelemetrySource  # noqa: E402

__all__ = ["plot_run", "plot_sweep", "run_events"]


#: how the two series of a panel are drawn: the reference dashed under the robot; for the voltages the commanded
#: thin and dark over the applied one (the same curve T later) drawn wide and light, so both stay visible
TRACK = ({"ls": "--", "lw": 1.0}, {"ls": "-", "lw": 1.0})
VOLTS = ({"ls": "-", "lw": 0.8, "color": "k"}, {"ls": "-", "lw": 3.0, "alpha": 0.35, "color": "C1"})
PAIR = ({"ls": "-", "lw": 1.0}, {"ls": "--", "lw": 1.0})


def _save(fig: Any, path: Path) -> Path:
    """Write a figure and free it now: a closed figure is a web of reference cycles that waits for the collector's
    oldest generation, and a run's figures would otherwise all stay in memory (about 30 MB of a 15 s run's)."""
    fig.savefig(path, dpi=110)
    plt.close(fig)
    gc.collect()
    return path


def _three(t, series, labels, ylabel, title, path, styles=PAIR, error=None, events=()) -> Path:
    """Three panels (one per joint or axis) of two series, an optional fourth with the three tracking errors
    (``error`` = (array, unit)), and a dotted red line with its label at each event (trip, conflict, end)."""
    rows = 4 if error is not None else 3
    fig, axes = plt.subplots(rows, 1, sharex=True, figsize=(9, 7 if rows == 3 else 8.5),
                             gridspec_kw={"height_ratios": [1.0, 1.0, 1.0, 0.9][:rows]})
    for j, ax in enumerate(axes[:3]):
        for (name, y), style in zip(series, styles):
            ax.plot(t, y[:, j], label=name, **style)
        ax.set_ylabel(f"{labels[j]} [{ylabel}]")
    if error is not None:
        e, unit = error
        for j in range(3):
            axes[3].plot(t, e[:, j], lw=0.8, label=labels[j])
        axes[3].set_ylabel(f"error [{unit}]")
        axes[3].legend(loc="upper right", fontsize=7, ncol=3)
    for ax in axes:
        ax.grid(True, alpha=0.3)
        for te, _ in events:
            ax.axvline(te, color="r", ls=":", lw=1.2)
    for te, what in events:
        axes[0].annotate(what, (te, 1.0), xycoords=("data", "axes fraction"), color="r", fontsize=7,
                         rotation=90, ha="right", va="top")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(title, fontsize=10)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return _save(fig, path)


def run_events(report: dict[str, Any]) -> list[tuple[float, str]]:
    """The moments a reader must see on every time plot: watchdog trips, an ID conflict, and the end of a run that
    did not complete."""
    events = [(float(trip["tripped_at_s"]), "watchdog trip") for trip in (report.get("watchdog") or {}).get("trips", [])]
    conflict = (report.get("id_conflict") or {}).get("plant")
    if conflict:
        events.append((float(conflict["at_s"]), "ID conflict"))
    end = report.get("ended_at_s")
    if report.get("status", "completed") != "completed" and end is not None and end < float(report.get("duration_s", 0.0)):
        events.append((float(end), str(report["status"])))  # it stopped early (a run in safe state goes on to its end)
    return events


#: rows a figure draws at most: a longer run is thinned to every m-th tick (fig. 8 zooms in at full resolution)
MAX_POINTS = 20_000


def plot_run(source: TelemetrySource, out: Path, report: dict[str, Any]) -> list[Path]:
    """Write fig4..fig8 PNGs into ``out`` (and estimates.png when the law estimated on line)."""
    tel = source.decimated(MAX_POINTS)
    t = tel.t
    deg = np.degrees(1.0)
    status = report.get("status", "completed")
    b0 = f", b0 {report['b0']}" if report.get("b0") is not None else ""  # gpi-predictor has none
    name = f"{report['controller']}{' +preview' if report.get('preview') else ''}{b0}, T = {report['delay_ms']:g} ms; {status}"
    events = run_events(report)
    p_err = (tel["p_true"] - tel["p_ref"]) * 1e3
    th_err = (tel["theta_true"] - tel["theta_ref"]) * deg
    files = [
        _three(t, [("reference", tel["p_ref"] * 1e3), ("robot", tel["p_true"] * 1e3)], "xyz", "mm",
               f"Fig. 4: Cartesian tracking ({name})", out / "fig4_cartesian.png", TRACK, (p_err, "mm"), events),
        _three(t, [("reference", tel["theta_ref"] * deg), ("robot", tel["theta_true"] * deg)],
               [r"$\theta_1$", r"$\theta_2$", r"$\theta_3$"], "deg", f"Fig. 5: joint tracking ({name})",
               out / "fig5_joints.png", TRACK, (th_err, "deg"), events),
        _three(t, [("commanded", tel["v_cmd"]), ("applied (after T)", tel["v_applied"])], ["V1", "V2", "V3"], "V",
               f"Fig. 6: control voltages ({name})", out / "fig6_voltages.png", VOLTS, events=events),
        _three(t, [(r"$\hat\psi(t)$", tel["psi_now"]), (r"$\hat\psi(t+T)$", tel["psi_pred"])],
               [r"$\psi_1$", r"$\psi_2$", r"$\psi_3$"], "rad/s²", f"Fig. 7: disturbance prediction ({name})",
               out / "fig7_disturbance.png", events=events),
    ]
    lo = report.get("tracking", {}).get("window_s", [t[0], t[-1]])[0]
    zoom = source.window(int(round(lo / source.Ts)), int(round((lo + 0.5) / source.Ts)) + 1)
    if zoom.n > 2:
        files.append(_three(zoom.t, [(r"$\hat\psi(t)$", zoom["psi_now"]), (r"$\hat\psi(t+T)$", zoom["psi_pred"])],
                            [r"$\psi_1$", r"$\psi_2$", r"$\psi_3$"], "rad/s²",
                            f"Fig. 8: zoom on the disturbance prediction ({status})", out / "fig8_disturbance_zoom.png"))
    if "estimate" in tel.data and np.isfinite(tel["estimate"][:, 0]).any():
        files.append(_estimates(t, tel["estimate"], report, name, out / "estimates.png", events))
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(tel["p_ref"][:, 0] * 1e3, tel["p_ref"][:, 1] * 1e3, "--", lw=1, label="reference")
    ax.plot(tel["p_true"][:, 0] * 1e3, tel["p_true"][:, 1] * 1e3, "-", lw=1, label="robot")
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title(f"Platform path, top view ({status})")
    fig.tight_layout()
    files.append(_save(fig, out / "xy_path.png"))
    return files


FRICTION = ("coulomb", "stribeck_peak", "viscous")


def _truth(t: np.ndarray, report: dict[str, Any]) -> tuple[np.ndarray, float | None]:
    """What the law estimates, on the rig of the report: the payload beyond the controller's robot.m_p at each t
    [kg] (the rig's m_p and its payload steps) and the rig's friction over the controller's, or None when its
    friction terms are not one common scale of the controller's."""
    ctl = report["config"]
    rig = (report.get("plant_config") or {}).get("config") or ctl
    added = np.full(len(t), rig["robot"]["m_p"] - ctl["robot"]["m_p"])
    for at, dm in rig["robot"].get("payload_steps") or ():
        added[t >= at] += dm
    ratios = {rig["drive"][k] / ctl["drive"][k] for k in FRICTION if ctl["drive"][k]}
    scale = ratios.pop() if len(ratios) == 1 else None
    return added, scale


def _estimates(t, est, report, name, path, events) -> Path:
    """gpi-predictor's on-line estimates against the rig's values, the spans in which one was held at a bound
    shaded."""
    added, scale = _truth(t, report)
    friction = np.isfinite(est[:, 1]).any()
    fig, axes = plt.subplots(2 if friction else 1, 1, sharex=True, figsize=(9, 5.5 if friction else 3.5), squeeze=False)
    axes = axes[:, 0]
    axes[0].plot(t, added, "--", lw=1.0, label="rig")
    axes[0].plot(t, est[:, 0], "-", lw=1.0, label="estimate")
    axes[0].set_ylabel("payload beyond m_p [kg]")
    if friction:
        if scale is not None:
            axes[1].axhline(scale, ls="--", lw=1.0, color="C0", label="rig")
        axes[1].plot(t, 1.0 + est[:, 1], "-", lw=1.0, color="C1", label="estimate")
        axes[1].set_ylabel("friction scale [1]")
    held = est[:, 2] == 1.0
    for ax in axes:
        ax.fill_between(t, 0, 1, where=held, transform=ax.get_xaxis_transform(), color="r", alpha=0.15, lw=0,
                        label="held at a bound")
        ax.grid(True, alpha=0.3)
        for te, _ in events:
            ax.axvline(te, color="r", ls=":", lw=1.2)
        ax.legend(loc="lower right", fontsize=8)
    axes[0].set_title(f"On-line estimates ({name})", fontsize=10)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return _save(fig, path)


def _number(v: str) -> float | None:
    try:
        return float(v)
    except ValueError:
        return None


def plot_sweep(rows: list[dict[str, str]], spec: Any, path: Path) -> Path:
    """The figure that suits a sweep's axes (rows as read from results.csv): box plots of the kept figures for
    random sampling (Monte Carlo), a heat map over two numeric axes, else lines over the first numeric axis, one
    per combination of the other axes (x: a run that did not complete). Log scale where the figure spans more than
    a decade."""
    figure = spec.table.get("figure") or spec.figures[0]
    names = [a.name for a in spec.axes]
    numeric = [n for n in names if all(_number(r[n]) is not None for r in rows) and
               not next(a for a in spec.axes if a.name == n).bundles]
    done = [r for r in rows if r["status"] == "completed" and r[figure] != ""]
    failed = len(rows) - len(done)
    if spec.sampling == "random":  # the spread of each figure; under it, the first figure against each numeric axis
        figs = [f for f in spec.figures if any(r[f] != "" for r in done)][:6]
        cols = max(1, len(figs), min(6, len(numeric)))
        fig, axes = plt.subplots(2 if numeric else 1, cols, figsize=(2.6 * cols + 1, 7.6 if numeric else 4.2), squeeze=False)
        for ax, f in zip(axes[0], figs):
            ax.boxplot([float(r[f]) for r in done if r[f] != ""], widths=0.6)
            ax.set_title(f, fontsize=9)
            ax.set_xticks([])
            ax.grid(True, axis="y", alpha=0.3)
        for ax, n in zip(axes[1] if numeric else (), numeric[:6]):
            drawn, fig_values = [float(r[n]) for r in done], [float(r[figure]) for r in done]
            ax.plot(drawn, fig_values, ".", ms=3, alpha=0.5)
            ax.set_xlabel(n, fontsize=8)
            ax.set_ylabel(figure, fontsize=8)
            varied = len(set(drawn)) > 1 and len(set(fig_values)) > 1
            ax.set_title(f"r = {np.corrcoef(drawn, fig_values)[0, 1]:.2f}" if varied else "", fontsize=9)
            ax.grid(True, alpha=0.3)
        for ax in [*axes[0][len(figs):], *(axes[1][len(numeric):] if numeric else ())]:
            ax.set_visible(False)
        fig.suptitle(f"{len(rows)} runs ({failed} not completed): {', '.join(names)} drawn at random", fontsize=10)
    elif len(numeric) >= 2:
        xs, ys = (sorted({float(r[n]) for r in rows}) for n in numeric[:2])
        grid = np.full((len(ys), len(xs)), np.nan)
        for yi, y in enumerate(ys):
            for xi, x in enumerate(xs):
                vals = [float(r[figure]) for r in done if float(r[numeric[0]]) == x and float(r[numeric[1]]) == y]
                grid[yi, xi] = np.mean(vals) if vals else np.nan
        fig, ax = plt.subplots(figsize=(7, 5))
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis",
                       norm=matplotlib.colors.LogNorm() if _decades(grid) > 1 else None)
        ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs], rotation=45)
        ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys])
        ax.set_xlabel(numeric[0])
        ax.set_ylabel(numeric[1])
        fig.colorbar(im, label=f"{figure} (mean; blank: not completed)")
        ax.set_title(f"{len(rows)} runs, {failed} not completed", fontsize=10)
    else:
        x_axis = numeric[0] if numeric else names[0]
        others = [n for n in names if n != x_axis]
        fig, ax = plt.subplots(figsize=(8, 4.8))
        labels = list(dict.fromkeys(r[x_axis] for r in rows))
        pos = {v: (float(v) if numeric else float(i)) for i, v in enumerate(labels)}
        top = max((float(r[figure]) for r in done), default=1.0)
        for combo in list(dict.fromkeys(tuple(r[o] for o in others) for r in rows))[:12]:
            mine = [r for r in rows if tuple(r[o] for o in others) == combo]
            pts = sorted((pos[r[x_axis]], float(r[figure])) for r in mine if r in done)
            (line,) = ax.plot(*zip(*pts), "o-", label=", ".join(combo) or figure) if pts else ax.plot([], [], "o-", label=", ".join(combo))
            for r in mine:
                if r not in done:
                    ax.plot(pos[r[x_axis]], top, "x", ms=10, color=line.get_color())
        if not numeric:
            ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right")
        if _decades(np.array([float(r[figure]) for r in done])) > 1:
            ax.set_yscale("log")
        ax.set_xlabel(x_axis)
        ax.set_ylabel(figure)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
        ax.set_title(f"{len(rows)} runs (x: not completed, drawn at the top)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def _decades(values: np.ndarray) -> float:
    v = values[np.isfinite(values) & (values > 0)]
    return float(np.log10(v.max() / v.min())) if v.size else 0.0
