"""Whose fault was a missed command? Per-tick timing of both nodes, merged after a real-time run.

Both nodes record on the host's wall clock (``time.time()``; receive times are
the kernel's timestamps where the interface gives them): the plant when it
sent feedback k and when Command k arrived at its socket and was read; the
controller when the feedback pair arrived, when it read it and when it sent
Command k. A tick's latency chain then splits into

- ``feedback_transport``: the plant encodes and sends feedback -> the pair arrives at the controller (bus),
- ``controller_wake``: arrives -> the controller has read and decoded it (controller),
- ``controller_compute``: -> the law's voltages are ready (controller),
- ``command_transport``: Command encoded and sent -> arrives at the plant (bus),
- ``plant_pickup``: arrives -> the plant reads it (plant).

A command misses when the chain exceeds the command deadline (measured from
the feedback the plant actually sent). Each miss is blamed on one cause:
``controller`` when it never answered or its own part is the largest,
``bus`` when the command never arrived or the transport is the largest, and
``plant`` when the command was at the plant's socket in time and the plant
read it late. The plant's own overruns (it woke more than a tick late) are
not misses: its schedule slips (see the plant node).
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["CAUSES", "COMPONENTS", "attribute", "plot_timing", "dominant_cause", "percentiles_us"]

CAUSES = ("controller", "plant", "bus")
COMPONENTS = ("feedback_transport", "controller_wake", "controller_compute", "command_transport", "plant_pickup")


def _pad(x: np.ndarray | None, n: int) -> np.ndarray:
    out = np.full(n, np.nan)
    if x is not None:
        m = min(n, len(x))
        out[:m] = x[:m]
    return out


def percentiles_us(x: np.ndarray) -> dict[str, float] | None:
    """p50, p99 and max of the finite values of x [s], in us (None when there are none)."""
    x = x[np.isfinite(x)]
    if x.size == 0:
        return None
    return {"p50": round(float(np.percentile(x, 50)) * 1e6, 1), "p99": round(float(np.percentile(x, 99)) * 1e6, 1),
            "max": round(float(np.max(x)) * 1e6, 1)}


def _chain(plant: Mapping[str, np.ndarray], ctl: Mapping[str, np.ndarray] | None) -> dict[str, np.ndarray]:
    n = len(plant["missed"])
    c = ctl or {}
    fb, rx, read = plant["t_feedback"], plant["t_cmd_rx"], plant["t_cmd_read"]
    c_rx, c_wake, c_sent = (_pad(c.get(name), n) for name in ("t_feedback_rx", "t_wake", "t_sent"))
    return {"feedback_transport": c_rx - fb, "controller_wake": c_wake - c_rx, "controller_compute": c_sent - c_wake,
            "command_transport": rx - c_sent, "plant_pickup": read - rx, "_sent": c_sent, "_rx": rx, "_fb": fb}


def attribute(plant: Mapping[str, np.ndarray], ctl: Mapping[str, np.ndarray] | None) -> dict[str, Any]:
    """``misses_by_cause``, the per-tick distributions of the chain's parts and the plant's overruns."""
    missed = np.asarray(plant["missed"], dtype=bool)
    deadline = float(plant["command_deadline_s"])
    ch = _chain(plant, ctl)
    causes = np.full(len(missed), "", dtype=object)
    for k in np.flatnonzero(missed):
        if not np.isfinite(ch["_sent"][k]):
            causes[k] = "controller"  # it never answered tick k (stopped, dead, or skipped it)
        elif not np.isfinite(ch["_rx"][k]):
            causes[k] = "bus"  # answered, never arrived
        elif ch["_rx"][k] <= ch["_fb"][k] + deadline:
            causes[k] = "plant"  # on time at the plant's socket, read late
        else:
            bus = np.nansum([ch["feedback_transport"][k], ch["command_transport"][k]])
            own = np.nansum([ch["controller_wake"][k], ch["controller_compute"][k]])
            causes[k] = "bus" if bus > own else "controller"
    overrun_s = np.asarray(plant.get("overrun_s", np.zeros(0)))
    return {
        "misses_by_cause": {c: int(np.sum(causes == c)) for c in CAUSES},
        "components_us": {name: percentiles_us(ch[name]) for name in COMPONENTS},
        "plant_overruns": {"count": int(overrun_s.size), "total_ms": round(float(overrun_s.sum()) * 1e3, 3),
                           "max_ms": round(float(overrun_s.max()) * 1e3, 3) if overrun_s.size else 0.0},
        "_causes": causes,
    }


def dominant_cause(by_cause: Mapping[str, int]) -> str | None:
    """The cause with the most misses (None without misses)."""
    total = sum(by_cause.values())
    if not total:
        return None
    return max(by_cause, key=lambda c: by_cause[c])


def plot_timing(path: Path, plant: Mapping[str, np.ndarray], attribution: Mapping[str, Any], title: str) -> Path:
    """timing.png: wake-up lateness and feedback-to-command latency over time with the misses by cause, and histograms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(plant["missed"])
    t = np.arange(n) * 1e-3
    late_us, lat_us = np.asarray(plant["lateness_s"]) * 1e6, np.asarray(plant["latency_s"]) * 1e6
    fig, ax = plt.subplots(2, 2, figsize=(12, 7), gridspec_kw={"width_ratios": [3, 1]})
    ax[0, 0].plot(t, late_us, lw=0.5, color="tab:blue")
    ax[0, 0].set_ylabel("plant wake-up lateness [us]")
    ax[1, 0].plot(t, lat_us, lw=0.5, color="tab:gray")
    ax[1, 0].axhline(float(plant["command_deadline_s"]) * 1e6, color="k", ls="--", lw=0.8, label="deadline")
    causes = attribution["_causes"]
    for cause, color in zip(CAUSES, ("tab:red", "tab:orange", "tab:purple")):
        sel = causes == cause
        if sel.any():
            y = np.full(sel.sum(), float(plant["command_deadline_s"]) * 1e6)
            ax[1, 0].plot(t[sel], y, "|", ms=12, color=color, label=f"missed: {cause} ({int(sel.sum())})")
    overruns = np.asarray(plant.get("overrun_tick", np.zeros(0, dtype=int)), dtype=int)
    for k in overruns:
        ax[0, 0].axvline(k * 1e-3, color="tab:orange", lw=0.8, alpha=0.6)
    ax[1, 0].set_ylabel("feedback to command [us]")
    ax[1, 0].set_xlabel("simulated time [s]")
    ax[1, 0].legend(loc="upper right", fontsize=8)
    for row, data in ((0, late_us), (1, lat_us)):
        d = data[np.isfinite(data)]
        if d.size:
            ax[row, 1].hist(d, bins=60, log=True, color="tab:blue" if row == 0 else "tab:gray")
        ax[row, 1].set_xlabel("us")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
