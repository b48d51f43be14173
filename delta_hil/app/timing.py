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

The run is read in chunks (:class:`Attribution` accumulates them), so the
distributions are kept as :class:`Distribution` histograms, not as samples.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from delta_hil.system.stats import Distribution

#: the README's real-time target for missed commands (a share of the ticks)
MISSED_TARGET = 0.005
#: the README's target for a run's start-up, from the launch to the first tick [s]
STARTUP_TARGET_S = 2.0

__all__ = ["MISSED_TARGET", "STARTUP_TARGET_S", "CAUSES", "COMPONENTS", "Distribution", "Attribution", "attribute", "plot_timing", "dominant_cause",
           "bucket_max"]

CAUSES = ("controller", "plant", "bus")
COMPONENTS = ("feedback_transport", "controller_wake", "controller_compute", "command_transport", "plant_pickup")
#: miss ticks kept per cause for the figure (all are counted)
MISSES_DRAWN = 100_000
#: points per curve of timing.png: a long run is reduced to the largest value of each bucket of ticks
PLOT_BUCKETS = 20_000


def bucket_max(x: np.ndarray, size: int) -> np.ndarray:
    """The largest finite value of each run of ``size`` samples (NaN where a bucket has none)."""
    n = len(x) // size * size
    if size == 1 or n == 0:
        return np.asarray(x, dtype=float)
    b = np.asarray(x[:n], dtype=float).reshape(-1, size)
    has = np.isfinite(b).any(axis=1)
    out = np.full(len(b), np.nan)
    out[has] = np.nanmax(b[has], axis=1)
    return out


class Attribution:
    """Misses by cause and the distributions of the chain's parts, accumulated over chunks of ticks.

    ``ticks`` (the run's length) sets the bucket size of the figure's curves; ``deadline_s`` is the plant's
    command deadline.
    """

    def __init__(self, ticks: int, deadline_s: float) -> None:
        self.deadline = deadline_s
        self.bucket = max(1, math.ceil(ticks / PLOT_BUCKETS))
        self.by_cause = dict.fromkeys(CAUSES, 0)
        self.parts = {name: Distribution() for name in (*COMPONENTS, "lateness", "latency")}
        self.miss_ticks: dict[str, list[np.ndarray]] = {c: [] for c in CAUSES}
        self.curves: dict[str, list[np.ndarray]] = {"lateness": [], "latency": []}
        self._drawn = 0

    def add(self, k0: int, cols: Mapping[str, np.ndarray]) -> None:
        """Ticks k0 .. k0 + n - 1: the plant's timing columns and the controller's (NaN where it recorded nothing)."""
        col = {name: np.asarray(v, dtype=float).reshape(-1) for name, v in cols.items()}
        n = len(col["missed"])
        nan = np.full(n, np.nan)
        fb, rx, read = col["t_feedback"], col["t_cmd_rx"], col["t_cmd_read"]
        c_rx, c_wake, c_sent = (col.get(name, nan) for name in ("t_feedback_rx", "t_wake", "t_sent"))
        chain = {"feedback_transport": c_rx - fb, "controller_wake": c_wake - c_rx, "controller_compute": c_sent - c_wake,
                 "command_transport": rx - c_sent, "plant_pickup": read - rx}
        for name, x in chain.items():
            self.parts[name].add(x)
        self.parts["lateness"].add(col["lateness_s"])
        self.parts["latency"].add(col["latency_s"])
        missed = col["missed"] == 1.0
        causes = np.full(n, "", dtype=object)
        never_sent, never_arrived = missed & ~np.isfinite(c_sent), missed & np.isfinite(c_sent) & ~np.isfinite(rx)
        timed = missed & ~never_sent & ~never_arrived
        on_time = timed & (rx <= fb + self.deadline)
        bus = np.nansum(np.column_stack([chain["feedback_transport"], chain["command_transport"]]), axis=1)
        own = np.nansum(np.column_stack([chain["controller_wake"], chain["controller_compute"]]), axis=1)
        late = timed & ~on_time
        causes[never_sent] = "controller"  # it never answered tick k (stopped, dead, or skipped it)
        causes[never_arrived] = "bus"  # answered, never arrived
        causes[on_time] = "plant"  # on time at the plant's socket, read late
        causes[late & (bus > own)] = "bus"
        causes[late & ~(bus > own)] = "controller"
        for c in CAUSES:
            ticks = k0 + np.flatnonzero(causes == c)
            self.by_cause[c] += len(ticks)
            if self._drawn < MISSES_DRAWN and len(ticks):
                self.miss_ticks[c].append(ticks[: MISSES_DRAWN - self._drawn])
                self._drawn += min(len(ticks), MISSES_DRAWN - self._drawn)
        for name, x in (("lateness", col["lateness_s"]), ("latency", col["latency_s"])):
            self.curves[name].append(bucket_max(x, self.bucket))

    def result(self, overruns: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """``misses_by_cause``, ``components_us`` and ``plant_overruns`` (from the plant's results) for report.json."""
        o = overruns or {}
        return {
            "misses_by_cause": dict(self.by_cause),
            "components_us": {name: self.parts[name].summary_us() for name in COMPONENTS},
            "plant_overruns": {"count": int(o.get("count", 0)), "total_ms": round(float(o.get("total_s", 0.0)) * 1e3, 3),
                               "max_ms": round(float(o.get("max_s", 0.0)) * 1e3, 3)},
        }


def attribute(plant: Mapping[str, np.ndarray], ctl: Mapping[str, np.ndarray] | None, deadline_s: float,
              overruns: Mapping[str, Any] | None = None) -> tuple[dict[str, Any], Attribution]:
    """:class:`Attribution` of whole-run arrays in one chunk (report part, accumulator)."""
    acc = Attribution(len(plant["missed"]), deadline_s)
    acc.add(0, {**plant, **(ctl or {})})
    return acc.result(overruns), acc


def dominant_cause(by_cause: Mapping[str, int]) -> str | None:
    """The cause with the most misses (None without misses)."""
    total = sum(by_cause.values())
    if not total:
        return None
    return max(by_cause, key=lambda c: by_cause[c])


def plot_timing(path: Path, acc: Attribution, Ts: float, overrun_ticks: Sequence[int], title: str) -> Path:
    """timing.png: wake-up lateness and feedback-to-command latency over time (the largest of each bucket of ticks
    in a long run) with the misses by cause and the plant's overruns, and their histograms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    late_us, lat_us = (np.concatenate(acc.curves[n]) * 1e6 if acc.curves[n] else np.zeros(0) for n in ("lateness", "latency"))
    t = np.arange(len(late_us)) * acc.bucket * Ts
    per = "" if acc.bucket == 1 else f" (largest per {acc.bucket * Ts * 1e3:g} ms)"
    fig, ax = plt.subplots(2, 2, figsize=(12, 7), gridspec_kw={"width_ratios": [3, 1]})
    ax[0, 0].plot(t, late_us, lw=0.5, color="tab:blue")
    ax[0, 0].set_ylabel(f"plant wake-up lateness [us]{per}", fontsize=8)
    ax[1, 0].plot(t[: len(lat_us)], lat_us, lw=0.5, color="tab:gray")
    deadline_us = acc.deadline * 1e6
    ax[1, 0].axhline(deadline_us, color="k", ls="--", lw=0.8, label="deadline")
    for cause, color in zip(CAUSES, ("tab:red", "tab:orange", "tab:purple")):
        if acc.miss_ticks[cause]:
            ticks = np.concatenate(acc.miss_ticks[cause])
            ax[1, 0].plot(ticks * Ts, np.full(len(ticks), deadline_us), "|", ms=12, color=color,
                          label=f"missed: {cause} ({acc.by_cause[cause]})")
    for k in overrun_ticks:
        ax[0, 0].axvline(k * Ts, color="tab:orange", lw=0.8, alpha=0.6)
    ax[1, 0].set_ylabel(f"feedback to command [us]{per}", fontsize=8)
    ax[1, 0].set_xlabel("simulated time [s]")
    ax[1, 0].legend(loc="upper right", fontsize=8)
    for row, name in ((0, "lateness"), (1, "latency")):
        d = acc.parts[name]
        if d.n:
            edges = d.LO * d.RATIO ** np.arange(d.bins + 1) * 1e6
            used = np.flatnonzero(d.counts)
            lo, hi = used[0], used[-1] + 1
            step = max(1, (hi - lo) // 60)  # about 60 bars
            starts = np.arange(lo, hi, step)
            counts = np.add.reduceat(d.counts[lo:hi], starts - lo)
            left, right = edges[starts], edges[np.minimum(starts + step, hi)]
            ax[row, 1].bar(left, counts, width=right - left, align="edge", log=True,
                           color="tab:blue" if row == 0 else "tab:gray")
            ax[row, 1].set_xscale("log")
        ax[row, 1].set_xlabel("us")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
