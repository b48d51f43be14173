"""Figures like the paper's 4 to 8: Cartesian and joint tracking, voltages, disturbance predictions."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from delta_hil.core.telemetry import TelemetrySource  # noqa: E402

__all__ = ["plot_run", "plot_delay_study"]


def _three(t, series, labels, ylabel, title, path, styles=("-", "--")) -> Path:
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(9, 7))
    for j, ax in enumerate(axes):
        for (name, y), style in zip(series, styles):
            ax.plot(t, y[:, j], style, lw=1.0, label=name)
        ax.set_ylabel(f"{labels[j]} [{ylabel}]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


#: rows a figure draws at most: a longer run is thinned to every m-th tick (fig. 8 zooms in at full resolution)
MAX_POINTS = 20_000


def plot_run(source: TelemetrySource, out: Path, report: dict[str, Any]) -> list[Path]:
    """Write fig4..fig8 PNGs into ``out``."""
    tel = source.decimated(MAX_POINTS)
    t = tel.t
    deg = np.degrees(1.0)
    name = f"{report['controller']}{' +preview' if report.get('preview') else ''}, b0 {report.get('b0')}, T = {report['delay_ms']:g} ms"
    files = [
        _three(t, [("reference", tel["p_ref"] * 1e3), ("robot", tel["p_true"] * 1e3)], "xyz", "mm",
               f"Fig. 4: Cartesian tracking ({name})", out / "fig4_cartesian.png", ("--", "-")),
        _three(t, [("reference", tel["theta_ref"] * deg), ("robot", tel["theta_true"] * deg)],
               [r"$\theta_1$", r"$\theta_2$", r"$\theta_3$"], "deg", f"Fig. 5: joint tracking ({name})",
               out / "fig5_joints.png", ("--", "-")),
        _three(t, [("commanded", tel["v_cmd"]), ("applied (after T)", tel["v_applied"])], ["V1", "V2", "V3"], "V",
               f"Fig. 6: control voltages ({name})", out / "fig6_voltages.png"),
        _three(t, [(r"$\hat\psi(t)$", tel["psi_now"]), (r"$\hat\psi(t+T)$", tel["psi_pred"])],
               [r"$\psi_1$", r"$\psi_2$", r"$\psi_3$"], "rad/s²", f"Fig. 7: disturbance prediction ({name})",
               out / "fig7_disturbance.png"),
    ]
    lo = report.get("tracking", {}).get("window_s", [t[0], t[-1]])[0]
    zoom = source.window(int(round(lo / source.Ts)), int(round((lo + 0.5) / source.Ts)) + 1)
    if zoom.n > 2:
        files.append(_three(zoom.t, [(r"$\hat\psi(t)$", zoom["psi_now"]), (r"$\hat\psi(t+T)$", zoom["psi_pred"])],
                            [r"$\psi_1$", r"$\psi_2$", r"$\psi_3$"], "rad/s²", "Fig. 8: zoom on the disturbance prediction",
                            out / "fig8_disturbance_zoom.png"))
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(tel["p_ref"][:, 0] * 1e3, tel["p_ref"][:, 1] * 1e3, "--", lw=1, label="reference")
    ax.plot(tel["p_true"][:, 0] * 1e3, tel["p_true"][:, 1] * 1e3, "-", lw=1, label="robot")
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title("Platform path, top view")
    fig.tight_layout()
    files.append(out / "xy_path.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


def plot_delay_study(rows: list[dict[str, Any]], path: Path) -> Path:
    """Cartesian RMS against delay, one line per controller variant (log scale)."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label in dict.fromkeys(r["variant"] for r in rows):
        pts = [(r["delay_ms"], r["cartesian_rms_mm"]) for r in rows if r["variant"] == label and r["cartesian_rms_mm"] is not None]
        (line,) = ax.plot(*zip(*pts), "o-", label=label) if pts else ax.plot([], [], "o-", label=label)
        for r in rows:
            if r["variant"] == label and r["status"] != "completed":
                ax.plot(r["delay_ms"], max(p[1] for p in pts) if pts else 1.0, "x", ms=10, color=line.get_color())
    ax.set_yscale("log")
    ax.set_xlabel("input delay T [ms]")
    ax.set_ylabel("Cartesian RMS error [mm]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Delay study (constant-speed circle; x = diverged)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
